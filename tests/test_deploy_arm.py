"""deploy/arm.py's closed loop on the simulated arm: its driver's settings (ArmConfig's flags, as robot.record's), a
checkpoint's policy held in a dry run and stopped by Ctrl-C, a non-finite target refused, a policy server asked
ahead, an exported policy with blending. Every run is the program's --sim in lock step on one simulated clock
(robot/lockstep.py's World: the loop's sleeps run the driver, the motors and the cameras), at the real 250 Hz and
25 ms deadline, so that what it does and sends follows from its steps alone, however fast this machine or the
policy server is; its timeouts only stop a hung test. Every frame the motors received is checked by
robot.lockstep's checker, which knows nothing of the driver."""
import json
import threading

import numpy as np
import pytest
import torch

pytest.importorskip("can", reason="robot/ needs python-can: pip install -e '.[robot]'")

from robot import damiao, record  # noqa: E402
from robot.lockstep import World, unsafe_frames  # noqa: E402
from robot.startup import TIMEOUT_UNIT  # noqa: E402
from robot.yam import JOINT_LIMITS, NAMES, ArmConfig  # noqa: E402
from conftest import TINY  # noqa: E402

SIM = ["--sim"]  # the real settings on the simulated clock
TIMEOUT = 60.0  # seconds a policy server may take for a chunk: only a hung test waits that long
DEPLOYED = ArmConfig(max_velocity=0.5)  # deploy.arm's driver settings
SIM_LIMITS = np.concatenate([JOINT_LIMITS, [[0.0, 2.0]]])  # the gripper's motor range in the simulator
SAFE_POSE = [0.4, 0.8, 0.8, 0.1, 0.1, 0.1, 0.7]  # a pose inside the arm's limits


def assert_no_unsafe_frame(frames):
    """No frame the motors received was unsafe for deploy's driver; returns the motors that got a damping
    (kp = 0) or disable frame."""
    unsafe = unsafe_frames(frames, SIM_LIMITS, DEPLOYED.max_velocity / DEPLOYED.rate_hz, DEPLOYED.max_velocity)
    assert not unsafe, unsafe[:3]
    return {f["motor"] for f in frames if f["kind"] == "disable" or f["kind"] == "mit" and f["kp"] == 0}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A state-only YAM policy trained for 3 steps on a hand-made recording of 12 steps."""
    folder = tmp_path_factory.mktemp("yam")
    record.write_meta(folder / "data", {"format": record.FORMAT, "hz": 10.0, "image_size": [8, 8],
                                        "cameras": ["front", "wrist"], "state": list(NAMES), "action": list(NAMES),
                                        "source": "hand"})
    rng = np.random.default_rng(0)
    state = np.clip(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (12, 6)), -2, 2)
    steps = [{"state": np.append(s, 0.5), "velocity": np.zeros(7), "torque": np.zeros(7), "time": np.float64(k),
              "front": np.full((8, 8, 3), k, np.uint8), "front_time": np.float64(k),
              "wrist": np.full((8, 8, 3), 100 + k, np.uint8), "wrist_time": np.float64(k)}
             for k, s in enumerate(state)]
    for now, following in zip(steps, steps[1:] + steps[-1:]):
        now["action"] = following["state"]
    record.save_episode(folder / "data", 0, steps)
    import train
    return str(train.main(["--task", "yam", *TINY, "--batch-size", "8", "--ema-decay", "0.5", "--data",
                           str(folder / "data"), "--obs", "state", "--max-steps", "3", "--out", str(folder / "run")]))


def reaching(state):
    """Stands in for policy_from_checkpoint: a policy whose every target is a safe pose away from the start."""
    return lambda obs, nfe, generator: np.tile(SAFE_POSE, (len(obs["state"]) if isinstance(obs, dict) else len(obs),
                                                           16, 1))


class Interrupted(World):
    """The lock-step world of a run that Ctrl-C stops: its n-th sleep raises KeyboardInterrupt."""

    def __init__(self, n):
        super().__init__()
        self.n = n

    def sleep(self, seconds):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt
        super().sleep(seconds)


def test_the_arm_settings_are_armconfigs_flags_in_deploy_and_record():
    import cli
    from deploy import arm
    assert cli.parse(arm.Args, []).arm == ArmConfig(max_velocity=0.5)  # a policy's targets walked to slower
    assert cli.parse(record.Args, []).arm == ArmConfig()
    flags = ["--rate-hz", "100", "--reply-timeout", "1.0", "--supply-voltage", "48", "--max-velocity", "0.3"]
    for args in (cli.parse(arm.Args, flags), cli.parse(record.Args, flags)):
        assert args.arm == ArmConfig(rate_hz=100, reply_timeout=1.0, supply_voltage=48, max_velocity=0.3)
    # the motors' own timeout (and the simulated motors' TIMEOUT) follows a reply deadline longer than it
    driver, _, sim = arm.open_setup(cli.parse(arm.Args, ["--sim", "--reply-timeout", "1.0"]), False, World())
    try:
        assert driver.config.motor_timeout == 1.0 and driver.config.max_velocity == 0.5
        assert sim.registers[0][damiao.REGISTERS["TIMEOUT"]] * TIMEOUT_UNIT == pytest.approx(1.0)
    finally:
        driver.close()
        sim.stop()


def test_deploy_dry_run_sends_nothing_and_ctrl_c_damps_then_disables(checkpoint, tmp_path, monkeypatch, capsys):
    from deploy import arm
    monkeypatch.setattr(arm, "policy_from_checkpoint", reaching)
    log = tmp_path / "frames.json"
    result = arm.main(["--ckpt", checkpoint, "--dry-run", "--threads", "1", "--sim-log", str(log), *SIM],
                      world=Interrupted(4))
    out, err = capsys.readouterr()
    assert result == {"steps": 4, "sent": 0} and out.count("would send joints [0.4, 0.8, 0.8, 0.1") == 4
    assert "stopped by Ctrl-C after 4 steps; damping, then disabling" in err
    frames = json.loads(log.read_text())
    position = [f for f in frames if f["kind"] == "mit" and f["kp"] > 0]
    for i in range(7):  # held where it was enabled: every position frame of a motor the same
        assert np.ptp([f["p"] for f in position if f["motor"] == i]) < 2e-4
    assert assert_no_unsafe_frame(frames) == set(range(7))
    assert frames[-8]["kind"] == "mit" and frames[-8]["kp"] == 0 and [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def test_deploy_refuses_a_nan_policy_output_and_halts(checkpoint, tmp_path, monkeypatch):
    from deploy import arm

    def broken(state):
        return lambda obs, nfe, generator: np.where(np.arange(7) == 2, np.nan, reaching(state)(obs, nfe, generator))
    monkeypatch.setattr(arm, "policy_from_checkpoint", broken)
    log = tmp_path / "frames.json"
    with pytest.raises(ValueError, match=r"target at step 0 was refused: refused a non-finite command"):
        arm.main(["--ckpt", checkpoint, "--threads", "1", "--sim-log", str(log), *SIM], world=World())
    frames = json.loads(log.read_text())
    assert all(np.isfinite([f.get("p", 0), f.get("v", 0), f.get("tau", 0)]).all() for f in frames)
    assert assert_no_unsafe_frame(frames) == set(range(7))
    assert [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def reaching_policy():
    """An RMF-x1 policy on R^7 whose network answers SAFE_POSE at every step (its last layer: weights 0, bias the
    pose), so that the arm's safety layer passes every target; state observations (the 7 joint numbers)."""
    from manifolds import Euclidean, Power
    from priors import make_prior
    from policy import Normalizer, Policy, build_net, make_method
    torch.manual_seed(0)
    action = Euclidean(7)
    net = build_net({"action_dim": 7, "obs_dim": 7, "obs_horizon": 2, "n_times": 2, "down_dims": (8,),
                     "kernel_size": 5, "n_groups": 4, "time_embed_dim": 8})
    with torch.no_grad():
        net.unet.final[-1].weight.zero_()
        net.unet.final[-1].bias.copy_(torch.tensor(SAFE_POSE))
    policy = Policy(net, make_method("rmfp-x1", Power(action, 16)), make_prior(action, sphere="hemi", means=[]),
                    Normalizer(torch.zeros(7), torch.ones(7)), 16)
    info = {"method": "rmfp-x1", "task": "yam", "lambda_anchor": 1.0, "lambda_semi": 1.0, "manifold": "Euclidean(7)",
            "nfe": 1, "prior": {"sphere": "hemi", "scale": 1.0, "means": []},
            "horizons": {"observation": 2, "prediction": 16, "action": 8}, "obs_dim": 7, "cameras": {}}
    return policy, info


