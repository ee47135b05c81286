"""robot/ on python-can's virtual bus, no hardware: the Damiao frames against hand-computed bytes and to the
quantisation step, the enable -> command -> state loop, every injected fault halting within 50 ms with no unsafe
frame sent, refused commands, gravity compensation, cameras, the recording format, and record -> train -> deploy.

The fault tests run the driver and the simulated motors in lock step on one simulated clock (tick, then the
motors answer), so that 50 ms means 50 ms of the loop's own schedule whatever else this machine runs; the
threaded tests check the same code under real threads, with deadlines loose enough for a shared CI machine."""
import itertools
import json
import re
import sys
import time

import numpy as np
import pytest

pytest.importorskip("can", reason="robot/ needs python-can: pip install -e '.[robot]'")

import envs  # noqa: E402
from envs import yam as yam_env  # noqa: E402
from robot import damiao, record  # noqa: E402
from robot.cameras import FakeCamera, RealSense, UVC, Orbbec  # noqa: E402
from robot.sim import SimArm  # noqa: E402
from robot.yam import JOINT_LIMITS, ArmConfig, ArmHalted, ArmState, UnsafeCommand, YAM  # noqa: E402
from conftest import TINY, run  # noqa: E402

RATE = 250.0
_names = itertools.count()


class Clock:
    """A simulated clock that the test moves forward."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


class LockStep:
    """The driver and the simulated motors on one simulated clock: each step moves it 1 / RATE, the driver ticks,
    then the motors answer what it sent."""

    def __init__(self, config=None, **sim_options):
        self.clock = Clock()
        self.sim = SimArm(f"lockstep-{next(_names)}", clock=self.clock, **sim_options)
        self.config = config or ArmConfig(damping_seconds=0.1)
        self.arm = YAM(bus=self.sim.host_bus(), config=self.config, clock=self.clock, close_bus=True)
        self.arm.enable(loop=False, between=self.sim.poll)

    def run(self, seconds):
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.clock.t += 1.0 / self.config.rate_hz
            self.arm.tick()
            self.sim.poll()

    def close(self):
        self.arm.close()
        self.sim.stop()


@pytest.fixture
def lockstep():
    made = []

    def make(**options):
        made.append(LockStep(**options))
        return made[-1]
    yield make
    for rig in made:
        rig.close()


def assert_no_unsafe_frame(frames, config, limits):
    """Every position frame inside the limits, within one step of the last, |v| within the cap; after a motor's
    first damping or disable frame, no position frame and no enable to it."""
    max_step = config.max_velocity / config.rate_hz
    last, halted = {}, set()
    for f in frames:
        i = f["motor"]
        if f["kind"] == "mit" and f["kp"] > 0:
            assert i not in halted, f"position frame to motor {i} after its halt: {f}"
            step = damiao.step_of(-12.5, 12.5, 16)
            assert limits[i, 0] - step <= f["p"] <= limits[i, 1] + step, f
            if i in last:
                assert abs(f["p"] - last[i]) <= max_step + 2 * step, f
            assert abs(f["v"]) <= config.max_velocity + damiao.step_of(-50, 50, 12), f
            last[i] = f["p"]
        elif f["kind"] in ("mit", "disable"):
            halted.add(i)
        elif f["kind"] == "enable":
            assert i not in halted, f
    return halted


# ----- frames
def test_mit_frame_against_hand_computed_bytes():
    # DM4340, p = 1 rad: (1 + 12.5) 65535 / 25 = 35388.9 -> 35389 = 0x8A3D; v = -2: (8) 4095 / 20 = 1638 = 0x666;
    # kp = 50: 409.5 -> 410 = 0x19A; kd = 1.5: 1228.5 -> 1229 = 0x4CD; tau = 3: 31 * 4095 / 56 = 2266.9 -> 0x8DB
    assert damiao.encode_mit("DM4340", 1.0, -2.0, 50.0, 1.5, 3.0) == bytes.fromhex("8a3d66619a4cd8db")
    # zero on a DM4310: every signed field at its middle level, 32767.5 -> 0x8000 and 2047.5 -> 0x800
    assert damiao.encode_mit("DM4310", 0, 0, 0, 0, 0) == bytes.fromhex("8000800000000800")
    # clamped: beyond P_MAX, V_MAX, KP_MAX, KD_MAX and T_MAX every field is at its end
    assert damiao.encode_mit("DM3507", 20.0, -99.0, 900.0, 9.0, 9.0) == bytes.fromhex("ffff000fffffffff")
    assert damiao.decode_mit("DM4340", bytes.fromhex("8a3d66619a4cd8db")) == pytest.approx(
        (35389 * 25 / 65535 - 12.5, 1638 * 20 / 4095 - 10, 410 * 500 / 4095, 1229 * 5 / 4095, 2267 * 56 / 4095 - 28))
    assert damiao.special(damiao.ENABLE) == bytes.fromhex("fffffffffffffffc")
    assert damiao.special(damiao.DISABLE)[-1] == 0xFD and damiao.special(damiao.SET_ZERO)[-1] == 0xFE
    assert damiao.decode_special(bytes.fromhex("fffffffffffffffb")) == damiao.CLEAR_ERROR
    assert damiao.decode_special(bytes.fromhex("8000800000000800")) is None
    with pytest.raises(ValueError, match="non-finite"):
        damiao.encode_mit("DM4310", float("nan"), 0, 0, 0, 0)


def test_reply_against_hand_computed_values():
    # error 0xC (rotor over-temperature), motor 5; p = 0x8A3D, v = 0x666 = 1638, tau = 0x8DB = 2267 on a DM4310
    reply = damiao.decode_reply("DM4310", bytes([0xC5, 0x8A, 0x3D, 0x66, 0x68, 0xDB, 40, 55]))
    assert (reply.error, reply.motor_id, reply.mosfet_temperature, reply.rotor_temperature) == (0xC, 5, 40, 55)
    assert reply.position == pytest.approx(1.0000381475547417, abs=1e-12)  # 35389 * 25 / 65535 - 12.5
    assert reply.velocity == pytest.approx(-6.0, abs=1e-12)  # 1638 * 60 / 4095 - 30
    assert reply.torque == pytest.approx(1.0720390720390718, abs=1e-12)  # 2267 * 20 / 4095 - 10
    assert damiao.encode_reply("DM4310", reply) == bytes([0xC5, 0x8A, 0x3D, 0x66, 0x68, 0xDB, 40, 55])
    with pytest.raises(ValueError, match="8 bytes, got 5"):
        damiao.decode_reply("DM4310", bytes(5))


@pytest.mark.parametrize("motor", list(damiao.MOTORS))
def test_frames_round_trip_to_half_a_quantisation_step(motor):
    p_max, v_max, t_max = damiao.MOTORS[motor]
    rng = np.random.default_rng(0)
    for _ in range(300):
        x = (rng.uniform(-p_max, p_max), rng.uniform(-v_max, v_max), rng.uniform(0, 500), rng.uniform(0, 5),
             rng.uniform(-t_max, t_max))
        back = damiao.decode_mit(motor, damiao.encode_mit(motor, *x))
        steps = [damiao.step_of(-p_max, p_max, 16), damiao.step_of(-v_max, v_max, 12), damiao.step_of(0, 500, 12),
                 damiao.step_of(0, 5, 12), damiao.step_of(-t_max, t_max, 12)]
        assert all(abs(a - b) <= s / 2 + 1e-12 for a, b, s in zip(x, back, steps))
        reply = damiao.Reply(3, 1, x[0], x[1], x[4], 30, 31)
        again = damiao.decode_reply(motor, damiao.encode_reply(motor, reply))
        assert abs(again.position - x[0]) <= steps[0] / 2 + 1e-12 and abs(again.torque - x[4]) <= steps[4] / 2 + 1e-12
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
    assert_no_unsafe_frame(frames, rig.config, arm.limits)
    # the commanded j3 walks 0.9 rad at 1.5 rad/s: 0.6 s, so 150 ticks of the largest step, then it holds
    j3 = [f["p"] for f in frames if f["motor"] == 2]
    moving = np.flatnonzero(np.abs(np.diff(j3)) > 1e-3)
    assert len(moving) == pytest.approx(150, abs=2)
    assert frames[-1]["kp"] == pytest.approx(rig.config.kp[6], abs=0.2)


def test_enable_command_state_loop_with_threads():
    config = ArmConfig(rate_hz=100, reply_timeout=0.5, damping_seconds=0.05)
    with SimArm(f"threads-{next(_names)}") as sim:
        arm = YAM(bus=sim.host_bus(), config=config, close_bus=True)
        arm.enable()
        try:
            target = [0.3, 0.6, 0.6, 0.1, -0.1, 0.2, 1.0]
            arm.command(target[:6], target[6])
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and np.abs(arm.state().proprioception() - target).max() > 0.01:
                time.sleep(0.05)
            np.testing.assert_allclose(arm.state().proprioception(), target, atol=0.01)
        finally:
            arm.close()
        assert not arm._thread.is_alive() and arm.fault is None
        deadline = time.monotonic() + 2  # the motors' thread may still be reading the last frames
        while time.monotonic() < deadline and [f["kind"] for f in sim.frames()[-7:]] != ["disable"] * 7:
            time.sleep(0.01)
        kinds = [f["kind"] for f in sim.frames()]
        assert kinds[:7] == ["enable"] * 7 and kinds[-7:] == ["disable"] * 7
        assert_no_unsafe_frame(sim.frames(), config, arm.limits)


def test_a_fault_halts_the_threaded_loop_damping_then_disabling():
    config = ArmConfig(rate_hz=100, reply_timeout=0.5, damping_seconds=0.1)
    with SimArm(f"threads-{next(_names)}") as sim:
        arm = YAM(bus=sim.host_bus(), config=config, close_bus=True)
        arm.enable()
        arm.command([0.3, 0.6, 0.6, 0.1, -0.1, 0.2], 1.0)
        time.sleep(0.2)
        onset = sim.inject("error", 2, code=0xE)
        arm._thread.join(timeout=3)
        assert not arm._thread.is_alive() and "j3 (0x03) reported error 0xe (overload)" in arm.fault
        with pytest.raises(ArmHalted, match="overload"):
            arm.command([0.3, 0.6, 0.6, 0.1, -0.1, 0.2], 1.0)
        arm.close()
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline and [f["kind"] for f in sim.frames()[-7:]] != ["disable"] * 7:
            time.sleep(0.01)
        frames = sim.frames()
        assert assert_no_unsafe_frame(frames, config, arm.limits) == set(range(7))
        assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7
        damping = [f for f in frames if f["t"] > onset and f["kind"] == "mit" and f["kp"] == 0]
        assert damping[-1]["t"] - damping[0]["t"] == pytest.approx(0.1, abs=0.05)


# ----- faults: kind, motor, options, what the error says
FAULTS = [
    ("drop", 3, {}, r"no reply from j4 \(0x04\) for \d+ ms"),
    ("late", 1, {"delay": 0.1}, r"no reply from j2 \(0x02\)"),
    ("truncate", 4, {"length": 5}, r"corrupted reply from j5 \(0x05\): 5 bytes"),
    ("corrupt", 0, {}, r"corrupted reply on 0x011: it names motor 0x9"),
    ("jump", 2, {"offset": 0.5}, r"implausible reply from j3 \(0x03\): position jumped"),
    ("error", 5, {"code": 0xB}, r"j6 \(0x06\) reported error 0xb \(MOSFET over-temperature\)"),
    ("error", 6, {"code": 0x9}, r"gripper \(0x07\) reported error 0x9 \(under-voltage\)"),
    ("silent", 3, {}, r"no reply from j4 \(0x04\)"),
]


@pytest.mark.parametrize("kind,motor,options,message", FAULTS, ids=[f"{f[0]}-{f[1]}" for f in FAULTS])
def test_every_fault_halts_within_50_ms_with_no_unsafe_frame(lockstep, kind, motor, options, message):
    rig = lockstep()
    rig.arm.command([0.5, 1.0, 1.0, 0.2, -0.2, 0.3], 0.5)  # moving when the fault comes
    rig.run(0.2)
    onset = rig.sim.inject(kind, motor, **options)
    rig.run(0.4)
    arm, frames = rig.arm, rig.sim.frames()
    assert arm.halt_reason is not None and re.search(message, arm.halt_reason), arm.halt_reason
    assert arm.halted_at - onset <= 0.050
    after = [f for f in frames if f["t"] > onset]
    first_halt = next(f for f in after if f["kind"] == "disable" or (f["kind"] == "mit" and f["kp"] == 0))
    assert first_halt["t"] - onset <= 0.050 and first_halt["kind"] == "mit"  # damping first
    halted = assert_no_unsafe_frame(frames, rig.config, arm.limits)
    assert halted == set(range(7))
    damping = [f for f in after if f["kind"] == "mit" and f["kp"] == 0]
    assert all(f["v"] == pytest.approx(0, abs=0.02) and f["kd"] > 0 for f in damping)
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7  # damping, then disable, every motor
    assert frames[-1]["t"] - first_halt["t"] == pytest.approx(rig.config.damping_seconds, abs=0.005)
    with pytest.raises(ArmHalted, match="reported|reply"):
        arm.state()
    with pytest.raises(ArmHalted):
        arm.command([0.5, 1.0, 1.0, 0.2, -0.2, 0.3], 0.5)


def test_bus_cut_halts_the_driver_and_the_motors_damp_themselves(lockstep):
    rig = lockstep()
    rig.arm.command([0.5, 1.0, 1.0, 0.2, -0.2, 0.3], 0.5)
    rig.run(0.2)
    onset = rig.sim.inject("bus_cut")
    rig.run(0.45)
    assert rig.arm.halted_at - onset <= 0.050 and "no reply from" in rig.arm.halt_reason
    assert rig.sim.frames(after=onset) == []  # nothing reached the motors: no unsafe frame either
    assert (rig.sim.error == 0xD).all()  # each motor's own 400 ms timeout: lost communication, damping only


def test_a_host_that_stops_sending_leaves_the_motors_damping_and_then_halts(lockstep):
    rig = lockstep()
    rig.arm.command([0.5, 1.0, 1.0, 0.2, -0.2, 0.3], 0.5)
    rig.run(0.2)
    for _ in range(110):  # the driver stalls 440 ms, the motors keep time
        rig.clock.t += 1 / RATE
        rig.sim.poll()
    assert (rig.sim.error == 0xD).all()
    rig.run(0.2)
    assert "no reply" in rig.arm.halt_reason or "lost communication" in rig.arm.halt_reason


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
    assert min(f["p"] for f in frames if f["motor"] == 1) == pytest.approx(0.0, abs=2e-4)
    assert max(f["p"] for f in frames if f["motor"] == 5) == pytest.approx(2.094, abs=2e-4)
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
            # what is left is the torque's quantisation: half a step, 0.0068 Nm on a DM4340, against
            # kd + friction = 0.5 Nm s/rad, at most 0.014 rad/s of creep
            assert np.abs(rig.sim.position[1:3] - settled[1:3]).max() < 0.02
            assert np.abs(rig.sim.position[1:3] - start[1:3]).max() < 0.06
        else:  # fallen onto the hard stops 0.1 rad below the limits
            np.testing.assert_allclose(rig.sim.position[1:3], [-0.1, -0.1])


def test_mujoco_gravity_of_a_pendulum(tmp_path):
    pytest.importorskip("mujoco", reason="MuJoCo is an optional install (pip install mujoco) that CI does not make")
    from robot.gravity import MujocoGravity
    links = "".join(f'<body pos="0 0 0.1"><joint name="j{k}" type="hinge" axis="0 1 0"/>'
                    '<geom type="sphere" size="0.01" mass="1e-6"/>' for k in range(2, 7))
    xml = (f'<mujoco><option gravity="0 0 -9.81"/><worldbody><body><joint name="j1" type="hinge" axis="0 1 0"/>'
           f'<geom type="sphere" size="0.01" mass="1e-9"/><body pos="0.5 0 0"><geom type="sphere" size="0.01" '
           f'mass="2"/>{links}{"</body>" * 5}</body></body></worldbody></mujoco>')
    (tmp_path / "arm.xml").write_text(xml)
    gravity = MujocoGravity(tmp_path / "arm.xml")
    for q1 in (0.0, 0.7):  # 2 kg 0.5 m out along x, turning about y: holding it takes -m g l cos(q1) about y
        assert gravity([q1, 0, 0, 0, 0, 0])[0] == pytest.approx(-2 * 9.81 * 0.5 * np.cos(q1), rel=1e-4)


# ----- cameras
def test_fake_camera_keeps_the_newest_timestamped_frame_resized():
    counter = itertools.count()
    camera = FakeCamera(lambda: np.full((48, 64, 3), next(counter) % 256, np.uint8), fps=1000)
    camera.capture()  # what the capture thread does, here in the test's own hands
    stamp, image = camera.latest(size=(24, 32))
    assert image.shape == (24, 32, 3) and image.dtype == np.uint8 and stamp <= time.monotonic()
    camera.capture()
    later, newer = camera.latest()
    assert later > stamp and newer.shape == (48, 64, 3) and newer[0, 0, 0] > image[0, 0, 0]
    time.sleep(0.06)
    with pytest.raises(RuntimeError, match="newest frame is .* old"):
        camera.latest(max_age=0.05)
    camera.start()
    assert camera.latest(after=later)[0] > later  # the thread's frames
    camera.stop()
    assert not camera._thread.is_alive()


def test_a_recorded_step_never_repeats_a_camera_frame():
    """The recorder's race: a capture thread that falls behind gave two steps the same frame (and timestamp);
    a step now takes the frame after the previous step's, and says so if none comes."""
    class Arm:
        def state(self):
            return ArmState(np.zeros(7), np.zeros(7), np.zeros(7), np.zeros((7, 2)), np.ones(7), np.zeros(7), 0.0)
    camera = FakeCamera(lambda: np.zeros((8, 8, 3), np.uint8), fps=1000, name="front")
    camera.capture()
    first = record.observe(Arm(), {"front": camera}, (8, 8), start=0.0)
    with pytest.raises(RuntimeError, match="camera front gave no new frame within 0.5 s"):
        record.observe(Arm(), {"front": camera}, (8, 8), start=0.1, previous=first)  # the thread fell behind
    camera.capture()
    second = record.observe(Arm(), {"front": camera}, (8, 8), start=0.1, previous=first)
    assert second["front_time"] > first["front_time"] and second["time"] == 0.1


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
    with pytest.raises(ValueError, match="python -m robot.deploy"):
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


