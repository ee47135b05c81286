"""Do the pose labels of joint-space kitchen demonstrations do what the joint actions did?

    python -m benchmarks.kitchen_labels --data <file or folder> [--episodes N] [--labels setpoint-step next ...]
    python -m benchmarks.kitchen_labels --expert N [--labels ...] [--results results]

Joint-space demonstrations (minari's, D4RL's, Diffusion Policy's arrays) are trained on as end-effector poses
(envs/kitchen_data.py, pose_labels): each step's label is the pose that forward kinematics gives for the step's
measured joints moved by the change of the native set point since the step before. For each episode this replays,
in FrankaKitchen-v1 from the episode's first observation,
- the native joint actions (native replay): each step's set point is the recorded measurement plus the recorded
  velocity times dt, as when the file was recorded (the environment adds its actions to its own noisy joint
  measurement; the recorded one is put in its place), and
- the pose labels through KitchenPoseEnv's controller (pose replay), closed loop on the environment's own noisy
  measurements, as a policy would run,
and reports whether the two complete the same subtasks, and the hand's error: the distance of the pose replay's
`end_effector` site from the native replay's after each step (mean and largest over the episode).
The start: both replays reset(seed = episode index), then set the simulator's joint and object positions from the
episode's first observation (noise and all), and the velocities too where the file holds them (minari's), zero
where it does not (D4RL's, Diffusion Policy's).

--expert N checks the scripted expert's own joint-space recording instead: episodes from reset(0 .. N-1), the
native joint actions that KitchenPoseEnv sent for its poses (info["native"]) written with the observations in
minari's layout to a temporary file (record_expert).

Labels compared (--labels): setpoint-step, the loaders' (the measured joints plus the set point's change, the
fingers' set point of the native action); next, the label before it (the next observed joints' pose, the same
fingers); next-fingers, next with the next observed fingers; after-next, the pose of the joints two frames ahead
with the loaders' fingers; target, the native action's set point for the arm too (the measured joints plus velocity
x dt, as the environment computes it). The figures: tests/test_kitchen_labels.py's docstring. --expert writes the
result file kitchen_labels.json to --results (benchmarks/results.py); --data prints only.

Exports: LABELS, record_expert, native_replay, pose_replay, check, Args, main.
"""
import dataclasses
import pathlib
import sys
import tempfile
import time

import numpy as np

from envs import kitchen, kitchen_data
from envs.kitchen_control import FINGER_MAX


def _poses(env, joints):
    poses = [env.controller.forward(q) for q in joints]
    return kitchen_data.to_action(np.array([p for p, _ in poses]), np.array([q for _, q in poses]),
                                  np.clip(joints[:, 7:9], 0, FINGER_MAX))


def _next(env, episode):
    """The pose of the next observed joints (the last step of an episode without a final observation: its own),
    the fingers' set point."""
    joints = episode.state[:, :9]
    following = joints[1:len(episode.actions) + 1]
    following = np.concatenate([following, joints[len(following):len(episode.actions)]])
    labels = kitchen_data.pose_labels(env.controller, episode)
    labels[:, :7] = _poses(env, following)[:, :7]
    return labels


def _next_fingers(env, episode):
    labels = _next(env, episode)
    following = np.minimum(np.arange(len(episode.actions)) + 1, len(episode.state) - 1)
    labels[:, 7:9] = 2 * episode.state[following, 7:9] / FINGER_MAX - 1  # to_action's finger coordinates
    return labels


def _after_next(env, episode):
    labels = kitchen_data.pose_labels(env.controller, episode)
    ahead = np.minimum(np.arange(len(episode.actions)) + 2, len(episode.state) - 1)
    labels[:, :7] = _poses(env, episode.state[ahead, :9])[:, :7]
    return labels


LABELS = {  # name -> (KitchenPoseEnv, JointEpisode) -> labels (T, 9) on A
    "setpoint-step": lambda env, episode: kitchen_data.pose_labels(env.controller, episode),
    "next": _next,
    "next-fingers": _next_fingers,
    "after-next": _after_next,
    "target": lambda env, episode: _poses(env, kitchen_data.native_setpoints(episode)),
}


