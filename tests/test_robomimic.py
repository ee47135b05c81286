"""envs/robomimic.py and envs/experts/robomimic.py: the tasks' Euclidean action manifolds, the hdf5 loader on robomimic's layout, the robosuite wrapper, the Transport and Tool Hang experts, training
and rollouts."""
import json
import types

import h5py
import numpy as np
import pytest
import torch

import envs
from envs import robomimic
from manifolds import Power

from conftest import TINY, run

F64 = torch.float64
OBJECT_DIM = {"lift": 10, "can": 14, "toolhang": 44, "transport": 41}


def options(task, **given):
    return envs.load(task).options(**given)


def chunk_manifold(task):
    return Power(envs.load(task).action_manifold, robomimic.Tp)


def test_action_manifolds_are_euclidean_so_exp_and_log_are_plus_and_minus():
    assert envs.load("toolhang").action_manifold.dim == 7 and envs.load("transport").action_manifold.dim == 14
    M = chunk_manifold("transport")
    gen = torch.Generator().manual_seed(0)
    a, b, v = (torch.randn(5, 16, 14, dtype=F64, generator=gen) for _ in range(3))
    torch.testing.assert_close(M.exp(a, v), a + v)
    torch.testing.assert_close(M.log(a, b), b - a)
    s = torch.rand(5, 1, 1, dtype=F64, generator=gen)
    point, speed = M.geodesic(a, b, s)
    torch.testing.assert_close(point, (1 - s) * a + s * b)
    torch.testing.assert_close(speed, b - a)
    torch.testing.assert_close(M.proj(v), v)
    torch.testing.assert_close(M.proj_tangent(a, v), v)


def synthetic_demos(task, lengths, seed=0, image=None):
    """Demonstrations of random numbers in the layout write_hdf5 takes; obs at step k of demo e hold 1000 e + k."""
    rng = np.random.default_rng(seed)
    dims = {"eef_pos": 3, "eef_quat": 4, "gripper_qpos": 2}
    demos = []
    for e, n in enumerate(lengths):
        obs = {k: rng.normal(size=(n, dims.get(k.partition("_")[2], OBJECT_DIM[task])))
               for k in robomimic.state_keys(task)}
        obs["object"][:, 0] = 1000 * e + np.arange(n)
        if image:
            obs[image] = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
        demos.append({"obs": obs, "next_obs": {k: np.roll(v, -1, 0) for k, v in obs.items()},
                      "actions": rng.uniform(-1, 1, (n, 7 * robomimic.ROBOSUITE[task]["arms"])),
                      "rewards": np.zeros(n), "dones": np.eye(n)[-1], "states": rng.normal(size=(n, 5))})
    return demos


def test_hdf5_round_trip_and_atomic_write(tmp_path, monkeypatch):
    path = tmp_path / "demos.hdf5"
    demos = synthetic_demos("transport", [5, 7], image="agentview_image")
    arguments = {"env_name": "TwoArmTransport", "type": 1, "env_kwargs": {"control_freq": 20}}
    robomimic.write_hdf5(path, demos, arguments, {"expert_episodes": 3})
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]
    keys = robomimic.state_keys("transport") + ["agentview_image"]
    loaded_args, episodes = robomimic.load_hdf5(path, keys)
    assert loaded_args == arguments and len(episodes) == 2
    for demo, episode in zip(demos, episodes):
        np.testing.assert_array_equal(episode["actions"], demo["actions"])
        np.testing.assert_array_equal(episode["dones"], demo["dones"])
        for k in keys:
            np.testing.assert_array_equal(episode["obs"][k], demo["obs"][k])
    assert episodes[0]["obs"]["agentview_image"].dtype == np.uint8
    with h5py.File(path) as h5:
        assert h5["data"].attrs["total"] == 12 and h5["data/demo_1"].attrs["num_samples"] == 7
        assert h5["data"].attrs["expert_episodes"] == 3 and "next_obs/object" in h5["data/demo_0"]
    # a crash while writing leaves the old file whole and no temporary file behind
    monkeypatch.setattr(h5py, "File", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        robomimic.write_hdf5(path, demos[:1], arguments)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"] and len(robomimic.load_hdf5(path, keys)[1]) == 2


def test_loader_reads_robomimics_own_layout_and_names_what_is_wrong(tmp_path):
    path = tmp_path / "robomimic.hdf5"
    with h5py.File(path, "w") as h5:  # as robomimic writes it: demo_10 after demo_2, a mask of byte strings
        data = h5.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "ToolHang", "type": 1, "env_kwargs": {}})
        for i, n in ((2, 3), (10, 4)):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.create_dataset("obs/robot0_eef_pos", data=np.full((n, 3), i, np.float32))
            g.create_dataset("actions", data=np.full((n, 7), i / 10))
            g.create_dataset("dones", data=np.zeros(n))
        h5.create_dataset("mask/valid", data=np.array([b"demo_10"]))
    arguments, episodes = robomimic.load_hdf5(path, ["robot0_eef_pos"])
    assert arguments["env_name"] == "ToolHang" and [len(e["actions"]) for e in episodes] == [3, 4]
    assert episodes[1]["obs"]["robot0_eef_pos"][0, 0] == 10
    assert [len(e["actions"]) for e in robomimic.load_hdf5(path, ["robot0_eef_pos"], "valid")[1]] == [4]
    with pytest.raises(ValueError, match=r"data/demo_2/obs has no object \(it has robot0_eef_pos\)"):
        robomimic.load_hdf5(path, ["robot0_eef_pos", "object"])
    with pytest.raises(ValueError, match="has no mask/train"):
        robomimic.load_hdf5(path, ["robot0_eef_pos"], "train")
    with h5py.File(tmp_path / "empty.hdf5", "w") as h5:
        h5.create_group("other")
    with pytest.raises(ValueError, match="empty.hdf5 has no 'data' group"):
        robomimic.load_hdf5(tmp_path / "empty.hdf5", [])
    with pytest.raises(FileNotFoundError, match="python -m envs.experts.robomimic"):
        robomimic.load_hdf5(tmp_path / "missing.hdf5", [])


