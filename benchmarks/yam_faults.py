"""Every fault of the YAM driver's table of promises (robot/yam.py), injected at the real settings (250 Hz, 25 ms
reply deadline, 0.5 s of damping) into the driver and the simulated motors run in lock step on one simulated
clock (robot/lockstep.py), so that the numbers are the loop's own and do not depend on the machine's load:

    python -m benchmarks.yam_faults [--rate-hz 250] [--reply-timeout 0.025]

In each run the arm is enabled and walking, j6 toward its limit (2.094 rad) at 1.5 rad/s, and the fault starts
when j6's command is 0.03 rad short of it: the worst moment for a stall. Read off the frames the motors received,
in ms after the fault starts: when the driver (or, for a host that dies, the motors' own timeout) detected it,
when the first damping frame and the first disable frame reached the motors; then the unsafe frames of the whole
run (robot.lockstep.unsafe_frames: outside the limits, a position frame more than one step from the previous
one or from the measured position, its equilibrium outside the limits, too fast), whether every disable
followed a damping frame, the largest step of any position frame, and how far any joint went past the target it
walked to, and past its limits. The start-up faults are refused by enable(), before any motor is enabled.
"""
import dataclasses

import numpy as np

import cli
from robot.config import JOINT_LIMITS, ArmConfig, EnableRefused
from robot.lockstep import LockStep, position_steps, unsafe_frames

TARGET = np.array([0.5, 1.0, 1.0, 0.2, -0.2, JOINT_LIMITS[5, 1], 1.0])  # joints (rad), gripper (motor rad)
SHORT = 0.03  # rad j6's command is short of its limit when the fault starts


@dataclasses.dataclass
class Args:
    arm: ArmConfig = dataclasses.field(default_factory=ArmConfig)
    """the driver's settings (robot/config.py), a flag per field: --rate-hz, --reply-timeout, ..."""


class Raising:
    """A gravity model that raises once when armed, and gives no torque otherwise (the simulator has none)."""

    def __init__(self):
        self.armed = False

    def __call__(self, q):
        if self.armed:
            self.armed = False
            raise FloatingPointError("model diverged")
        return np.zeros(6)


def walking(rig):
    rig.arm.command(TARGET[:6], TARGET[6] / 2.0)
    rig.run((TARGET[5] - SHORT) / rig.config.max_velocity)


def inject(kind, motor=0, **params):
    return lambda rig: rig.sim.inject(kind, motor, **params)


def transmit_error(rig):  # in the next tick's first frame
    rig.bus.fail(1)
    return rig.clock() + 1 / rig.config.rate_hz


def model_raises(rig):  # in the next tick
    rig.arm.gravity.armed = True
    return rig.clock() + 1 / rig.config.rate_hz


def stall(seconds):
    def start(rig):
        onset = rig.clock()
        rig.stall(seconds)
        return onset
    return start


HALTS = [  # (what, the fault's start, LockStep options)
    ("replies dropped (j4)", inject("drop", 3), {}),
    ("replies 100 ms late (j2)", inject("late", 1, delay=0.1), {}),
    ("reply cut to 5 bytes (j5)", inject("truncate", 4, length=5), {}),
    ("reply naming another motor (j1)", inject("corrupt", 0), {}),
    ("position jump 0.5 rad (j3)", inject("jump", 2, offset=0.5), {}),
    ("position jump 0.15 rad (j5)", inject("jump", 4, offset=0.15), {}),
    ("extended-ID replies (j3)", inject("extended", 2), {}),
    ("error 0xB MOSFET hot (j6)", inject("error", 5, code=0xB), {}),
    ("error 0x9 under-voltage (grip)", inject("error", 6, code=0x9), {}),
    ("motor silent (j4)", inject("silent", 3), {}),
    ("bus cut", inject("bus_cut"), {}),
    ("transmit buffer full (ENOBUFS)", transmit_error, {"transmit_fault": True}),
    ("gravity model raises", model_raises, {"model": "raising"}),
    ("driver loop stalls 100 ms", stall(0.1), {}),
    ("driver loop stalls 350 ms", stall(0.35), {}),
    ("host dies (the loop never comes back)", stall(1.0), {"dies": True}),
]


def measure(rig, onset, start):
    """The row of a run: times after onset (ms), unsafe frames, damping before disable, steps and excursions."""
    frames = rig.sim.frames()
    after = [f for f in frames if f["t"] >= onset - 1e-9]
    damping = next((f["t"] for f in after if f["kind"] == "mit" and f["kp"] == 0), None)
    disable = next((f["t"] for f in after if f["kind"] == "disable"), None)
    disables = [f for f in after if f["kind"] == "disable"]
    ordered = all(any(d["motor"] == f["motor"] and d["kind"] == "mit" and d["kp"] == 0 and d["t"] <= f["t"]
                      for d in after) for f in disables) if disables else None
    trace = [(t, q) for t, q, _ in rig.trace if t >= onset]
    direction = np.sign(TARGET - start)[:6]
    past_target = max(max(0.0, float(np.max((q[:6] - TARGET[:6]) * direction))) for t, q in trace)
    past_limit = max(max(0.0, float(np.max(np.maximum(JOINT_LIMITS[:, 0] - q[:6], q[:6] - JOINT_LIMITS[:, 1]))))
                     for t, q in trace)
    timeouts = [t for t, _, errors in rig.trace if t >= onset and (errors == 0xD).all()]
    detected = rig.arm.halted_at if rig.arm.halted_at is not None else (timeouts[0] if timeouts else None)
    steps = position_steps(frames)
    return {"detected": detected, "damping": damping, "disable": disable, "timeouts": timeouts, "onset": onset,
            "unsafe": len(unsafe_frames(frames, rig.arm.limits, rig.arm.max_step, rig.config.max_velocity)),
            "ordered": ordered, "step": max(steps) if steps else 0.0, "past_target": past_target,
            "past_limit": past_limit, "reason": rig.arm.halt_reason or ""}