def record_expert(path, seeds):
    """The expert's episodes from reset(seed), written to path as minari records FrankaKitchen-v1: observations
    (T+1, 59), the native joint actions (T, 9) that its poses became, rewards; the subtasks each completed."""
    import h5py

    from envs.experts.kitchen import expert_episode

    env, completed = kitchen.KitchenPoseEnv(), []
    with h5py.File(path, "w") as h5:
        for e, seed in enumerate(seeds):
            obs, poses, rewards, done, _ = expert_episode(seed)
            env.reset(seed=seed)
            natives = []
            for k, pose in enumerate(poses):  # the same poses from the same seed: the same run, and its native actions
                natives.append(env.step(pose)[4]["native"])
                if not np.allclose(env.raw, obs[k + 1], rtol=0, atol=1e-9):
                    raise RuntimeError(f"the expert's poses replayed from seed {seed} left its run at step {k}")
            h5[f"episode_{e}/observations/observation"], h5[f"episode_{e}/actions"] = obs, np.array(natives)
            h5[f"episode_{e}/rewards"] = rewards
            h5[f"episode_{e}/terminations"] = np.zeros(len(poses), bool)
            h5[f"episode_{e}/truncations"] = np.arange(1, len(poses) + 1) == len(poses)
            completed.append(list(done))
    return completed


def native_replay(env, episode, seed):
    """The episode's native actions from its first observation: (subtasks completed, hand positions (T, 3))."""
    env.reset_to(episode.state[0], episode.qvel, seed=seed)
    robot, hands = env.kitchen.robot_env, []
    for k, action in enumerate(episode.actions):
        robot._last_robot_qpos = episode.state[k, :9].copy()  # the measurement the recorded action was added to
        env.env.step(action)
        hands.append(env.ee_pose()[0])
    return list(env.kitchen.episode_task_completions), np.array(hands)


def pose_replay(env, episode, labels, seed):
    """The labels (T, 9) through the pose controller from the episode's first observation: (subtasks, hands (T, 3))."""
    env.reset_to(episode.state[0], episode.qvel, seed=seed)
    hands = []
    for label in labels:
        env.step(label)
        hands.append(env.ee_pose()[0])
    return list(env.completed), np.array(hands)


def check(path, episodes=0, labels=("setpoint-step",), noise=kitchen.NOISE_RATIO, progress=False):
    """Both replays of the first `episodes` (0: all) episodes at path, observation noise ratio `noise`:
    {label: [{"native", "pose": subtasks, "agree": bool, "hand_mean_mm", "hand_max_mm"} per episode]}."""
    from tqdm import tqdm

    data = kitchen_data.joint_episodes(path)
    data = data[:episodes] if episodes else data
    env = kitchen.KitchenPoseEnv(max(len(e.actions) for e in data) + 1, robot_noise_ratio=noise,
                                 object_noise_ratio=noise)
    report = {label: [] for label in labels}
    for seed, episode in enumerate(tqdm(data, desc="kitchen label replays", unit="episode", disable=not progress)):
        native, native_hands = native_replay(env, episode, seed)
        for label in labels:
            pose, pose_hands = pose_replay(env, episode, LABELS[label](env, episode), seed)
            error = 1000 * np.linalg.norm(pose_hands - native_hands, axis=1)
            report[label].append({"native": native, "pose": pose, "agree": sorted(native) == sorted(pose),
                                  "hand_mean_mm": float(error.mean()), "hand_max_mm": float(error.max())})
    return report


def _summary(label, rows):
    agree = sum(r["agree"] for r in rows)
    mean_mm, max_mm = np.mean([r["hand_mean_mm"] for r in rows]), max(r["hand_max_mm"] for r in rows)
    return (f"{label}: the same subtasks in {agree}/{len(rows)} episodes ({100 * agree / len(rows):.0f}%); hand error "
            f"{mean_mm:.1f} mm on average, {max_mm:.1f} mm at most; "
            f"{np.mean([len(r['native']) for r in rows]):.2f} subtasks per native replay")


