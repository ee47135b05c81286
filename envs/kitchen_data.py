"""Franka Kitchen's data: the observation's layout, the coordinates of the action manifold A = R^3 x S^3 x R^2
(envs/kitchen.py describes both), the demonstration files read into joint space, and the end-effector pose labels of
their actions. envs/kitchen.py builds its environment on this module.

Demonstrations: `load_minari` reads minari's `main_data.hdf5` (episode_N/{observations/observation,
actions, rewards, terminations, truncations}); `load_d4rl` reads D4RL's flat kitchen hdf5 (observations
(N, 60), actions (N, 9), terminals, and timeouts where present); `load_dp_arrays` reads Diffusion Policy's low-dim
kitchen folder (DP_FILES); `load_demonstrations` picks by the path. All three hold joint space (`joint_episodes`:
observed states, native joint actions) and make each step's action an end-effector pose (`pose_labels`): forward
kinematics of the step's measured joints moved by the change of the native set point since the step before
(`native_setpoints`: the measurement plus 2 a dt, as the environment computes it), with the fingers' set point.
The pose controller adds each step's IK step to its own set point, so these labels make it send the recorded set
points again; the pose of the next observed joints, the label before, trails them by the controller's lag and by
the push a contact needs. `python -m benchmarks.kitchen_labels` checks that the labels, replayed through the
controller, complete the subtasks that the joint actions do: on the seven-subtask expert's own recording
(--expert 40, results/kitchen_labels.json), 39/40 episodes (the miss: a kettle), against 26/40 for the next frame's
pose (its misses microwaves, hinge doors, kettles, a light switch).
Our expert's own file (python -m envs.experts.kitchen) is in minari's layout with the commanded poses as actions
already, which `load_minari` takes as they are.

Exports: STATE, VELOCITY, WORKSPACE_CENTRE, WORKSPACE_SCALE, to_action, from_action, pin_quaternions,
state_observation, DP_FILES, CONTROL_DT, ROBOT_POS_BOUND, JointEpisode, native_setpoints, finger_targets, pose_labels,
joint_episodes, load_minari, load_d4rl, load_dp_arrays, load_demonstrations, episodes_to_arrays.
"""
import collections
import pathlib

import gymnasium
import numpy as np
import torch

from envs.kitchen_control import FINGER_MAX, PoseController
from manifolds import pin_sign

WORKSPACE_CENTRE, WORKSPACE_SCALE = np.array([-0.35, 0.45, 2.2]), 0.25
STATE = np.r_[0:9, 18:39]  # joint and object positions in FrankaKitchen-v1's 59-number observation
VELOCITY = np.r_[9:18, 39:59]  # and their velocities

DP_FILES = ("observations_seq.npy", "actions_seq.npy", "existence_mask.npy")
CONTROL_DT = 0.08  # s: FrankaKitchen-v1's control step (40 x 2 ms), over which a native action's velocity acts
ROBOT_POS_BOUND = np.array([[-2.9, 2.9], [-1.8, 1.8], [-2.9, 2.9], [-3.1, 0.0], [-2.9, 2.9], [0.0, 3.8], [-2.9, 2.9],
                            [0.0, 0.04], [0.0, 0.04]])  # FrankaKitchen-v1's robot_pos_bound: it clips set points there


