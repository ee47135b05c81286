"""envs/kitchen.py, envs/kitchen_control.py and envs/experts/kitchen.py: the site Jacobian against finite differences,
IK tracking of a reachable pose, joint limits under arbitrary commands, quaternion pinning, the D4RL, minari and
Diffusion Policy loaders on files written here, the expert and its generator's file, the evaluation loop, train/eval
and Table III."""
import json
import os
import pathlib

import h5py
import numpy as np
import pytest

import envs
import policy
from envs import kitchen, kitchen_data
from envs.kitchen_control import REST, quat_conjugate, quat_multiply, rotvec
from envs.experts.kitchen import about_axis, expert_episode, generate
from conftest import TINY, run





@pytest.fixture(scope="module")
def env():
    return kitchen.KitchenPoseEnv()


def angle_between(a, b):
    return np.linalg.norm(rotvec(quat_multiply(a, quat_conjugate(b))))


def test_rotation_helpers_against_closed_forms():
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    np.testing.assert_allclose(rotvec(about_axis(axis, 0.7)), 0.7 * axis, atol=1e-12)
    np.testing.assert_allclose(rotvec(-about_axis(axis, 0.7)), 0.7 * axis, atol=1e-12)  # -q is the same rotation
    np.testing.assert_allclose(rotvec(about_axis(axis, 3.0)), 3.0 * axis, atol=1e-12)
    composed = quat_multiply(about_axis([0, 0, 1], 0.3), about_axis([0, 0, 1], 0.4))
    np.testing.assert_allclose(composed, about_axis([0, 0, 1], 0.7), atol=1e-12)


def test_forward_kinematics_is_the_simulators_site_and_the_jacobian_its_derivative(env):
    env.reset(seed=0)
    c = env.controller
    position, quat = c.forward(env.qpos)
    np.testing.assert_allclose(position, env.site("end_effector"), atol=1e-12)
    q = REST + np.array([0.1, 0.2, -0.1, 0.3, -0.2, 0.1, 0.2])
    J, h = c.jacobian(q), 1e-6
    p0, q0 = c.forward(q)
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        (pp, qp), (pm, qm) = c.forward(q + dq), c.forward(q - dq)
        np.testing.assert_allclose((pp - pm) / (2 * h), J[:3, j], atol=1e-6)
        # angular velocity: rotvec(q(q + h e_j) q(q - h e_j)^-1) / 2h, in the world frame
        np.testing.assert_allclose(rotvec(quat_multiply(qp, quat_conjugate(qm))) / (2 * h), J[3:, j], atol=1e-6)


def test_ik_tracks_a_reachable_pose_to_millimetres_and_degrees(env):
    """Without observation noise the hand settles on the pose; at the default noise (joints measured within
    +-0.01 rad) it jitters about it: within 15 mm and 3 degrees at every step, its mean within 3 mm."""
    quiet = kitchen.KitchenPoseEnv(robot_noise_ratio=0.0, object_noise_ratio=0.0)
    target_position, target_quat = env.controller.forward(REST + np.array([0.2, 0.3, -0.2, 0.3, 0.2, -0.2, 0.3]))
    action = kitchen_data.to_action(target_position, target_quat, [0.02, 0.01])
    for sim in (quiet, env):
        sim.reset(seed=1)
        assert np.linalg.norm(target_position - sim.ee_pose()[0]) > 0.2  # a real move, 27 cm
        for _ in range(30):
            sim.step(action)
    position, quat = quiet.ee_pose()
    assert np.linalg.norm(position - target_position) < 2e-3 and np.degrees(angle_between(quat, target_quat)) < 0.5
    np.testing.assert_allclose(quiet.qpos[7:9], [0.02, 0.01], atol=2e-3)
    poses = []
    for _ in range(30):
        env.step(action)
        poses.append(env.ee_pose())
    errors = [np.linalg.norm(p - target_position) for p, _ in poses]
    assert max(errors) < 0.015 and max(np.degrees(angle_between(q, target_quat)) for _, q in poses) < 3.0
    assert np.linalg.norm(np.mean([p for p, _ in poses], 0) - target_position) < 3e-3
    np.testing.assert_allclose(env.qpos[7:9], [0.02, 0.01], atol=2e-3)


