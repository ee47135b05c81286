"""robot/ on python-can's virtual bus, no hardware: the Damiao frames against Damiao's worked example and a packer
written here from the published layout, the enable -> command -> state loop, every promise of the driver's table
(robot/yam.py) under its fault: each injected fault halting within 50 ms, damping then disabling, with no unsafe
frame sent, crashes in the tick, stalls of the loop and a host that dies, the start-up checks, refused commands,
gravity compensation, cameras, the recording format, and record -> train -> deploy.

The fault tests run the driver and the simulated motors in lock step on one simulated clock (robot/lockstep.py:
tick, then the motors answer), so that 50 ms means 50 ms of the loop's own schedule whatever else this machine
runs, and check every frame with a checker that reads only what the motors received. The threaded tests run the
driver's own loop thread on that clock, taking turns with the test (lockstep.Threaded); the recorder and the
deployment run their --sim in lock step (lockstep.World), the cameras on the simulated clock too, so that no
test here waits on the wall clock or on how the threads are scheduled (its timeouts only stop a hung test)."""
import itertools
import json
import re
import sys

import numpy as np
import pytest

pytest.importorskip("can", reason="robot/ needs python-can: pip install -e '.[robot]'")

import envs  # noqa: E402
from envs import yam as yam_env  # noqa: E402
from robot import damiao, record, startup  # noqa: E402
from robot.cameras import FakeCamera, RealSense, UVC, Orbbec  # noqa: E402
from robot.lockstep import Clock, LockStep, Threaded, World, unsafe_frames  # noqa: E402
from robot.yam import JOINT_LIMITS, ArmConfig, ArmHalted, ArmState, EnableRefused, UnsafeCommand  # noqa: E402
from conftest import TINY  # noqa: E402

RATE = 250.0
TARGET = [0.5, 1.0, 1.0, 0.2, -0.2, 0.3]


def rigs_of(kind):
    made = []

    def make(**options):
        made.append(kind(**options))
        return made[-1]
    yield make
    for rig in made:
        rig.close()


@pytest.fixture
def lockstep():
    yield from rigs_of(LockStep)


@pytest.fixture
def threaded():
    yield from rigs_of(Threaded)


def assert_no_unsafe_frame(frames, config, limits):
    """robot.lockstep's checker (written from the frames alone, not the driver) finds no unsafe frame; returns the
    motors that got a damping (kp = 0) or disable frame."""
    unsafe = unsafe_frames(frames, limits, config.max_velocity / config.rate_hz, config.max_velocity)
    assert not unsafe, unsafe[:3]
    return {f["motor"] for f in frames if f["kind"] == "disable" or f["kind"] == "mit" and f["kp"] == 0}


def assert_damps_then_disables(frames, onset, config, within=0.050):
    """From `onset`: damping frames to every motor, the first within `within` s, in every tick for
    damping_seconds, then the disable frames; returns the time of the first damping frame."""
    after = [f for f in frames if f["t"] >= onset]
    first = next(f for f in after if f["kind"] == "disable" or f["kind"] == "mit" and f["kp"] == 0)
    assert first["kind"] == "mit" and first["t"] - onset <= within + 1e-9, first  # damping first
    damping = [f for f in after if f["kind"] == "mit" and f["kp"] == 0]
    assert {f["motor"] for f in damping} == set(range(7))
    ticks = sorted({round(f["t"] * config.rate_hz) for f in damping})
    assert len(ticks) == pytest.approx(config.damping_seconds * config.rate_hz, abs=1)
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # damping in every tick until the disable
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7
    assert frames[-1]["t"] - first["t"] == pytest.approx(config.damping_seconds, abs=1.5 / config.rate_hz)
    return first["t"]


# ----- frames: against Damiao's worked example and a packer written here from its published layout
def damiao_float_to_uint(x, lo, hi, bits):
    """Damiao's reference conversion: clamp, scale onto 2^bits - 1 steps, truncate."""
    return int((min(max(x, lo), hi) - lo) * ((1 << bits) - 1) / (hi - lo))


def damiao_mit_frame(p_max, v_max, t_max, p, v, kp, kd, tau):
    """An MIT frame from the published layout: the five fields one after another, 16 + 4 * 12 bits, big endian."""
    fields = [(damiao_float_to_uint(p, -p_max, p_max, 16), 16), (damiao_float_to_uint(v, -v_max, v_max, 12), 12),
              (damiao_float_to_uint(kp, 0, 500, 12), 12), (damiao_float_to_uint(kd, 0, 5, 12), 12),
              (damiao_float_to_uint(tau, -t_max, t_max, 12), 12)]
    word = 0
    for value, bits in fields:
        word = word << bits | value
    return word.to_bytes(8, "big")


def test_mit_frame_reproduces_damiaos_worked_example():
    # DM4310, p = 1, v = 0, kp = 20, kd = 0.5, tau = 0.2: 35388.9 -> 0x8A3C, 2047.5 -> 0x7FF, 163.8 -> 0x0A3,
    # 409.5 -> 0x199, 2088.45 -> 0x828, each truncated
    assert damiao.encode_mit(damiao.motor("DM4310"), 1.0, 0.0, 20.0, 0.5, 0.2) == bytes.fromhex("8a3c7ff0a3199828")
    assert damiao_mit_frame(12.5, 30, 10, 1.0, 0.0, 20.0, 0.5, 0.2) == bytes.fromhex("8a3c7ff0a3199828")


