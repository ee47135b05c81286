"""Simulated YAM motors on python-can's `virtual` interface, speaking the Damiao protocol of robot/damiao.py,
so that the driver, the recorder and the deployment run end to end without hardware.

    sim = SimArm("yam-sim").start()          # seven motors on the virtual channel "yam-sim"
    arm = YAM(bus=sim.host_bus())            # the driver on the same channel
    sim.inject("error", motor=2, code=0xC)   # a fault from now on; returns its onset (time.monotonic)
    sim.frames(after=t)                      # every frame the motors received after t, decoded

Each motor answers every frame it receives on motor ID + 0x10 and applies, while enabled, the MIT law
tau = kp (p_des - p) + kd (v_des - v) + tau_ff, clamped to its T_MAX, reading the frames over the ranges in its
registers PMAX, VMAX, TMAX (Damiao's defaults at `supply_voltage` unless a test writes others with
`registers`). Register reads and writes on 0x7FF are answered as robot/damiao.py describes.

Joint dynamics, per motor and independent: J dv/dt = tau + tau_hand - g(q) - b v, integrated by semi-implicit
Euler in steps of at most 0.5 ms up to the time of each event, with hard stops 0.1 rad past the joint limits; g
is an optional gravity function (the torque that holds the arm, as MuJoCo's qfrc_bias), tau_hand =
K (q_hand(t) - q) - D v an optional scripted hand (`guide`; K = 5 Nm/rad, D = 0.5 Nm s/rad) that moves the arm as
a person would. A motor that receives no command for its TIMEOUT register (`command_timeout`, 0.4 s, as the real
motors' default; 0 = never) reports lost communication (0xD) and only damps, until a clear-error frame. The
clock is time.monotonic, or any function given as `clock` (the lock-step clock of robot/lockstep.py), and the
replies carry its time as their timestamps.

Faults (`inject(kind, motor, ...)`), each from its onset until `clear()`:
    drop       the motor's replies are lost (it still obeys commands)
    late       its replies come `delay` seconds late
    truncate   its replies are cut to `length` bytes
    corrupt    its replies name another motor in byte 0
    jump       its replies report the position `offset` rad away from the true one
    error      it latches error `code` (e.g. 0xC rotor over-temperature), stops driving and reports the code
    silent     it stops answering and obeying altogether (a dead motor)
    extended   its replies go out with 29-bit (extended) IDs, as from another device on the bus
    blocked    its joint meets an obstacle at `at` rad on the side it is on (an object in the gripper, a clog)
    bus_cut    no frame reaches any motor and none answers (a cable pulled; motor ignored)

Each frame a motor receives is kept with the position its last reply reported (`measured`, what a driver
could know then), for the frame checker of robot/lockstep.py.

Exports: SimArm, FAULTS, simulated_arm, scripted_hand, sim_cameras.
"""
import threading
import time

import numpy as np

from robot import damiao
from robot.startup import TIMEOUT_UNIT
from robot.yam import JOINT_LIMITS, MOTOR_IDS, MOTOR_TYPES, YAM

FAULTS = ("drop", "late", "truncate", "corrupt", "jump", "error", "silent", "extended", "blocked", "bus_cut")
INERTIA = np.array([0.05, 0.05, 0.03, 0.01, 0.005, 0.005, 0.005])  # kg m^2 seen by each motor
FRICTION = np.array([0.2, 0.2, 0.2, 0.05, 0.02, 0.02, 0.02])  # Nm s/rad
HAND_STIFFNESS, HAND_DAMPING, TIMEOUT_KD = 5.0, 0.5, 1.0
KINDS = {damiao.ENABLE: "enable", damiao.DISABLE: "disable", damiao.SET_ZERO: "zero", damiao.CLEAR_ERROR: "clear"}