def write_for_robomimic(path, lengths):
    """Synthetic Transport demos written as the expert writes them: env_args(), a model_file per demo."""
    demos = synthetic_demos("transport", lengths)
    for e, demo in enumerate(demos):
        demo["attrs"] = {"seed": e, "model_file": f"<mujoco model='demo {e}'/>"}
    robomimic.write_hdf5(path, demos, robomimic.env_args("transport"))
    return demos


def test_written_file_carries_robomimics_env_version_model_files_and_train_valid_masks(tmp_path):
    """What robomimic's playback_dataset.py and SequenceDataset(filter_by_attribute=...) read, checked with h5py:
    env_args["env_version"], data/demo_N.attrs["model_file"], mask/train and mask/valid (90/10, byte strings)."""
    import robosuite

    write_for_robomimic(tmp_path / "a.hdf5", [3] * 20)
    write_for_robomimic(tmp_path / "b.hdf5", [3] * 20)
    with h5py.File(tmp_path / "a.hdf5") as h5, h5py.File(tmp_path / "b.hdf5") as again:
        arguments = json.loads(h5["data"].attrs["env_args"])
        assert arguments["env_version"] == robosuite.__version__ and arguments["env_name"] == "TwoArmTransport"
        assert h5["data/demo_7"].attrs["model_file"] == "<mujoco model='demo 7'/>"
        train, valid = (h5[f"mask/{split}"][:] for split in ("train", "valid"))
        assert train.dtype.kind == "S" and valid.dtype.kind == "S" and len(train) == 18 and len(valid) == 2
        assert sorted(train.tolist() + valid.tolist()) == sorted(f"demo_{i}".encode() for i in range(20))
        np.testing.assert_array_equal(again["mask/valid"][:], valid)  # the same split every time
    train_episodes = robomimic.load_hdf5(tmp_path / "a.hdf5", ["object"], "train")[1]
    assert sorted(e["obs"]["object"][0, 0] // 1000 for e in train_episodes) == sorted(
        int(n[5:]) for n in train.astype(str))
    write_for_robomimic(tmp_path / "few.hdf5", [3] * 5)  # int(0.1 * 5) = 0 validation demos, as robomimic splits
    with h5py.File(tmp_path / "few.hdf5") as h5:
        assert len(h5["mask/train"]) == 5 and len(h5["mask/valid"]) == 0


def test_a_recording_the_size_of_the_experts_is_written_and_read_back(tmp_path):
    """100 demos, each with a scene XML the size of Tool Hang's (~200 kB): h5py reads back from the file it writes
    once its metadata outgrows its cache, which the write-only temporary file refused (io.UnsupportedOperation:
    read) for every default recording."""
    demos = synthetic_demos("lift", [5] * 100)
    for e, demo in enumerate(demos):
        demo["attrs"] = {"model_file": f"<mujoco model='{e}'>" + " " * 200_000 + "</mujoco>"}
    robomimic.write_hdf5(tmp_path / "big.hdf5", demos, {"env_name": "Lift"})
    _, episodes = robomimic.load_hdf5(tmp_path / "big.hdf5", robomimic.state_keys("lift"))
    assert [e["obs"]["object"][0, 0] for e in episodes] == [1000.0 * e for e in range(100)]
    with h5py.File(tmp_path / "big.hdf5") as h5:
        assert h5["data/demo_99"].attrs["model_file"].startswith("<mujoco model='99'>")