# ----- record -> train -> deploy, as a user types them
SIM = ["--sim", "--rate-hz", "100", "--reply-timeout", "1.0"]  # deadlines for a shared CI machine, see the top
TRAIN_YAM = ["--task", "yam", *TINY, "--batch-size", "8", "--ema-decay", "0.5"]




@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two 2.5 s episodes of teleoperation on the simulated arms, recorded as a user types it."""
    data = tmp_path_factory.mktemp("recording") / "demos"
    out = run("-m", "robot.record", "--out", str(data), "--episodes", "2", "--seconds", "2.5", "--image-size", "16",
              "16", *SIM).stdout
    assert "2 episodes saved" in out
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
        assert (np.diff(episode["time"]) >= 1 / meta["hz"]).all()


def test_record_train_deploy_with_the_proprioception(recording, tmp_path):
    import train  # in this process: train.py's own tests run it as a subprocess already
    ckpt = str(train.main([*TRAIN_YAM, "--data", str(recording), "--obs", "state", "--max-steps", "40",
                           "--out", str(tmp_path / "run")]))
    out = run("-m", "robot.deploy", "--ckpt", ckpt, "--steps", "12", "--threads", "1", "--sim-log",
              str(tmp_path / "frames.json"), *SIM).stdout
    assert "12 steps in" in out and "12 targets sent" in out
    frames = json.loads((tmp_path / "frames.json").read_text())
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def test_record_train_evaluate_deploy_with_both_cameras(recording, tmp_path, monkeypatch):
    import eval as evaluate_script
    import train
    from robot import deploy
    ckpt = str(train.main([*TRAIN_YAM, "--data", str(recording), "--holdout", "1", "--max-steps", "2",
                           "--out", str(tmp_path / "run")]))
    scores = evaluate_script.main(["--ckpt", ckpt, "--nfe", "1", "--threads", "1"])
    assert scores[0]["chunks"] == 4 and np.isfinite(scores[0]["joint_error"])  # 25 held-out steps: 0, 8, 16, 24
    seen, real = [], deploy.policy_from_checkpoint

    def clipped(state):  # the two-step policy, its targets clipped into the limits (an untrained one's are refused)
        policy = real(state)

        def call(obs, nfe, generator):
            seen.append({k: (v.shape, v.dtype) for k, v in obs.items()})
            chunk = policy(obs, nfe, generator)
            lo, hi = np.append(JOINT_LIMITS[:, 0], 0.0), np.append(JOINT_LIMITS[:, 1], 1.0)
            return np.clip(chunk, lo, hi)
        return call
    monkeypatch.setattr(deploy, "policy_from_checkpoint", clipped)
    log = tmp_path / "frames.json"
    assert deploy.main(["--ckpt", ckpt, "--steps", "10", "--threads", "1", "--sim-log", str(log), *SIM]) == \
        {"steps": 10, "sent": 10}
    assert len(seen) == 2 and seen[0] == {"state": ((1, 2, 7), np.float64), "front": ((1, 2, 16, 16, 3), np.uint8),
                                          "wrist": ((1, 2, 16, 16, 3), np.uint8)}
    frames = json.loads(log.read_text())
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A state-only YAM policy trained for 3 steps on a hand-made recording."""
    folder = tmp_path_factory.mktemp("yam")
    record.write_meta(folder / "data", {"format": record.FORMAT, "hz": 10.0, "image_size": [8, 8],
                                        "cameras": ["front", "wrist"], "state": list(record.NAMES),
                                        "action": list(record.NAMES), "source": "hand"})
    record.save_episode(folder / "data", 0, fake_episode(12))
    import train
    return str(train.main([*TRAIN_YAM, "--data", str(folder / "data"), "--obs", "state", "--max-steps",
                           "3", "--out", str(folder / "run")]))