@pytest.mark.parametrize("name,volts", list(damiao.MOTORS))
def test_mit_frames_equal_an_independent_packer_of_damiaos_layout(name, volts):
    motor = damiao.motor(name, volts)
    rng = np.random.default_rng(volts)
    for _ in range(2000):
        x = (rng.uniform(-14, 14), rng.uniform(-1.2, 1.2) * motor.v_max, rng.uniform(-10, 510), rng.uniform(-0.5, 5.5),
             rng.uniform(-1.2, 1.2) * motor.t_max)
        assert damiao.encode_mit(motor, *x) == damiao_mit_frame(motor.p_max, motor.v_max, motor.t_max, *x), x
    for x in [(0, 0, 0, 0, 0), (motor.p_max, motor.v_max, 500, 5, motor.t_max), (-99, -99, -1, -1, -99)]:
        assert damiao.encode_mit(motor, *x) == damiao_mit_frame(motor.p_max, motor.v_max, motor.t_max, *x), x
    assert damiao.encode_mit(motor, 99, 99, 999, 9, 99) == bytes.fromhex("ffffffffffffffff")
    assert damiao.encode_mit(motor, -99, -99, -9, -9, -99) == bytes(8)


def test_special_and_register_frames_against_their_bytes():
    assert damiao.special(damiao.ENABLE) == bytes.fromhex("fffffffffffffffc")
    assert damiao.special(damiao.CLEAR_ERROR) == bytes.fromhex("fffffffffffffffb")
    assert damiao.special(damiao.DISABLE)[-1] == 0xFD and damiao.special(damiao.SET_ZERO)[-1] == 0xFE
    assert damiao.decode_special(bytes.fromhex("8000800000000800")) is None
    # read TIMEOUT (0x09) of motor 3; write VMAX (0x16) = 8.0 (float32 0x41000000, little endian) to motor 5
    assert damiao.register_request(3, damiao.READ, 0x09) == bytes.fromhex("0300330900000000")
    assert damiao.register_request(5, damiao.WRITE, 0x16, 8.0) == bytes.fromhex("0500551600000041")
    assert damiao.decode_register(bytes.fromhex("03003309401f0000")) == (3, 0x33, 0x09, 8000)  # 400 ms
    assert damiao.decode_register(bytes.fromhex("8a3c7ff0a3199828")) is None
    with pytest.raises(ValueError, match="non-finite"):
        damiao.encode_mit(damiao.motor("DM4310"), float("nan"), 0, 0, 0, 0)
    with pytest.raises(ValueError, match="no motor 'DM3507' at 48 V"):
        damiao.motor("DM3507", 48)


def test_reply_against_hand_computed_values():
    # error 0xC (rotor over-temperature), motor 5; p = 0x8A3D, v = 0x666 = 1638, tau = 0x8DB = 2267 on a DM4310
    motor = damiao.motor("DM4310")
    reply = damiao.decode_reply(motor, bytes([0xC5, 0x8A, 0x3D, 0x66, 0x68, 0xDB, 40, 55]))
    assert (reply.error, reply.motor_id, reply.mosfet_temperature, reply.rotor_temperature) == (0xC, 5, 40, 55)
    assert reply.position == pytest.approx(1.0000381475547417, abs=1e-12)  # 35389 * 25 / 65535 - 12.5
    assert reply.velocity == pytest.approx(-6.0, abs=1e-12)  # 1638 * 60 / 4095 - 30
    assert reply.torque == pytest.approx(1.0720390720390718, abs=1e-12)  # 2267 * 20 / 4095 - 10
    with pytest.raises(ValueError, match="8 bytes, got 5"):
        damiao.decode_reply(motor, bytes(5))


@pytest.mark.parametrize("name,volts", list(damiao.MOTORS))
def test_frames_round_trip_to_one_quantisation_step_below(name, volts):
    motor = damiao.motor(name, volts)
    rng = np.random.default_rng(0)
    steps = [damiao.step_of(-motor.p_max, motor.p_max, 16), damiao.step_of(-motor.v_max, motor.v_max, 12),
             damiao.step_of(0, 500, 12), damiao.step_of(0, 5, 12), damiao.step_of(-motor.t_max, motor.t_max, 12)]
    for _ in range(300):
        x = (rng.uniform(-motor.p_max, motor.p_max), rng.uniform(-motor.v_max, motor.v_max), rng.uniform(0, 500),
             rng.uniform(0, 5), rng.uniform(-motor.t_max, motor.t_max))
        back = damiao.decode_mit(motor, damiao.encode_mit(motor, *x))
        assert all(0 <= a - b < s + 1e-12 for a, b, s in zip(x, back, steps))
        again = damiao.decode_reply(motor, damiao.encode_reply(motor, damiao.Reply(3, 1, x[0], x[1], x[4], 30, 31)))
        assert 0 <= x[0] - again.position < steps[0] + 1e-12 and 0 <= x[4] - again.torque < steps[4] + 1e-12
        assert (again.motor_id, again.error) == (3, 1)


# ----- the loop
def test_enable_command_state_loop_in_lock_step(lockstep):
    rig = lockstep()
    arm, sim = rig.arm, rig.sim
    start = arm.state()
    assert (start.errors == 1).all() and (start.temperatures == [30, 32]).all()
    np.testing.assert_allclose(start.positions, sim.position, atol=damiao.step_of(-12.5, 12.5, 16))
    target = np.array([0.5, 1.0, 1.2, 0.2, -0.3, 0.4])
    t0 = rig.clock()
    arm.command(target, 0.75)
    rig.run(2.0)
    state = arm.state()
    np.testing.assert_allclose(state.positions[:6], target, atol=0.01)
    assert state.gripper == pytest.approx(0.75, abs=0.01)
    assert sim.position[6] == pytest.approx(0.75 * 2.0, abs=0.02)  # the opening onto the calibrated [0, 2] rad
    frames = [f for f in sim.frames(after=t0) if f["kind"] == "mit"]
    assert len(frames) == 7 * 500  # one command per motor per tick, 2 s at 250 Hz
    assert_no_unsafe_frame(sim.frames(), rig.config, arm.limits)
    # the commanded j3 walks 0.9 rad at 1.5 rad/s: 0.6 s, so 150 ticks of the largest step, then it holds
    j3 = [f["p"] for f in frames if f["motor"] == 2]
    moving = np.flatnonzero(np.abs(np.diff(j3)) > 1e-3)
    assert len(moving) == pytest.approx(150, abs=2)
    assert frames[-1]["kp"] == pytest.approx(rig.config.kp[6], abs=0.2)
    kinds = [f["kind"] for f in sim.frames()]  # start-up: the register reads, a status query, then enable
    assert kinds[:35] == ["register"] * 35 and kinds[35:42] == ["disable"] * 7 and kinds[42:49] == ["enable"] * 7