def halt_row(config, what, begin, options):
    options, dies = dict(options), options.get("dies", False)
    options.pop("dies", None)
    if options.get("model") == "raising":
        options["model"] = Raising()
    rig = LockStep(config=config, **options)
    try:
        walking(rig)
        start = rig.sim.position.copy()
        onset = begin(rig)
        if not dies:
            rig.run(1.0)
        return measure(rig, onset, start)
    finally:
        rig.close()


def ms(t, onset):
    return "-" if t is None else f"{1000 * (t - onset):.0f}"


def start_up_rows(config):
    """(what, outcome, unsafe frames, largest step (mrad)) of the faults met at enable() or hold()."""
    rows = []
    for what, options in [("registers: TIMEOUT 0 (j4)", {"registers": {3: {"TIMEOUT": 0}}}),
                          ("registers: CTRL_MODE 2 (j1)", {"registers": {0: {"CTRL_MODE": 2}}}),
                          ("48 V motors, arm set for 24 V", {"supply_voltage": 48}),
                          ("j6 at 2.2 rad (beyond limit + margin)", {"start_positions": [0, .3, .3, 0, 0, 2.2, 0]})]:
        rig = LockStep(config=config, enable=False, **options)
        try:
            rig.enable()
            outcome = "enabled (!)"
        except EnableRefused as error:
            outcome = "refused: " + str(error).removeprefix("enable refused: ")[:70]
        rows.append((what, outcome, rig.sim.frames()))
        rig.close()
    rig = LockStep(config=config, start_positions=[0, .3, .3, 0, 0, 2.13, 0])
    rig.run(0.5)
    rows.append(("j6 at 2.13 rad (within the margin)", f"walked in from 2.13 to {rig.sim.position[5]:.3f}",
                 rig.sim.frames()))
    rig.arm.passive()
    rig.sim.guide(lambda t: np.array([0, .3, .3, 0, 0, 2.13, 0]), ramp=1.0)
    rig.run(2.0)
    rig.sim.guide(None)
    rig.arm.hold()
    rig.run(0.5)
    rows.append(("hold after hand guiding j6 to 2.13", f"walked in to {rig.sim.position[5]:.3f}", rig.sim.frames()))
    rig.sim.inject("bus_cut")
    rig.run(0.6)
    rig.sim.clear()
    rig.enable()
    cleared = sum(f["kind"] == "clear" for f in rig.sim.frames())
    rig.arm.command(TARGET[:6], 0.5)
    rig.run(0.5)
    rows.append(("re-enable after a bus cut (0xD latched)", f"{cleared} clear-error frames, enabled"
                 + (f", halted: {rig.arm.halt_reason}" if rig.arm.halt_reason else ""), rig.sim.frames()))
    rig.close()
    rig = LockStep(config=config, start_positions=[0, .3, .3, 0, 0, 0, 1.6])
    rig.sim.inject("blocked", 6, at=0.8)
    rig.arm.command(TARGET[:6], 0.0)
    rig.run(1.5)
    rows.append(("gripper blocked at 0.8 rad, closing", f"squeezes with {abs(rig.sim.torque[6]):.2f} Nm "
                 f"(limit {config.gripper_torque_limit}, T_MAX 10)", rig.sim.frames()))
    rig.close()
    return [(what, outcome, len(unsafe_frames(frames, rig.arm.limits, rig.arm.max_step, config.max_velocity)),
             max(position_steps(frames), default=0.0)) for what, outcome, frames in rows]


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    config = args.arm
    max_step = 1000 * config.max_velocity / config.rate_hz
    print(f"lock-step, {config.rate_hz:.0f} Hz, deadline {1000 * config.reply_timeout:.0f} ms, damping "
          f"{config.damping_seconds} s, one step = {max_step:.1f} mrad; times in ms after the fault starts")
    print("| fault | detected | first damping frame | disable | unsafe frames | damping before disable | "
          "largest step (mrad) | past target (mrad) | past limit (mrad) | halted because |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for what, begin, options in HALTS:
        r = halt_row(config, what, begin, options)
        detected = ms(r["detected"], r["onset"]) + (" (motors' timeout)" if r["timeouts"] and not r["reason"] else "")
        damping = ms(r["damping"], r["onset"]) if r["damping"] is not None else (
            "motors' own at " + ms(r["timeouts"][0], r["onset"]) if r["timeouts"] else "none reached")
        ordered = "-" if r["ordered"] is None else "yes" if r["ordered"] else "NO"
        print(f"| {what} | {detected} | {damping} | {ms(r['disable'], r['onset'])} | {r['unsafe']} | {ordered} | "
              f"{1000 * r['step']:.1f} | {1000 * r['past_target']:.1f} | {1000 * r['past_limit']:.1f} | "
              f"{r['reason'][:60]} |")
    print()
    print("| at start-up or hold | outcome | unsafe frames | largest step (mrad) |")
    print("|---|---|---|---|")
    for what, outcome, unsafe, step in start_up_rows(config):
        print(f"| {what} | {outcome} | {unsafe} | {1000 * step:.1f} |")


if __name__ == "__main__":
    cli.run(main)
