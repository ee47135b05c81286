"""benchmarks/toolhang_failures.py: the stage probe against robosuite's own success check on the expert, the chunk
joins against hand-computed jumps, and the script end to end on a tiny run."""
import json

import numpy as np
import pytest

from envs import robomimic
from benchmarks import toolhang_failures as failures

from conftest import TINY, run

pytest.importorskip("robosuite")


def test_jumps_are_the_commanded_position_steps_inside_chunks_and_across_joins():
    chunks = [[np.array([0.0, 0, 0, 1, 1, 1, 1]), np.array([0.1, 0, 0, 0, 0, 0, 0])],  # inner 0.1 (rotation ignored)
              [np.array([0.1, 0.3, 0.4, 0, 0, 0, 0]), np.array([0.1, 0.3, 0.4, 0, 0, 0, 0])]]  # join 0.5, inner 0
    got = failures.jumps(chunks)
    assert got["inner_jump_mm"] == pytest.approx(50 * np.median([0.1, 0.0]))
    assert got["join_jump_mm"] == pytest.approx(50 * 0.5)
    assert failures.jumps([[np.zeros(7)]]) == {"inner_jump_mm": None, "join_jump_mm": None}


def test_the_expert_reaches_every_stage_in_the_tasks_order_and_robosuites_success_last():
    """Seed 0's expert episode (10-20 s): robosuite's success holds, so each of its parts read separately must
    have held by then, in the order the task needs them; the closest approaches are inside robosuite's tolerances."""
    e = failures.expert_episode(0, 700)
    first = e["first_step"]
    assert e["success"] and e["failed_at"] is None and all(first[s] is not None for s in failures.STAGES)
    order = [first[s] for s in failures.STAGES]
    assert order == sorted(order) and first["frame grasped"] < first["frame lifted"] < first["tool grasped"]
    assert first["success"] == e["steps"]  # the episode stops at success
    assert e["closest_tip_mm"] < 1000 * failures.TIP_TOLERANCE
    assert e["inner_jump_mm"] is not None and e["join_jump_mm"] is not None  # its actions cut into chunks of Ta
    th = robomimic.RobomimicEnv("toolhang").env
    ring_tolerance = th.tool_args["inner_radius_1"] - th.frame_args["frame_thickness"] / 2.0
    assert e["closest_ring_mm"] < 1000 * ring_tolerance  # the bar is nearer than the line robosuite tests
    th.close()


def test_a_policy_that_holds_still_fails_at_the_grasp_and_its_joins_are_its_steps():
    """Chunks of constant actions, chunk k at 0.01 k in x: no stage is reached, the jumps inside a chunk are 0 and
    at each join 0.01 (0.5 mm of command)."""
    import functools

    from envs.workers import rollouts

    calls = []

    def policy(obs):
        calls.append(len(calls))
        chunk = np.zeros((len(obs), robomimic.Tp, 7))
        chunk[..., 0] = 0.01 * calls[-1]
        return chunk

    (e,) = rollouts(functools.partial(failures.ProbedEpisode, 24), [100000], policy,
                    functools.partial(robomimic._stack, cams=[]), action_horizon=robomimic.Ta, horizon=24,
                    keep=robomimic.To, batch=1, workers=0)
    assert e["failed_at"] == "frame grasped" and not any(e["first_step"].values()) and e["steps"] == 24
    assert e["inner_jump_mm"] == 0 and e["join_jump_mm"] == pytest.approx(0.5)
    assert not e["success"] and not e["stages"]["frame in stand"]


def test_script_probes_a_run_beside_the_expert_and_records_each_episode(tmp_path):
    from test_robomimic import synthetic_demos

    data = tmp_path / "demos.hdf5"
    robomimic.write_hdf5(data, synthetic_demos("toolhang", [20, 20]), robomimic.env_args("toolhang"))
    folder = tmp_path / "run"
    run("train.py", "--task", "toolhang", "--method", "rfmp", "--data", str(data), "--epochs", "1", "--batch-size",
        "8", "--out", str(folder), *TINY)
    out = run("-m", "benchmarks.toolhang_failures", "--runs", str(folder), "--nfe", "1", "--episodes", "2",
              "--horizon", "16", "--results", str(tmp_path / "results")).stdout
    data = json.loads((tmp_path / "results" / "toolhang_failures.json").read_text())
    assert [r["method"] for r in data["rows"]] == ["expert", "RFM 5 steps, NFE 1"]
    for row, probed in zip(data["rows"], data["episodes_probed"]):
        assert len(probed["episodes"]) == 2
        for stage in failures.STAGES:  # each share is the episodes' own records
            reached = [e["first_step"][stage] is not None for e in probed["episodes"]]
            assert row[failures.key_of(stage)] == 100 * np.mean(reached)
    assert "seed 100001: failed at frame grasped" in out and "RFM 5 steps, NFE 1" in out