def test_enable_command_state_loop_with_threads(threaded):
    """The driver's own loop thread, at the real 250 Hz and 25 ms deadline on the simulated clock: it ticks once a
    period on its schedule, command() and state() reach it from the test's thread, close() halts and joins it."""
    rig = threaded(config=ArmConfig(damping_seconds=0.05))
    rig.enable()
    arm, t0 = rig.arm, rig.clock()
    target = [0.3, 0.6, 0.6, 0.1, -0.1, 0.2, 1.0]
    arm.command(target[:6], target[6])
    rig.run(2.0)
    np.testing.assert_allclose(arm.state().proprioception(), target, atol=0.01)
    frames = [f for f in rig.sim.frames(after=t0) if f["kind"] == "mit"]
    assert len(frames) == 7 * 500  # one command per motor per period, each period of the loop's schedule
    assert sorted({round((f["t"] - t0) * RATE) for f in frames}) == list(range(1, 501))
    rig.close()
    assert not arm._thread.is_alive() and arm.fault is None
    kinds = [f["kind"] for f in rig.sim.frames() if f["kind"] != "register"]
    assert kinds[7:14] == ["enable"] * 7 and kinds[-7:] == ["disable"] * 7
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, arm.limits)


@pytest.mark.parametrize("kind,motor,options,message", [
    ("error", 2, {"code": 0xE}, "j3 (0x03) reported error 0xe (overload)"),
    ("drop", 3, {}, "no reply from j4 (0x04) for 28 ms"),  # a stale reply, judged on the loop's clock
], ids=["error", "drop"])
def test_a_fault_halts_the_threaded_loop_damping_then_disabling(threaded, kind, motor, options, message):
    rig = threaded()
    rig.enable()
    arm = rig.arm
    arm.command([0.3, 0.6, 0.6, 0.1, -0.1, 0.2], 1.0)
    rig.run(0.2)
    onset = rig.sim.inject(kind, motor, **options)
    rig.free()  # the loop thread on its own: it halts the arm, damps, disables and ends
    assert not arm._thread.is_alive() and message in arm.fault and arm.halted_at - onset <= 0.050
    with pytest.raises(ArmHalted, match=re.escape(message)):
        arm.command([0.3, 0.6, 0.6, 0.1, -0.1, 0.2], 1.0)
    rig.close()
    frames = rig.sim.frames()
    assert assert_no_unsafe_frame(frames, rig.config, arm.limits) == set(range(7))
    assert_damps_then_disables(frames, onset, rig.config)  # for damping_seconds of the loop's own clock


# ----- faults: kind, motor, options, what the error says
FAULTS = [
    ("drop", 3, {}, r"no reply from j4 \(0x04\) for \d+ ms"),
    ("late", 1, {"delay": 0.1}, r"no reply from j2 \(0x02\)"),
    ("truncate", 4, {"length": 5}, r"corrupted reply from j5 \(0x05\): 5 bytes"),
    ("corrupt", 0, {}, r"corrupted reply on 0x011: it names motor 0x9"),
    ("jump", 2, {"offset": 0.5}, r"implausible reply from j3 \(0x03\): position jumped"),
    ("jump", 4, {"offset": 0.15}, r"implausible reply from j5 \(0x05\): position jumped"),  # < V_MAX dt + 0.05
    ("error", 5, {"code": 0xB}, r"j6 \(0x06\) reported error 0xb \(MOSFET over-temperature\)"),
    ("error", 6, {"code": 0x9}, r"gripper \(0x07\) reported error 0x9 \(under-voltage\)"),
    ("silent", 3, {}, r"no reply from j4 \(0x04\)"),
    ("extended", 2, {}, r"no reply from j3 \(0x03\)"),  # a 29-bit frame on 0x13 is no reply of j3's
]


@pytest.mark.parametrize("kind,motor,options,message", FAULTS, ids=[f"{f[0]}-{f[1]}" for f in FAULTS])
def test_every_fault_halts_within_50_ms_with_no_unsafe_frame(lockstep, kind, motor, options, message):
    rig = lockstep()
    rig.arm.command(TARGET, 0.5)  # moving when the fault comes
    rig.run(0.2)
    onset = rig.sim.inject(kind, motor, **options)
    rig.run(0.4)
    arm, frames = rig.arm, rig.sim.frames()
    assert arm.halt_reason is not None and re.search(message, arm.halt_reason), arm.halt_reason
    assert arm.halted_at - onset <= 0.050
    assert_damps_then_disables(frames, onset, rig.config)
    assert assert_no_unsafe_frame(frames, rig.config, arm.limits) == set(range(7))
    damping = [f for f in frames if f["t"] > onset and f["kind"] == "mit" and f["kp"] == 0]
    assert all(f["v"] == pytest.approx(0, abs=0.02) and f["kd"] > 0 for f in damping)
    with pytest.raises(ArmHalted, match="reported|reply"):
        arm.state()
    with pytest.raises(ArmHalted):
        arm.command(TARGET, 0.5)


def test_an_implausible_reply_halts_under_hand_guiding_too(lockstep):
    rig = lockstep()
    rig.arm.passive()
    rig.sim.guide(lambda t: np.array([0.0, 0.3, 0.3, 0.0, 0.6, 0.0, 0.0]), ramp=0.5)  # a hand moves j5 quickly
    rig.run(1.0)
    assert rig.arm.halt_reason is None and rig.sim.position[4] == pytest.approx(0.6, abs=0.01)
    onset = rig.sim.inject("jump", 4, offset=0.15)  # under the hand's 10 rad/s * 4 ms + 0.05 rad, over V_MAX's
    rig.run(0.2)
    assert "implausible reply from j5 (0x05)" in rig.arm.halt_reason and rig.arm.halted_at - onset <= 0.010