def test_robomimics_sequence_dataset_reads_the_train_mask_and_finds_the_env_version(tmp_path):
    """robomimic's own reader (pip install --no-deps robomimic: its SequenceDataset and env version check import
    without the deps it lists) on a file write_hdf5 wrote."""
    pytest.importorskip("robomimic", reason="robomimic is not installed (pip install --no-deps robomimic)")
    import robomimic.utils.env_utils as EnvUtils
    import robosuite
    import robomimic.utils.log_utils as LogUtils
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    demos = write_for_robomimic(tmp_path / "demos.hdf5", [4, 5, 6, 7, 8, 9, 10, 11, 12, 13])
    keys = ["robot0_eef_pos", "object"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys, "rgb": []}})
    dataset = SequenceDataset(str(tmp_path / "demos.hdf5"), keys, ("actions", "rewards", "dones"), frame_stack=1,
                              seq_length=robomimic.Tp, filter_by_attribute="train")
    with h5py.File(tmp_path / "demos.hdf5") as h5:
        (valid,) = h5["mask/valid"][:].astype(str)
    held_out = int(valid[5:])
    assert dataset.n_demos == 9 and valid not in dataset.demos and len(dataset) == sum(range(4, 14)) - (4 + held_out)
    first = dataset.demos[0]
    item = dataset[0]
    np.testing.assert_allclose(item["actions"][:len(demos[int(first[5:])]["actions"])],
                               demos[int(first[5:])]["actions"], rtol=1e-6)
    assert item["obs"]["object"].shape == (robomimic.Tp, OBJECT_DIM["transport"])

    with h5py.File(tmp_path / "demos.hdf5") as h5:
        env_meta = json.loads(h5["data"].attrs["env_args"])
    warnings = len(LogUtils.WARNINGS_BUFFER)
    installed = types.SimpleNamespace(version=robosuite.__version__)  # all check_env_version asks of an env
    EnvUtils.check_env_version(installed, env_meta)
    assert len(LogUtils.WARNINGS_BUFFER) == warnings  # neither "No environment version found" nor a mismatch
    assert EnvUtils.is_robosuite_env(env_meta)


def test_robomimics_file_utils_read_the_env_and_shape_metadata(tmp_path):
    """robomimic.utils.file_utils imports robomimic's algorithms, which need torchvision besides robomimic."""
    FileUtils = pytest.importorskip("robomimic.utils.file_utils", reason="robomimic's file_utils needs robomimic and "
                                    "torchvision")
    import robomimic.utils.obs_utils as ObsUtils

    write_for_robomimic(tmp_path / "demos.hdf5", [4, 5])
    env_meta = FileUtils.get_env_metadata_from_dataset(str(tmp_path / "demos.hdf5"))
    assert env_meta == json.loads(json.dumps(robomimic.env_args("transport")))
    keys = ["robot0_eef_pos", "object"]
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys, "rgb": []}})
    shapes = FileUtils.get_shape_metadata_from_dataset(str(tmp_path / "demos.hdf5"), keys)
    assert shapes["ac_dim"] == 14 and list(shapes["all_shapes"]["object"]) == [OBJECT_DIM["transport"]]


def test_training_data_windows_stay_inside_each_demo(tmp_path):
    path = tmp_path / "demos.hdf5"
    demos = synthetic_demos("transport", [3, 4])
    robomimic.write_hdf5(path, demos, {})
    obs, chunks = robomimic.training_data("transport", options("transport", data=str(path)))
    d = 2 * 9 + OBJECT_DIM["transport"]
    assert obs.shape == (7, 2, d) and chunks.shape == (7, 16, 14)
    first_object = 2 * 9  # the object keys follow the two arms' 9 numbers each
    np.testing.assert_array_equal(obs[:, :, first_object], [[0, 0], [0, 1], [1, 2], [1000, 1000], [1000, 1001],
                                                            [1001, 1002], [1002, 1003]])
    np.testing.assert_array_equal(chunks[3, :4], demos[1]["actions"])  # a new demo starts a new chunk
    np.testing.assert_array_equal(chunks[3, 4:], np.repeat(demos[1]["actions"][-1:], 12, 0))  # then holds its last
    np.testing.assert_array_equal(obs[4, 1, :3], demos[1]["obs"]["robot0_eef_pos"][1])
    # with cameras: the state stack and one uint8 frame stack per camera, windowed alike
    cams = robomimic.camera_keys("transport")
    with_images = synthetic_demos("transport", [3, 4], image=cams[0])
    for demo in with_images:
        demo["obs"].update({k: demo["obs"][cams[0]][..., ::-1].copy() for k in cams[1:]})
    robomimic.write_hdf5(tmp_path / "images.hdf5", with_images, {})
    views, _ = robomimic.training_data("transport", options("transport", data=str(tmp_path / "images.hdf5"),
                                                            obs="image"))
    assert set(views) == {"state", *cams} and views["state"].shape == (7, 2, d)
    assert views[cams[2]].shape == (7, 2, 8, 8, 3) and views[cams[2]].dtype == np.uint8
    np.testing.assert_array_equal(views[cams[0]][4, 0], with_images[1]["obs"][cams[0]][0])
    with pytest.raises(ValueError, match="actions have 14 dimensions, toolhang has 7"):
        envs.load("toolhang").training_data(options("toolhang", data=str(path)))
    with pytest.raises(ValueError, match="--obs must be one of state, image on transport, got 'rgb'"):
        options("transport", data=str(path), obs="rgb")


@pytest.fixture(scope="module")
def transport_env():
    return robomimic.RobomimicEnv("transport")