def test_arbitrary_chunks_never_leave_the_joint_limits(env):
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    low, high = env.model.jnt_range[:7, 0], env.model.jnt_range[:7, 1]
    for _ in range(4):  # chunks of poses far outside the workspace, random orientations and fingers
        chunk = np.concatenate([rng.normal(0, 4, (kitchen.Ta, 3)), rng.normal(size=(kitchen.Ta, 4)),
                                rng.uniform(-3, 3, (kitchen.Ta, 2))], -1)
        for action in chunk:
            env.step(action)
            q = env.qpos
            assert np.all(q[:7] >= low - 1e-3) and np.all(q[:7] <= high + 1e-3)
            assert np.all(q[7:9] >= -1e-3) and np.all(q[7:9] <= 0.04 + 1e-3)


def test_quaternions_of_either_sign_pin_to_the_same_points_on_the_hemisphere_of_their_mean():
    rng = np.random.default_rng(0)
    base = about_axis([0, 0, 1], 1.0)
    axes = rng.normal(size=(50, 3))
    q = np.stack([quat_multiply(base, about_axis(a / np.linalg.norm(a), 0.3 * rng.uniform())) for a in axes])
    signs = rng.choice([-1.0, 1.0], (50, 1))
    pinned, mean = kitchen_data.pin_quaternions(q)
    pinned_flipped, mean_flipped = kitchen_data.pin_quaternions(signs * q)
    np.testing.assert_allclose(pinned, pinned_flipped, atol=1e-12)
    np.testing.assert_allclose(mean, mean_flipped, atol=1e-12)
    assert np.all(pinned @ mean > 0) and angle_between(mean, base) < 0.1
    np.testing.assert_allclose(np.abs(np.sum(pinned * q, -1)), 1.0, atol=1e-12)  # the same rotations
    np.testing.assert_allclose(kitchen_data.pin_quaternions(-q[:1])[0], kitchen_data.pin_quaternions(q[:1])[0])


def test_action_coordinates_round_trip():
    rng = np.random.default_rng(0)
    p, q, f = rng.normal(size=(5, 3)), rng.normal(size=(5, 4)), rng.uniform(0, 0.04, (5, 2))
    p2, q2, f2 = kitchen_data.from_action(kitchen_data.to_action(p, q, f))
    np.testing.assert_allclose(p2, p), np.testing.assert_allclose(f2, f)
    np.testing.assert_allclose(q2, q / np.linalg.norm(q, axis=1, keepdims=True))
    np.testing.assert_allclose(kitchen_data.to_action(kitchen_data.WORKSPACE_CENTRE, [1, 0, 0, 0], [0.0, 0.04]),
                               [0, 0, 0, 1, 0, 0, 0, -1, 1])


def joint_rollout(env, seed, steps):
    """Observations (steps + 1, 59) and joint-velocity actions (steps, 9) of random motions of the robot."""
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, 9))
    obs = [env.raw.copy()]
    for a in actions:
        obs.append(env.env.step(a)[0]["observation"].copy())  # the native environment, in joint space
    return np.array(obs), actions


def pose_of(controller, joints):
    position, quat = controller.forward(joints)
    return position, quat