def test_bus_cut_halts_the_driver_and_the_motors_damp_themselves(lockstep):
    rig = lockstep()
    rig.arm.command(TARGET, 0.5)
    rig.run(0.2)
    onset = rig.sim.inject("bus_cut")
    rig.run(0.45)
    assert rig.arm.halted_at - onset <= 0.050 and "no reply from" in rig.arm.halt_reason
    assert rig.sim.frames(after=onset) == []  # nothing reached the motors: no unsafe frame either
    assert (rig.sim.error == 0xD).all()  # each motor's own 400 ms timeout: lost communication, damping only


# ----- crashes inside the tick
def test_a_transmit_error_halts_damping_for_damping_seconds_then_disables(lockstep):
    rig = lockstep(transmit_fault=True)
    rig.arm.command(TARGET, 0.5)
    rig.run(0.2)
    onset = rig.clock()
    rig.bus.fail(1)  # one "Transmit buffer full" (ENOBUFS), in the next tick's first frame
    rig.run(0.3)
    assert "Transmit buffer full" in rig.arm.halt_reason
    assert_damps_then_disables(rig.sim.frames(), onset, rig.config, within=1 / RATE)
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, rig.arm.limits)


@pytest.mark.parametrize("failure", ["raises", "nan"])
def test_a_gravity_model_that_fails_halts_damping_then_disabling(lockstep, failure):
    calls = itertools.count()

    def gravity(q):  # fails from its 60th call on
        if next(calls) >= 60:
            if failure == "raises":
                raise FloatingPointError("model diverged")
            return np.full(6, np.nan)
        return np.array([0.0, 6.0 * np.cos(q[1]), 2.0 * np.cos(q[1] + q[2]), 0.0, 0.0, 0.0])
    rig = lockstep(model=gravity)
    rig.arm.command(TARGET, 0.5)
    rig.run(0.5)
    assert ("model diverged" if failure == "raises" else "tau=nan not sent: not finite") in rig.arm.halt_reason
    onset = rig.arm.halted_at
    assert_damps_then_disables(rig.sim.frames(), onset, rig.config, within=0)
    damping = [f for f in rig.sim.frames(after=onset - 1e-9) if f["kind"] == "mit" and f["kp"] == 0]
    assert all(abs(f["tau"]) < 0.02 for f in damping)  # damping without the failed model


def test_the_halt_damps_with_the_gravity_feed_forward(lockstep):
    def gravity(q):
        return np.array([0.0, 6.0 * np.cos(q[1]), 2.0 * np.cos(q[1] + q[2]), 0.0, 0.0, 0.0])
    rig = lockstep(model=gravity, gravity=gravity, config=ArmConfig(damping_seconds=0.2))  # the model is right
    rig.arm.command(TARGET, 0.5)
    rig.run(0.5)
    onset = rig.sim.inject("error", 3, code=0xC)
    rig.run(0.3)
    damping = [f for f in rig.sim.frames(after=onset) if f["kind"] == "mit" and f["kp"] == 0 and f["motor"] == 1]
    assert len(damping) >= 45
    for f in damping:  # j2 held up against 6 cos(q2) Nm, at the position its last reply reported
        assert f["tau"] == pytest.approx(6.0 * np.cos(f["measured"]), abs=0.03) and f["tau"] > 1


# ----- the driver's loop stalls, the host dies
@pytest.mark.parametrize("seconds", [0.1, 0.35])
def test_a_stalled_loop_halts_at_once_and_leaves_the_joint_inside_its_limits(lockstep, seconds):
    rig = lockstep()
    arm, limit = rig.arm, JOINT_LIMITS[5, 1]
    arm.command([0.0, 0.3, 0.3, 0.0, 0.0, limit], 0.0)  # j6 walks to its limit at 1.5 rad/s
    rig.run((limit - 0.03) / rig.config.max_velocity)  # its command is 0.03 rad short of the limit
    assert limit - arm._command[5] == pytest.approx(0.03, abs=0.007)
    rig.stall(seconds)
    assert arm.halt_reason is None
    onset = rig.clock()
    rig.run(0.3)
    stalled = (round(seconds * RATE) + 1) / RATE  # the stall and the tick after it
    assert re.search(rf"no reply from .* for {1000 * stalled:.0f} ms", arm.halt_reason), arm.halt_reason
    assert_damps_then_disables(rig.sim.frames(), onset, rig.config, within=1 / RATE)  # in the first tick after it
    j6 = max(q[5] for t, q, _ in rig.trace)
    assert j6 <= limit + 1e-3, j6  # the last frame's equilibrium p + kd v / kp did not pass the target
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, arm.limits)


def test_a_host_that_dies_mid_walk_leaves_the_motors_damping_inside_the_limits(lockstep):
    rig = lockstep()
    limit = JOINT_LIMITS[5, 1]
    rig.arm.command([0.0, 0.3, 0.3, 0.0, 0.0, limit], 0.0)
    rig.run((limit - 0.03) / rig.config.max_velocity)
    onset = rig.clock()
    rig.stall(0.6)  # the host is gone: the motors' own 400 ms timeout
    assert (rig.sim.error == 0xD).all()
    assert max(q[5] for t, q, _ in rig.trace if t > onset) <= limit + 1e-3
    rig.run(0.2)  # had it come back, it would see the stale replies and halt
    assert "no reply" in rig.arm.halt_reason


# ----- enabling: the registers, the limits, a latched error
REGISTERS = [({3: {"TIMEOUT": 0}}, r"j4 \(0x04\) has no communication timeout \(TIMEOUT = 0\)"),
             ({4: {"TIMEOUT": 20000}}, r"j5 \(0x05\)'s communication timeout is 1000 ms, longer than the 400 ms"),
             ({0: {"CTRL_MODE": 2}}, r"j1 \(0x01\) is in control mode 2, not MIT \(1\)"),
             ({1: {"PMAX": 3.1415926}}, r"j2 \(0x02\) maps PMAX = 3.14159, the frames assume 12.5"),
             ({6: {"TMAX": 7.0}}, r"gripper \(0x07\) maps TMAX = 7, the frames assume 10")]