class SimArm:
    """Seven simulated motors (j1..j6 and the gripper) on a virtual CAN channel, run by a daemon thread."""

    def __init__(self, channel="yam-sim", start_positions=None, gravity=None, gripper_motor="DM4310",
                 gripper_range=(0.0, 2.0), command_timeout=0.4, clock=time.monotonic, supply_voltage=24,
                 registers=None):
        import can
        self.channel, self.gravity, self.clock = channel, gravity, clock
        self.motors = [damiao.motor(kind, supply_voltage) for kind in MOTOR_TYPES + (gripper_motor,)]
        self.registers = [{damiao.REGISTERS["MST_ID"]: MOTOR_IDS[i] + damiao.REPLY_OFFSET,
                           damiao.REGISTERS["ESC_ID"]: MOTOR_IDS[i], damiao.REGISTERS["CTRL_MODE"]: 1,
                           damiao.REGISTERS["TIMEOUT"]: int(round(command_timeout / TIMEOUT_UNIT)),
                           damiao.REGISTERS["PMAX"]: m.p_max, damiao.REGISTERS["VMAX"]: m.v_max,
                           damiao.REGISTERS["TMAX"]: m.t_max} for i, m in enumerate(self.motors)]
        for i, values in (registers or {}).items():  # {motor index: {register name: value}}
            self.registers[i].update({damiao.REGISTERS[name]: value for name, value in values.items()})
        stops = np.concatenate([JOINT_LIMITS, [sorted(gripper_range)]])
        self.stops = stops + np.array([-0.1, 0.1])
        default = np.array([0.0, 0.3, 0.3, 0.0, 0.0, 0.0, gripper_range[0]])
        self.position = np.array(default if start_positions is None else start_positions, dtype=np.float64)
        self.velocity, self.torque = np.zeros(7), np.zeros(7)
        self.command = np.zeros((7, 5))  # p, v, kp, kd, tau of the last MIT frame
        self.enabled, self.error = np.zeros(7, bool), np.zeros(7, int)
        self.last_command = np.full(7, np.inf)
        self.reported = np.full(7, np.nan)  # the position each motor's last reply reported
        self.hand = None  # q_hand(t) -> (7,), or None
        self.faults = {}  # motor index (or "bus") -> (kind, params)
        self.received = []  # (time, arbitration ID, data bytes, reported position) of every frame a motor got
        self._late = []  # (due time, message)
        # the replies keep the timestamps the motors give them, in the simulator's clock
        self._bus = can.Bus(channel=channel, interface="virtual", receive_own_messages=False, preserve_timestamps=True)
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

    def guide(self, hand, ramp=1.5):
        """Let a scripted hand move the arm: hand(t) -> (7,) positions, t seconds from now; the hand pulls toward
        them, blended in from where the arm is over the first `ramp` seconds (a smoothstep)."""
        with self._lock:
            start, t0 = self.position.copy(), self._t

            def pulled(t):
                t = t - t0
                blend = min(1.0, t / ramp) if ramp > 0 else 1.0
                blend = blend * blend * (3 - 2 * blend)
                return start + blend * (hand(t) - start)
            self.hand = pulled if hand is not None else None

    def inject(self, kind, motor=0, **params):
        """Start a fault on motor index `motor` (0..6; ignored by bus_cut); returns its onset time."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; choose one of {', '.join(FAULTS)}")
        with self._lock:
            onset = self.clock()
            if kind == "blocked":
                params = {**params, "side": np.sign(self.position[motor] - params["at"])}
            self.faults["bus" if kind == "bus_cut" else motor] = (kind, params)
            if kind == "error":
                self.error[motor] = params.get("code", 0xC)
        return onset

    def clear(self):
        with self._lock:
            self.faults.clear()

    def frames(self, after=-np.inf):
        """The frames the motors received after time `after`, decoded: dicts with t, motor (index), kind
        ('mit', 'enable', 'disable', 'zero', 'clear', 'register', 'bad'), measured (the position the motor's last
        reply reported, None before any) and for 'mit' p, v, kp, kd, tau."""
        out = []
        with self._lock:
            received = list(self.received)
        for t, arbitration_id, data, reported in received:
            if t <= after:
                continue
            register = damiao.decode_register(data) if arbitration_id == damiao.REGISTER_ID else None
            i = MOTOR_IDS.index(register[0]) if register else arbitration_id - MOTOR_IDS[0]
            frame = {"t": t, "motor": i, "measured": None if np.isnan(reported) else float(reported)}
            code = damiao.decode_special(data)
            if register:
                frame["kind"] = "register"
            elif code is not None:
                frame["kind"] = KINDS[code]
            elif len(data) == 8:
                p, v, kp, kd, tau = damiao.decode_mit(self._mapping(i), data)
                frame.update(kind="mit", p=p, v=v, kp=kp, kd=kd, tau=tau)
            else:
                frame["kind"] = "bad"
            out.append(frame)
        return out

    # ----- the motors
    def _run(self):
        while not self._stop.is_set():
            self.poll(timeout=0.01)

    def poll(self, timeout=0.0):
        """Answer every frame waiting on the bus (waiting up to `timeout` for the first), moving the joints up
        to now; the daemon thread calls it in a loop, a lock-step rig calls it between the driver's ticks."""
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
                break
            message = self._bus.recv(timeout=0)
        with self._lock:  # after the frames that waited: a simulator starved of CPU does not time out by itself
            timeout = np.array([r[damiao.REGISTERS["TIMEOUT"]] * TIMEOUT_UNIT for r in self.registers])
            timed_out = self.enabled & (self.error == 1) & (timeout > 0) & (self.clock() - self.last_command > timeout)
            self.error[timed_out] = damiao.LOST_COMMUNICATION

    def _mapping(self, i):
        """Motor i as its registers map the frames."""
        r, m = self.registers[i], self.motors[i]
        return damiao.Motor(m.name, m.volts, *(float(r[damiao.REGISTERS[k]]) for k in ("PMAX", "VMAX", "TMAX")))

    def _integrate(self, now):
        driving = self.enabled & (self.error == 1)
        damping = self.enabled & (self.error == damiao.LOST_COMMUNICATION)
        pd, vd, kp, kd, tau_ff = self.command.T
        p, v = self.position, self.velocity
        t_max = np.array([self._mapping(i).t_max for i in range(7)])
        blocked = [(i, params) for i, (kind, params) in self.faults.items() if kind == "blocked"]
        while now - self._t > 1e-4:
            dt = min(5e-4, now - self._t)
            tau = np.minimum(np.maximum(kp * (pd - p) + kd * (vd - v) + tau_ff, -t_max), t_max)
            tau = np.where(driving, tau, np.where(damping, -TIMEOUT_KD * v, 0.0))
            total = tau - FRICTION * v
            if self.hand is not None:
                total = total + HAND_STIFFNESS * (self.hand(self._t) - p) - HAND_DAMPING * v
            if self.gravity is not None:
                total[:6] -= self.gravity(p[:6])
            v = v + dt * total / INERTIA
            p = p + dt * v
            low, high = p < self.stops[:, 0], p > self.stops[:, 1]
            if low.any() or high.any():
                p = np.where(low, self.stops[:, 0], np.where(high, self.stops[:, 1], p))
                v = np.where(low | high, 0.0, v)
            for i, params in blocked:  # the obstacle stops the joint where it meets it
                if (p[i] - params["at"]) * params["side"] < 0:
                    p[i], v[i] = params["at"], 0.0
            self.torque = tau
            self._t += dt
        self.position, self.velocity = p, v

    def _handle(self, message, now):
        if "bus" in self.faults or message.is_extended_id:
            return
        data = bytes(message.data)
        if message.arbitration_id == damiao.REGISTER_ID:
            return self._register(data, now)
        i = message.arbitration_id - MOTOR_IDS[0]
        if not 0 <= i < 7:
            return
        self.received.append((now, message.arbitration_id, data, self.reported[i]))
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
                self.command[i] = damiao.decode_mit(self._mapping(i), data)
        self._reply(i, kind, params, now)

    def _register(self, data, now):
        import can
        request = damiao.decode_register(data)
        if request is None or request[0] not in MOTOR_IDS:
            return
        motor_id, command, register, value = request
        i = MOTOR_IDS.index(motor_id)
        self.received.append((now, damiao.REGISTER_ID, data, self.reported[i]))
        if self.faults.get(i, (None,))[0] == "silent" or register not in self.registers[i]:
            return
        if command == damiao.WRITE:
            self.registers[i][register] = value
        answer = damiao.register_request(motor_id, command, register, self.registers[i][register])
        self._bus.send(can.Message(timestamp=now, arbitration_id=self.registers[i][damiao.REGISTERS["MST_ID"]],
                                   data=answer, is_extended_id=False))

    def _reply(self, i, kind, params, now):
        import can
        if kind == "drop":
            return
        position = self.position[i] + (params.get("offset", 0.5) if kind == "jump" else 0.0)
        reply = damiao.Reply(MOTOR_IDS[i], int(self.error[i]), float(np.clip(position, -12.5, 12.5)),
                             float(self.velocity[i]), float(self.torque[i]), 30, 32)
        data = damiao.encode_reply(self._mapping(i), reply)
        if kind == "truncate":
            data = data[:params.get("length", 4)]
        elif kind == "corrupt":
            data = bytes([data[0] ^ 0x08]) + data[1:]
        if kind in (None, "error", "blocked"):  # a reply the driver takes as it is
            self.reported[i] = damiao.decode_reply(self._mapping(i), data).position
        message = can.Message(timestamp=now, arbitration_id=MOTOR_IDS[i] + damiao.REPLY_OFFSET, data=data,
                              is_extended_id=kind == "extended")
        if kind == "late":
            message.timestamp = now + params.get("delay", 0.1)
            self._late.append((message.timestamp, message))
        else:
            self._bus.send(message)


