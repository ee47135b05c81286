"""Simulated YAM motors on python-can's `virtual` interface, speaking the Damiao protocol of robot/damiao.py,
so that the driver, the recorder and the deployment run end to end without hardware.

    sim = SimArm("yam-sim").start()          # seven motors on the virtual channel "yam-sim"
    arm = YAM(bus=sim.host_bus())            # the driver on the same channel
    sim.inject("error", motor=2, code=0xC)   # a fault from now on; returns its onset (time.monotonic)
    sim.frames(after=t)                      # every frame the motors received since t, decoded

Each motor answers every frame it receives on motor ID + 0x10 and applies, while enabled, the MIT law
tau = kp (p_des - p) + kd (v_des - v) + tau_ff, clamped to its T_MAX. Joint dynamics, per motor and independent:
J dv/dt = tau + tau_hand - g(q) - b v, integrated by semi-implicit Euler in steps of at most 0.5 ms up to the
wall-clock time of each event, with hard stops 0.1 rad past the joint limits; g is an optional gravity
function (the torque needed to hold the arm, as MuJoCo's qfrc_bias), tau_hand = K (q_hand(t) - q) - D v an
optional scripted hand (`guide`) that moves the arm as a person would. A motor that receives no command for
`command_timeout` (0.4 s, as the real motors' default) reports lost communication (0xD) and only damps.

Faults (`inject(kind, motor, ...)`), each from its onset until `clear()`:
    drop       the motor's replies are lost (it still obeys commands)
    late       its replies come `delay` seconds late
    truncate   its replies are cut to `length` bytes
    corrupt    its replies name another motor in byte 0
    jump       its replies report the position `offset` rad away from the true one
    error      it latches error `code` (e.g. 0xC rotor over-temperature), stops driving and reports the code
    silent     it stops answering and obeying altogether (a dead motor)
    bus_cut    no frame reaches any motor and none answers (a cable pulled; motor ignored)

Exports: SimArm, FAULTS.
"""
import threading
import time

import numpy as np

from robot import damiao
from robot.yam import JOINT_LIMITS, MOTOR_IDS, MOTOR_TYPES

FAULTS = ("drop", "late", "truncate", "corrupt", "jump", "error", "silent", "bus_cut")
INERTIA = np.array([0.05, 0.05, 0.03, 0.01, 0.005, 0.005, 0.005])  # kg m^2 seen by each motor
FRICTION = np.array([0.2, 0.2, 0.2, 0.05, 0.02, 0.02, 0.02])  # Nm s/rad
HAND_STIFFNESS, HAND_DAMPING, TIMEOUT_KD = 20.0, 1.0, 1.0