@pytest.mark.parametrize("registers,message", REGISTERS, ids=[str(r[0]) for r in REGISTERS])
def test_enable_refuses_motors_whose_registers_disagree_with_the_frames(lockstep, registers, message):
    rig = lockstep(enable=False, registers=registers)
    with pytest.raises(EnableRefused, match=message):
        rig.enable()
    assert {f["kind"] for f in rig.sim.frames()} == {"register"}  # nothing enabled, nothing commanded


def test_the_supply_voltage_sets_the_ranges_and_enable_checks_the_motors_agree(lockstep):
    rig = lockstep(enable=False, supply_voltage=48)  # 48 V motors, the arm configured for 24 V
    with pytest.raises(EnableRefused, match=r"j1 \(0x01\) maps VMAX = 10, the frames assume 8 \(DM4340 at 24 V\)"):
        rig.enable()
    rig = lockstep(config=ArmConfig(supply_voltage=48, damping_seconds=0.1))
    assert [m.v_max for m in rig.arm.motors] == [10.0] * 3 + [30.0] * 4
    rig.arm.command(TARGET, 0.5)
    rig.run(1.0)
    np.testing.assert_allclose(rig.arm.state().positions[:6], TARGET, atol=0.01)


def test_enable_refuses_replies_stamped_on_another_clock(lockstep):
    rig = lockstep(enable=False)
    rig.arm.bus_clock = lambda: rig.clock() + 5.0  # as a SocketCAN bus's wall-clock stamps read as monotonic
    with pytest.raises(EnableRefused, match="timestamp is 5.000 s old: the bus's timestamps are not on the driver's clock"):
        rig.enable()


@pytest.mark.parametrize("kind", ["lockstep", "threaded"])
@pytest.mark.parametrize("fault, message", [("silent", r"j4 \(0x04\) did not answer the register reads"),
                                            ("drop", r"no answer from j4 \(0x04\)")])
def test_enable_waits_for_a_motor_that_does_not_answer_on_the_drivers_clock(request, kind, fault, message):
    """enable() waits enable_timeout for the answers on the driver's clock and sleep: a silent motor (no register
    answers) or one whose replies are lost (to the disable frames) is refused after 0.5 s of the rig's clock."""
    rig = request.getfixturevalue(kind)(enable=False) if kind == "lockstep" else request.getfixturevalue(kind)()
    rig.sim.inject(fault, motor=3)
    t0 = rig.clock()
    with pytest.raises(EnableRefused, match=message):
        rig.enable()
    assert 0 <= rig.clock() - t0 - rig.config.enable_timeout <= startup.POLL + 1e-9
    assert "enable" not in {f["kind"] for f in rig.sim.frames()}


def test_enable_refuses_a_joint_beyond_its_limit_naming_it(lockstep):
    rig = lockstep(enable=False, start_positions=[0.0, 0.3, 0.3, 0.0, 0.0, 2.2, 0.0])
    with pytest.raises(EnableRefused, match=r"j6 is at 2.200 rad, outside \[-2.094, 2.094\] by more than the margin"):
        rig.enable()
    assert "enable" not in {f["kind"] for f in rig.sim.frames()}


@pytest.mark.parametrize("start", [2.13, -2.13])
def test_enable_just_beyond_a_limit_walks_in_from_where_the_arm_is(lockstep, start):
    rig = lockstep(start_positions=[0.0, 0.3, 0.3, 0.0, 0.0, start, 0.0])
    t0 = rig.clock()
    rig.run(0.1)
    j6 = [f for f in rig.sim.frames(after=t0) if f["kind"] == "mit" and f["motor"] == 5]
    assert abs(j6[0]["p"] - start) <= rig.arm.max_step + 1e-3  # not a jump onto the limit
    assert abs(j6[-1]["p"]) == pytest.approx(2.094, abs=4e-4)
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, rig.arm.limits)


def test_after_a_bus_cut_the_arm_clears_the_latched_error_and_enables_again(lockstep):
    rig = lockstep()
    rig.arm.command(TARGET, 0.5)
    rig.run(0.2)
    rig.sim.inject("bus_cut")
    rig.run(0.5)
    assert (rig.sim.error == 0xD).all() and rig.arm.halt_reason
    rig.sim.clear()  # the cable back in
    t0 = rig.clock()
    rig.enable()
    kinds = [f["kind"] for f in rig.sim.frames(after=t0 - 1e-9) if f["kind"] != "register"]
    assert kinds[:21] == ["disable"] * 7 + ["clear"] * 7 + ["disable"] * 7 and "enable" in kinds
    rig.arm.command([0.2, 0.5, 0.5, 0.0, 0.0, 0.0], 0.5)
    rig.run(1.0)
    assert rig.arm.halt_reason is None and (rig.sim.error == 1).all()
    np.testing.assert_allclose(rig.arm.state().positions[:3], [0.2, 0.5, 0.5], atol=0.01)
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, rig.arm.limits)


# ----- hand guiding, then holding; the gripper's squeeze
def test_hold_after_hand_guiding_starts_where_the_hand_left_the_arm(lockstep):
    rig = lockstep()
    rig.arm.passive()
    for end, refused in ((2.13, False), (2.17, True)):  # the hand pushes j6 past its limit: within the margin, beyond
        rig.sim.guide(lambda t, end=end: np.array([0.0, 0.3, 0.3, 0.0, 0.0, end, 0.0]), ramp=1.0)
        rig.run(2.0)
        rig.sim.guide(None)
        rig.run(0.1)
        assert rig.sim.position[5] == pytest.approx(end, abs=0.01)
        t0 = rig.clock()
        if refused:
            with pytest.raises(UnsafeCommand, match=r"hold refused: j6 is at 2.1\d+ rad, outside"):
                rig.arm.hold()
            rig.run(0.1)
            assert all(f["kp"] == 0 for f in rig.sim.frames(after=t0) if f["kind"] == "mit")  # still passive
        else:
            rig.arm.hold()
            rig.run(0.2)
            j6 = [f for f in rig.sim.frames(after=t0) if f["kind"] == "mit" and f["motor"] == 5]
            assert abs(j6[0]["p"] - j6[0]["measured"]) <= rig.arm.max_step + 1e-3 < abs(j6[0]["p"] - 2.094)
            assert j6[-1]["p"] == pytest.approx(2.094, abs=4e-4)
            rig.arm.passive()
    assert rig.arm.halt_reason is None
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, rig.arm.limits)