def simulated_arm(channel, config, gravity=None, world=None):
    """(YAM, SimArm) of a program's --sim, the arm not yet enabled: the motors on their own thread, their command
    timeout config.motor_timeout; with a robot.lockstep.World both in lock step on its clock instead, no thread
    (world.enable(arm) enables it, world.sleep runs it)."""
    if world is not None:
        return world.arm(config, gravity)
    sim = SimArm(channel, command_timeout=config.motor_timeout, supply_voltage=config.supply_voltage).start()
    return YAM(bus=sim.host_bus(), config=config, gravity=gravity, close_bus=True), sim


def scripted_hand(seed, limits=JOINT_LIMITS):
    """A smooth demonstration for the scripted hand: hand(t) -> (7,), each joint a slow sum of two sines inside
    the middle half of its range, the gripper closing and opening (0.2 to 1.0 rad); different for every seed."""
    rng = np.random.default_rng(seed)
    centre, half = limits.mean(1), (limits[:, 1] - limits[:, 0]) / 4
    amplitude, frequency, phase = rng.uniform(0.3, 1.0, (2, 6)) * half / 2, rng.uniform(0.1, 0.4, (2, 6)), \
        rng.uniform(0, 2 * np.pi, (2, 6))
    grip_period = rng.uniform(2.0, 4.0)

    def hand(t):
        q = centre + (amplitude * np.sin(2 * np.pi * frequency * t + phase)).sum(0)
        return np.concatenate([q, [0.6 + 0.4 * np.cos(2 * np.pi * t / grip_period)]])  # as a hand squeezes
    return hand


def sim_cameras(sim, fps=30.0):
    """Fake front and wrist cameras that see the simulated arm: the front one a dot at (j1, j2) on a gradient,
    the wrist one a colour set by j5 and the gripper; 120 x 160 frames, as {"front": ..., "wrist": ...}, stamped by
    the simulator's clock."""
    from robot.cameras import FakeCamera
    rows, cols = np.mgrid[0:120, 0:160]

    def front():
        q = sim.position
        image = np.stack([rows * 2, cols * 1.5, np.full_like(rows, 80)], -1).astype(np.uint8)
        r, c = 60 + 40 * np.tanh(q[1] - 1.8), 80 + 60 * np.tanh(q[0] - 0.26)
        image[(rows - r) ** 2 + (cols - c) ** 2 < 100] = 255
        return image

    def wrist():
        q = sim.position
        colour = np.array([128 + 100 * np.tanh(q[4]), 40 + 200 * np.clip(q[6] / 2, 0, 1), 128], np.uint8)
        return np.broadcast_to(colour, (120, 160, 3)).copy()
    return {"front": FakeCamera(front, fps, "front", sim.clock), "wrist": FakeCamera(wrist, fps, "wrist", sim.clock)}
