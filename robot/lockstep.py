"""The YAM driver and the simulated motors in lock step on one simulated clock, and a checker of every frame
the motors received that knows nothing of the driver: what the tests and benchmarks/yam_faults.py run, so
that their timings are the loop's own schedule, whatever else the machine does.

    rig = LockStep()                      # SimArm + YAM on one Clock, enabled; each step: tick, then the motors
    rig.arm.command(q, gripper)
    rig.run(0.5)                          # 125 ticks at 250 Hz
    rig.stall(0.1)                        # the driver's loop stalls 100 ms, the motors keep time
    unsafe_frames(rig.sim.frames(), rig.arm.limits, max_step, max_velocity)   # [] when every frame was safe

    rig = Threaded()                      # the same, but the driver's own loop thread ticks (YAM.enable())
    rig.enable()
    rig.run(0.5)                          # the thread runs 125 periods of the clock, then waits for the next run

    robot.record.main(argv, world=World())    # a program's --sim in lock step: its sleeps run the arms and cameras

Exports: Clock, LockStep, Threaded, World, TransmitFault, unsafe_frames, position_steps.
"""
import itertools
import threading
import time

from robot import damiao
from robot.config import ArmConfig
from robot.sim import SimArm
from robot.yam import YAM

_names = itertools.count()
P_STEP = damiao.step_of(-12.5, 12.5, 16)  # one level of a frame's position
V_STEP = damiao.step_of(-50.0, 50.0, 12)  # one level of a frame's velocity on the widest range (DM3507)


class Clock:
    """A simulated clock that the rig moves forward: clock() reads it, as time.monotonic; sleep(seconds) moves it
    on, as time.sleep would, for waits that run nothing else (enable()'s for the motors' answers, which `between`
    polls)."""

    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t

    def sleep(self, seconds):
        self.t += seconds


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
    the driver and the bus. `trace` keeps (t, true positions (7,), error codes (7,)) per step (unless
    trace=False). `clock`: another rig's, for rigs that share one (a World moves it for them)."""

    def __init__(self, config=None, model=None, enable=True, transmit_fault=False, clock=None, trace=True,
                 **sim_options):
        self.clock = clock or Clock()
        self.config = config or ArmConfig(damping_seconds=0.1)
        sim_options.setdefault("supply_voltage", self.config.supply_voltage)
        self.sim = SimArm(f"lockstep-{next(_names)}", clock=self.clock, **sim_options)
        bus = self.sim.host_bus()
        self.bus = TransmitFault(bus) if transmit_fault else bus
        self.arm = YAM(bus=self.bus, config=self.config, gravity=model, clock=self.clock, sleep=self.clock.sleep,
                       close_bus=True)
        self.trace = [] if trace else None
        if enable:
            self.enable()

    def enable(self):
        self.arm.enable(loop=False, between=self.sim.poll)

    def run(self, seconds):
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.clock.t += 1.0 / self.config.rate_hz
            self.step()

    def step(self):
        """The driver ticks at the clock's time, then the motors answer; returns the tick's (False once disabled)."""
        running = self.arm.tick()
        self.sim.poll()
        if self.trace is not None:
            self.trace.append((self.clock.t, self.sim.position.copy(), self.sim.error.copy()))
        return running

    def stall(self, seconds):
        """The driver's loop stops for `seconds` (GIL, scheduler, a slow policy; for good: a host that died); the
        motors keep applying the last frames."""
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.clock.t += 1.0 / self.config.rate_hz
            self.sim.poll()
            if self.trace is not None:
                self.trace.append((self.clock.t, self.sim.position.copy(), self.sim.error.copy()))

    def close(self):
        self.arm.close()
        self.sim.stop()


GUARD = 60.0  # s of the wall clock a Threaded rig waits for its loop thread: a hung test fails, none waits on time


