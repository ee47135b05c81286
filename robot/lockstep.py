"""The YAM driver and the simulated motors in lock step on one simulated clock, and a checker of every frame
the motors received that knows nothing of the driver: what the tests and benchmarks/yam_faults.py run, so
that their timings are the loop's own schedule, whatever else the machine does.

    rig = LockStep()                      # SimArm + YAM on one Clock, enabled; each step: tick, then the motors
    rig.arm.command(q, gripper)
    rig.run(0.5)                          # 125 ticks at 250 Hz
    rig.stall(0.1)                        # the driver's loop stalls 100 ms, the motors keep time
    unsafe_frames(rig.sim.frames(), rig.arm.limits, max_step, max_velocity)   # [] when every frame was safe

Exports: Clock, LockStep, TransmitFault, unsafe_frames, position_steps.
"""
import itertools

from robot import damiao
from robot.config import ArmConfig
from robot.sim import SimArm
from robot.yam import YAM

_names = itertools.count()
P_STEP = damiao.step_of(-12.5, 12.5, 16)  # one level of a frame's position
V_STEP = damiao.step_of(-50.0, 50.0, 12)  # one level of a frame's velocity on the widest range (DM3507)


class Clock:
    """A simulated clock that the rig moves forward."""

    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


class TransmitFault:
    """A python-can bus whose next `fail(n)` sends raise "Transmit buffer full", as SocketCAN does under load."""

    def __init__(self, bus):
        self.bus, self.failures = bus, 0

    def fail(self, n=1):
        self.failures = n

    def send(self, message, timeout=None):
        import can
        if self.failures > 0:
            self.failures -= 1
            raise can.CanOperationError("Transmit buffer full")
        self.bus.send(message, timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


class LockStep:
    """SimArm and YAM on one Clock, the arm enabled unless enable=False: each step moves the clock 1 / rate_hz,
    the driver ticks, then the motors answer what it sent. `model` is the driver's gravity model, sim_options
    go to SimArm (its `gravity` is the arm's physics); transmit_fault puts a TransmitFault (`rig.bus`) between
    the driver and the bus. `trace` keeps (t, true positions (7,), error codes (7,)) per step."""

    def __init__(self, config=None, model=None, enable=True, transmit_fault=False, **sim_options):
        self.clock = Clock()
        self.config = config or ArmConfig(damping_seconds=0.1)
        sim_options.setdefault("supply_voltage", self.config.supply_voltage)
        self.sim = SimArm(f"lockstep-{next(_names)}", clock=self.clock, **sim_options)
        bus = self.sim.host_bus()
        self.bus = TransmitFault(bus) if transmit_fault else bus
        self.arm = YAM(bus=self.bus, config=self.config, gravity=model, clock=self.clock, close_bus=True)
        self.trace = []
        if enable:
            self.enable()

    def enable(self):
        self.arm.enable(loop=False, between=self.sim.poll)

    def run(self, seconds):
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.clock.t += 1.0 / self.config.rate_hz
            self.arm.tick()
            self.sim.poll()
            self.trace.append((self.clock.t, self.sim.position.copy(), self.sim.error.copy()))

    def stall(self, seconds):
        """The driver's loop stops for `seconds` (GIL, scheduler, a slow policy; for good: a host that died); the
        motors keep applying the last frames."""
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.clock.t += 1.0 / self.config.rate_hz
            self.sim.poll()
            self.trace.append((self.clock.t, self.sim.position.copy(), self.sim.error.copy()))

    def close(self):
        self.arm.close()
        self.sim.stop()


def _position_frames(frames):
    """(frame, reference, motor disabled) of every position frame (kp > 0) in SimArm.frames(): the reference is
    the previous position frame to the motor, or for the first of a run the position its last reply reported."""
    last, disabled = {}, set()
    for f in frames:
        i = f["motor"]
        if f["kind"] in ("enable", "disable"):
            last.pop(i, None)
            (disabled.discard if f["kind"] == "enable" else disabled.add)(i)
        elif f["kind"] == "mit" and f["kp"] <= 0:
            last.pop(i, None)
        elif f["kind"] == "mit":
            yield f, last.get(i, f["measured"]), i in disabled
            last[i] = f["p"]


def position_steps(frames):
    """|p - reference| of every position frame with a reference (see unsafe_frames)."""
    return [abs(f["p"] - reference) for f, reference, _ in _position_frames(frames) if reference is not None]


def unsafe_frames(frames, limits, max_step, max_velocity):
    """[(frame, why)] for every unsafe frame in SimArm.frames(): a position frame (kp > 0) beyond the limits
    (unless walking in, no farther out than its reference), more than max_step from its reference (the previous
    position frame to the motor, or for the first of a run the position its last reply reported), its
    equilibrium p + kd v / kp beyond the limits, |v| > max_velocity, or sent to a disabled motor; each bound
    allowing the frame's quantisation."""
    unsafe = []
    for f, reference, disabled in _position_frames(frames):
        (lo, hi), p = limits[f["motor"]], f["p"]
        beyond = max(lo - p, p - hi, 0)
        equilibrium = p + f["kd"] * f["v"] / f["kp"]
        if disabled:
            unsafe.append((f, "a position frame to a disabled motor"))
        elif reference is None:
            unsafe.append((f, "a position frame before any reply: nothing to start from"))
        elif beyond > max(lo - reference, reference - hi, 0) + P_STEP:
            unsafe.append((f, "outside the limits"))
        elif abs(p - reference) > max_step + 2 * P_STEP:
            unsafe.append((f, f"a step of {abs(p - reference):.4f} rad from {reference:.4f}"))
        elif max(lo - equilibrium, equilibrium - hi) > beyond + P_STEP + f["kd"] * V_STEP / f["kp"]:
            unsafe.append((f, f"its equilibrium {equilibrium:.4f} outside the limits"))
        elif abs(f["v"]) > max_velocity + V_STEP:
            unsafe.append((f, "faster than the maximum velocity"))
    return unsafe
