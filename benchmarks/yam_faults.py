"""Every fault of robot/sim.py injected into the YAM driver at its real settings (250 Hz, 25 ms reply deadline),
with real threads on the wall clock: python benchmarks/yam_faults.py [--repeats 3] [--rate-hz 250].

For each fault: the arm is enabled and moving, the fault starts, and the script reads off the frames the
simulated motors received: how long until the driver halted and until the first damping frame reached the
motors (ms), the halt's reason, whether any unsafe frame was sent (a position frame outside the limits or
past one step, or any position frame after the motor's first damping frame), and whether every motor got its
disable frame. Wall-clock numbers depend on the machine's load (they are printed with the load average); the
lock-step tests in tests/test_robot.py check the same bound on the loop's own clock.
"""
import dataclasses
import os
import sys
import time


sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cli  # noqa: E402
from robot.sim import SimArm  # noqa: E402
from robot.yam import ArmConfig, YAM  # noqa: E402

FAULTS = [("drop", 3, {}), ("late", 1, {"delay": 0.1}), ("truncate", 4, {"length": 5}), ("corrupt", 0, {}),
          ("jump", 2, {"offset": 0.5}), ("error", 5, {"code": 0xB}), ("error", 6, {"code": 0x9}), ("silent", 3, {}),
          ("bus_cut", 0, {})]


@dataclasses.dataclass
class Args:
    repeats: int = 3
    """runs of each fault"""
    rate_hz: float = 250.0
    """the driver's loop rate"""
    reply_timeout: float = 0.025
    """the driver's reply deadline (s)"""


def unsafe(frames, config, limits):
    max_step, last, halted = config.max_velocity / config.rate_hz, {}, set()
    for f in frames:
        i = f["motor"]
        if f["kind"] == "mit" and f["kp"] > 0:
            if i in halted or not limits[i, 0] - 1e-3 <= f["p"] <= limits[i, 1] + 1e-3 or \
                    (i in last and abs(f["p"] - last[i]) > max_step + 1e-3):
                return True
            last[i] = f["p"]
        elif f["kind"] in ("mit", "disable"):
            halted.add(i)
    return False


def one(kind, motor, options, config, name):
    sim = SimArm(name).start()
    arm = YAM(bus=sim.host_bus(), config=config, close_bus=True)
    try:
        arm.enable()
        arm.command([0.5, 1.0, 1.0, 0.2, -0.2, 0.3], 0.5)
        time.sleep(0.3)
        if arm.halt_reason:
            return {"spurious": arm.halt_reason}
        onset = sim.inject(kind, motor, **options)
        deadline = time.monotonic() + 2.0
        while arm.halt_reason is None and time.monotonic() < deadline:
            time.sleep(0.001)
        arm._join()
        time.sleep(0.05)
        frames = sim.frames()
        after = [f for f in frames if f["t"] > onset]
        damping = next((f for f in after if f["kind"] == "mit" and f["kp"] == 0), None)
        disabled = {f["motor"] for f in after if f["kind"] == "disable"}
        motors_timeout = None
        if kind == "bus_cut":
            while not (sim.error == 0xD).all() and time.monotonic() < onset + 1.0:
                time.sleep(0.005)
            motors_timeout = 1000 * (time.monotonic() - onset) if (sim.error == 0xD).all() else None
        return {"halt_ms": 1000 * (arm.halted_at - onset), "reason": arm.halt_reason,
                "damping_ms": 1000 * (damping["t"] - onset) if damping else None,
                "unsafe": unsafe(frames, config, arm.limits), "disabled": len(disabled),
                "motors_timeout_ms": motors_timeout}
    finally:
        arm.close()
        sim.stop()


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    config = ArmConfig(rate_hz=args.rate_hz, reply_timeout=args.reply_timeout, damping_seconds=0.1)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; loop {args.rate_hz:.0f} Hz, "
          f"deadline {1000 * args.reply_timeout:.0f} ms, {args.repeats} runs each")
    print(f"{'fault':<16}| {'halt ms (max)':<14}| {'damping ms (max)':<17}| unsafe | disabled | reason")
    for k, (kind, motor, options) in enumerate(FAULTS):
        runs = [one(kind, motor, options, config, f"bench-{k}-{r}") for r in range(args.repeats)]
        spurious = [r["spurious"] for r in runs if "spurious" in r]
        runs = [r for r in runs if "spurious" not in r]
        label = f"{kind} m{motor}"
        if not runs:
            print(f"{label:<16}| every run halted before the fault: {spurious[0]}")
            continue
        halt = max(r["halt_ms"] for r in runs)
        damp = [r["damping_ms"] for r in runs]
        damp_text = "none reached" if None in damp else f"{max(damp):.1f}"
        extra = f"; motors' own timeout {runs[0]['motors_timeout_ms']:.0f} ms" if kind == "bus_cut" and \
            runs[0]["motors_timeout_ms"] else ""
        print(f"{label:<16}| {halt:<14.1f}| {damp_text:<17}| {str(any(r['unsafe'] for r in runs)):<7}| "
              f"{min(r['disabled'] for r in runs)}/7      | {runs[0]['reason']}{extra}"
              + (f" ({len(spurious)} spurious halts before the fault)" if spurious else ""))


if __name__ == "__main__":
    cli.run(main)