def to_action(position, quaternion, fingers):
    """(..., 3) site positions (m), (..., 4) quaternions, (..., 2) finger joints (m) -> (..., 9) points of A."""
    u = (np.asarray(position, float) - WORKSPACE_CENTRE) / WORKSPACE_SCALE
    q = np.asarray(quaternion, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([u, q, 2 * np.asarray(fingers, float) / FINGER_MAX - 1], -1)


def from_action(action):
    """(..., 9) points of A -> position (m), unit quaternion, finger joints (m); the inverse of to_action."""
    a = np.asarray(action, float)
    q = a[..., 3:7] / np.maximum(np.linalg.norm(a[..., 3:7], axis=-1, keepdims=True), 1e-12)
    return WORKSPACE_CENTRE + WORKSPACE_SCALE * a[..., :3], q, (a[..., 7:9] + 1) * FINGER_MAX / 2


def pin_quaternions(quaternions):
    """Quaternions (N, 4) of either sign -> the same rotations on the hemisphere of their Frechet mean, and
    that mean (manifolds.pin_sign: neither depends on the order or the signs that forward kinematics returned)."""
    q, mean = pin_sign(torch.as_tensor(np.asarray(quaternions, float)))
    return q.numpy(), mean.numpy()


def state_observation(observation):
    """FrankaKitchen-v1's observation (..., 59) -> the 30 joint and object positions."""
    return np.asarray(observation, float)[..., STATE]


JointEpisode = collections.namedtuple("JointEpisode", "state actions qvel")
JointEpisode.__doc__ = """A joint-space demonstration: state (L, 30) the observed joint and object positions, actions
(T, 9) FrankaKitchen-v1's native joint actions, qvel (29,) the observed velocities at the start, or None where the file
has none. L = T + 1 where the file holds the observation after the last action (minari's), else L = T."""


def native_setpoints(episode):
    """The joint set points (T, 9) of a JointEpisode's native actions, as FrankaKitchen-v1 (and D4RL's env)
    computes them: the measured joints plus 2 a x 0.08 s, within ROBOT_POS_BOUND (its velocity bound, 10 rad/s,
    never binds: 2 a is at most 2)."""
    velocity = 2 * np.clip(episode.actions, -1, 1)
    return np.clip(episode.state[:len(episode.actions), :9] + velocity * CONTROL_DT, *ROBOT_POS_BOUND.T)


def finger_targets(episode):
    """The fingers' set points (T, 2) of a JointEpisode's native actions (native_setpoints), within [0, 0.04] m."""
    return native_setpoints(episode)[:, 7:9]


def pose_labels(controller, episode):
    """A JointEpisode's actions (T, 9) on A. Each step's arm label is the site pose of the step's measured joints
    moved by the change of the native set point since the step before (the first step's: the set point itself),
    q_k + (c_k - c_(k-1)): PoseController.native_action adds the IK step IK(label) - q_k to its last set point, so
    replayed from the same measurements it sends c_k again. The fingers' label is their set point (where the
    fingers were sent, which keeps a grasp's squeeze; where they got to does not)."""
    measured, setpoints = episode.state[:len(episode.actions), :9], native_setpoints(episode)
    joints = measured + setpoints - np.concatenate([measured[:1], setpoints[:-1]])
    poses = [controller.forward(q) for q in joints]
    return to_action(np.array([p for p, _ in poses]), np.array([q for _, q in poses]), setpoints[:, 7:9])


def _controller():
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    return PoseController(gymnasium.make("FrankaKitchen-v1", disable_env_checker=True).unwrapped.model)


def _labelled(episodes):
    """JointEpisodes -> [(obs (T, 30), actions (T, 9) on A)]."""
    controller = _controller() if episodes else None
    return [(e.state[:len(e.actions)], pose_labels(controller, e)) for e in episodes]


def _read(h5, key, path):
    if key not in h5:
        raise ValueError(f"{path} has no {key!r}")
    return np.asarray(h5[key][()])


def _read_minari(path):
    """Whether the file's actions are poses (our expert's attrs), and its episodes [(observation (T+1, 59),
    actions (T, 9))] in episode order."""
    import h5py

    episodes = []
    with h5py.File(path, "r") as h5:
        names = sorted((k for k in h5 if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise ValueError(f"{path} has no episode_N groups (minari's layout)")
        for name in names:
            obs = _read(h5, f"{name}/observations/observation", path).astype(np.float64)
            actions = _read(h5, f"{name}/actions", path).astype(np.float64)
            if obs.ndim != 2 or obs.shape[1] != 59 or actions.shape != (len(obs) - 1, 9):
                raise ValueError(f"{path}: {name}/observations/observation must be (T+1, 59) and {name}/actions "
                                 f"(T, 9), got {obs.shape} and {actions.shape}")
            episodes.append((obs, actions))
        return h5.attrs.get("actions") == "pose", episodes


def _read_d4rl(path):
    """JointEpisodes of a D4RL kitchen hdf5 (no final observations, no velocities)."""
    import h5py

    with h5py.File(path, "r") as h5:
        obs, actions = _read(h5, "observations", path).astype(np.float64), _read(h5, "actions", path)
        terminals = _read(h5, "terminals", path).astype(bool)
        timeouts = _read(h5, "timeouts", path).astype(bool) if "timeouts" in h5 else np.zeros_like(terminals)
    n = len(obs)
    shapes_fit = obs.ndim == 2 and obs.shape[1] == 60 and actions.shape == (n, 9)
    if not (shapes_fit and terminals.shape == timeouts.shape == (n,)):
        raise ValueError(f"{path}: observations must be (N, 60), actions (N, 9), terminals and timeouts (N,), got "
                         f"{obs.shape}, {actions.shape}, {terminals.shape} and {timeouts.shape}")
    ends = terminals | timeouts
    ends[-1] = True
    starts = np.r_[0, np.flatnonzero(ends)[:-1] + 1]
    return [JointEpisode(obs[a:b, :30], actions[a:b].astype(np.float64), None)
            for a, b in zip(starts, np.flatnonzero(ends) + 1)]


def _read_dp(folder):
    """JointEpisodes of Diffusion Policy's low-dim kitchen arrays (no final observations, no velocities)."""
    folder = pathlib.Path(folder)
    for name in DP_FILES:
        if not (folder / name).is_file():
            raise ValueError(f"{folder} has no {name} (Diffusion Policy's kitchen arrays: {', '.join(DP_FILES)})")
    obs, actions, mask = (np.load(folder / name) for name in DP_FILES)
    if obs.ndim != 3 or obs.shape[2] != 60:
        raise ValueError(f"{folder / DP_FILES[0]}: observations must be (N, T, 60), got {obs.shape}")
    if actions.shape != (*obs.shape[:2], 9):
        raise ValueError(f"{folder / DP_FILES[1]}: actions must be (N, T, 9) beside observations {obs.shape}, "
                         f"got {actions.shape}")
    if mask.shape != obs.shape[:2] or not np.isin(mask, (0, 1)).all():
        raise ValueError(f"{folder / DP_FILES[2]}: existence_mask must be (N, T) of 0 and 1 beside observations "
                         f"{obs.shape}, got {mask.shape} {mask.dtype}")
    lengths = mask.sum(1).astype(int)
    steps = np.arange(mask.shape[1])
    bad = np.flatnonzero((mask.astype(bool) != (steps < lengths[:, None])).any(1) | (lengths == 0))
    if len(bad):
        raise ValueError(f"{folder / DP_FILES[2]}: existence_mask row {bad[0]} is not one or more real steps followed "
                         f"by padding (Diffusion Policy keeps the first mask.sum() steps of each row)")
    return [JointEpisode(obs[i, :n, :30].astype(np.float64), actions[i, :n].astype(np.float64), None)
            for i, n in enumerate(lengths)]


def _kind(path):
    """'dp' (a folder of Diffusion Policy's arrays), 'd4rl' (flat hdf5 arrays) or 'minari' (episode_N groups)."""
    import h5py

    path = pathlib.Path(path)
    if path.is_dir():
        return "dp"
    if not path.exists():
        raise FileNotFoundError(f"no Franka Kitchen demonstrations at {path}; generate them with "
                                f"python -m envs.experts.kitchen --out {path}")
    try:
        with h5py.File(path, "r") as h5:
            return "d4rl" if "observations" in h5 and not isinstance(h5["observations"], h5py.Group) else "minari"
    except OSError as error:
        raise ValueError(f"{path} is not a readable hdf5 file: {error}") from None


def joint_episodes(path):
    """The JointEpisodes of a joint-space source: a minari file, a D4RL file or Diffusion Policy's folder."""
    kind = _kind(path)
    if kind != "minari":
        return _read_dp(path) if kind == "dp" else _read_d4rl(path)
    poses, episodes = _read_minari(path)
    if poses:
        raise ValueError(f"{path} holds commanded poses (our expert's file), not joint actions")
    return [JointEpisode(state_observation(obs), actions, obs[0, VELOCITY]) for obs, actions in episodes]


def load_minari(path):
    """Episodes [(obs (T, 30), actions (T, 9) on A)] of a minari Franka Kitchen main_data.hdf5, or of our
    expert's file in that layout (whose actions are the commanded poses already)."""
    poses, episodes = _read_minari(path)
    if poses:
        return [(state_observation(obs[:-1]), actions) for obs, actions in episodes]
    return _labelled([JointEpisode(state_observation(obs), actions, None) for obs, actions in episodes])


def load_d4rl(path):
    """Episodes [(obs (T, 30), actions (T, 9) on A)] of a D4RL kitchen hdf5: observations (N, 60) (joints 9,
    objects 21, goal 30), actions (N, 9) joint velocities, terminals (N,) and, where the file has them, timeouts
    (N,) ending the episodes (D4RL's loader takes timeouts as optional; its kitchen generator writes none)."""
    return _labelled(_read_d4rl(path))


def load_dp_arrays(folder):
    """Episodes [(obs (T, 30), actions (T, 9) on A)] of Diffusion Policy's low-dim kitchen folder:
    observations_seq.npy (N, T, 60) float32 as D4RL's rows, actions_seq.npy (N, T, 9) joint velocities,
    existence_mask.npy (N, T), 1 on the first mask.sum() steps of a row (its real steps), 0 on the padding after
    (its kitchen_lowdim_dataset.py reads axis 0 as the episodes; BET's loaders of files of these names swap the first
    two axes first: a file in that layout fails the mask check unless its episodes run longest first)."""
    return _labelled(_read_dp(folder))


def load_demonstrations(path):
    """The episodes of a kitchen hdf5 file in minari's layout (episode_N groups) or D4RL's (flat arrays), or of
    a folder of Diffusion Policy's arrays."""
    return {"dp": load_dp_arrays, "d4rl": load_d4rl, "minari": load_minari}[_kind(path)](path)


def episodes_to_arrays(episodes):
    """Episodes -> obs (N, 30), actions (N, 9) with their quaternions pinned to one hemisphere, episode_ends (E,)."""
    obs = np.concatenate([o for o, _ in episodes])
    actions = np.concatenate([a for _, a in episodes])
    actions[:, 3:7], _ = pin_quaternions(actions[:, 3:7])
    return obs, actions, np.cumsum([len(o) for o, _ in episodes])
