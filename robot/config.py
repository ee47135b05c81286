"""The YAM arm's fixed facts and settings, for its driver (robot/yam.py, which exports them too): joint names,
motor IDs and types, joint limits, ArmConfig (a docstring per field: robot.record's and deploy.arm's command
lines nest it, a flag per field: --rate-hz, --reply-timeout, --max-velocity, ...), ArmState, and the driver's
exceptions.

Exports: NAMES, MOTOR_IDS, MOTOR_TYPES, JOINT_LIMITS, ArmConfig, ArmState, UnsafeCommand, ArmHalted, EnableRefused.
"""
import dataclasses

import numpy as np

NAMES = ("j1", "j2", "j3", "j4", "j5", "j6", "gripper")
MOTOR_IDS = (0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07)
MOTOR_TYPES = ("DM4340",) * 3 + ("DM4310",) * 3
JOINT_LIMITS = np.array([[-2.618, 3.142], [0.0, 3.665], [0.0, 3.142], [-1.693, 1.571], [-1.571, 1.571],
                         [-2.094, 2.094]])  # (6, 2) rad


@dataclasses.dataclass
class ArmConfig:
    rate_hz: float = 250.0
    """rate of the MIT-mode command loop"""
    kp: tuple[float, ...] = (80.0, 80.0, 80.0, 40.0, 10.0, 10.0, 20.0)
    """position gains of j1..j6 and the gripper (Nm/rad)"""
    kd: tuple[float, ...] = (5.0, 5.0, 5.0, 1.5, 1.0, 1.0, 0.5)
    """velocity gains of j1..j6 and the gripper (Nm s/rad)"""
    max_velocity: float = 1.5
    """fastest the commanded position moves (rad/s); bounds the per-tick step, v_des and a reply's plausible jump"""
    hand_velocity: float = 10.0
    """fastest a hand moves the arm in passive mode (rad/s): the plausible jump of a reply there"""
    limit_margin: float = 0.05
    """targets (and the arm at enable or hold) up to this far beyond a limit (rad; gripper: opening) are taken,
    clipped onto it or walked in from it; further ones are refused"""
    reply_timeout: float = 0.025
    """a motor whose newest reply is older than this (s, by the bus's timestamps) halts the arm"""
    damping_kd: tuple[float, ...] = (3.0, 3.0, 3.0, 1.0, 0.5, 0.5, 0.3)
    """kd of the damping frames of a halt"""
    damping_seconds: float = 0.5
    """how long a halt damps before it disables the motors"""
    passive_kd: tuple[float, ...] = (0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.1)
    """kd while hand guiding (passive mode)"""
    gravity_torque_limit: tuple[float, ...] = (14.0, 14.0, 14.0, 5.0, 5.0, 5.0)
    """largest gravity feed-forward per joint (Nm), half the motors' T_MAX"""
    gripper_motor: str = "DM4310"
    """the gripper's motor: DM4310 or DM3507"""
    gripper_closed: float = 0.0
    """motor position of the closed gripper (rad); calibrate on your arm"""
    gripper_open: float = 2.0
    """motor position of the open gripper (rad); calibrate on your arm"""
    gripper_torque_limit: float = 1.0
    """most torque the gripper squeezes (or pushes a clog) with (Nm): its command leads it by at most this / kp"""
    supply_voltage: int = 24
    """the motors' supply voltage (V), 24 or 48, as the arm is wired: it sets the ranges the frames are mapped over
    (robot/damiao.py), and enable() checks the motors agree"""
    motor_timeout: float = 0.4
    """longest communication timeout (TIMEOUT register, s) enable() accepts; a motor with none is refused
    (robot.record and deploy.arm raise it to --reply-timeout where that is longer)"""
    enable_timeout: float = 0.5
    """how long enable() waits for every motor's answer (s)"""


@dataclasses.dataclass
class ArmState:
    """One read of the arm: per motor (j1..j6, gripper) the last reply and when it came (the driver's clock)."""
    positions: np.ndarray  # (7,) rad, the gripper's as its motor position
    velocities: np.ndarray  # (7,) rad/s
    torques: np.ndarray  # (7,) Nm
    temperatures: np.ndarray  # (7, 2) MOSFET, rotor (deg C)
    errors: np.ndarray  # (7,) error codes, 1 = normal
    stamps: np.ndarray  # (7,) arrival times
    gripper: float  # opening in [0, 1]

    def proprioception(self):
        """(7,) the six joint positions then the gripper opening: the observation's "state"."""
        return np.concatenate([self.positions[:6], [self.gripper]])


class UnsafeCommand(ValueError):
    """A target or frame that the safety layer refused; it was not sent."""


class ArmHalted(RuntimeError):
    """The arm has halted (damping, then disabled); the message says why."""


class EnableRefused(ArmHalted):
    """enable() found the arm unsafe to enable (registers, a latched error, a joint beyond its limits); no motor
    was enabled."""