def reaching(state):
    """Stands in for policy_from_checkpoint: a policy whose every target is a safe pose away from the start."""
    return lambda obs, nfe, generator: np.tile([0.4, 0.8, 0.8, 0.1, 0.1, 0.1, 0.7], (len(obs["state"]) if isinstance(
        obs, dict) else len(obs), 16, 1))


DEPLOYED = ArmConfig(rate_hz=100, max_velocity=0.5)
SIM_LIMITS = np.concatenate([JOINT_LIMITS, [[0.0, 2.0]]])  # the gripper's motor range in the simulator


class Interrupt:
    """Stands in for robot.deploy's time module: Ctrl-C on the n-th sleep."""

    def __init__(self, n):
        self.n, self.monotonic = n, time.monotonic

    def sleep(self, seconds):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt
        time.sleep(seconds)


def test_deploy_dry_run_sends_nothing_and_ctrl_c_damps_then_disables(checkpoint, tmp_path, monkeypatch, capsys):
    from robot import deploy
    monkeypatch.setattr(deploy, "time", Interrupt(4))
    monkeypatch.setattr(deploy, "policy_from_checkpoint", reaching)
    log = tmp_path / "frames.json"
    result = deploy.main(["--ckpt", checkpoint, "--dry-run", "--threads", "1", "--sim-log", str(log), *SIM])
    out, err = capsys.readouterr()
    assert result == {"steps": 4, "sent": 0} and out.count("would send joints [0.4, 0.8, 0.8, 0.1") == 4
    assert "stopped by Ctrl-C after 4 steps; damping, then disabling" in err
    frames = json.loads(log.read_text())
    position = [f for f in frames if f["kind"] == "mit" and f["kp"] > 0]
    for i in range(7):  # held where it was enabled: every position frame of a motor the same
        assert np.ptp([f["p"] for f in position if f["motor"] == i]) < 2e-4
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))
    assert frames[-8]["kind"] == "mit" and frames[-8]["kp"] == 0 and [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def test_deploy_refuses_a_nan_policy_output_and_halts(checkpoint, tmp_path, monkeypatch):
    from robot import deploy

    def broken(state):
        return lambda obs, nfe, generator: np.where(np.arange(7) == 2, np.nan, reaching(state)(obs, nfe, generator))
    monkeypatch.setattr(deploy, "policy_from_checkpoint", broken)
    log = tmp_path / "frames.json"
    with pytest.raises(ValueError, match=r"target at step 0 was refused: refused a non-finite command"):
        deploy.main(["--ckpt", checkpoint, "--threads", "1", "--sim-log", str(log), *SIM])
    frames = json.loads(log.read_text())
    assert all(np.isfinite([f.get("p", 0), f.get("v", 0), f.get("tau", 0)]).all() for f in frames)
    assert assert_no_unsafe_frame(frames, DEPLOYED, SIM_LIMITS) == set(range(7))
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7
