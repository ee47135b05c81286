"""The I2RT YAM arm (paper Sec. IV-C) over CAN with python-can: six Damiao joints and a linear gripper.

    arm = YAM("can0")              # or YAM(bus=...) on any python-can bus, e.g. robot.sim's virtual one
    arm.enable()                   # registers checked, every motor answers, the loop starts where the arm is
    arm.command(q, gripper)        # q (6,) joint positions (rad), gripper opening in [0, 1]: 0 closed, 1 open
    arm.state()                    # ArmState: positions, velocities, torques, temperatures, error codes
    arm.passive()                  # hand guiding: no stiffness, gravity feed-forward when a model is given
    arm.hold()                     # back to position control where the arm is
    arm.close()                    # damping, then disable

Action space: a target in R^6 x [0, 1], the six joint positions and the gripper opening, as one Euclidean
point of R^7 (manifolds.Euclidean(7)). A control thread sends MIT-mode frames to the seven motors at `rate_hz`
(250): the commanded position walks from where the arm is toward the target by at most one step, max_velocity /
rate_hz, a tick; v_des is that walk's velocity, cut so that the frame's equilibrium p_des + kd v_des / kp (where
the motor settles if no further frame comes) never passes the target; tau_ff is the gravity torque of the
model, if one is given. The gripper's command leads its measured position by at most gripper_torque_limit / kp.

Safety, inside the driver where no caller can step around it: every frame is checked just before it is sent
(robot/safety.py: finite, inside the limits, one step from the last position frame or the measured position, its
equilibrium inside the limits, speed, gains, torque); one that fails is not sent and the arm halts: damping
frames (kp = 0, kd = damping_kd, the gravity feed-forward) for damping_seconds, then disable frames, and every
later call raises ArmHalted. Reply ages come from the bus's timestamps (`bus_clock`).

The faults it answers, fault by fault (detection, what is sent, measured bounds, tests): docs/robot.md's table.

Exports: JOINT_LIMITS, MOTOR_IDS, MOTOR_TYPES, NAMES, ArmConfig, ArmState, UnsafeCommand, ArmHalted,
EnableRefused, YAM. The gravity feed-forward from a MuJoCo model is robot/gravity.py's MujocoGravity.
"""
import math
import threading
import time

import numpy as np

from robot import damiao, safety, startup
from robot.config import (JOINT_LIMITS, MOTOR_IDS, MOTOR_TYPES, NAMES, ArmConfig, ArmHalted, ArmState,  # noqa: F401
                          EnableRefused, UnsafeCommand)

JUMP_TOLERANCE = 0.05  # rad a reply may move beyond the fastest motion * dt (encoder noise, overshoot)
LABELS = [f"{name} ({motor_id:#04x})" for name, motor_id in zip(NAMES, MOTOR_IDS)]


