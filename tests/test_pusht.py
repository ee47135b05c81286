"""envs/pusht.py and envs/experts/pusht.py: coverage against hand-computed overlaps, the S^2 map, determinism,
the replay loader on Diffusion Policy's layout, the generator's file, the expert, and the evaluation loop."""
import json

import numpy as np
import pytest

import envs
from envs import pusht
from envs.experts.pusht import expert_episode, generate
from conftest import ROOT, TINY, run

HUMAN = ROOT.parent / "shared/data/pusht/pusht_cchi_v7_replay.zarr"
needs_human = pytest.mark.skipif(not HUMAN.exists(), reason=f"Diffusion Policy's human demonstrations not at {HUMAN}")



def shifted_goal(dx, dy=0.0, dangle=0.0):
    """The goal pose moved by (dx, dy) in the block's own frame and turned by dangle."""
    x, y, angle = pusht.GOAL_POSE
    c, s = np.cos(angle), np.sin(angle)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, angle + dangle])


def test_coverage_on_the_goal_far_from_it_and_half_way():
    assert pusht.coverage(pusht.GOAL_POSE) == pytest.approx(1.0, abs=1e-12)
    assert pusht.coverage([60.0, 60.0, 0.0]) == 0.0
    # slid 10 px along the bar: the bar keeps 110 x 30 of its 120 x 30, the stem 20 x 90 of its 30 x 90
    assert pusht.coverage(shifted_goal(10.0)) == pytest.approx((110 * 30 + 20 * 90) / 6300, rel=1e-9)
    # slid 10 px along the stem: the bar keeps 120 x 20, the stem 30 x 80, and the bar now covers 30 x 10 of the stem
    assert pusht.coverage(shifted_goal(0.0, 10.0)) == pytest.approx((120 * 20 + 30 * 80 + 30 * 10) / 6300, rel=1e-9)
    assert pusht.reward_of(0.95) == 1.0 and pusht.reward_of(0.475) == pytest.approx(0.5)


def test_block_placed_on_the_goal_scores_one_in_the_simulator():
    env = pusht.PushTEnv()
    env.reset(options={"state": [30.0, 30.0, *pusht.GOAL_POSE]})
    np.testing.assert_allclose(env.state[2:], pusht.GOAL_POSE, atol=1e-9)  # the pose is the body's origin
    _, reward, terminated, _, info = env.step([30.0, 30.0])
    assert info["coverage"] == pytest.approx(1.0, abs=1e-9) and reward == 1.0 and terminated
    # the keypoints are the T's corners and centre of gravity at that pose
    obs = pusht.state_observation(env.state)
    np.testing.assert_allclose(obs[:18].reshape(9, 2), pusht.keypoints(pusht.GOAL_POSE), atol=1e-9)
    np.testing.assert_allclose(obs[18:], [30.0, 30.0], atol=1e-9)


def test_sphere_map_is_a_bijection_on_the_workspace():
    grid = np.stack(np.meshgrid(np.linspace(0, 512, 101), np.linspace(0, 512, 101)), -1).reshape(-1, 2)
    p = pusht.to_sphere(grid)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(pusht.to_plane(p), grid, atol=1e-9)
    np.testing.assert_allclose(pusht.to_sphere(pusht.to_plane(p)), p, atol=1e-12)  # so one to one, and onto its cap
    np.testing.assert_allclose(pusht.to_sphere([256.0, 256.0]), [0.0, 0.0, 1.0])
    # the corners sit at polar angle 2 atan(1/sqrt 2), the edge midpoints at 2 atan(1/2): inside the upper hemisphere
    np.testing.assert_allclose(np.arccos(pusht.to_sphere([[0.0, 0.0], [512.0, 512.0]])[:, 2]), 2 * np.arctan(2 ** -0.5))
    np.testing.assert_allclose(np.arccos(pusht.to_sphere([512.0, 256.0])[2]), 2 * np.arctan(0.5))
    assert p[:, 2].min() > 0.33
    # a point of S^2 outside the cap maps to a target clipped to the workspace
    np.testing.assert_allclose(pusht.to_plane([0.0, -0.6, -0.8]), [256.0, 0.0])