@dataclasses.dataclass
class Args:
    data: str = ""
    """joint-space demonstrations: a minari or D4RL hdf5 file, or Diffusion Policy's folder"""
    episodes: int = 0
    """episodes to check, the first ones (0: all)"""
    labels: tuple[str, ...] = ("setpoint-step",)
    """labels to replay: setpoint-step (the loaders'), next, next-fingers, after-next, target"""
    noise: float = kitchen.NOISE_RATIO
    """observation noise ratio of both replays (robot and objects; 0.1 is the evaluation's)"""
    expert: int = 0
    """check the scripted expert's joint-space recording of this many episodes (seeds 0 ..) instead of --data"""
    results: str = "results"
    """folder of the result file kitchen_labels.json, written for --expert (benchmarks/results.py)"""


def main(argv=None):
    import cli

    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    unknown = set(args.labels) - set(LABELS)
    if unknown:
        raise ValueError(f"unknown labels {sorted(unknown)}; known: {', '.join(LABELS)}")
    if not args.data and not args.expert:
        raise ValueError("give --data (joint-space demonstrations) or --expert N (the expert's own, recorded here)")
    from benchmarks import results, runs as run_files

    start = time.time()
    with results.LoadSampler() as load, tempfile.TemporaryDirectory() as folder:
        data = args.data
        if args.expert:
            data = pathlib.Path(folder) / "expert_joint_space.hdf5"
            record_expert(data, range(args.expert))
        report = check(data, args.episodes, args.labels, args.noise, progress=True)
    for label, rows in report.items():
        for e, r in enumerate(rows):
            if not r["agree"]:
                print(f"  {label} episode {e}: native {r['native']}, pose {r['pose']}")
        print(_summary(label, rows))
    episodes = len(next(iter(report.values())))
    source = "the expert's joint-space recording" if args.expert else args.data
    print(f"{episodes} episodes of {source} in {time.time() - start:.0f} s")
    if args.expert:
        rows = [{"method": label, "nfe": None, "agree": 100 * float(np.mean([r["agree"] for r in rows])),
                 "agreed": int(sum(r["agree"] for r in rows)),
                 "hand_mean_mm": float(np.mean([r["hand_mean_mm"] for r in rows])),
                 "hand_max_mm": float(max(r["hand_max_mm"] for r in rows)),
                 "misses": [{"episode": e, "native": r["native"], "pose": r["pose"]}
                            for e, r in enumerate(rows) if not r["agree"]]} for label, rows in report.items()]
        budget = (f"the expert's joint-space recording from seeds 0-{args.expert - 1}, both replays at observation "
                  f"noise {args.noise}")
        notes = ["agree: the share of episodes whose pose replay completes the native replay's subtasks; hand: the "
                 "distance of the pose replay's end_effector site from the native replay's after each step, its mean "
                 "over steps averaged over episodes, and its largest."]
        path = results.record(
            "kitchen_labels", rows=rows, metrics=[results.Metric("agreed", "episodes agreeing", "d"),
                                                  results.Metric("agree", "agree %", ".0f"),
                                                  results.Metric("hand_mean_mm", "hand mean mm", ".1f"),
                                                  results.Metric("hand_max_mm", "hand max mm", ".0f")],
            commands=[run_files.command_line("kitchen_labels", argv)], seeds=list(range(args.expert)),
            budget=budget, code=["envs/kitchen.py", "envs/kitchen_data.py", "envs/kitchen_control.py",
                                 "envs/experts/kitchen.py", "benchmarks/kitchen_labels.py"], episodes=episodes,
            timing=load.summary(),
            notes=notes, results=run_files.results_folder(args.results))
        print(f"written: {path}")


if __name__ == "__main__":
    import cli

    cli.run(main)