def test_minari_and_d4rl_loaders_turn_joint_trajectories_into_poses(tmp_path, env):
    c = env.controller
    rollouts = [joint_rollout(env, seed, 5) for seed in (0, 1)]
    with h5py.File(tmp_path / "main_data.hdf5", "w") as h5:
        for e, (obs, actions) in enumerate(rollouts):
            h5.create_dataset(f"episode_{e}/observations/observation", data=obs)
            for key, value in (("actions", actions), ("rewards", np.zeros(5)), ("terminations", np.zeros(5, bool)),
                               ("truncations", np.arange(5) == 4)):
                h5.create_dataset(f"episode_{e}/{key}", data=value)
    episodes = kitchen_data.load_demonstrations(tmp_path / "main_data.hdf5")
    assert len(episodes) == 2 and episodes[0][0].shape == (5, 30) and episodes[0][1].shape == (5, 9)
    obs0 = rollouts[0][0]
    np.testing.assert_allclose(episodes[0][0][3], np.concatenate([obs0[3, :9], obs0[3, 18:39]]))
    assert env.dt == kitchen_data.CONTROL_DT == 0.08

    def setpoint(k):  # where FrankaKitchen-v1 sent the actuators at step k: measured + 2 a dt, within its bounds
        return np.clip(obs0[k, :9] + 2 * rollouts[0][1][k] * 0.08, *kitchen_data.ROBOT_POS_BOUND.T)
    for k, joints in ((0, setpoint(0)), (2, obs0[2, :9] + setpoint(2) - setpoint(1))):  # step 0: its set point
        position, quat, fingers = kitchen_data.from_action(episodes[0][1][k])  # the measured joints + the set point's step
        p, q = pose_of(c, joints)
        np.testing.assert_allclose(position, p, atol=1e-12)
        assert angle_between(quat, q) < 1e-9
        np.testing.assert_allclose(fingers, np.clip(setpoint(k)[7:9], 0, 0.04), atol=1e-12)  # the fingers' set point

    # D4RL: the same two episodes flat, (N, 60) = joints, objects, goal; terminals and timeouts end them
    flat = np.concatenate([np.concatenate([o[:-1, :9], o[:-1, 18:39], np.zeros((5, 30))], 1) for o, _ in rollouts])
    with h5py.File(tmp_path / "kitchen_d4rl.hdf5", "w") as h5:
        h5["observations"], h5["actions"] = flat, np.concatenate([a for _, a in rollouts])
        h5["terminals"], h5["timeouts"] = np.zeros(10, bool), np.arange(10) == 4
    d4rl = kitchen_data.load_demonstrations(tmp_path / "kitchen_d4rl.hdf5")
    assert [len(o) for o, _ in d4rl] == [5, 5]
    np.testing.assert_allclose(d4rl[1][0], episodes[1][0])
    np.testing.assert_allclose(d4rl[1][1], episodes[1][1], atol=1e-12)  # no label needs the final observation
    obs, actions, ends = kitchen_data.episodes_to_arrays(d4rl)
    assert obs.shape == (10, 30) and list(ends) == [5, 10]
    _, mean = kitchen_data.pin_quaternions(actions[:, 3:7])
    assert np.all(actions[:, 3:7] @ mean > 0)

    # D4RL's kitchen generator writes no timeouts: terminals (1 at each demo's last step) end the episodes
    with h5py.File(tmp_path / "no_timeouts.hdf5", "w") as h5:
        h5["observations"], h5["actions"] = flat, np.concatenate([a for _, a in rollouts])
        h5["terminals"] = (np.arange(10) % 5 == 4).astype(np.float32)
    no_timeouts = kitchen_data.load_d4rl(tmp_path / "no_timeouts.hdf5")
    assert [len(o) for o, _ in no_timeouts] == [5, 5]
    for (o, a), (o_ref, a_ref) in zip(no_timeouts, d4rl):
        np.testing.assert_array_equal(o, o_ref), np.testing.assert_array_equal(a, a_ref)
    with h5py.File(tmp_path / "short_terminals.hdf5", "w") as h5:
        h5["observations"], h5["actions"], h5["terminals"] = flat, np.zeros((10, 9)), np.zeros(9)
    with pytest.raises(ValueError, match=r"short_terminals.hdf5: .*terminals and timeouts \(N,\), got .*\(9,\)"):
        kitchen_data.load_d4rl(tmp_path / "short_terminals.hdf5")

    with h5py.File(tmp_path / "broken.hdf5", "w") as h5:
        h5["observations"] = flat
    with pytest.raises(ValueError, match="broken.hdf5 has no 'actions'"):
        kitchen_data.load_demonstrations(tmp_path / "broken.hdf5")
    with pytest.raises(FileNotFoundError, match="python -m envs.experts.kitchen --out"):
        kitchen_data.load_demonstrations(tmp_path / "missing.hdf5")