def test_env_is_deterministic_for_a_seed_and_resets_as_diffusion_policy():
    actions = np.random.default_rng(0).uniform(0, 512, (40, 2))

    def run(seed):
        env = pusht.PushTEnv()
        env.reset(seed=seed)
        return np.stack([env.step(a)[0] for a in actions])

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.allclose(run(7), run(8))
    rs = np.random.RandomState(7)
    drawn = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400),
             rs.randn() * 2 * np.pi - np.pi]
    env = pusht.PushTEnv()
    env.reset(seed=7)
    # the legacy order: the origin goes to the drawn x, y at angle 0, then the body turns about its centre of
    # gravity, which stays at x, y + (0, 45); the origin ends at that centre less the turned (0, 45)
    c, s = np.cos(drawn[4]), np.sin(drawn[4])
    origin = np.array(drawn[2:4]) + [0.0, 45.0] - np.array([-s * 45.0, c * 45.0])
    np.testing.assert_allclose(env.state[2:], [*origin, drawn[4]], atol=1e-9)  # the agent has moved for 10 ms already
    # an explicit state is placed exactly (angle first), as a recorded one must be
    env.reset(options={"state": drawn})
    np.testing.assert_allclose(env.state[2:], drawn[2:], atol=1e-9)


def test_image_observation_shows_the_goal_and_an_unknown_kind_is_refused_by_name():
    env = pusht.PushTEnv(obs_type="image")
    obs, _ = env.reset(options={"state": [60.0, 60.0, 400.0, 100.0, 0.0]})
    assert obs["image"].shape == (96, 96, 3) and obs["image"].dtype == np.uint8
    gx, gy = (pusht.to_world(pusht.GOAL_POSE, np.array([0.0, 45.0])) * 96 / 512).astype(int)
    assert tuple(obs["image"][gy, gx]) == (144, 238, 144)  # green goal at its centre of gravity
    assert tuple(obs["image"][int(60 * 96 / 512), int(60 * 96 / 512)]) == (65, 105, 225)  # blue agent
    with pytest.raises(ValueError, match="--obs must be one of state, image on pusht, got 'rgbd'"):
        envs.load("pusht").options(obs="rgbd")


def test_zarr_loader_reads_diffusion_policys_layout(tmp_path):
    zarr = pytest.importorskip("zarr")
    rng = np.random.default_rng(0)
    state, action = rng.uniform(0, 512, (9, 5)), rng.uniform(0, 512, (9, 2))
    root = zarr.open_group(str(tmp_path / "replay.zarr"), mode="w", zarr_format=2)
    root.create_array("data/state", data=state.astype(np.float32))
    root.create_array("data/action", data=action.astype(np.float32))
    root.create_array("data/keypoint", data=np.zeros((9, 9, 2), np.float32))
    root.create_array("meta/episode_ends", data=np.array([4, 9]))
    data = pusht.load_replay(tmp_path / "replay.zarr")
    np.testing.assert_allclose(data["state"], state.astype(np.float32))
    np.testing.assert_allclose(data["action"], action.astype(np.float32))
    np.testing.assert_array_equal(data["episode_ends"], [4, 9])
    obs, chunks = pusht.training_data(envs.load("pusht").options(data=str(tmp_path / "replay.zarr")))
    assert obs.shape == (9, 2, 20) and chunks.shape == (9, 16, 3)
    np.testing.assert_allclose(pusht.to_plane(chunks[4, 0]), action[4].astype(np.float32), atol=1e-9)  # a new episode
    broken = zarr.open_group(str(tmp_path / "broken.zarr"), mode="w", zarr_format=2)
    broken.create_array("data/state", data=state)
    with pytest.raises(ValueError, match="broken.zarr has no 'data/action'"):
        pusht.load_replay(tmp_path / "broken.zarr")
    with pytest.raises(FileNotFoundError, match="python -m envs.experts.pusht --out"):
        pusht.load_replay(tmp_path / "missing.npz")