def test_deploy_runs_the_arm_from_a_policy_server_asking_ahead(tmp_path, capsys):
    pytest.importorskip("zmq")
    from deploy import arm, serve
    policy, info = reaching_policy()
    instance = serve.Server(serve.TorchBackend(policy, 1), {**info, "backend": "pytorch"}, port=0)
    thread = threading.Thread(target=instance.serve, daemon=True)
    thread.start()
    log = tmp_path / "frames.json"
    try:
        result = arm.main(["--server", instance.address, "--steps", "20", "--lead", "2", "--server-timeout",
                           str(TIMEOUT), "--threads", "1", "--sim-log", str(log), *SIM], world=World())
    finally:
        instance.stop()
        thread.join(TIMEOUT)
    assert result == {"steps": 20, "sent": 20} and not thread.is_alive()
    # the first chunk, then two asked 2 steps before the switches at steps 8 and 16, whenever the server answers
    assert instance.answered == 3 and " of 2 chunks" in capsys.readouterr().out
    frames = json.loads(log.read_text())
    assert assert_no_unsafe_frame(frames) == set(range(7)) and [f["kind"] for f in frames[-7:]] == ["disable"] * 7


def test_deploy_runs_an_exported_policy_with_blending(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    from deploy import arm, export
    policy, info = reaching_policy()
    path = export.export_policy(policy, tmp_path / "yam.onnx", 1, info)
    result = arm.main(["--onnx", str(path), "--steps", "10", "--threads", "1", "--blend", "--candidates", "2",
                       "--dry-run", *SIM], world=World())
    assert result == {"steps": 10, "sent": 0}
    assert capsys.readouterr().out.count("would send joints [0.4, 0.8, 0.8, 0.1") == 10
    with pytest.raises(ValueError, match="give one of --ckpt"):
        arm.main(["--onnx", str(path), "--server", "tcp://127.0.0.1:1", *SIM], world=World())