def test_env_reset_is_seeded_and_actions_are_world_frame_deltas(transport_env):
    env = transport_env
    first, again, other = (env.state_vector(env.reset(seed=s)) for s in (3, 3, 4))
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other) and first.shape == (2 * 9 + OBJECT_DIM["transport"],)
    start = env.reset(seed=3)
    push = np.zeros(14)
    push[7] = 0.5  # robot1 (its base turned by -90 degrees about z) asked for +x in the world, 2.5 cm a step
    for _ in range(10):
        obs, reward, success, info = env.step(push)
    moved0 = obs["robot0_eef_pos"] - start["robot0_eef_pos"]
    moved1 = obs["robot1_eef_pos"] - start["robot1_eef_pos"]
    # along world +x (in robot1's base frame +x is world -y): the OSC lags the goal, so 5 cm rather than 25
    assert moved1[0] > 0.04 and np.abs(moved1[1:]).max() < 0.2 * moved1[0] and np.abs(moved0).max() < 0.01
    assert reward == 0.0 and not success and info["state"].ndim == 1
    with pytest.raises(ValueError, match=r"transport takes actions of shape \(14,\)"):
        env.step(np.zeros(7))


def test_tool_hang_resets_and_steps():
    env = robomimic.RobomimicEnv("toolhang")
    obs = env.reset(seed=0)
    assert env.state_vector(obs).shape == (9 + OBJECT_DIM["toolhang"],)
    obs, _, success, _ = env.step(np.r_[np.zeros(6), 1.0])
    assert not success and env.steps == 1
    with pytest.raises(ValueError, match="unknown robomimic task 'square'"):
        robomimic.make_env("square")


def test_tool_hangs_first_observation_has_its_object_to_hand_entries():
    """robosuite computes Tool Hang's object-to-hand sensors before the object poses they read, from a cache that
    reset empties: a bare reset gives 21 of them as zeros. Ours observes once more, the state unchanged, so the
    first observation is the one the sensors give the state (as every later observation is)."""
    env = robomimic.RobomimicEnv("toolhang")
    bare = env.env.reset()["object-state"]
    obs = env.reset(seed=0)
    again = env.env._get_observations(force_update=True)["object-state"]
    np.testing.assert_array_equal(obs["object"], again)
    assert (bare == 0).sum() >= 20 and (obs["object"] == 0).sum() <= (bare == 0).sum() - 20


@pytest.mark.parametrize("task", ["lift", "can"])
def test_lift_and_can_experts_succeed_and_their_actions_replay_exactly(task):
    """The experts read the hand's pose without running the simulator, so the recorded actions, executed from
    the same reset, give back the recorded states bit for bit (a forced controller update, which runs
    sim.forward() between steps, made them part at step 1)."""
    from envs.experts.robomimic import expert_episode

    env = robomimic.RobomimicEnv(task)
    demo, success = expert_episode(task, 0, env=env)  # 50 (lift) and 150 (can) steps, 1 to 3 s
    n = len(demo["actions"])
    assert success and n < robomimic.ROBOSUITE[task]["horizon"] and demo["dones"][-1] == 1
    assert demo["obs"]["object"].shape == (n, OBJECT_DIM[task])
    env.reset(seed=0)
    reached = {name: False for name in robomimic.STAGES[task]}
    for k, action in enumerate(demo["actions"]):
        np.testing.assert_array_equal(env.sim_state(), demo["states"][k], err_msg=f"step {k}")
        env.step(action)
        reached = {name: was or bool(test(env.env)) for (name, was), test in
                   zip(reached.items(), robomimic.STAGES[task].values())}
    assert all(reached.values()), reached