class SimArm:
    """Seven simulated motors (j1..j6 and the gripper) on a virtual CAN channel, run by a daemon thread."""

    def __init__(self, channel="yam-sim", start_positions=None, gravity=None, gripper_motor="DM4310",
                 gripper_range=(0.0, 2.0), command_timeout=0.4, clock=time.monotonic):
        import can
        self.channel, self.gravity, self.command_timeout, self.clock = channel, gravity, command_timeout, clock
        self.motor_types = MOTOR_TYPES + (gripper_motor,)
        self.t_max = np.array([damiao.MOTORS[k][2] for k in self.motor_types])
        stops = np.concatenate([JOINT_LIMITS, [sorted(gripper_range)]])
        self.stops = stops + np.array([-0.1, 0.1])
        default = np.array([0.0, 0.3, 0.3, 0.0, 0.0, 0.0, gripper_range[0]])
        self.position = np.array(default if start_positions is None else start_positions, dtype=np.float64)
        self.velocity, self.torque = np.zeros(7), np.zeros(7)
        self.command = np.zeros((7, 5))  # p, v, kp, kd, tau of the last MIT frame
        self.enabled, self.error = np.zeros(7, bool), np.zeros(7, int)
        self.last_command = np.full(7, np.inf)
        self.hand = None  # q_hand(t) -> (7,), or None
        self.faults = {}  # motor index (or "bus") -> (kind, params)
        self.received = []  # (time, arbitration ID, data bytes) of every frame a motor got
        self._late = []  # (due time, message)
        self._bus = can.Bus(channel=channel, interface="virtual", receive_own_messages=False)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        self._t = self.clock()
        self._t0 = self._t

    def host_bus(self):
        """A python-can bus on the same virtual channel, for the driver."""
        import can
        return can.Bus(channel=self.channel, interface="virtual", receive_own_messages=False)

    def start(self):
        self._thread = threading.Thread(target=self._run, name=f"sim-{self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._bus.shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def guide(self, hand):
        """Let a scripted hand move the arm: hand(t) -> (7,) positions it pulls toward, t seconds since start."""
        with self._lock:
            self.hand = hand

    def inject(self, kind, motor=0, **params):
        """Start a fault on motor index `motor` (0..6; ignored by bus_cut); returns its onset time."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; choose one of {', '.join(FAULTS)}")
        with self._lock:
            onset = self.clock()
            self.faults["bus" if kind == "bus_cut" else motor] = (kind, params)
            if kind == "error":
                self.error[motor] = params.get("code", 0xC)
        return onset

    def clear(self):
        with self._lock:
            self.faults.clear()

    def frames(self, after=-np.inf):
        """The frames the motors received at or after `after`, decoded: dicts with t, motor (index), kind
        ('mit', 'enable', 'disable', 'zero', 'clear', 'bad') and for 'mit' p, v, kp, kd, tau."""
        out = []
        with self._lock:
            received = list(self.received)
        for t, arbitration_id, data in received:
            if t < after:
                continue
            i = arbitration_id - MOTOR_IDS[0]
            code = damiao.decode_special(data)
            names = {damiao.ENABLE: "enable", damiao.DISABLE: "disable", damiao.SET_ZERO: "zero",
                     damiao.CLEAR_ERROR: "clear"}
            if code is not None:
                out.append({"t": t, "motor": i, "kind": names[code]})
            elif len(data) == 8:
                p, v, kp, kd, tau = damiao.decode_mit(self.motor_types[i], data)
                out.append({"t": t, "motor": i, "kind": "mit", "p": p, "v": v, "kp": kp, "kd": kd, "tau": tau})
            else:
                out.append({"t": t, "motor": i, "kind": "bad"})
        return out

    # ----- the motors
    def _run(self):
        while not self._stop.is_set():
            self.poll(timeout=0.001)

    def poll(self, timeout=0.0):
        """Answer every frame waiting on the bus (waiting up to `timeout` for the first), moving the joints up
        to now; the daemon thread calls it in a loop, a lock-step test calls it between the driver's ticks."""
        message = self._bus.recv(timeout=timeout)
        while True:
            with self._lock:
                now = self.clock()
                self._integrate(now)
                if message is not None:
                    self._handle(message, now)
                while self._late and self._late[0][0] <= now:
                    self._bus.send(self._late.pop(0)[1])
            if message is None:
                return
            message = self._bus.recv(timeout=0)

    def _integrate(self, now):
        timed_out = self.enabled & (now - self.last_command > self.command_timeout)
        self.error[timed_out & (self.error == 1)] = 0xD
        driving = self.enabled & (self.error == 1)
        damping = self.enabled & (self.error == 0xD)
        pd, vd, kp, kd, tau_ff = self.command.T
        p, v = self.position, self.velocity
        while now - self._t > 1e-4:
            dt = min(5e-4, now - self._t)
            tau = np.minimum(np.maximum(kp * (pd - p) + kd * (vd - v) + tau_ff, -self.t_max), self.t_max)
            tau = np.where(driving, tau, np.where(damping, -TIMEOUT_KD * v, 0.0))
            total = tau - FRICTION * v
            if self.hand is not None:
                total = total + HAND_STIFFNESS * (self.hand(self._t - self._t0) - p) - HAND_DAMPING * v
            if self.gravity is not None:
                total[:6] -= self.gravity(p[:6])
            v = v + dt * total / INERTIA
            p = p + dt * v
            low, high = p < self.stops[:, 0], p > self.stops[:, 1]
            if low.any() or high.any():
                p, v = np.where(low, self.stops[:, 0], np.where(high, self.stops[:, 1], p)), np.where(low | high, 0.0, v)
            self.torque = tau
            self._t += dt
        self.position, self.velocity = p, v

    def _handle(self, message, now):
        i = message.arbitration_id - MOTOR_IDS[0]
        if not 0 <= i < 7 or "bus" in self.faults:
            return
        data = bytes(message.data)
        self.received.append((now, message.arbitration_id, data))
        kind, params = self.faults.get(i, (None, {}))
        if kind == "silent":
            return
        code = damiao.decode_special(data)
        if code == damiao.ENABLE:
            self.enabled[i] = True
            self.error[i] = self.error[i] if self.error[i] > 1 else 1
            self.last_command[i] = now
        elif code == damiao.DISABLE:
            self.enabled[i] = False
            self.error[i] = self.error[i] if self.error[i] > 1 else 0
            self.command[i] = 0.0
        elif code == damiao.CLEAR_ERROR and kind != "error":
            self.error[i] = 1 if self.enabled[i] else 0
        elif code == damiao.SET_ZERO:
            self.position[i] = 0.0
        elif code is None and len(data) == 8:
            self.last_command[i] = now
            if self.enabled[i] and self.error[i] == 1:
                self.command[i] = damiao.decode_mit(self.motor_types[i], data)
        self._reply(i, kind, params, now)

    def _reply(self, i, kind, params, now):
        import can
        if kind == "drop":
            return
        position = self.position[i] + (params.get("offset", 0.5) if kind == "jump" else 0.0)
        reply = damiao.Reply(MOTOR_IDS[i], int(self.error[i]), float(np.clip(position, -12.5, 12.5)),
                             float(self.velocity[i]), float(self.torque[i]), 30, 32)
        data = damiao.encode_reply(self.motor_types[i], reply)
        if kind == "truncate":
            data = data[:params.get("length", 4)]
        elif kind == "corrupt":
            data = bytes([data[0] ^ 0x08]) + data[1:]
        message = can.Message(arbitration_id=MOTOR_IDS[i] + damiao.REPLY_OFFSET, data=data, is_extended_id=False)
        if kind == "late":
            self._late.append((now + params.get("delay", 0.1), message))
        else:
            self._bus.send(message)