@needs_human
def test_recorded_human_episodes_replay_in_the_simulator():
    """Diffusion Policy's physics: its first five human episodes (738 steps), rolled from their first recorded
    state under their recorded targets, give back the recorded block trajectory (measured: 2.5e-4 px, 1e-5 rad,
    float32 rounding; with friction 1 on the shapes it drifts 45 to 210 px). On the whole file 203 of 206
    episodes stay within 2e-3 px; 50 and 186 jump 9 to 10 px at their first step and 107 drifts to 0.17 px."""
    data = pusht.load_replay(HUMAN)
    ends = data["episode_ends"][:5]
    starts = np.concatenate([[0], ends[:-1]])
    env = pusht.PushTEnv()
    for start, end in zip(starts, ends):
        env.reset(options={"state": data["state"][start]})
        for k in range(start, end):
            recorded = data["state"][k]
            np.testing.assert_allclose(env.state[:4], recorded[:4], atol=1e-3, err_msg=f"step {k}")
            assert abs((env.state[4] - recorded[4] + np.pi) % (2 * np.pi) - np.pi) < 1e-4, f"step {k}"
            env.step(data["action"][k])


@needs_human
def test_state_observation_holds_diffusion_policys_keypoints():
    zarr = pytest.importorskip("zarr")
    root = zarr.open_group(str(HUMAN), mode="r")
    state, recorded = root["data/state"][:].astype(np.float64), root["data/keypoint"][:].astype(np.float64)
    obs = pusht.state_observation(state)  # (N, 20): the keypoints flattened, then the agent
    error = np.abs(obs[:, :18].reshape(-1, 9, 2) - recorded).max((1, 2))
    assert np.median(error) < 1e-4 and np.quantile(error, 0.99) < 0.05  # measured 1.5e-5 and 0.038 px
    np.testing.assert_array_equal(obs[:, 18:], state[:, :2])


def test_evaluation_starts_are_diffusion_policys_legacy_ones():
    """Position then angle: on the 50 evaluation seeds the block's origin lands a median 61 px from the drawn x, y
    (where setting the angle first would leave it)."""
    moved = []
    for i in range(pusht.EVAL_EPISODES):
        rs = np.random.RandomState(pusht.EVAL_SEED + i)
        drawn = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400)]
        env = pusht.PushTEnv()
        env.reset(seed=pusht.EVAL_SEED + i)
        moved.append(np.linalg.norm(env.state[2:4] - drawn[2:4]))
    assert 55 < np.median(moved) < 65  # 90 |sin(angle / 2)| each, and a few pixels where the agent starts on the block


def test_zipped_zarr_reads_as_its_folder(tmp_path):
    zarr = pytest.importorskip("zarr")
    rng = np.random.default_rng(1)
    state, action = rng.uniform(0, 512, (6, 5)), rng.uniform(0, 512, (6, 2))
    with zarr.storage.ZipStore(tmp_path / "replay.zarr.zip", mode="w") as store:
        root = zarr.open_group(store, mode="w", zarr_format=2)
        root.create_array("data/state", data=state)
        root.create_array("data/action", data=action)
        root.create_array("meta/episode_ends", data=np.array([2, 6]))
    data = pusht.load_replay(tmp_path / "replay.zarr.zip")
    np.testing.assert_array_equal(data["state"], state)
    np.testing.assert_array_equal(data["action"], action)
    np.testing.assert_array_equal(data["episode_ends"], [2, 6])
    with zarr.storage.ZipStore(tmp_path / "broken.zarr.zip", mode="w") as store:
        zarr.open_group(store, mode="w", zarr_format=2).create_array("data/state", data=state)
    with pytest.raises(ValueError, match="broken.zarr.zip has no 'data/action'"):
        pusht.load_replay(tmp_path / "broken.zarr.zip")


