"""The I2RT YAM arm (paper Sec. IV-C) over CAN with python-can: six Damiao joints and a linear gripper.

    arm = YAM("can0")              # or YAM(bus=...) on any python-can bus, e.g. robot.sim's virtual one
    arm.enable()                   # every motor answers, the target is where the arm is, the loop starts
    arm.command(q, gripper)        # q (6,) joint positions (rad), gripper opening in [0, 1]: 0 closed, 1 open
    arm.state()                    # ArmState: positions, velocities, torques, temperatures, error codes
    arm.passive()                  # hand guiding: no stiffness, gravity feed-forward when a model is given
    arm.close()                    # damping, then disable

Action space: a target in R^6 x [0, 1], the six joint positions and the gripper opening, as one Euclidean
point of R^7 (manifolds.Euclidean(7)). A control thread sends MIT-mode commands to the seven motors at
`rate_hz` (250 by default): the commanded position walks toward the target by at most max_velocity / rate_hz
a tick, v_des is that walk's velocity, tau_ff the gravity torque of the model if one is given.

Safety, inside the driver where no caller can step around it:
- a target that is not finite, or beyond a joint limit (or the gripper's [0, 1]) by more than `limit_margin`,
  is refused with UnsafeCommand and nothing changes; one within the margin is clipped onto the limit;
- every position frame is checked once more just before it is sent: finite, inside the limits, within one
  step of the last, |v_des| <= max_velocity, |tau_ff| <= gravity_torque_limit; otherwise nothing is sent;
- the loop halts on a reply missing or stale past `reply_timeout` (25 ms), any error code, a reply that is
  malformed (length, motor ID) or implausible (a position jump no motor can make in one tick), a motor that
  reports itself disabled, or a crash of the loop: it sends damping frames (kp = 0, kd = damping_kd) for
  `damping_seconds`, then disable frames, and every later call raises ArmHalted with the reason.
The motors themselves fall into damping when no command arrives for their timeout (commonly 400 ms),
which covers a host that stops altogether.

Exports: JOINT_LIMITS, MOTOR_IDS, MOTOR_TYPES, NAMES, ArmConfig, ArmState, UnsafeCommand, ArmHalted, YAM.
The gravity feed-forward from a MuJoCo model is robot/gravity.py's MujocoGravity.
"""
import dataclasses
import math
import threading
import time

import numpy as np

from robot import damiao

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
    """fastest the commanded position moves (rad/s); bounds the per-tick step and v_des"""
    limit_margin: float = 0.05
    """targets up to this far beyond a limit (rad; gripper: opening) are clipped onto it, further ones refused"""
    reply_timeout: float = 0.025
    """a motor silent for longer than this (s) halts the arm"""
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
    enable_timeout: float = 0.5
    """how long enable() waits for every motor's answer (s)"""


@dataclasses.dataclass
class ArmState:
    """One read of the arm: per motor (j1..j6, gripper) the last reply and when it came (time.monotonic)."""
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
    """A target that the safety layer refused; nothing was sent."""


class ArmHalted(RuntimeError):
    """The arm has halted (damping, then disabled); the message says why."""


