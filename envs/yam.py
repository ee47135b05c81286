"""The real arm (paper Sec. IV-C): demonstrations recorded on the I2RT YAM by robot/record.py, for train.py --task yam.

Action manifold: Euclidean(7), a target of the six joint positions (rad) and the gripper opening in [0, 1]
(robot/yam.py's action space). Observations, To = 2 stacked: "state", the proprioception (j1..j6 and the
gripper opening, 7 numbers), and the two cameras "front" (Orbbec Femto Mega) and "wrist" (RealSense D405) as
(H, W, 3) uint8 frames at the size they were recorded at; --obs state keeps the proprioception only.
Chunks: Tp = 16 targets, the first Ta = 8 executed at the recording rate (10 Hz by default), as on Push-T.

The arm cannot be rolled out here: closed-loop evaluation is running deploy/arm.py on it. `evaluate`
scores a policy open loop instead, on the last --holdout episodes of the folder (--data, default data/yam), which training then leaves
out: at every Ta-th step of those episodes, the recorded observation stack in, a chunk out, and the mean
absolute error of its first Ta targets against the recorded actions (joints in rad, gripper opening).

Exports: TASKS (the "yam" Task), To, Tp, Ta, ACTION_MANIFOLD, EPOCHS, CAMERAS, load_episodes, training_data,
evaluate, table.
"""
import json
import pathlib

import numpy as np

import envs
from manifolds import Euclidean

To, Tp, Ta = 2, 16, 8
ACTION_MANIFOLD = Euclidean(7)
EPOCHS = 50  # untuned: no real demonstrations here to tune on
CAMERAS = ("front", "wrist")
FORMAT = "rmfp-yam-v1"
DEFAULT_DATA = "data/yam"


def load_episodes(folder):
    """(meta, episodes) of a folder written by robot/record.py; each episode a dict of arrays, checked."""
    folder = pathlib.Path(folder)
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"no recorded demonstrations at {folder} (no meta.json); record them with "
                                f"python -m robot.record --out {folder}")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    paths = sorted(folder.glob("episode_*.npz"))
    if not paths:
        raise FileNotFoundError(f"{folder} has no episode_*.npz; record some with python -m robot.record --out {folder}")
    size = tuple(meta["image_size"])
    episodes = []
    for path in paths:
        try:
            with np.load(path) as npz:
                episode = {key: npz[key] for key in npz.files}
        except Exception as error:
            raise ValueError(f"{path} is not a readable episode: {error}") from None
        for key in ("state", "action", *CAMERAS):
            if key not in episode:
                raise ValueError(f"{path} has no {key!r}")
        n = len(episode["state"])
        shapes = {"state": (n, 7), "action": (n, 7), **{c: (n, *size, 3) for c in CAMERAS}}
        for key, shape in shapes.items():
            if episode[key].shape != shape:
                raise ValueError(f"{path}: {key} must be {shape}, got {episode[key].shape}")
        if n == 0 or not (np.isfinite(episode["state"]).all() and np.isfinite(episode["action"]).all()):
            raise ValueError(f"{path}: empty, or state/action not finite")
        episodes.append(episode)
    return meta, episodes


def _split(options):
    meta, episodes = load_episodes(options.data)
    holdout = options.holdout
    if not 0 <= holdout < len(episodes):
        raise ValueError(f"--holdout {holdout} leaves no training episode of the {len(episodes)} recorded")
    return meta, episodes[:len(episodes) - holdout], episodes[len(episodes) - holdout:]


def stack(episodes, obs_kind):
    """(obs, actions (T, 7), episode_ends) of episodes concatenated: obs (T, 7) for "state", else {"state",
    "front", "wrist"}."""
    ends = np.cumsum([len(e["action"]) for e in episodes])
    actions = np.concatenate([e["action"] for e in episodes])
    state = np.concatenate([e["state"] for e in episodes])
    if obs_kind == "state":
        return state, actions, ends
    return {"state": state, **{c: np.concatenate([e[c] for e in episodes]) for c in CAMERAS}}, actions, ends


def training_data(options):
    """Every window of the training episodes of options.data: obs (N, To, 7) or a dict of (N, To, ...), chunks
    (N, Tp, 7)."""
    _, train, _ = _split(options)
    return envs.windows(*stack(train, options.obs), To, Tp)


def evaluate(policy, options):
    """Open-loop scores on the held-out episodes (see the module docstring); the arm itself: deploy/arm.py."""
    _, _, held_out = _split(options)
    if not held_out:
        raise ValueError("the real arm is evaluated by running it: python -m deploy.arm --ckpt PATH --can can0; "
                         "for an open-loop score on recorded episodes, train with --holdout K")
    obs, chunks = envs.windows(*stack(held_out, options.obs), To, Tp)
    ends = np.cumsum([len(e["state"]) for e in held_out])
    starts = np.concatenate([np.arange(start, end, Ta) for start, end in zip(np.r_[0, ends[:-1]], ends)])
    batch = {k: v[starts] for k, v in obs.items()} if isinstance(obs, dict) else obs[starts]
    chunk = np.asarray(policy(batch))[:, :Ta]  # (B, Ta, 7)
    error = np.abs(chunk - chunks[starts][:, :Ta])
    return {"joint_error": float(error[..., :6].mean()), "gripper_error": float(error[..., 6].mean()),
            "chunks": len(starts)}


def table(name, results):
    """Open-loop errors per NFE: mean |target - recorded action| of the executed Ta steps."""
    return envs.nfe_table(name, results, (("joints(rad)", "joint_error", 11, ".4f"),
                                          ("gripper", "gripper_error", 7, ".4f")))


TASKS = {"yam": envs.Task(
    "yam", ACTION_MANIFOLD, To, Tp, Ta, EPOCHS, data=DEFAULT_DATA, obs_kinds=("cameras", "state"),
    windows=training_data, evaluate=evaluate, table=table, holdout=True)}
