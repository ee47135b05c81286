"""benchmarks/kitchen_labels.py on the scripted expert's own joint-space recording (record_expert: the native joint
actions that KitchenPoseEnv sent for its poses, info["native"], and the observations, in minari's layout), then both
replays, on episodes 0 and 1: their pose replays complete the native replays' four subtasks, and the hand stays
within a centimetre of the native replay's on average (the label before, the next frame's pose, trails it by 20 mm).

Measured at the evaluation's noise (0.1) on the seven-subtask expert, python -m benchmarks.kitchen_labels --expert 20
--labels next setpoint-step (156 s beside two trainings): the loaders' label (setpoint-step: the measured joints
moved by the set point's change) completed the native replay's subtasks in 20/20 episodes, the hand 6.7 mm from the
native replay's on average (220 mm at most, a transient); the next frame's pose (next, the label before) in 15/20,
23.2 mm, its misses three microwaves, a hinge door and a light switch: the controller runs about a step behind its
commands, and a label of where the hand got to holds none of the lead by which the expert's commands pushed. On the
default recording's 40 episodes (--expert 40, results/kitchen_labels.json, 1931 s at a third of a core): 39/40
against 26/40, 6.9 against 23.5 mm. Earlier figures, on earlier
versions of the expert: next 7/10 and 4/6 (every miss a microwave or the kettle); the next frame's fingers instead
of their set point 0/6 (the handle holds the fingers apart, so the fingers' position commands no squeeze); the arm's
set point itself (target) 0/6, 34 mm: it carries the controller's integrated sag compensation, which the
controller then adds again.
"""
import json
import re

import numpy as np

from benchmarks import kitchen_labels
from conftest import run
from envs import kitchen, kitchen_data

SEEDS = (0, 1)


def test_pose_labels_of_the_experts_joint_recording_complete_what_its_joint_actions_did(tmp_path):
    path = tmp_path / "main_data.hdf5"
    completed = kitchen_labels.record_expert(path, SEEDS)  # the native actions the expert's poses became
    assert all(len(c) >= kitchen.SUCCESS_SUBTASKS for c in completed)
    episodes = kitchen_data.joint_episodes(path)
    assert [len(e.state) for e in episodes] == [len(e.actions) + 1 for e in episodes]
    assert all(np.abs(e.actions).max() <= 1 for e in episodes)  # FrankaKitchen-v1's action space
    rows = kitchen_labels.check(path)["setpoint-step"]
    for row, done in zip(rows, completed, strict=True):
        assert sorted(row["native"]) == sorted(done)  # the native replay does what the recording did
        assert row["agree"] and sorted(row["pose"]) == sorted(done)
        assert row["hand_mean_mm"] < 12 and row["hand_max_mm"] < 100  # measured 5.1 and 61; the next frame's: 20, 79

    out = run("-m", "benchmarks.kitchen_labels", "--data", str(path), "--episodes", "1").stdout
    (line,) = [line for line in out.splitlines() if line.startswith("setpoint-step: ")]
    assert "the same subtasks in 1/1 episodes (100%)" in line
    mean_mm = float(re.search(r"hand error ([\d.]+) mm on average", line).group(1))
    assert abs(mean_mm - rows[0]["hand_mean_mm"]) < 0.05  # the command's figures are check()'s


def test_the_expert_check_writes_its_result_file(tmp_path):
    run("-m", "benchmarks.kitchen_labels", "--expert", "1", "--labels", "setpoint-step", "next",
        "--results", str(tmp_path))
    data = json.loads((tmp_path / "kitchen_labels.json").read_text())
    rows = {r["method"]: r for r in data["rows"]}
    assert set(rows) == {"setpoint-step", "next"} and data["seeds"] == [0] and data["episodes"] == 1
    assert rows["setpoint-step"]["agreed"] == 1 and rows["setpoint-step"]["agree"] == 100.0
    assert rows["setpoint-step"]["hand_mean_mm"] < rows["next"]["hand_mean_mm"]
    assert "benchmarks/kitchen_labels.py" in data["code"] and data["commands"][0].endswith("--results " + str(tmp_path))


def test_the_set_points_bounds_are_the_environments():
    """native_setpoints clips where FrankaKitchen-v1 clips its actuators' set points."""
    env = kitchen.KitchenPoseEnv()
    np.testing.assert_array_equal(kitchen_data.ROBOT_POS_BOUND, env.kitchen.robot_env.robot_pos_bound[:9])
    assert (env.kitchen.robot_env.robot_vel_bound[:9, 1] >= 2).all()  # 2 a never reaches the velocity bound