class YAM:
    """The arm on a python-can bus: SocketCAN `channel` (can0), or an existing `bus` (shut down by close() only
    if close_bus); `gravity` q (6,) -> tau (6,), e.g. a MujocoGravity; `bus_clock` the clock of the bus's
    timestamps (default: time.time for the SocketCAN bus opened here, else `clock`); `clock` and `sleep` are the
    driver's time, of the loop thread and of enable()'s waits for the motors' answers (robot/lockstep.py runs
    both on a simulated clock); see the module docstring."""

    def __init__(self, channel="can0", bus=None, config=None, gravity=None, clock=time.monotonic, close_bus=False,
                 bus_clock=None, sleep=time.sleep):
        self.config = config or ArmConfig()
        c = self.config
        if len(c.kp) != 7 or len(c.kd) != 7 or len(c.damping_kd) != 7 or len(c.passive_kd) != 7:
            raise ValueError("ArmConfig kp, kd, damping_kd and passive_kd need 7 values (j1..j6, gripper)")
        self.motors = [damiao.motor(kind, c.supply_voltage) for kind in MOTOR_TYPES + (c.gripper_motor,)]
        if bus is None:
            import can
            try:
                bus = can.Bus(channel=channel, interface="socketcan", bitrate=1_000_000)
            except (OSError, can.CanError) as error:
                raise ValueError(f"cannot open the CAN interface {channel!r} ({error}); bring it up with "
                                 f"sudo ip link set {channel} type can bitrate 1000000 && "
                                 f"sudo ip link set {channel} up") from None
            self._owns_bus, bus_clock = True, bus_clock or time.time  # SocketCAN stamps with the kernel's wall clock
        else:
            self._owns_bus = close_bus
        self._bus, self.gravity, self.clock, self.bus_clock = bus, gravity, clock, bus_clock or clock
        self._sleep = sleep
        lo, hi = sorted((c.gripper_closed, c.gripper_open))
        self.limits = np.concatenate([JOINT_LIMITS, [[lo, hi]]])  # (7, 2) motor positions
        self.margin = np.array([c.limit_margin] * 6 + [c.limit_margin * (hi - lo)])  # (7,) motor positions
        self.max_step = c.max_velocity / c.rate_hz
        self._lock = threading.Lock()
        self._thread = None
        n = len(MOTOR_IDS)
        self._position, self._velocity, self._torque = np.zeros(n), np.zeros(n), np.zeros(n)
        self._temperature, self._error, self._stamp = np.zeros((n, 2)), np.zeros(n, int), np.full(n, -np.inf)
        self._phase = "off"  # off, running, damping, disabled
        self._reset()

    def _reset(self):
        self.halt_reason = self.halted_at = None  # why and when (clock) the arm halted
        self.fault = None  # the fault that halted it, or None for a requested stop
        self._target = None  # (7,) motor positions
        self._command = None  # (7,) the walk's position; None: the next position frame starts a run
        self._last_sent = np.full(len(MOTOR_IDS), np.nan)  # last position frame of the run, NaN: none
        self._mode, self._gravity_failed = "position", False

    # ----- what a caller may do
    def enable(self, loop=True, between=None):
        """Check the motors' registers, clear a latched lost-communication error, refuse a joint beyond its limits
        by more than the margin (EnableRefused, nothing enabled), enable every motor, hold where the arm is and
        start the loop thread. loop=False starts no thread: the caller then runs tick() itself (lock-step), and
        `between`, if given, is called while waiting for the motors' answers (e.g. SimArm.poll)."""
        if self._phase in ("running", "damping") or self._thread is not None and self._thread.is_alive():
            raise RuntimeError("the arm is already enabled")
        self._reset()
        while self._bus.recv(timeout=0) is not None:  # what came before is no answer to what follows
            pass
        c = self.config
        values = startup.read_registers(self._bus, MOTOR_IDS, between=between, timeout=c.enable_timeout,
                                        clock=self.clock, sleep=self._sleep)
        problems = startup.register_problems(values, self.motors, MOTOR_IDS, LABELS, c.motor_timeout)
        if problems:
            raise EnableRefused("enable refused: " + "; ".join(problems))
        self._ask(damiao.DISABLE, between)  # answered with position and error code, and enables nothing
        lost = [i for i in range(7) if self._error[i] == damiao.LOST_COMMUNICATION]
        for i in lost:  # latched by a bus cut or a host that stopped: cleared, as the motors need to be enabled
            self._send(i, damiao.special(damiao.CLEAR_ERROR))
        if lost:
            self._ask(damiao.DISABLE, between)
        problems = self._enable_problems()
        if not problems:
            self._ask(damiao.ENABLE, between)
            problems = self._enable_problems(enabled=True)
        if problems:
            self._disable_all()
            self._phase = "off"
            raise EnableRefused("enable refused: " + "; ".join(problems))
        self._target = np.clip(self._position, self.limits[:, 0], self.limits[:, 1])
        self._phase = "running"
        if loop:
            self._thread = threading.Thread(target=self._loop, name="yam-control", daemon=True)
            self._thread.start()

    def check(self, joints, gripper):
        """The safety layer's verdict on a target without sending it: the (7,) target (joints, gripper opening)
        clipped onto the limits, or UnsafeCommand if it is not finite or beyond a limit by more than the margin."""
        return safety.check_target(joints, gripper, JOINT_LIMITS, self.config.limit_margin, NAMES)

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
        """Back to position control, holding where the arm is now; UnsafeCommand (and still passive) if a joint
        is beyond its limits by more than the margin."""
        self._check_running()
        with self._lock:
            problem = self._outside(self._position)
            if problem:
                raise UnsafeCommand(f"hold refused: {problem}; move it back by hand")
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
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.config.damping_seconds + 2.0)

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
    def _loop(self):
        period = 1.0 / self.config.rate_hz
        wake = self.clock()
        while self.tick():
            wake += period
            delay = wake - self.clock()
            if delay > 0:
                self._sleep(delay)
            else:
                wake = self.clock()  # overran: start the schedule again rather than burst

    def tick(self):
        """One period of the loop, a state machine: running (read the replies, check them, send the commands),
        then on any halt damping (from this same tick, for damping_seconds), then disabled. Returns False once
        the motors are disabled."""
        now = self.clock()
        if self._phase == "running":
            try:
                self._read(halt_on_problems=True)
                self._check_fresh(now)
                if self.halt_reason is None:
                    self._send_commands()
            except UnsafeCommand as error:
                self._request_halt(str(error))
            except Exception as error:  # noqa: BLE001 - any crash of the tick halts the arm, damping
                self._request_halt(f"control loop crashed: {error!r}")
            if self.halt_reason is not None:  # no walk any more: replies are judged as under a hand
                self._phase, self._damp_until, self._command = "damping", now + self.config.damping_seconds, None
        if self._phase == "damping":
            if now < self._damp_until:
                self._damp()
            else:
                self._disable_all()
        return self._phase in ("running", "damping")

    def _damp(self):
        """Damping frames to every motor, each on its own: one that fails to go out is tried again next tick."""
        try:
            self._read(halt_on_problems=False)  # the measured position, for the gravity feed-forward
        except Exception:  # noqa: BLE001 - a failing bus must not stop the damping of the others
            pass
        tau = np.zeros(7)
        if self.gravity is not None and not self._gravity_failed:
            try:
                tau = self._gravity_torque(self._position.copy())
                if not np.isfinite(tau).all():
                    raise FloatingPointError(f"gravity torque {tau}")
            except Exception:  # noqa: BLE001 - a model that fails is not asked again; damping goes on without it
                self._gravity_failed, tau = True, np.zeros(7)
        for i in range(7):
            try:
                self._send_mit(i, 0.0, 0.0, 0.0, self.config.damping_kd[i], tau[i], None)
            except Exception:  # noqa: BLE001
                pass

    def _send_commands(self):
        c = self.config
        with self._lock:
            position = self._position.copy()
            if self._mode == "hold":
                self._target, self._mode, self._command = np.clip(position, *self.limits.T), "position", None
            mode, target = self._mode, self._target.copy()
        tau = self._gravity_torque(position) if self.gravity is not None else np.zeros(7)
        if mode == "passive":
            self._command = None
            for i in range(7):
                self._send_mit(i, 0.0, 0.0, 0.0, c.passive_kd[i], tau[i], position)
            return
        if self._command is None:  # a run starts where the arm is, not where it should be
            problem = self._outside(position)
            if problem:
                raise UnsafeCommand(f"cannot start position control: {problem}")
            self._command = position
        self._command, velocity = safety.walk(self._command, target, position, self.max_step, c.rate_hz, c.kp, c.kd,
                                              c.gripper_torque_limit / c.kp[6])
        for i in range(7):
            self._send_mit(i, self._command[i], velocity[i], c.kp[i], c.kd[i], tau[i], position)

    def _send_mit(self, i, p, v, kp, kd, tau, measured):
        """The last check before a frame goes out; one that fails it is not sent (UnsafeCommand: the arm halts)."""
        c = self.config
        finite = all(math.isfinite(x) for x in (p, v, kp, kd, tau))
        tau_limit = c.gravity_torque_limit[i] if i < 6 else 0.0
        if kp > 0:  # a position frame: the motor will pull toward p
            reference = self._last_sent[i] if math.isfinite(self._last_sent[i]) else measured[i]
            problem = safety.frame_problem(p, v, kp, kd, tau, reference, self.limits[i], self.max_step,
                                           c.max_velocity, c.kp[i], c.kd[i], tau_limit)
            if problem:
                raise UnsafeCommand(f"{NAMES[i]} frame p={p} v={v} kp={kp} kd={kd} tau={tau} not sent: {problem}")
            self._last_sent[i] = p
        elif (not finite or v != 0 or abs(tau) > tau_limit + safety.TOLERANCE
              or kd > max(c.damping_kd[i], c.passive_kd[i])):
            raise UnsafeCommand(f"{NAMES[i]} damping frame v={v} kd={kd} tau={tau} not sent")
        else:
            self._last_sent[i] = np.nan  # no position commanded: the next position frame starts from the measured one
        self._send(i, damiao.encode_mit(self.motors[i], p, v, kp, kd, tau))

    def _gravity_torque(self, position):
        limit = np.array(self.config.gravity_torque_limit)
        return np.append(np.clip(self.gravity(position[:6]), -limit, limit), 0.0)  # (7,), none for the gripper

    # ----- replies
    def _read(self, halt_on_problems):
        while (message := self._bus.recv(timeout=0)) is not None:
            problem = self._receive(message, checks=True)
            if problem and halt_on_problems:
                self._request_halt(problem)

    def _receive(self, message, checks):
        """Take a reply into the state; returns what is wrong with it (and leaves the state alone), or None.
        Frames that are no reply of ours (extended IDs, remote or error frames, other IDs) are passed over."""
        i = message.arbitration_id - damiao.REPLY_OFFSET - MOTOR_IDS[0]
        if message.is_extended_id or message.is_remote_frame or message.is_error_frame or not 0 <= i < 7:
            return None
        name = LABELS[i]
        if message.dlc != 8 or len(message.data) != 8:
            return f"corrupted reply from {name}: {message.dlc} bytes instead of 8"
        reply = damiao.decode_reply(self.motors[i], message.data)
        if reply.motor_id != MOTOR_IDS[i] & 0xF:
            return f"corrupted reply on {message.arbitration_id:#05x}: it names motor {reply.motor_id:#x}, not {name}"
        stamp = message.timestamp + (self.clock() - self.bus_clock())  # the bus's time of the reply, on our clock
        if checks:
            if reply.error != 1:
                return f"{name} reported error {reply.error:#x} ({damiao.ERRORS.get(reply.error, 'unknown')})"
            elapsed = stamp - self._stamp[i]  # under the loop's walk, or a hand's (passive, or before a run starts)
            fastest = self.config.max_velocity if self._command is not None else self.config.hand_velocity
            if abs(reply.position - self._position[i]) > fastest * elapsed + JUMP_TOLERANCE:
                return (f"implausible reply from {name}: position jumped from {self._position[i]:.3f} to "
                        f"{reply.position:.3f} rad in {1000 * elapsed:.0f} ms")
        with self._lock:
            self._position[i], self._velocity[i], self._torque[i] = reply.position, reply.velocity, reply.torque
            self._temperature[i] = reply.mosfet_temperature, reply.rotor_temperature
            self._error[i], self._stamp[i] = reply.error, stamp
        return None

    def _check_fresh(self, now):
        age = now - self._stamp
        i = int(np.argmax(age))
        if age[i] > self.config.reply_timeout:
            self._request_halt(f"no reply from {LABELS[i]} for {1000 * age[i]:.0f} ms "
                               f"(deadline {1000 * self.config.reply_timeout:.0f} ms)")

    # ----- enabling
    def _ask(self, code, between):
        """Send a special frame to every motor and wait for each to answer (for ENABLE: as enabled)."""
        self._stamp[:] = -np.inf
        for i in range(7):
            self._send(i, damiao.special(code))
        startup.wait_for(self._bus, lambda message: self._receive(message, checks=False), between,
                         lambda: np.isfinite(self._stamp).all() and (code != damiao.ENABLE or (self._error == 1).all()),
                         self.config.enable_timeout, self.clock, self._sleep)

    def _enable_problems(self, enabled=False):
        c = self.config
        problems = startup.answer_problems(self._stamp, self._error, self.clock(), LABELS, enabled,
                                           c.enable_timeout + c.reply_timeout)
        if not problems and (problem := self._outside(self._position)):
            problems.append(f"{problem}; move it back by hand")
        return problems

    def _outside(self, position):
        return safety.outside(position, self.limits, self.margin, NAMES)

    # ----- sending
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

    def _disable_all(self):
        self._phase = "disabled"
        for i in range(7):
            try:
                self._send(i, damiao.special(damiao.DISABLE))
            except Exception:  # noqa: BLE001 - the other motors still get theirs
                pass

    def _send(self, i, data):
        import can
        self._bus.send(can.Message(arbitration_id=MOTOR_IDS[i], data=data, is_extended_id=False))

    def _gripper_position(self, opening):
        return self.config.gripper_closed + opening * (self.config.gripper_open - self.config.gripper_closed)

    def _gripper_opening(self, position):
        c = self.config
        return float(np.clip((position - c.gripper_closed) / (c.gripper_open - c.gripper_closed), 0.0, 1.0))