class Threaded:
    """SimArm and YAM on one Clock as LockStep, but ticked by the driver's own loop thread (YAM.enable(), its
    _loop), the loop's clock the rig's and its sleep the rig's: the motors answer what the tick sent, the thread
    waits until the test lets it go on, then the sleep moves the clock. run(seconds) lets the thread run that
    many periods and returns once they have run, so that the test and the thread take turns and every tick
    falls on the loop's own schedule, however the threads are scheduled; free() lets it run on by itself
    (close() does: the halt's damping runs to the disable). Not enabled until enable()."""

    def __init__(self, config=None, model=None, **sim_options):
        self.clock = Clock()
        self.config = config or ArmConfig(damping_seconds=0.1)
        sim_options.setdefault("supply_voltage", self.config.supply_voltage)
        self.sim = SimArm(f"threaded-{next(_names)}", clock=self.clock, **sim_options)
        self.arm = YAM(bus=self.sim.host_bus(), config=self.config, gravity=model, clock=self.clock,
                       sleep=self._sleep, close_bus=True)
        self._turn = threading.Condition()
        self._allowed, self._waiting, self._free, self._closed = 0, False, False, False

    def enable(self):
        """enable() with its loop thread (the motors answering the start-up in this thread); returns once the
        thread's first tick has run."""
        self.arm.enable(between=self.sim.poll)
        self._wait()

    def run(self, seconds):
        with self._turn:
            self._allowed += int(round(seconds * self.config.rate_hz))
            self._turn.notify_all()
        self._wait()

    def free(self):
        """Let the loop thread run on by itself, as fast as it goes, until it ends; returns once it has."""
        with self._turn:
            self._free = True
            self._turn.notify_all()
        self.arm._thread.join(GUARD)
        if self.arm._thread.is_alive():
            raise RuntimeError(f"the loop thread is still running after {GUARD} s on its own")
        self.sim.poll()  # the motors take the last tick's frames

    def close(self):
        """Halt (the loop on its own damps, then disables) and stop the motors; again, nothing."""
        if self._closed:
            return
        self._closed = True
        with self._turn:
            self._free = True
            self._turn.notify_all()
        self.arm.close()
        if self.arm._thread is not None:
            self.free()
        self.sim.stop()

    def _wait(self):
        """Until the loop thread has used up what it was let run and waits, or has ended."""
        deadline = time.monotonic() + GUARD
        with self._turn:
            while not (self._waiting and self._allowed == 0) and self.arm._thread.is_alive():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the loop thread did not come back within {GUARD} s")
                self._turn.wait(0.05)

    def _sleep(self, seconds):
        self.sim.poll()  # the motors answer the tick, at its time
        if threading.current_thread() is not self.arm._thread:  # enable()'s wait for the answers, in the test's thread
            self.clock.sleep(seconds)
            return
        with self._turn:
            if not self._free and self._allowed == 0:
                self._waiting = True
                self._turn.notify_all()
                self._turn.wait_for(lambda: self._allowed > 0 or self._free)
                self._waiting = False
            if not self._free:
                self._allowed -= 1
        self.clock.t += seconds


class World:
    """Simulated arms and fake cameras on one Clock, for a program that sleeps between its steps: robot.record's
    and deploy.arm's main(argv, world=World()) run --sim in lock step, no thread anywhere. monotonic() reads the
    clock; sleep(seconds) runs those seconds tick by tick, every arm's driver ticking and then its motors
    answering (LockStep.step), and each camera keeping a frame whenever one falls due at its fps. What the program
    records or sends then follows from its own steps alone, whatever else the machine runs."""

    def __init__(self):
        self.clock = Clock()
        self.rigs, self.rate_hz = [], None
        self._cameras = []  # [camera, when its next frame is due]

    def arm(self, config, gravity=None):
        """(YAM, SimArm) in lock step on the world's clock, the motors' command timeout config.motor_timeout; not
        enabled (enable(arm) does)."""
        if self.rate_hz not in (None, config.rate_hz):
            raise ValueError(f"the world's arms tick together: {config.rate_hz} Hz, not {self.rate_hz} Hz")
        self.rate_hz = config.rate_hz
        rig = LockStep(config, model=gravity, enable=False, clock=self.clock, trace=False,
                       command_timeout=config.motor_timeout)
        self.rigs.append(rig)
        return rig.arm, rig.sim

    def enable(self, arm):
        """enable() one of the world's arms in lock step: no loop thread, its motors answering the start-up."""
        next(rig for rig in self.rigs if rig.arm is arm).enable()

    def watch(self, cameras):
        """Keep the frames of unstarted FakeCameras {name: camera} on the world's clock: one now, then one every
        period."""
        for camera in cameras.values():
            camera.clock = self.clock
            camera.keep(camera.render())
            self._cameras.append([camera, self.clock() + camera.period])
        return cameras

    def monotonic(self):
        return self.clock()

    def sleep(self, seconds):
        end = self.clock.t + seconds
        while self.clock.t < end - 1e-9:
            self.tick()
        self.clock.t = max(self.clock.t, end)  # at least what was asked, as time.sleep (not a rounding short)

    def tick(self):
        self.clock.t += 1.0 / (self.rate_hz or 250.0)
        for rig in self.rigs:
            rig.step()
        for due in self._cameras:
            if self.clock.t >= due[1] - 1e-9:
                due[0].keep(due[0].render())
                due[1] = max(due[1] + due[0].period, self.clock.t)

    def halt(self, reason="closed"):
        """Halt every running arm and run the clock on until each has damped and disabled, as YAM.halt() waits
        for a loop thread."""
        running = [rig for rig in self.rigs if rig.arm._phase in ("running", "damping")]
        for rig in running:
            rig.arm.halt(reason)
        while any(rig.arm._phase in ("running", "damping") for rig in running):
            self.tick()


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