def test_transport_expert_succeeds_on_seed_0_and_its_states_restore_the_scene(transport_env, tmp_path):
    from envs.experts.robomimic import expert_episode

    demo, success = expert_episode("transport", 0, env=transport_env)
    n = len(demo["actions"])
    assert success and n < 700 and demo["dones"][-1] == 1 and demo["dones"][:-11].sum() == 0
    assert np.abs(demo["actions"]).max() <= 1 and demo["actions"].shape == (n, 14)
    assert all(reached(transport_env.env) for reached in robomimic.STAGES["transport"].values())  # both stages
    robomimic.write_hdf5(tmp_path / "expert.hdf5", [demo], robomimic.env_args("transport"))
    arguments, (episode,) = robomimic.load_hdf5(tmp_path / "expert.hdf5", robomimic.state_keys("transport"))
    assert arguments["env_name"] == "TwoArmTransport"
    assert arguments["env_kwargs"]["controller_configs"]["body_parts"]["right"]["input_ref_frame"] == "world"
    # robomimic's playback (EnvRobosuite.reset_to on robosuite >= 1.4) loads the episode's model_file, then a
    # recorded MuJoCo state: the state of step k puts the payload where the observation of step k saw it
    with h5py.File(tmp_path / "expert.hdf5") as h5:
        model_file = h5["data/demo_0"].attrs["model_file"]
        assert arguments["env_version"] == json.loads(h5["data"].attrs["env_args"])["env_version"]
    assert model_file.startswith("<mujoco") and model_file == demo["attrs"]["model_file"]
    suite = transport_env.env
    suite.reset()
    suite.reset_from_xml_string(suite.edit_model_xml(model_file))
    suite.sim.reset()
    for k in (0, n // 2, n - 1):
        suite.sim.set_state_from_flattened(demo["states"][k])
        suite.sim.forward()
        np.testing.assert_allclose(suite.transport.payload_pos, episode["obs"]["object"][k, :3], atol=1e-4)
        # robosuite (lite physics) observes after a substep's integration, before its kinematics: up to one
        # 2 ms substep behind the state, under 2 mm for the hand
        np.testing.assert_allclose(suite._get_observations(force_update=True)["robot1_eef_pos"],
                                   episode["obs"]["robot1_eef_pos"][k], atol=2e-3)


def test_tool_hang_expert_hangs_the_tool_on_seed_0():
    from envs.experts.robomimic import expert_episode

    env = robomimic.RobomimicEnv("toolhang")
    demo, success = expert_episode("toolhang", 0, env=env)  # about 450 steps, 10 to 20 s
    n = len(demo["actions"])
    assert success and n < 700 and demo["dones"][-1] == 1 and demo["dones"][:-11].sum() == 0
    assert np.abs(demo["actions"]).max() <= 1 and demo["actions"].shape == (n, 7)
    frame_in_stand = robomimic.STAGES["toolhang"]["frame in stand"]
    assert frame_in_stand(env.env)  # the evaluation's stage: reached at the end, not at the start
    env.reset(seed=0)
    assert not frame_in_stand(env.env)


def test_arm_takes_a_full_rotation_target_and_keeps_its_yaw_targets():
    from envs.experts.robomimic_scripts import Arm, yaw_rotation

    env = robomimic.RobomimicEnv("toolhang")
    env.reset(seed=0)
    arm = Arm(env, 0)
    target = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # pointing along +x
    np.testing.assert_allclose(arm.rotation(target), target)
    np.testing.assert_allclose(arm.rotation(0.3), yaw_rotation(0.3) @ arm.down)
    position, rotation = arm.pose()
    action = arm.action(position, rotation, 1.0)
    np.testing.assert_allclose(action[:6], 0.0, atol=1e-9)  # already there: no motion, only the gripper
    assert action[6] == 1.0


def test_evaluate_scores_each_episode_by_what_its_actions_did_and_runs_them_in_lock_step():
    """Three Lift episodes from the evaluation's seeds, each driven by a known plan: the expert's recorded actions
    replayed (it lifts the cube: success, ended at its first successful step), the same with the gripper held open
    (nothing grasped), and the expert's actions up to its grasp, then held there with the gripper closed, then opened
    (grasped for a while, never lifted: a stage counts if reached at any step). The policy finds each row's
    episode by its observation, which must be the one the plan's own run saw at that step, and answers with the
    plan's next actions; batch 2: the third episode runs alone."""
    from envs.experts.robomimic import expert_episode

    env = robomimic.RobomimicEnv("lift")
    seeds = [robomimic.EVAL_SEED + i for i in range(3)]
    demos = [expert_episode("lift", seed, env=env)[0] for seed in seeds]  # about 50 steps each, a second
    succeeded = int(np.argmax(demos[0]["dones"])) + 1  # the step of the expert's first success, counted from 1
    horizon = robomimic.Ta * (succeeded // robomimic.Ta + 2)  # a chunk or two past it

    def padded(actions, last):
        return np.concatenate([actions[:horizon], np.tile(last, (max(0, horizon - len(actions)), 1))])
    opened = demos[1]["actions"].copy()
    opened[:, 6] = -1
    grasped = int(np.argmax(demos[2]["actions"][:, 6] > 0)) + 10  # the script closes the gripper for 10 steps
    hold = np.tile(np.r_[np.zeros(6), 1.0], (robomimic.Ta, 1))  # still, closed, then still and open to the end
    plans = [demos[0]["actions"], padded(opened, np.r_[np.zeros(6), -1.0]),
             padded(np.concatenate([demos[2]["actions"][:grasped], hold]), np.r_[np.zeros(6), -1.0])]
    assert grasped + len(hold) + robomimic.Ta <= horizon  # a chunk's steps with the cube let go

    def observed(seed, actions):  # the state observation before each action of a plan, from the seed's reset
        obs, states = env.reset(seed=seed), []
        for action in actions:
            states.append(env.state_vector(obs))
            obs = env.step(action)[0]
        return np.array(states)
    seen = [observed(seed, plan) for seed, plan in zip(seeds, plans)]
    recorded = np.concatenate([demos[0]["obs"][k] for k in robomimic.state_keys("lift")], 1)
    np.testing.assert_array_equal(seen[0], recorded)  # the expert's replay observes what the expert recorded
    asked, calls = [0, 0, 0], []

    def replay(obs):
        chunk, rows = np.zeros((len(obs), robomimic.Tp, 7)), []
        for row, stack in enumerate(obs):
            k = [robomimic.Ta * n for n in asked]  # each episode's next step, if it is still running
            (e,) = [e for e in range(3) if k[e] < len(seen[e]) and np.array_equal(stack[-1], seen[e][k[e]])]
            np.testing.assert_array_equal(stack[0], seen[e][max(k[e] - 1, 0)])  # the step before, or the first again
            part = plans[e][k[e]:k[e] + robomimic.Tp]
            chunk[row] = np.concatenate([part, np.repeat(part[-1:], robomimic.Tp - len(part), 0)])
            rows.append((e, k[e]))
            asked[e] += 1
        calls.append(rows)
        return chunk

    scores = robomimic.evaluate("lift", replay, options("lift", episodes=3, horizon=horizon), batch=2)
    steps = [succeeded, horizon, horizon]
    assert scores == {"success": pytest.approx(100 / 3), "per_episode": [1, 0, 0], "steps": steps,
                      "stages": {"cube grasped": pytest.approx(200 / 3)}}
    # lock step: every live episode of a batch is asked at each chunk, an ended one no more
    assert calls == [[(e, k) for e in batch if k < steps[e]] for batch in ([0, 1], [2])
                     for k in range(0, horizon, robomimic.Ta)]


def our_row(out, name):
    """Our numbers in a printed table's row (the paper's, in brackets, left out)."""
    (line,) = [line for line in out.splitlines() if line.startswith(f"{name} ")]
    return [float(cell.split()[0]) for cell in line.split("|")[1:]]


def stage_row(out, stage):
    """The numbers after `stage:` in the printed stages below a table."""
    (line,) = [line for line in out.splitlines() if f" {stage}:" in line]
    return [float(v) for v in line.split(f"{stage}:")[1].split()]


def rewrite_scores(folder, scores):
    """Replace a finished run's eval.json results by others: scores = [(per-episode successes, {stage: share})
    per NFE], the success rate theirs."""
    record = json.loads((folder / "eval.json").read_text())
    for result, (per_episode, stages) in zip(record["results"], scores, strict=True):
        result.update(success=100 * float(np.mean(per_episode)), per_episode=per_episode, stages=stages)
    record["episodes"] = len(per_episode)
    (folder / "eval.json").write_text(json.dumps(record))


def test_table_script_trains_and_evaluates_on_transport(tmp_path, capsys):
    """python -m benchmarks.robomimic_table runs train.py then eval.py (the commands users type) at a tiny budget;
    its table holds the run's scores: at this budget they are all 0, so the run's eval.json is then rewritten with
    other scores and the table asked again (the finished run is kept): it must show those."""
    from benchmarks import robomimic_table

    data = tmp_path / "demos.hdf5"
    robomimic.write_hdf5(data, synthetic_demos("transport", [20, 20]), robomimic.env_args("transport"),
                         {"expert_episodes": 4, "expert_successes": 3})
    command = ["--task", "transport", "--out", str(tmp_path / "table"), "--methods", "rmfp-v", "--data", str(data),
               "--epochs", "1", "--episodes", "1", "--horizon", "8", "--results", str(tmp_path / "results"), "--",
               *TINY]
    out = run("-m", "benchmarks.robomimic_table", *command).stdout

    def result_rows():  # the result file's (method, NFE, success, stages), what RESULTS.md is rendered from
        rows = json.loads((tmp_path / "results" / "table5_transport.json").read_text())["rows"]
        return [(r["method"], r["nfe"], r["success"], r["trash_in_trash_bin"], r["hammer_in_target_bin"])
                for r in rows]
    assert "Table V" in out and "(90.0)" in out and "(92.0)" in out  # the paper's RMF-v row beside ours
    folder = tmp_path / "table" / "rmfp-v-seed0"
    scores = json.loads((folder / "eval.json").read_text())
    assert scores["step"] == 1 and scores["config"]["task"] == "transport"  # 40 windows: one batch, one step
    results = scores["results"]
    assert [r["nfe"] for r in results] == [1, 2, 5, 10] and all(r["steps"] == [8] for r in results)
    assert all(r["success"] == 100 * np.mean(r["per_episode"]) and len(r["per_episode"]) == 1 for r in results)
    stages = ("trash in trash bin", "hammer in target bin")
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    assert table["table"] == {"rmfp-v": [r["success"] for r in results]} and table["steps"] == {"rmfp-v": 1}
    assert table["stages"] == {"rmfp-v": {s: [r["stages"][s] for r in results] for s in stages}}
    assert our_row(out, "RMF-v") == table["table"]["rmfp-v"]
    assert [stage_row(out, s) for s in stages] == [table["stages"]["rmfp-v"][s] for s in stages]
    assert table["expert"] == 75.0 and our_row(out, "Expert") == [75.0] * 4  # 3 of the recording's 4 episodes
    assert result_rows() == [("RMF-v", r["nfe"], r["success"], *(r["stages"][s] for s in stages)) for r in results]
    written = (folder / "ckpt" / "model.safetensors").stat().st_mtime_ns

    rewrite_scores(folder, [([1], {stages[0]: 100.0, stages[1]: 100.0}), ([0], {stages[0]: 100.0, stages[1]: 0.0}),
                            ([1], {stages[0]: 0.0, stages[1]: 100.0}), ([1], {stages[0]: 0.0, stages[1]: 0.0})])
    robomimic_table.main(command)  # in this process: the run is kept, neither trained nor evaluated again
    out = capsys.readouterr().out
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    assert table["table"]["rmfp-v"] == our_row(out, "RMF-v") == [100.0, 0.0, 100.0, 100.0]
    assert table["stages"]["rmfp-v"] == {stages[0]: [100.0, 100.0, 0.0, 0.0], stages[1]: [100.0, 0.0, 100.0, 0.0]}
    assert [stage_row(out, s) for s in stages] == [[100.0, 100.0, 0.0, 0.0], [100.0, 0.0, 100.0, 0.0]]
    assert result_rows() == [("RMF-v", 1, 100.0, 100.0, 100.0), ("RMF-v", 2, 0.0, 100.0, 0.0),
                             ("RMF-v", 5, 100.0, 0.0, 100.0), ("RMF-v", 10, 100.0, 0.0, 0.0)]
    assert (folder / "ckpt" / "model.safetensors").stat().st_mtime_ns == written

    # --recipe fast at NFE 1 and 10: RMF-v trained under it in a run of its own, into a result file of its own
    paper_table = (tmp_path / "results" / "table5_transport.json").read_text()
    robomimic_table.main([*command[:-len(TINY) - 1], "--recipe", "fast", "--nfe", "1", "10", "--", *TINY])
    fast = json.loads((tmp_path / "table" / "rmfp-v-fast-seed0" / "eval.json").read_text())
    assert fast["config"]["recipe"] == "fast" and [r["nfe"] for r in fast["results"]] == [1, 10]
    recorded = json.loads((tmp_path / "results" / "table5_transport_fast.json").read_text())
    assert [(r["method"], r["nfe"], r["success"]) for r in recorded["rows"]] == [
        ("RMF-v", r["nfe"], r["success"]) for r in fast["results"]]
    assert [(r["nfe"], r["success"]) for r in recorded["paper"]] == [(1, 90.0), (10, 92.0)]
    assert any(note.startswith("--recipe fast: RMF-v fast at 1 epochs") for note in recorded["notes"])
    assert (tmp_path / "results" / "table5_transport.json").read_text() == paper_table
    assert json.loads((tmp_path / "table" / "table_fast.json").read_text())["nfe"] == [1, 10]


def test_train_on_transport_cameras(tmp_path):
    """--obs image: the state and the four cameras of every window go through train.py to a checkpoint
    whose network has one ResNet-18 per camera, and the rebuilt policy maps such a stack to a chunk."""
    from policy import load_checkpoint, policy_from_checkpoint

    cams = robomimic.camera_keys("transport")
    demos = synthetic_demos("transport", [6, 6], image=cams[0])
    for demo in demos:
        demo["obs"].update({k: demo["obs"][cams[0]] for k in cams[1:]})
    robomimic.write_hdf5(tmp_path / "images.hdf5", demos, robomimic.env_args("transport", cameras=True))
    run("train.py", "--task", "transport", "--obs", "image", "--method", "rfmp", "--data",
        str(tmp_path / "images.hdf5"), "--max-steps", "1", "--batch-size", "4", *TINY, "--out", str(tmp_path / "run"))
    checkpoint = load_checkpoint(tmp_path / "run")
    assert checkpoint["net"]["cameras"] == {k: [8, 8] for k in cams} and checkpoint["net"]["obs_dim"] == 59
    views, _ = robomimic.training_data("transport", options("transport", data=str(tmp_path / "images.hdf5"),
                                                            obs="image"))
    chunk = policy_from_checkpoint(checkpoint)({k: v[:3] for k, v in views.items()}, 2)
    assert chunk.shape == (3, 16, 14) and np.isfinite(chunk).all()


def test_budget_script_trains_each_budget_and_draws_the_curves(tmp_path, capsys):
    """python -m benchmarks.robomimic_budget: one run per (method, epochs), each evaluated at its NFEs, the table,
    budget.json and the PNG; each point is its run's scores (all 0 at this budget, so the runs' eval.json are then
    rewritten with others and the curves asked again: the points must follow them, each to its own budget)."""
    from benchmarks import robomimic_budget

    data = tmp_path / "demos.hdf5"
    robomimic.write_hdf5(data, synthetic_demos("toolhang", [20, 20]), robomimic.env_args("toolhang"))
    command = ["--task", "toolhang", "--data", str(data), "--methods", "rfmp", "--epochs", "1", "2", "--nfe", "1",
               "--episodes", "1", "--horizon", "8", "--out", str(tmp_path / "budget"), "--results",
               str(tmp_path / "results"), "--", *TINY]

    def result_rows():  # the result file's (epochs, steps, success, stage), what RESULTS.md is rendered from
        rows = json.loads((tmp_path / "results" / "toolhang_budget.json").read_text())["rows"]
        assert [r["nfe"] for r in rows] == [1, 1]
        return [(r["epochs"], r["steps"], r["success"], r["frame_in_stand"]) for r in rows]
    out = run("-m", "benchmarks.robomimic_budget", *command).stdout
    record = json.loads((tmp_path / "budget" / "budget.json").read_text())
    points = record["points"]["rfmp"]
    folders = [tmp_path / "budget" / f"rfmp-e{e}-seed0" for e in (1, 2)]
    runs = [json.loads((folder / "eval.json").read_text()) for folder in folders]
    assert [p["epochs"] for p in points] == [1, 2]
    assert [p["steps"] for p in points] == [r["step"] for r in runs] == [1, 2]
    for point, scores in zip(points, runs):  # 40 windows: a batch, one step an epoch
        (result,) = scores["results"]
        assert result["nfe"] == 1 and result["steps"] == [8]
        assert result["success"] == 100 * np.mean(result["per_episode"])
        assert point["success"] == {"1": result["success"]} and point["stages"] == {"1": result["stages"]}
        assert set(result["stages"]) == {"frame in stand"}
    assert record["paper"]["rfmp"] == [60.0, 60.0, 60.0, 64.0] and "RFM       1 epochs      1 steps" in out
    assert result_rows() == [(e, r["step"], r["results"][0]["success"], r["results"][0]["stages"]["frame in stand"])
                             for e, r in zip((1, 2), runs)]
    assert (tmp_path / "budget" / "budget.png").stat().st_size > 10_000

    rewrite_scores(folders[0], [([1, 0], {"frame in stand": 100.0})])  # as if of two episodes each
    rewrite_scores(folders[1], [([0, 0], {"frame in stand": 50.0})])
    robomimic_budget.main(command)  # in this process: both runs are kept
    out = capsys.readouterr().out
    points = json.loads((tmp_path / "budget" / "budget.json").read_text())["points"]["rfmp"]
    assert [p["success"] for p in points] == [{"1": 50.0}, {"1": 0.0}]
    assert [p["stages"] for p in points] == [{"1": {"frame in stand": 100.0}}, {"1": {"frame in stand": 50.0}}]
    assert "1 steps | NFE 1:  50.0 (60), frame in stand 100 |" in out
    assert "2 steps | NFE 1:   0.0 (60), frame in stand 50 |" in out
    assert result_rows() == [(1, 1, 50.0, 100.0), (2, 2, 0.0, 50.0)]


def test_demos_script_trains_each_file_at_the_same_steps_and_shares_the_default_recordings_run(tmp_path):
    """python -m benchmarks.robomimic_demos: each file gets the whole epochs nearest the step budget (40 and 80
    windows at batch 8: 5 and 10 steps an epoch, so 10 steps are 2 and 1 epochs), one run each, its scores in the
    result file's rows; the default recording's run is the budget curve's folder, the others under --out."""
    from benchmarks import robomimic_demos

    assert robomimic_demos.epochs_for(5000, 45_000) == 7 and robomimic_demos.epochs_for(10, 640) == 1
    with pytest.raises(ValueError, match="no batch"):
        robomimic_demos.epochs_for(10, 63)
    small, large = tmp_path / "small.hdf5", tmp_path / "large.hdf5"
    robomimic.write_hdf5(small, synthetic_demos("toolhang", [20, 20]), robomimic.env_args("toolhang"))
    robomimic.write_hdf5(large, synthetic_demos("toolhang", [20, 20, 20, 20], seed=1), robomimic.env_args("toolhang"))
    command = ["--task", "toolhang", "--data", str(small), str(large), "--steps", "10", "--method", "rfmp", "--nfe",
               "1", "--episodes", "1", "--horizon", "8", "--out", str(tmp_path / "demos"), "--budget-out",
               str(tmp_path / "budget"), "--results", str(tmp_path / "results"), "--", *TINY, "--batch-size", "8"]
    out = run("-m", "benchmarks.robomimic_demos", *command).stdout
    folders = [tmp_path / "demos" / "small" / "rfmp-e2-seed0", tmp_path / "demos" / "large" / "rfmp-e1-seed0"]
    runs = [json.loads((folder / "eval.json").read_text()) for folder in folders]
    assert [r["step"] for r in runs] == [10, 10] and [r["config"]["epochs"] for r in runs] == [2, 1]
    rows = json.loads((tmp_path / "results" / "toolhang_demos.json").read_text())["rows"]
    assert [(r["method"], r["demonstrations"], r["windows"], r["epochs"], r["steps"]) for r in rows] == [
        ("RFM, 2 demonstrations", 2, 40, 2, 10), ("RFM, 4 demonstrations", 4, 80, 1, 10)]
    assert [(r["success"], r["frame_in_stand"]) for r in rows] == [
        (r["results"][0]["success"], r["results"][0]["stages"]["frame in stand"]) for r in runs]
    assert "RFM, 4 demonstrations" in out and "80 windows   1 epochs     10 steps" in out

    args = robomimic_demos.Args(task="toolhang", method="rmfp-v", budget_out=str(tmp_path / "budget"))
    default = robomimic_demos.ROOT / robomimic.default_data("toolhang")
    assert robomimic_demos.run_folder(args, default, 7) == tmp_path / "budget" / "rmfp-v-e7-seed0"
    assert robomimic_demos.run_folder(args, small, 7) == (robomimic_demos.ROOT / "runs" / "toolhang_demos" / "small"
                                                          / "rmfp-v-e7-seed0")


def test_budget_script_trains_a_largest_only_method_at_the_largest_budget_alone():
    from benchmarks import robomimic_budget

    args = robomimic_budget.Args(methods=("rmfp-v", "rfmp"), largest=("rmfp-x1", "rfmp"), epochs=(26, 2, 7))
    assert robomimic_budget.every_method(args) == ["rmfp-v", "rfmp", "rmfp-x1"]
    assert [robomimic_budget.budgets(args, m) for m in robomimic_budget.every_method(args)] == [[2, 7, 26]] * 2 + [[26]]