def test_diffusion_policys_arrays_load_their_real_steps_labelled_with_the_set_points_step(tmp_path, env):
    """Diffusion Policy's kitchen folder: observations_seq (N, T, 60) and actions_seq (N, T, 9) float32, existence_mask
    (N, T) 1 on each row's real steps; the padding after them (NaN here) must never reach an observation or a label."""
    rollouts = [joint_rollout(env, seed, steps) for seed, steps in ((3, 5), (4, 3))]
    obs, actions = np.full((2, 7, 60), np.nan, np.float32), np.full((2, 7, 9), np.nan, np.float32)
    mask = np.zeros((2, 7))
    for i, (o, a) in enumerate(rollouts):
        n = len(a)
        obs[i, :n] = np.concatenate([o[:-1, :9], o[:-1, 18:39], np.zeros((n, 30))], 1)
        actions[i, :n], mask[i, :n] = a, 1
    folder = tmp_path / "kitchen"
    folder.mkdir()
    for name, value in zip(kitchen_data.DP_FILES, (obs, actions, mask)):
        np.save(folder / name, value)
    episodes = kitchen_data.load_demonstrations(folder)
    assert [(o.shape, a.shape) for o, a in episodes] == [((5, 30), (5, 9)), ((3, 30), (3, 9))]
    for (o, a), rows, native in zip(episodes, obs, actions):
        n = len(o)
        np.testing.assert_array_equal(o, rows[:n, :30].astype(np.float64))
        sent = np.clip(rows[:n, :9].astype(np.float64) + 2 * native[:n].astype(np.float64) * 0.08,
                       *kitchen_data.ROBOT_POS_BOUND.T)  # the real steps' set points
        for k in range(n):
            joints = rows[k, :9].astype(np.float64) + sent[k] - (sent[k - 1] if k else rows[0, :9])
            position, quat, fingers = kitchen_data.from_action(a[k])
            p, q = pose_of(env.controller, joints)
            np.testing.assert_allclose(position, p, atol=1e-12)
            assert angle_between(quat, q) < 1e-9
            np.testing.assert_allclose(fingers, np.clip(sent[k, 7:9], 0, 0.04), atol=1e-12)
    episode = kitchen_data.joint_episodes(folder)[1]
    np.testing.assert_array_equal(episode.actions, actions[1, :3])
    np.testing.assert_array_equal(episode.state, episodes[1][0])
    assert episode.qvel is None

    def broken(name, value, match):
        np.save(folder / name, value)
        with pytest.raises(ValueError, match=match):
            kitchen_data.load_dp_arrays(folder)
        np.save(folder / name, dict(zip(kitchen_data.DP_FILES, (obs, actions, mask)))[name])
    broken("observations_seq.npy", obs[..., :59], r"observations_seq.npy: observations must be \(N, T, 60\), got "
                                                   r"\(2, 7, 59\)")
    broken("actions_seq.npy", actions[:, :6], r"actions_seq.npy: actions must be \(N, T, 9\) .*got \(2, 6, 9\)")
    holed = mask.copy()
    holed[0, 2] = 0
    broken("existence_mask.npy", holed, r"existence_mask.npy: existence_mask row 0 is not one or more real steps")
    broken("existence_mask.npy", mask[:, :6], r"existence_mask.npy: existence_mask must be \(N, T\)")
    (folder / "actions_seq.npy").unlink()
    with pytest.raises(ValueError, match=r"kitchen has no actions_seq.npy"):
        kitchen_data.load_demonstrations(folder)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("kitchen") / "demos.hdf5"
    counts = generate(path, episodes=1, seed=0, progress=False)
    return path, counts