def test_the_gripper_squeezes_a_blocked_object_with_a_bounded_torque(lockstep):
    rig = lockstep(start_positions=[0.0, 0.3, 0.3, 0.0, 0.0, 0.0, 1.6])
    rig.sim.inject("blocked", 6, at=0.8)  # an object between the fingers, or a clog
    rig.arm.command([0.0, 0.3, 0.3, 0.0, 0.0, 0.0], 0.0)  # close
    rig.run(1.5)
    assert rig.sim.position[6] == pytest.approx(0.8, abs=1e-3)
    assert abs(rig.sim.torque[6]) <= rig.config.gripper_torque_limit + 0.05
    rig.arm.command([0.0, 0.3, 0.3, 0.0, 0.0, 0.0], 1.0)  # and it lets go
    rig.run(1.5)
    assert rig.sim.position[6] == pytest.approx(2.0, abs=0.02) and rig.arm.halt_reason is None
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, rig.arm.limits)


# ----- refused commands
def test_nan_and_out_of_limit_targets_are_refused_and_nothing_changes(lockstep):
    rig = lockstep()
    arm, sim = rig.arm, rig.sim
    arm.command([0.2, 0.5, 0.5, 0.0, 0.0, 0.0], 0.5)
    rig.run(0.1)
    bad = [([np.nan, 0.5, 0.5, 0, 0, 0], 0.5, "non-finite"), ([0.2, 0.5, 0.5, 0, 0, 0], np.inf, "non-finite"),
           ([0.2, -0.06, 0.5, 0, 0, 0], 0.5, r"j2 = -0.0600, outside \[0.0, 3.665\]"),
           ([0.2, 0.5, 0.5, 0, 0, 2.2], 0.5, "j6 = 2.2000"), ([0.2, 0.5, 0.5, 0, 0, 0], 1.2, "gripper = 1.2000"),
           ([0.2, 0.5, 0.5], 0.5, "got 3 joint values")]
    for joints, gripper, message in bad:
        with pytest.raises(UnsafeCommand, match=message):
            arm.command(joints, gripper)
    rig.run(1.0)
    assert arm.fault is None
    np.testing.assert_allclose(arm.state().proprioception(), [0.2, 0.5, 0.5, 0, 0, 0, 0.5], atol=0.01)
    # within the margin: clipped onto the limit
    arm.command([0.2, -0.04, 0.5, 0, 0, 2.13], 1.03)
    t0 = rig.clock()
    rig.run(1.6)  # j6 walks 2.094 rad at 1.5 rad/s
    frames = [f for f in sim.frames(after=t0) if f["kind"] == "mit"]
    assert min(f["p"] for f in frames if f["motor"] == 1) == pytest.approx(0.0, abs=4e-4)
    assert max(f["p"] for f in frames if f["motor"] == 5) == pytest.approx(2.094, abs=4e-4)
    assert_no_unsafe_frame(sim.frames(), rig.config, arm.limits)


def test_a_target_forced_past_the_checks_is_stopped_by_the_frame_check(lockstep):
    rig = lockstep()
    arm = rig.arm
    arm.command([0.2, 0.1, 0.5, 0, 0, 0], 0.5)
    rig.run(0.2)
    arm._target[1] = -1.0  # reaching inside the driver: the last check before each frame still holds
    rig.run(0.3)
    assert "j2" in arm.halt_reason and "outside the limits" in arm.halt_reason
    assert_no_unsafe_frame(rig.sim.frames(), rig.config, arm.limits)


# ----- gravity
def test_gravity_feed_forward_holds_a_limp_arm(lockstep):
    def gravity(q):  # the torque that holds j2 and j3 up against gravity, as MuJoCo's qfrc_bias
        return np.array([0.0, 6.0 * np.cos(q[1]), 2.0 * np.cos(q[1] + q[2]), 0.0, 0.0, 0.0])
    start = [0.0, 0.5, 0.6, 0.0, 0.0, 0.0, 0.5]
    for compensated in (True, False):
        rig = lockstep(gravity=gravity, start_positions=start)
        rig.arm.gravity = gravity if compensated else None
        rig.arm.passive()
        rig.run(0.5)  # the first tick's 4 ms before any feed-forward set j2 moving: it settles 0.04 rad lower
        settled = rig.sim.position.copy()
        rig.run(1.0)
        if compensated:
            # what is left is the torque's quantisation: up to a step, 0.014 Nm on a DM4340, against
            # kd + friction = 0.5 Nm s/rad, at most 0.03 rad/s of creep
            assert np.abs(rig.sim.position[1:3] - settled[1:3]).max() < 0.04
            assert np.abs(rig.sim.position[1:3] - start[1:3]).max() < 0.08
        else:  # fallen onto the hard stops 0.1 rad below the limits
            np.testing.assert_allclose(rig.sim.position[1:3], [-0.1, -0.1])


# ----- cameras
def test_fake_camera_keeps_the_newest_timestamped_frame_resized():
    counter, clock = itertools.count(), Clock()
    camera = FakeCamera(lambda: np.full((48, 64, 3), next(counter) % 256, np.uint8), fps=1000, clock=clock)
    camera.capture()  # what the capture thread does, here in the test's own hands
    stamp, image = camera.latest(size=(24, 32))
    assert image.shape == (24, 32, 3) and image.dtype == np.uint8 and stamp == clock()
    clock.t += 0.001
    camera.capture()
    later, newer = camera.latest()
    assert later == stamp + 0.001 and newer.shape == (48, 64, 3) and newer[0, 0, 0] > image[0, 0, 0]
    clock.t += 0.06  # 60 ms and no frame since
    with pytest.raises(RuntimeError, match="newest frame is 0.060 s old"):
        camera.latest(max_age=0.05)
    assert camera.latest(max_age=0.07)[0] == later
    camera.start()
    assert camera.latest(after=later, wait=60)[0] > later  # the thread's frames (the wait only stops a hung test)
    camera.stop()
    assert not camera._thread.is_alive()


