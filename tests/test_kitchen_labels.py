"""benchmarks/kitchen_labels.py on the scripted expert's own joint-space recording (record_expert: the native joint
actions that KitchenPoseEnv sent for its poses, info["native"], and the observations, in minari's layout), then both
replays, on episodes 0 and 1: their pose replays complete the native replays' four subtasks.

Measured at the evaluation's noise (0.1) on the seven-subtask expert, python -m benchmarks.kitchen_labels --expert 10
--labels next after-next (757 s on a loaded 2-core machine): next 7/10 episodes, hand error 23.9 mm on average, 224 mm
at most; after-next 7/10, 22.0 mm; every miss the microwave (the pose replay leaves the door short). On an earlier
version of the expert, --expert 6 --labels next next-fingers after-next (348 s): the loaders' label (the
next frame's pose, the fingers' set point) completed the native replay's subtasks in 4/6 episodes, the hand 21.8 mm
from the native replay's on average, 190 mm at most (misses: episode 2's microwave, episode 5's kettle); the next
frame's fingers instead (next-fingers) 0/6, every microwave lost (the handle holds the fingers apart, so the
fingers' position commands no squeeze); the pose two frames ahead (after-next) 4/6, 20.1 mm. On the earlier expert
(burners, light switch, slide cabinet; --expert 12) next-fingers and after-next gave 9/12, 17.7 and 15.7 mm, the
misses all the light switch, which needs -0.39 rad (its goal, -0.69, less the 0.3 threshold): episode 9's pose
replay pushed it to -0.38, its native replay to -0.47. The controller runs about a step behind its commands, and a
label of where the hand got to holds none of the lead by which the expert's commands pushed. The arm's set point
(target) there: 0/6, 34 mm; it carries the controller's integrated sag compensation, which the controller then adds
again.
"""
import re

import numpy as np

from benchmarks import kitchen_labels
from conftest import run
from envs import kitchen

SEEDS = (0, 1)


def test_pose_labels_of_the_experts_joint_recording_complete_what_its_joint_actions_did(tmp_path):
    path = tmp_path / "main_data.hdf5"
    completed = kitchen_labels.record_expert(path, SEEDS)  # the native actions the expert's poses became
    assert all(len(c) >= kitchen.SUCCESS_SUBTASKS for c in completed)
    episodes = kitchen.joint_episodes(path)
    assert [len(e.state) for e in episodes] == [len(e.actions) + 1 for e in episodes]
    assert all(np.abs(e.actions).max() <= 1 for e in episodes)  # FrankaKitchen-v1's action space
    rows = kitchen_labels.check(path)["next"]
    for row, done in zip(rows, completed, strict=True):
        assert sorted(row["native"]) == sorted(done)  # the native replay does what the recording did
        assert row["agree"] and sorted(row["pose"]) == sorted(done)
        assert row["hand_mean_mm"] < 30 and row["hand_max_mm"] < 100

    out = run("-m", "benchmarks.kitchen_labels", "--data", str(path), "--episodes", "1").stdout
    (line,) = [line for line in out.splitlines() if line.startswith("next: ")]
    assert "the same subtasks in 1/1 episodes (100%)" in line
    mean_mm = float(re.search(r"hand error ([\d.]+) mm on average", line).group(1))
    assert abs(mean_mm - rows[0]["hand_mean_mm"]) < 0.05  # the command's figures are check()'s