def test_expert_completes_four_subtasks_and_its_file_round_trips_and_replays(demos, env, monkeypatch):
    path, counts = demos
    assert counts.tolist() == [4] and [p.name for p in path.parent.iterdir()] == ["demos.hdf5"]
    with h5py.File(path, "r") as h5:
        obs, actions = h5["episode_0/observations/observation"][()], h5["episode_0/actions"][()]
        assert len(h5["episode_0"].attrs["completed"]) == 4
    (loaded_obs, loaded_actions), = kitchen_data.load_demonstrations(path)
    np.testing.assert_allclose(loaded_obs, kitchen_data.state_observation(obs[:-1]))
    np.testing.assert_array_equal(loaded_actions, actions)
    # the recorded poses, replayed from the same seed, reproduce every recorded observation
    env.reset(seed=0)
    for k, action in enumerate(actions):
        env.step(action)
        np.testing.assert_allclose(env.raw, obs[k + 1], atol=1e-9)
    assert len(env.completed) == 4
    # a crash while writing leaves the old file whole and no temporary file behind
    monkeypatch.setattr(h5py.File, "create_group", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        generate(path, episodes=1, seed=3, progress=False)
    assert [p.name for p in path.parent.iterdir()] == ["demos.hdf5"] and len(kitchen_data.load_demonstrations(path)) == 1


def test_expert_styles_change_the_subtask_order():
    orders = {tuple(expert_episode(0, style_seed=s, max_steps=1)[4]) for s in range(8)}
    assert len(orders) > 1


def test_evaluate_counts_each_episodes_subtasks_from_what_its_actions_did():
    """Two episodes from the evaluation's seeds driven by known plans: the expert's actions replayed (its four
    subtasks: a success), and the expert's actions of the other seed until its first subtask is done, then that pose
    held (one subtask, no success). The policy checks each row's observations against the plan's own run at that step
    and answers with the plan's next poses; the scores must be what those runs did."""
    env = kitchen.KitchenPoseEnv()
    seeds = [kitchen.EVAL_SEED + i for i in range(2)]
    experts = [expert_episode(seed, env=env)[1] for seed in seeds]  # about 220 steps each, a second

    def play(seed, actions, first_subtask_only=False):  # the plan over the whole episode, what it observes and does
        obs, _ = env.reset(seed=seed)
        seen, plan = [], []
        for k in range(kitchen.EVAL_STEPS):
            plan.append(actions[min(k, len(actions) - 1)])  # past the expert's end: its last pose, held
            seen.append(obs)
            obs, *_ = env.step(plan[-1])
            if first_subtask_only and env.completed:
                actions, first_subtask_only = np.array(plan), False  # this step's pose from now on
        return np.array(seen), np.array(plan), list(env.completed)
    (seen0, plan0, done0), (seen1, plan1, done1) = play(seeds[0], experts[0]), play(seeds[1], experts[1], True)
    assert len(done0) >= kitchen.SUCCESS_SUBTASKS and len(done1) == 1
    asked = []

    def replay(obs):
        k = kitchen.Ta * len(asked)
        asked.append(obs.shape)
        chunk = []
        for stack, seen, plan in zip(obs, (seen0, seen1), (plan0, plan1), strict=True):
            np.testing.assert_array_equal(stack[-1], seen[k])
            np.testing.assert_array_equal(stack[0], seen[max(k - 1, 0)])  # the step before, or the first again
            part = plan[k:k + kitchen.Tp]
            chunk.append(np.concatenate([part, np.repeat(part[-1:], kitchen.Tp - len(part), 0)]))
        return np.array(chunk)

    scores = kitchen.evaluate(replay, envs.load("kitchen").options(episodes=2))
    shares = {f"p{k}": 100.0 if k == 1 else 50.0 if k <= len(done0) else 0.0 for k in range(1, 8)}  # DP's p_k, in %
    assert scores == {"success": 50.0, "subtasks": (len(done0) + 1) / 2, **shares, "per_episode": [len(done0), 1],
                      "completed": [done0, done1]}
    printed = kitchen.table("RMF-x1-hemi", [{"nfe": 1, **scores}]).splitlines()
    assert printed[1].split("|")[1].split() == ["succ%", "p1", "p2", "p3", "tasks"]
    assert printed[2].split("|")[1].split() == ["50.0", "100", "50", "50" if len(done0) >= 3 else "0",
                                                f"{(len(done0) + 1) / 2:.2f}"]
    assert asked == [(2, 2, 30)] * (kitchen.EVAL_STEPS // kitchen.Ta)  # in lock step, 280 steps each


def test_train_then_eval_on_kitchen(tmp_path, demos):
    run("train.py", "--task", "kitchen", "--method", "rmfp-x1", "--prior", "uni", "--data", str(demos[0]),
        "--max-steps", "3", *TINY, "--out", str(tmp_path))
    checkpoint = policy.load_checkpoint(tmp_path)
    assert checkpoint["manifold"] == "Product(Euclidean(3), Sphere(3), Euclidean(2))"
    assert checkpoint["prior"]["sphere"] == "uni"
    assert checkpoint["config"]["lambda_semi"] == 1.0  # the paper's weight of L_semi off spherical LASA
    out = run("eval.py", "--ckpt", str(tmp_path), "--nfe", "1", "--episodes", "1", "--threads", "1").stdout
    assert "(kitchen, step 3)" in out and "RMF-x1" in out and "NFE 1" in out
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert len(results) == 1 and len(results[0]["per_episode"]) == 1
    assert results[0]["success"] == 100.0 * (results[0]["per_episode"][0] >= 4)


def table_row(out, name):
    """Our success rates and the mean subtasks in a printed Table III row (the paper's, in brackets, left out)."""
    (line,) = [line for line in out.splitlines() if line.startswith(f"{name} ")]
    *cells, subtasks = line.split("|")[1:]
    return [float(c.split()[0]) for c in cells], [float(v) for v in subtasks.split()]


def test_kitchen_table_benchmark_runs_end_to_end(tmp_path, demos, capsys):
    """Its table holds the run's scores, those eval.py wrote to the run folder: at this budget they are 0, so the
    run's eval.json is then rewritten with others and the table asked again (the run is kept): it must show them."""
    from benchmarks import kitchen_table

    def command(*nfe):
        return ["--out", str(tmp_path / "table"), "--methods", "rfmp", "--priors", "hemi", "--data", str(demos[0]),
                "--epochs", "1", "--episodes", "1", "--expert-episodes", "0", "--nfe", *nfe,
                "--results", str(tmp_path / "results"), "--", *TINY, "--max-steps", "2"]
    folder = tmp_path / "table" / "rfmp-hemi-seed0"

    def check(out, nfes):  # the table, its printed row and the run's scores agree, the scores with their episodes
        table = json.loads((tmp_path / "table" / "table.json").read_text())
        scores = json.loads((folder / "eval.json").read_text())
        results = scores["results"]
        assert [r["nfe"] for r in results] == nfes
        assert table["steps"] == {"rfmp-hemi": scores["step"]} == {"rfmp-hemi": 2}
        for r in results:
            counts = np.array(r["per_episode"])
            assert len(counts) == 1 and r["success"] == 100 * np.mean(counts >= kitchen.SUCCESS_SUBTASKS)
            assert r["subtasks"] == counts.mean()
        assert table["table"] == {"rfmp-hemi": [r["success"] for r in results]}
        assert table["subtasks"] == {"rfmp-hemi": [r["subtasks"] for r in results]}
        assert table_row(out, "RFM-hemi") == (table["table"]["rfmp-hemi"], table["subtasks"]["rfmp-hemi"])
        rows = json.loads((tmp_path / "results" / "table3_kitchen.json").read_text())["rows"]  # RESULTS.md's
        assert [(r["method"], r["nfe"], r["success"], r["subtasks"]) for r in rows] == [
            ("RFM-hemi", r["nfe"], r["success"], r["subtasks"]) for r in results]
        for row, r in zip(rows, results):  # p_k: the share (%) of the episodes with at least k subtasks done
            assert [row[f"p{k}"] for k in (1, 2, 3, 4)] == [100.0 * (r["per_episode"][0] >= k) for k in (1, 2, 3, 4)]
        return table

    out = run("-m", "benchmarks.kitchen_table", *command("1")).stdout
    assert "Table III" in out and "(20.6)" in out and "Expert" in out  # the paper's RFM-hemi at NFE 1 beside ours
    check(out, [1])
    assert (tmp_path / "table" / "nfe_sweep.png").read_bytes()[:4] == b"\x89PNG"
    # asked for another NFE, the trained run is evaluated again, not retrained
    ckpt = folder / "ckpt" / "model.safetensors"
    written = ckpt.stat().st_mtime_ns
    table = check(run("-m", "benchmarks.kitchen_table", *command("1", "2")).stdout, [1, 2])
    assert ckpt.stat().st_mtime_ns == written
    assert table["times"]["rfmp-hemi"]["eval_options"] == ["--nfe", "1", "2", "--episodes", "1"]
    # other scores in the kept run: the table shows them
    record = json.loads((folder / "eval.json").read_text())
    for result, counts in zip(record["results"], ([5], [2])):
        result.update(per_episode=counts, success=100.0 * (counts[0] >= 4), subtasks=float(counts[0]))
    (folder / "eval.json").write_text(json.dumps(record))
    kitchen_table.main(command("1", "2"))  # in this process: neither trained nor evaluated again
    table = check(capsys.readouterr().out, [1, 2])
    assert table["table"]["rfmp-hemi"] == [100.0, 0.0] and table["subtasks"]["rfmp-hemi"] == [5.0, 2.0]


def test_kitchen_budget_reuses_table_iii_at_its_budget_and_trains_the_others(tmp_path, demos):
    """The curve's point at Table III's budget is that run (not trained or evaluated again); another budget is its
    own run; each row holds its run's scores."""
    common = ["--data", str(demos[0]), "--episodes", "1", "--results", str(tmp_path / "results")]
    run("-m", "benchmarks.kitchen_table", "--out", str(tmp_path / "table"), "--methods", "rfmp", "--priors", "hemi",
        "--epochs", "1", "--expert-episodes", "0", *common, "--", *TINY, "--max-steps", "2")
    kept = tmp_path / "table" / "rfmp-hemi-seed0" / "eval.json"
    written = kept.stat().st_mtime_ns
    out = run("-m", "benchmarks.kitchen_budget", "--runs", "rfmp-hemi", "--epochs", "1", "2", "--jobs", "1",
              "--table", str(tmp_path / "table"), "--out", str(tmp_path / "budget"), *common,
              "--", *TINY, "--max-steps", "2").stdout
    assert kept.stat().st_mtime_ns == written and "(20.6)" not in out and "20.6" in out  # the paper's row beside
    assert [p.name for p in (tmp_path / "budget").iterdir() if p.is_dir()] == ["rfmp-hemi-e2-seed0"]
    other = json.loads((tmp_path / "budget" / "rfmp-hemi-e2-seed0" / "eval.json").read_text())
    assert other["config"]["epochs"] == 2 and other["config"]["prior"] == "hemi"
    rows = json.loads((tmp_path / "results" / "kitchen_budget.json").read_text())["rows"]
    for epochs, scores in ((1, json.loads(kept.read_text())), (2, other)):
        mine = [r for r in rows if r["epochs"] == epochs]
        assert [(r["nfe"], r["success"], r["subtasks"]) for r in mine] == [
            (e["nfe"], e["success"], e["subtasks"]) for e in scores["results"]]
    assert (tmp_path / "budget" / "budget.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit, match="--runs: unknown row 'rfmp-flat'"):
        from benchmarks import kitchen_budget
        kitchen_budget.method_and_prior("rfmp-flat")


def test_eval_picks_the_newest_checkpoint_of_the_task(tmp_path, monkeypatch):
    import eval as evaluation

    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint runs/kitchen-"):
        evaluation.newest_checkpoint("kitchen")
    for age, name in ((100, "kitchen-rfmp-seed0"), (0, "lasa-WShape-rmfp-x1-seed0")):  # the LASA run is newer
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "ckpt").mkdir()
        os.utime(tmp_path / "runs" / name / "ckpt", (1e9 - age, 1e9 - age))
    assert evaluation.newest_checkpoint("kitchen") == pathlib.Path("runs/kitchen-rfmp-seed0/ckpt")
    assert evaluation.newest_checkpoint() == pathlib.Path("runs/lasa-WShape-rmfp-x1-seed0/ckpt")