def test_generator_file_round_trips_and_replays_in_the_simulator(tmp_path, monkeypatch):
    path = tmp_path / "demos.npz"
    final = generate(path, episodes=2, seed=3, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["demos.npz"]
    data = pusht.load_replay(path)
    ends = data["episode_ends"]
    assert len(ends) == 2 and final.min() > 0.9
    # re-running the recorded targets from the recorded first state reproduces every recorded state
    env = pusht.PushTEnv()
    env.reset(seed=4)
    for k in range(ends[0], ends[1]):
        np.testing.assert_allclose(env.state, data["state"][k], atol=1e-9)
        env.step(data["action"][k])
    with np.load(path) as raw:
        np.testing.assert_allclose(raw["data/keypoint"][5], pusht.keypoints(data["state"][5, 2:]))
    # a crash while writing leaves the old file whole and no temporary file behind
    monkeypatch.setattr(np, "savez", lambda f, **arrays: (f.write(b"partial"), 1 / 0))
    with pytest.raises(ZeroDivisionError):
        generate(path, episodes=1, seed=0, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["demos.npz"] and len(pusht.load_replay(path)["state"]) == ends[1]


def test_expert_reaches_high_coverage_and_pushes_in_more_than_one_way():
    states, actions, best, final = expert_episode(0)
    assert best > 0.95 and final > 0.95 and len(states) < 300
    # the same initial state pushed in other styles: other paths of the agent
    others = [expert_episode(3, style_seed=s)[1][:60] for s in range(4)]
    gaps = [np.abs(others[0][:len(b)] - b[:len(others[0])]).max() for b in others[1:]]
    assert max(gaps) > 50


def test_evaluate_runs_the_episodes_in_lock_step():
    shapes = []

    def stay(obs):  # command the agent's own position: nothing moves, so each score is the initial reward
        shapes.append(obs.shape)
        return np.repeat(pusht.to_sphere(obs[:, -1, 18:20])[:, None], pusht.Tp, 1)

    scores = pusht.evaluate(stay, envs.load("pusht").options(episodes=3))
    initial = [pusht.reward_of(pusht.PushTEnv().reset(seed=pusht.EVAL_SEED + i)[1]["coverage"]) for i in range(3)]
    assert scores["per_episode"] == pytest.approx(initial, abs=1e-3)
    assert scores["coverage"] == pytest.approx(100 * np.mean(scores["per_episode"]))
    assert shapes[0] == (3, 2, 20) and len(shapes) == 300 // 8 + 1 and scores["first_episode"].shape == (301, 5)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("pusht") / "demos.npz"
    generate(path, episodes=2, seed=0, progress=False)
    return path


def test_train_then_eval_on_pusht(tmp_path, demos):
    run("train.py", "--task", "pusht", "--method", "rmfp-v", "--data", str(demos), "--max-steps", "3",
        *TINY, "--out", str(tmp_path))
    out = run("eval.py", "--ckpt", str(tmp_path), "--nfe", "1", "2", "--episodes", "2",
              "--threads", "1").stdout
    assert "(pusht, step 3)" in out and "RMF-v" in out and "NFE 2" in out
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert [r["nfe"] for r in results] == [1, 2] and all(len(r["per_episode"]) == 2 for r in results)
    assert all(r["coverage"] == pytest.approx(100 * np.mean(r["per_episode"])) for r in results)
    assert (tmp_path / "eval.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "eval.gif").read_bytes()[:3] == b"GIF"


def printed_rows(out, name):
    """The numbers after the first | of each printed row of a method."""
    return [[float(c.split()[0]) for c in line.split("|")[1:]] for line in out.splitlines()
            if line.startswith(f"{name} ")]


def test_pusht_table_and_budget_benchmarks_run_end_to_end(tmp_path, demos):
    """The table's cells are the coverage scores eval.py wrote for its run, which eval.py computes again from the
    run folder; the budget curve's point at the table's budget is that run's, the other its own run's."""
    import eval as evaluation

    out = run("-m", "benchmarks.pusht_table", "--out", str(tmp_path / "table"), "--methods", "rfmp", "--data",
              str(demos), "--epochs", "1", "--episodes", "2", "--jobs", "1", "--results", str(tmp_path / "results"),
              "--", *TINY, "--max-steps", "2").stdout
    assert "Table II" in out and "(67.9)" in out and "(84.7)" in out and "Expert" in out  # the paper's RFM row beside
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    folder = tmp_path / "table" / "rfmp-seed0"
    scores = json.loads((folder / "eval.json").read_text())
    results = scores["results"]
    assert [r["nfe"] for r in results] == [1, 2, 5, 10] and table["steps"] == {"rfmp": scores["step"]} == {"rfmp": 2}
    for r in results:  # each score the mean of its episodes' best rewards, each in [0, 1]
        assert len(r["per_episode"]) == 2 and all(0 <= s <= 1 for s in r["per_episode"])
        assert r["coverage"] == pytest.approx(100 * np.mean(r["per_episode"]))
    assert table["table"] == {"rfmp": [r["coverage"] for r in results]} and min(table["table"]["rfmp"]) > 0
    assert printed_rows(out, "RFM") == [[round(c, 1) for c in table["table"]["rfmp"]]]
    rows = json.loads((tmp_path / "results" / "table2_pusht.json").read_text())["rows"]  # what RESULTS.md renders
    assert [(r["method"], r["nfe"], r["coverage"]) for r in rows] == [("RFM", r["nfe"], r["coverage"])
                                                                      for r in results]
    again = evaluation.main(["--ckpt", str(folder), "--nfe", "1", "--episodes", "2", "--threads", "1",
                             "--json", str(tmp_path / "again.json"), "--figure", str(tmp_path / "again.png")])
    assert again[0]["coverage"] == table["table"]["rfmp"][0] and again[0]["per_episode"] == results[0]["per_episode"]
    assert table["expert"] > 90
    # the budget curve: the table's run at its budget is reused (not evaluated again), another budget is trained
    kept = (folder / "eval.json").stat().st_mtime_ns
    out = run("-m", "benchmarks.pusht_budget", "--out", str(tmp_path / "budget"), "--table", str(tmp_path / "table"),
              "--methods", "rfmp", "--epochs", "1", "2", "--data", str(demos), "--episodes", "2", "--jobs", "1",
              "--results", str(tmp_path / "results"), "--", *TINY, "--max-steps", "2").stdout
    assert (folder / "eval.json").stat().st_mtime_ns == kept
    assert [p.name for p in (tmp_path / "budget").iterdir() if p.is_dir()] == ["rfmp-e2-seed0"]
    other = json.loads((tmp_path / "budget" / "rfmp-e2-seed0" / "eval.json").read_text())
    budget = json.loads((tmp_path / "budget" / "budget.json").read_text())
    assert [r["epochs"] for r in budget["results"]["rfmp"]] == [1, 2]
    assert [r["steps"] for r in budget["results"]["rfmp"]] == [scores["step"], other["step"]]
    assert [r["coverage"] for r in budget["results"]["rfmp"]] == [table["table"]["rfmp"],
                                                                   [r["coverage"] for r in other["results"]]]
    printed = [row[:4] for row in printed_rows(out, "RFM")]  # our two rows; the paper's follows as "  paper"
    assert printed == [[round(c, 1) for c in r["coverage"]] for r in budget["results"]["rfmp"]]
    rows = json.loads((tmp_path / "results" / "pusht_budget.json").read_text())["rows"]
    assert [(r["epochs"], r["nfe"], r["coverage"]) for r in rows] == [
        (r["epochs"], nfe, c) for r in budget["results"]["rfmp"] for nfe, c in zip((1, 2, 5, 10), r["coverage"])]
    assert "67.9" in out  # the paper's RFM row beside
    assert (tmp_path / "budget" / "budget.png").read_bytes()[:4] == b"\x89PNG"
    # under --recipe fast, RFM (which the recipe leaves at the paper's) is the paper curve's run, kept as it is; the
    # curve goes to its own files, and the paper curve's stay as they were
    paper_curve = (tmp_path / "results" / "pusht_budget.json").read_text()
    out = run("-m", "benchmarks.pusht_budget", "--out", str(tmp_path / "budget"), "--table", str(tmp_path / "table"),
              "--methods", "rfmp", "--epochs", "2", "--data", str(demos), "--episodes", "2", "--jobs", "1",
              "--recipe", "fast", "--results", str(tmp_path / "results"), "--", *TINY, "--max-steps", "2").stdout
    assert (tmp_path / "results" / "pusht_budget.json").read_text() == paper_curve
    assert [p.name for p in (tmp_path / "budget").iterdir() if p.is_dir()] == ["rfmp-e2-seed0"]
    fast = json.loads((tmp_path / "results" / "pusht_budget_fast.json").read_text())
    assert [r["coverage"] for r in fast["rows"]] == [r["coverage"] for r in rows if r["epochs"] == 2]
    assert any("RFM the paper's recipe" in note for note in fast["notes"])
    assert (tmp_path / "budget" / "budget_fast.json").exists() and (tmp_path / "budget" / "budget.json").exists()


def test_pusht_ablation_runs_its_arms_and_shares_table_runs(tmp_path, demos):
    """An arm that changes nothing is Table II's run (same folder, not trained again); the others train with their
    one option changed (the run's own config says so); each row is the run's two evaluations, the 50-episode one and
    the second one, with the standard error of its per-episode scores."""
    common = ["--data", str(demos), "--episodes", "2", "--jobs", "1", "--results", str(tmp_path / "results")]
    run("-m", "benchmarks.pusht_table", "--out", str(tmp_path / "table"), "--methods", "rmfp-x1", "--epochs", "1",
        *common, "--", *TINY, "--max-steps", "2")
    kept = (tmp_path / "table" / "rmfp-x1-seed0" / "eval.json").stat().st_mtime_ns
    out = run("-m", "benchmarks.pusht_ablation", "--arms", "x1", "x1-hemi", "--epochs", "1",
              "--table", str(tmp_path / "table"), "--out", str(tmp_path / "abl"), "--episodes-extra", "3", *common,
              "--", *TINY, "--max-steps", "2").stdout
    shared = tmp_path / "table" / "rmfp-x1-seed0"
    assert (shared / "eval.json").stat().st_mtime_ns == kept and (shared / "eval_3.json").exists()
    assert [p.name for p in (tmp_path / "abl").iterdir() if p.is_dir()] == ["x1-hemi-seed0"]
    config = json.loads((tmp_path / "abl" / "x1-hemi-seed0" / "eval.json").read_text())["config"]
    assert config["prior"] == "hemi" and config["epochs"] == 1 and config["method"] == "rmfp-x1"
    rows = json.loads((tmp_path / "results" / "pusht_ablation.json").read_text())["rows"]
    for arm, folder in (("x1", shared), ("x1-hemi", tmp_path / "abl" / "x1-hemi-seed0")):
        first = json.loads((folder / "eval.json").read_text())["results"]
        second = json.loads((folder / "eval_3.json").read_text())["results"]
        mine = [r for r in rows if r["method"] == arm]
        assert [r["coverage"] for r in mine] == [r["coverage"] for r in first]
        assert [r["coverage_extra"] for r in mine] == [r["coverage"] for r in second]
        assert all(len(r["per_episode"]) == 3 for r in second)
        assert mine[0]["coverage_extra_se"] == pytest.approx(100 * np.std(second[0]["per_episode"], ddof=1) / 3 ** 0.5)
    assert "x1-hemi" in out and "(2 episodes in brackets)" in out


def test_pusht_ablation_longer_arms_are_the_budget_curves_runs_at_their_budget(tmp_path):
    from benchmarks import pusht_ablation

    args = pusht_ablation.Args(epochs=4, data="d.zarr", table=str(tmp_path / "table"))  # no Table II yet
    folder, train, evaluate, epochs = pusht_ablation.run_options(args, "v-longer", 1, ["--max-steps", "2"])
    # pusht_budget.py's folder of RMF-v at 6 epochs, seed 1, trained with the same options
    assert (folder.name, epochs, folder.parent.name) == ("rmfp-v-e6-seed1", 6, "pusht_budget")
    assert train == ["--task", "pusht", "--method", "rmfp-v", "--data", "d.zarr", "--seed", 1, "--max-steps", "2"]
    folder, train, _, epochs = pusht_ablation.run_options(args, "x1", 1)
    assert (folder.parent, folder.name, epochs) == (tmp_path / "table", "rmfp-x1-seed1", 4)
    assert pusht_ablation.run_options(args, "v-semi5", 0)[1][-2:] == ["--lambda-semi", "5"]
    assert evaluate == ["--nfe", 1, 2, 5, 10, "--episodes", 50]
    # Table II trained at 6 epochs: its runs are the -longer arms', and the budget curve's 4-epoch runs the others'
    (tmp_path / "table").mkdir()
    (tmp_path / "table" / "table.json").write_text(json.dumps({"epochs": 6}))
    folder, _, _, epochs = pusht_ablation.run_options(args, "v-longer", 1)
    assert (folder.parent, folder.name, epochs) == (tmp_path / "table", "rmfp-v-seed1", 6)
    folder, _, _, epochs = pusht_ablation.run_options(args, "x1", 1)
    assert (folder.parent.name, folder.name, epochs) == ("pusht_budget", "rmfp-x1-e4-seed1", 4)


def test_image_training_data_are_the_frames_of_the_recorded_states(demos):
    obs, chunks = pusht.training_data(envs.load("pusht").options(data=str(demos), obs="image"))
    states_obs, state_chunks = pusht.training_data(envs.load("pusht").options(data=str(demos)))
    data = pusht.load_replay(demos)
    np.testing.assert_array_equal(chunks, state_chunks)
    assert obs["image"].shape == (len(chunks), 2, 96, 96, 3) and obs["image"].dtype == np.uint8
    np.testing.assert_array_equal(obs["state"], states_obs[:, :, 18:20])  # the agent position
    k = 5  # window k stacks steps k-1 and k of the first episode
    np.testing.assert_array_equal(obs["image"][k, 1], pusht.render_state(data["state"][k]))
    np.testing.assert_array_equal(obs["image"][k, 0], pusht.render_state(data["state"][k - 1]))


def test_train_then_eval_on_pusht_images(tmp_path, demos):
    run("train.py", "--task", "pusht", "--obs", "image", "--method", "rmfp-x1", "--data", str(demos),
        "--max-steps", "2", "--batch-size", "4", *TINY, "--out", str(tmp_path))
    out = run("eval.py", "--ckpt", str(tmp_path), "--nfe", "1", "--episodes", "2", "--threads", "1").stdout
    assert "(pusht, step 2)" in out and "RMF-x1" in out
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    scores = results[0]["per_episode"]
    assert len(scores) == 2 and results[0]["coverage"] == pytest.approx(100 * np.mean(scores))


def test_pusht_table_one_seed_methods_train_once_and_their_rows_are_that_seeds():
    from benchmarks import pusht_table

    args = pusht_table.Args(methods=("rdp-x", "rfmp", "rmfp-v"), seeds=(0, 1, 2), one_seed=("rdp-x",))
    seeds_of, order = pusht_table.plan(args)
    assert seeds_of == {"rdp-x": (0,), "rfmp": (0, 1, 2), "rmfp-v": (0, 1, 2)}
    assert order == [("rmfp-v", 0), ("rdp-x", 0), ("rfmp", 0), ("rmfp-v", 1), ("rfmp", 1), ("rmfp-v", 2), ("rfmp", 2)]

    def run(episodes):  # eval.py's results: at each of the four NFEs the episodes' scores (0..1) and their mean (%)
        return {"results": [{"coverage": 100 * float(np.mean(episodes)), "per_episode": list(episodes)}] * 4}

    runs = {("rdp-x", 0): run([0.2, 0.4]), ("rfmp", 0): run([1.0, 0.0]), ("rfmp", 1): run([0.5, 0.5]),
            ("rfmp", 2): run([0.0, 0.0]), ("rdp-x", 1): run([1.0, 1.0])}  # a seed-1 rdp-x run on disk is not read
    table, per_seed, errors = pusht_table.summarise(runs, ("rdp-x", "rfmp"), seeds_of)
    assert table["rdp-x"] == pytest.approx([30.0] * 4) and table["rfmp"] == pytest.approx([100 / 3] * 4)
    assert per_seed["rdp-x"] == [pytest.approx([30.0] * 4)] and len(per_seed["rfmp"]) == 3
    assert errors["rdp-x"][0] == pytest.approx(100 * np.std([0.2, 0.4], ddof=1) / 2 ** 0.5)
    with pytest.raises(SystemExit, match="--one-seed: rdp-eps not among --methods"):
        pusht_table.plan(pusht_table.Args(methods=("rfmp",), one_seed=("rdp-eps",)))