class YAM:
    """The arm on a python-can bus: SocketCAN `channel` (can0), or an existing `bus` (shut down by close() only
    if close_bus); `gravity` q (6,) -> tau (6,), e.g. a MujocoGravity; see the module docstring."""

    def __init__(self, channel="can0", bus=None, config=None, gravity=None, clock=time.monotonic, close_bus=False):
        self.config = config or ArmConfig()
        c = self.config
        if len(c.kp) != 7 or len(c.kd) != 7 or len(c.damping_kd) != 7 or len(c.passive_kd) != 7:
            raise ValueError("ArmConfig kp, kd, damping_kd and passive_kd need 7 values (j1..j6, gripper)")
        self.motor_types = MOTOR_TYPES + (c.gripper_motor,)
        for kind in self.motor_types:
            damiao._ranges(kind)
        if bus is None:
            import can
            try:
                bus = can.Bus(channel=channel, interface="socketcan", bitrate=1_000_000)
            except (OSError, can.CanError) as error:
                raise ValueError(f"cannot open the CAN interface {channel!r} ({error}); bring it up with "
                                 f"sudo ip link set {channel} type can bitrate 1000000 && "
                                 f"sudo ip link set {channel} up") from None
            self._owns_bus = True
        else:
            self._owns_bus = close_bus
        self._bus, self.gravity, self.clock = bus, gravity, clock
        lo, hi = sorted((c.gripper_closed, c.gripper_open))
        self.limits = np.concatenate([JOINT_LIMITS, [[lo, hi]]])  # (7, 2) motor positions
        self.max_step = c.max_velocity / c.rate_hz
        self._lock = threading.Lock()
        self._thread = None
        self.halt_reason = self.halted_at = None  # why and when (clock) the arm halted
        self.fault = None  # the fault that halted it, or None for a requested stop
        self.sent = 0  # frames sent
        n = len(MOTOR_IDS)
        self._position, self._velocity, self._torque = np.zeros(n), np.zeros(n), np.zeros(n)
        self._temperature, self._error, self._stamp = np.zeros((n, 2)), np.zeros(n, int), np.full(n, -np.inf)
        self._reply_time = np.full(n, -np.inf)  # the bus's timestamp of each motor's last reply
        self._target = self._command = None  # (7,) motor positions
        self._mode, self._phase = "position", "off"  # phase: off, running, damping, disabled

    # ----- what a caller may do
    def enable(self, loop=True, between=None):
        """Enable every motor, wait for each to answer as normal, hold where the arm is, start the loop thread.
        loop=False starts no thread: the caller then runs tick() itself (lock-step simulation), and `between`,
        if given, is called while waiting for the answers (e.g. SimArm.poll)."""
        if self._phase != "off":
            raise RuntimeError("the arm is already enabled")
        self._drain()
        for i in range(len(MOTOR_IDS)):
            self._send(i, damiao.special(damiao.ENABLE))
        deadline = time.monotonic() + self.config.enable_timeout
        while time.monotonic() < deadline and not (np.isfinite(self._stamp).all() and (self._error == 1).all()):
            if between is not None:
                between()
            self._receive(self._bus.recv(timeout=0.01), checks=False)
        silent = [f"{NAMES[i]} ({MOTOR_IDS[i]:#04x})" for i in range(len(MOTOR_IDS)) if not np.isfinite(self._stamp[i])]
        bad = [f"{NAMES[i]}: {damiao.ERRORS.get(e, hex(e))}" for i, e in enumerate(self._error)
               if e != 1 and np.isfinite(self._stamp[i])]
        if silent or bad:
            for i in range(len(MOTOR_IDS)):
                self._send(i, damiao.special(damiao.DISABLE))
            raise ArmHalted("enable failed: " + "; ".join(
                ([f"no answer from {', '.join(silent)}"] if silent else []) + bad))
        self._command = np.clip(self._position, self.limits[:, 0], self.limits[:, 1])
        self._target = self._command.copy()
        self._last_sent = self._command.copy()
        self._phase = "running"
        if loop:
            self._thread = threading.Thread(target=self._loop, name="yam-control", daemon=True)
            self._thread.start()

    def check(self, joints, gripper):
        """The safety layer's verdict on a target without sending it: the (7,) target (joints, gripper opening)
        clipped onto the limits, or UnsafeCommand if it is not finite or beyond a limit by more than the margin."""
        target = np.concatenate([np.asarray(joints, dtype=np.float64).reshape(-1), np.ravel([gripper]).astype(float)])
        if target.shape != (7,):
            raise UnsafeCommand(f"a command is 6 joint positions and a gripper opening, got {target.shape[0] - 1} "
                                "joint values")
        if not np.isfinite(target).all():
            raise UnsafeCommand(f"refused a non-finite command {target.tolist()}")
        m = self.config.limit_margin
        limits = np.concatenate([JOINT_LIMITS, [[0.0, 1.0]]])
        outside = np.flatnonzero((target < limits[:, 0] - m) | (target > limits[:, 1] + m))
        if outside.size:
            i = outside[0]
            raise UnsafeCommand(f"refused {NAMES[i]} = {target[i]:.4f}, outside [{limits[i, 0]}, {limits[i, 1]}] "
                                f"by more than the margin {m}")
        return np.clip(target, limits[:, 0], limits[:, 1])

    def command(self, joints, gripper):
        """Set the target: joints (6,) rad, gripper opening in [0, 1]. Refused (UnsafeCommand) if not finite or
        beyond a limit by more than the margin; clipped onto the limits within it."""
        self._check_running()
        target = self.check(joints, gripper)
        target[6] = self._gripper_position(target[6])
        with self._lock:
            self._target, self._mode = target, "position"

    def passive(self):
        """Hand guiding: kp = 0, a little damping, and the gravity feed-forward if the arm has a model."""
        self._check_running()
        with self._lock:
            self._mode = "passive"

    def hold(self):
        """Back to position control, holding where the arm is now."""
        self._check_running()
        with self._lock:
            self._mode = "hold"

    def state(self):
        """The latest ArmState; raises ArmHalted once the arm has halted on a fault."""
        if self.fault:
            raise ArmHalted(self.fault)
        with self._lock:
            p = self._position.copy()
            return ArmState(p, self._velocity.copy(), self._torque.copy(), self._temperature.copy(),
                            self._error.copy(), self._stamp.copy(), self._gripper_opening(p[6]))

    def halt(self, reason="halt requested"):
        """Stop now: the loop damps, then disables. Returns once done (or after a timeout)."""
        self._request_halt(reason, fault=False)
        self._join()

    def close(self):
        """Halt (if running) and release the bus."""
        if self._phase in ("running", "damping"):
            self.halt("closed")
            if self._thread is None:  # lock-step: no loop to damp, disable now
                self._disable_all()
        if self._owns_bus:
            self._bus.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ----- the loop
    def _check_running(self):
        if self.halt_reason:
            raise ArmHalted(self.halt_reason)
        if self._phase == "off":
            raise RuntimeError("enable() the arm first")

    def _request_halt(self, reason, fault=True):
        if self.halt_reason is None:
            self.halt_reason = reason
            self.halted_at = self.clock()
            if fault:
                self.fault = reason

    def _join(self):
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.config.damping_seconds + 2.0)

    def _loop(self):
        period = 1.0 / self.config.rate_hz
        wake = self.clock()
        while self.tick():
            wake += period
            delay = wake - self.clock()
            if delay > 0:
                time.sleep(delay)
            else:
                wake = self.clock()  # overran: start the schedule again rather than burst

    def tick(self):
        """One period of the loop: read the replies, check them, send the seven commands; after a halt, the
        damping frames, then the disable frames. Returns False once the motors are disabled."""
        try:
            if self._phase == "running":
                while (message := self._bus.recv(timeout=0)) is not None:
                    self._receive(message)
                self._check_fresh()
                if self.halt_reason is None:
                    try:
                        self._send_commands()
                    except UnsafeCommand as error:
                        self._request_halt(str(error))
            if self._phase == "running" and self.halt_reason is not None:
                self._phase, self._damp_until = "damping", self.clock() + self.config.damping_seconds
            if self._phase == "damping":
                self._drain()
                if self.clock() < self._damp_until:
                    for i in range(7):
                        self._send(i, damiao.encode_mit(self.motor_types[i], 0.0, 0.0, 0.0,
                                                        self.config.damping_kd[i], 0.0))
                else:
                    self._disable_all()
        except Exception as error:  # noqa: BLE001 - any crash of the loop halts the arm
            self._request_halt(f"control loop crashed: {error!r}")
            if self._phase != "running":  # the halt itself failed: disable at once
                self._disable_all()
            self._phase = "damping" if self._phase == "running" else self._phase
        return self._phase in ("running", "damping")

    def _disable_all(self):
        self._phase = "disabled"
        for i in range(7):
            try:
                self._send(i, damiao.special(damiao.DISABLE))
            except Exception:  # noqa: BLE001 - the other motors still get theirs
                pass

    def _receive(self, message, checks=True):
        if message is None or not 0 <= message.arbitration_id - damiao.REPLY_OFFSET - 1 < len(MOTOR_IDS):
            return
        i = message.arbitration_id - damiao.REPLY_OFFSET - 1
        name = f"{NAMES[i]} ({MOTOR_IDS[i]:#04x})"
        if message.dlc != 8 or len(message.data) != 8:
            return self._request_halt(f"corrupted reply from {name}: {message.dlc} bytes instead of 8")
        reply = damiao.decode_reply(self.motor_types[i], message.data)
        if reply.motor_id != MOTOR_IDS[i] & 0xF:
            return self._request_halt(f"corrupted reply on {message.arbitration_id:#05x}: it names motor "
                                      f"{reply.motor_id:#x}, not {name}")
        now = self.clock()
        if checks:
            if reply.error != 1:
                return self._request_halt(f"{name} reported error {reply.error:#x} "
                                          f"({damiao.ERRORS.get(reply.error, 'unknown')})")
            v_max = damiao.MOTORS[self.motor_types[i]][1]
            elapsed = message.timestamp - self._reply_time[i]  # between the bus's timestamps of the two replies
            if abs(reply.position - self._position[i]) > v_max * elapsed + 0.05:
                return self._request_halt(f"implausible reply from {name}: position jumped from "
                                          f"{self._position[i]:.3f} to {reply.position:.3f} rad")
        with self._lock:
            self._position[i], self._velocity[i], self._torque[i] = reply.position, reply.velocity, reply.torque
            self._temperature[i] = reply.mosfet_temperature, reply.rotor_temperature
            self._error[i], self._stamp[i], self._reply_time[i] = reply.error, now, message.timestamp

    def _check_fresh(self):
        age = self.clock() - self._stamp
        i = int(np.argmax(age))
        if age[i] > self.config.reply_timeout:
            self._request_halt(f"no reply from {NAMES[i]} ({MOTOR_IDS[i]:#04x}) for {1000 * age[i]:.0f} ms "
                               f"(deadline {1000 * self.config.reply_timeout:.0f} ms)")

    def _send_commands(self):
        c = self.config
        with self._lock:
            if self._mode == "hold":
                self._target, self._mode = np.clip(self._position, self.limits[:, 0], self.limits[:, 1]), "position"
            mode, target, position = self._mode, self._target.copy(), self._position.copy()
        tau = np.zeros(7)
        if self.gravity is not None:
            tau[:6] = np.clip(self.gravity(position[:6]), -np.array(c.gravity_torque_limit), c.gravity_torque_limit)
        if mode == "passive" or not np.isfinite(self._last_sent).all():
            self._command = np.clip(position, self.limits[:, 0], self.limits[:, 1])
        if mode == "passive":
            for i in range(7):
                self._send_mit(i, self._command[i], 0.0, 0.0, c.passive_kd[i], tau[i])
            return
        step = np.clip(target - self._command, -self.max_step, self.max_step)
        self._command = self._command + step
        velocity = step * c.rate_hz
        for i in range(7):
            self._send_mit(i, self._command[i], velocity[i], c.kp[i], c.kd[i], tau[i])

    def _send_mit(self, i, p, v, kp, kd, tau):
        """The last check before a command frame goes out; a frame that fails it is not sent, and the arm halts."""
        c = self.config
        finite = all(math.isfinite(x) for x in (p, v, kp, kd, tau))
        if kp > 0:  # a position frame: the motor will pull toward p
            tolerance = 1e-9
            problem = (not finite and "not finite"
                       or not self.limits[i, 0] - tolerance <= p <= self.limits[i, 1] + tolerance and "outside the limits"
                       or abs(p - self._last_sent[i]) > self.max_step + tolerance and "a larger step than allowed"
                       or abs(v) > c.max_velocity + tolerance and "too fast"
                       or (kp > c.kp[i] or kd > c.kd[i]) and "gains above the configured ones"
                       or i < 6 and abs(tau) > c.gravity_torque_limit[i] and "too much feed-forward torque")
            if problem:
                raise UnsafeCommand(f"{NAMES[i]} frame p={p} v={v} kp={kp} kd={kd} tau={tau} not sent: {problem}")
            self._last_sent[i] = p
        elif not finite or v != 0:
            raise UnsafeCommand(f"{NAMES[i]} damping frame v={v} kd={kd} tau={tau} not sent")
        else:
            self._last_sent[i] = np.nan  # no position commanded: the next position frame starts from the measured one
        self._send(i, damiao.encode_mit(self.motor_types[i], p, v, kp, kd, tau))

    def _send(self, i, data):
        import can
        self._bus.send(can.Message(arbitration_id=MOTOR_IDS[i], data=data, is_extended_id=False))
        self.sent += 1

    def _drain(self):
        while self._bus.recv(timeout=0) is not None:
            pass

    def _gripper_position(self, opening):
        return self.config.gripper_closed + opening * (self.config.gripper_open - self.config.gripper_closed)

    def _gripper_opening(self, position):
        c = self.config
        return float(np.clip((position - c.gripper_closed) / (c.gripper_open - c.gripper_closed), 0.0, 1.0))