def test_a_recorded_step_never_repeats_a_camera_frame():
    """The recorder's race: a capture thread that falls behind gave two steps the same frame (and timestamp);
    a step now takes the frame after the previous step's, and says so if none comes."""
    class Arm:
        def state(self):
            return ArmState(np.zeros(7), np.zeros(7), np.zeros(7), np.zeros((7, 2)), np.ones(7), np.zeros(7), 0.0)
    clock = Clock()
    camera = FakeCamera(lambda: np.zeros((8, 8, 3), np.uint8), fps=1000, name="front", clock=clock)
    camera.capture()
    first = record.observe(Arm(), {"front": camera}, (8, 8), start=0.0, sleep=clock.sleep)
    clock.t += 0.1
    waited = clock()
    with pytest.raises(RuntimeError, match="camera front gave no new frame within 0.5 s"):
        record.observe(Arm(), {"front": camera}, (8, 8), start=0.1, previous=first, sleep=clock.sleep)  # none came
    assert clock() == pytest.approx(waited + 0.5)  # the wait ran on the test's clock
    due = clock() + 0.2

    def sleep(seconds):  # the capture thread, on the test's clock: the next frame 0.2 s into the wait
        clock.sleep(seconds)
        if clock() >= due and camera.frames == 1:
            camera.capture()
    second = record.observe(Arm(), {"front": camera}, (8, 8), start=0.1, previous=first, sleep=sleep)
    assert due <= second["front_time"] <= due + 0.005 + 1e-9 and second["time"] == 0.1


def test_a_camera_that_fails_says_so_and_missing_sdks_say_what_to_install(monkeypatch):
    broken = FakeCamera(lambda: 1 / 0, name="wrist").start()
    broken._thread.join()  # the capture thread ends on the error
    with pytest.raises(RuntimeError, match="camera wrist failed: ZeroDivisionError"):
        broken.latest(wait=1.0)
    broken.stop()
    for module, camera, hint in (("pyrealsense2", RealSense(), "pip install pyrealsense2"),
                                 ("pyorbbecsdk", Orbbec(), "pyorbbecsdk"), ("cv2", UVC(0), "pip install opencv-python")):
        monkeypatch.setitem(sys.modules, module, None)  # as if not installed
        with pytest.raises(ImportError, match=hint):
            camera.start()


# ----- the recording format and its loader
def fake_episode(n, size=(8, 8), seed=0):
    rng = np.random.default_rng(seed)
    state = np.clip(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (n, 6)), -2, 2)
    steps = [{"state": np.append(s, 0.5), "velocity": np.zeros(7), "torque": np.zeros(7), "time": np.float64(k),
              "front": np.full((*size, 3), k, np.uint8), "front_time": np.float64(k),
              "wrist": np.full((*size, 3), 100 + k, np.uint8), "wrist_time": np.float64(k)}
             for k, s in enumerate(state)]
    for now, following in zip(steps, steps[1:] + steps[-1:]):
        now["action"] = following["state"]
    return steps


def test_episodes_are_written_atomically_and_read_back_as_training_windows(tmp_path, monkeypatch):
    meta = {"format": record.FORMAT, "hz": 10.0, "image_size": [8, 8], "cameras": ["front", "wrist"],
            "state": list(record.NAMES), "action": list(record.NAMES), "source": "hand"}
    record.write_meta(tmp_path, meta)
    first, second = fake_episode(5), fake_episode(3, seed=1)
    record.save_episode(tmp_path, 0, first)
    record.save_episode(tmp_path, record.next_index(tmp_path), second)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_0000.npz", "episode_0001.npz", "meta.json"]
    with pytest.raises(ValueError, match="recorded with other hz"):
        record.write_meta(tmp_path, {**meta, "hz": 30.0})
    # a crash while saving leaves the episodes before it whole and no temporary file
    monkeypatch.setattr(np, "savez_compressed", lambda f, **a: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        record.save_episode(tmp_path, 2, first)
    monkeypatch.undo()
    assert len(list(tmp_path.iterdir())) == 3
    task = envs.load("yam")
    args = task.options(data=str(tmp_path))
    obs, chunks = yam_env.training_data(args)
    assert obs["state"].shape == (8, 2, 7) and obs["front"].shape == (8, 2, 8, 8, 3) and chunks.shape == (8, 16, 7)
    # step 1 of episode 0 sees steps 0, 1; its chunk is the actions 1.. clamped to the episode's last
    np.testing.assert_array_equal(obs["front"][1, :, 0, 0, 0], [0, 1])
    np.testing.assert_array_equal(obs["wrist"][5, :, 0, 0, 0], [100, 100])  # episode 1 starts again
    np.testing.assert_allclose(chunks[1, :4], [s["action"] for s in first[1:5]])
    np.testing.assert_allclose(chunks[1, 4:], np.repeat(first[4]["action"][None], 12, 0))
    state_obs, _ = yam_env.training_data(task.options(data=str(tmp_path), obs="state"))
    np.testing.assert_allclose(state_obs, obs["state"])
    held = task.options(data=str(tmp_path), holdout=1)
    assert yam_env.training_data(held)[1].shape == (5, 16, 7)
    with pytest.raises(ValueError, match="python -m deploy.arm"):
        yam_env.evaluate(lambda o: None, args)
    perfect = yam_env.evaluate(lambda o: np.repeat(np.asarray(o["state"])[:, -1:, :], 16, 1), held)
    assert perfect["chunks"] == 1 and perfect["gripper_error"] == 0.0  # one chunk start in a 3-step episode
    # the hold-still policy's error: the mean of |action_k - state_0| over the Ta = 8 executed steps, the
    # episode's 3 actions then its last one repeated, as the windows clamp
    expected = np.mean([np.abs(second[k]["action"][:6] - second[0]["state"][:6]) for k in (0, 1, 2, 2, 2, 2, 2, 2)])
    assert perfect["joint_error"] == pytest.approx(expected)


def test_the_loader_names_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="python -m robot.record --out"):
        yam_env.load_episodes(tmp_path / "none")
    (tmp_path / "meta.json").write_text(json.dumps({"format": "rmfp-yam-v1", "image_size": [8, 8]}))
    with pytest.raises(FileNotFoundError, match="no episode_"):
        yam_env.load_episodes(tmp_path)
    steps = fake_episode(4)
    for s in steps:
        s["front"] = s["front"][:4]
    record.save_episode(tmp_path, 0, steps)
    with pytest.raises(ValueError, match=r"episode_0000.npz: front must be \(4, 8, 8, 3\), got \(4, 4, 8, 3\)"):
        yam_env.load_episodes(tmp_path)
    (tmp_path / "episode_0000.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="episode_0000.npz is not a readable episode"):
        yam_env.load_episodes(tmp_path)
    with pytest.raises(ValueError, match="--obs must be one of cameras, state on yam, got 'pixels'"):
        envs.load("yam").options(obs="pixels")


# ----- record -> train -> deploy, as a user types them (the programs' --sim in lock step: lockstep.World)
SIM = ["--sim"]  # the real settings, 250 Hz and a 25 ms deadline, on the simulated clock
TRAIN_YAM = ["--task", "yam", *TINY, "--batch-size", "8", "--ema-decay", "0.5"]
DEPLOYED = ArmConfig(max_velocity=0.5)  # deploy.arm's driver settings
SIM_LIMITS = np.concatenate([JOINT_LIMITS, [[0.0, 2.0]]])  # the gripper's motor range in the simulator


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two 2.5 s episodes of teleoperation on the simulated arms, recorded as a user types it."""
    data = tmp_path_factory.mktemp("recording") / "demos"
    saved = record.main(["--out", str(data), "--episodes", "2", "--seconds", "2.5", "--image-size", "16", "16", *SIM],
                        world=World())
    assert [p.name for p in saved] == ["episode_0000.npz", "episode_0001.npz"]
    return data


def test_recording_from_the_simulated_leader(recording):
    meta, episodes = yam_env.load_episodes(recording)
    assert meta["source"] == "leader" and meta["image_size"] == [16, 16] and [len(e["state"]) for e in episodes] == [25, 25]
    moved = np.abs(np.diff(episodes[0]["state"], axis=0)).max(0)
    assert (moved[:6] > 1e-3).all()  # the leader's hand moved every joint, and the follower followed
    # the follower lags its leader by the tracking error only
    assert np.abs(episodes[1]["state"][5:] - episodes[1]["action"][4:-1]).max() < 0.3
    assert np.ptp(episodes[0]["wrist"].reshape(25, -1).mean(1)) > 1  # the wrist camera saw the gripper move
    for episode in episodes:  # every step a new frame of each camera, the steps a full period apart
        assert (np.diff(episode["front_time"]) > 0).all() and (np.diff(episode["wrist_time"]) > 0).all()
        assert (np.diff(episode["time"]) >= 1 / meta["hz"] - 1e-9).all()


def test_record_train_deploy_with_the_proprioception(recording, tmp_path, capsys):
    import train  # in this process: train.py's own tests run it as a subprocess already
    from deploy import arm
    ckpt = str(train.main([*TRAIN_YAM, "--data", str(recording), "--obs", "state", "--max-steps", "40",
                           "--out", str(tmp_path / "run")]))
    capsys.readouterr()
    assert arm.main(["--ckpt", ckpt, "--steps", "12", "--threads", "1", "--sim-log", str(tmp_path / "frames.json"),
                     *SIM], world=World()) == {"steps": 12, "sent": 12}
    assert "12 steps in 1.2 s, 12 targets sent" in capsys.readouterr().out
    frames = json.loads((tmp_path / "frames.json").read_text())
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def test_record_train_evaluate_deploy_with_both_cameras(recording, tmp_path, monkeypatch):
    import eval as evaluate_script
    import train
    from deploy import arm
    ckpt = str(train.main([*TRAIN_YAM, "--data", str(recording), "--holdout", "1", "--max-steps", "2",
                           "--out", str(tmp_path / "run")]))
    scores = evaluate_script.main(["--ckpt", ckpt, "--nfe", "1", "--threads", "1"])
    assert scores[0]["chunks"] == 4 and np.isfinite(scores[0]["joint_error"])  # 25 held-out steps: 0, 8, 16, 24
    seen, real = [], arm.policy_from_checkpoint

    def clipped(state):  # the two-step policy, its targets clipped into the limits (an untrained one's are refused)
        policy = real(state)

        def call(obs, nfe, generator):
            seen.append({k: (v.shape, v.dtype) for k, v in obs.items()})
            chunk = policy(obs, nfe, generator)
            lo, hi = np.append(JOINT_LIMITS[:, 0], 0.0), np.append(JOINT_LIMITS[:, 1], 1.0)
            return np.clip(chunk, lo, hi)
        return call
    monkeypatch.setattr(arm, "policy_from_checkpoint", clipped)
    log = tmp_path / "frames.json"
    assert arm.main(["--ckpt", ckpt, "--steps", "10", "--threads", "1", "--sim-log", str(log), *SIM],
                    world=World()) == {"steps": 10, "sent": 10}
    assert len(seen) == 2 and seen[0] == {"state": ((1, 2, 7), np.float64), "front": ((1, 2, 16, 16, 3), np.uint8),
                                          "wrist": ((1, 2, 16, 16, 3), np.uint8)}
    frames = json.loads(log.read_text())
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))
