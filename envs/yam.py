"""The real arm (paper Sec. IV-C): demonstrations recorded on the I2RT YAM by robot/record.py, for train.py --task yam.

Action manifold: Euclidean(7), a target of the six joint positions (rad) and the gripper opening in [0, 1]
(robot/yam.py's action space). Observations, To = 2 stacked: "state", the proprioception (j1..j6 and the
gripper opening, 7 numbers), and the two cameras "front" (Orbbec Femto Mega) and "wrist" (RealSense D405) as
(H, W, 3) uint8 frames at the size they were recorded at; --yam-obs state keeps the proprioception only.
Chunks: Tp = 16 targets, the first Ta = 8 executed at the recording rate (10 Hz by default), as on Push-T.

The arm cannot be rolled out here: closed-loop evaluation is running robot/deploy.py on it. `evaluate`
scores a policy open loop instead, on the last --yam-holdout episodes of the folder, which training then leaves
out: at every Ta-th step of those episodes, the recorded observation stack in, a chunk out, and the mean
absolute error of its first Ta targets against the recorded actions (joints in rad, gripper opening).

Exports: To, Tp, Ta, ACTION_MANIFOLD, EPOCHS, CAMERAS, load_episodes, windows, training_data, evaluate, table.
"""
import json
import pathlib

import numpy as np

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


def windows(lengths, obs_horizon=To, horizon=Tp):
    """Index arrays of every window of consecutive episodes of the given lengths: at step k the observations
    k-To+1..k and the actions k..k+Tp-1, clamped to the episode; (N, To) and (N, Tp) into the concatenation."""
    obs_index, act_index, start = [], [], 0
    for n in lengths:
        k = np.arange(start, start + n)[:, None]
        obs_index.append(np.clip(k + np.arange(1 - obs_horizon, 1), start, start + n - 1))
        act_index.append(np.clip(k + np.arange(horizon), start, start + n - 1))
        start += n
    return np.concatenate(obs_index), np.concatenate(act_index)


def _split(args):
    meta, episodes = load_episodes(getattr(args, "yam_data", DEFAULT_DATA))
    holdout = getattr(args, "yam_holdout", 0)
    if not 0 <= holdout < len(episodes):
        raise ValueError(f"yam_holdout = {holdout} leaves no training episode of the {len(episodes)} recorded")
    return meta, episodes[:len(episodes) - holdout], episodes[len(episodes) - holdout:]


def stack(episodes, obs_kind):
    """(obs, actions (T, 7)) of episodes concatenated: obs (T, 7) for "state", else {"state", "front", "wrist"}."""
    if obs_kind not in ("cameras", "state"):
        raise ValueError(f"yam_obs must be 'cameras' (proprioception and both cameras) or 'state', got {obs_kind!r}")
    actions = np.concatenate([e["action"] for e in episodes])
    state = np.concatenate([e["state"] for e in episodes])
    if obs_kind == "state":
        return state, actions
    return {"state": state, **{c: np.concatenate([e[c] for e in episodes]) for c in CAMERAS}}, actions


def training_data(args):
    """Every window of the training episodes of args.yam_data: obs (N, To, 7) or a dict of (N, To, ...), chunks
    (N, Tp, 7)."""
    _, train, _ = _split(args)
    obs, actions = stack(train, getattr(args, "yam_obs", "cameras"))
    obs_index, act_index = windows([len(e["state"]) for e in train])
    if isinstance(obs, dict):
        return {k: v[obs_index] for k, v in obs.items()}, actions[act_index]
    return obs[obs_index], actions[act_index]


def evaluate(policy, args):
    """Open-loop scores on the held-out episodes (see the module docstring); the arm itself: robot/deploy.py."""
    _, _, held_out = _split(args)
    if not held_out:
        raise ValueError("the real arm is evaluated by running it: python -m robot.deploy --ckpt PATH --can can0; "
                         "for an open-loop score on recorded episodes, train with --yam-holdout K")
    obs, actions = stack(held_out, getattr(args, "yam_obs", "cameras"))
    obs_index, act_index = windows([len(e["state"]) for e in held_out])
    starts = np.concatenate([np.arange(s, s + len(e["state"]), Ta) for s, e in
                             zip(np.cumsum([0] + [len(e["state"]) for e in held_out[:-1]]), held_out)])
    batch = {k: v[obs_index[starts]] for k, v in obs.items()} if isinstance(obs, dict) else obs[obs_index[starts]]
    chunk = np.asarray(policy(batch))[:, :Ta]  # (B, Ta, 7)
    error = np.abs(chunk - actions[act_index[starts]][:, :Ta])
    return {"joint_error": float(error[..., :6].mean()), "gripper_error": float(error[..., 6].mean()),
            "chunks": len(starts)}


def table(name, results):
    """Open-loop errors per NFE: mean |target - recorded action| of the executed Ta steps."""
    head = "Method    " + "".join(f"| NFE {r['nfe']:<18}" for r in results)
    sub = "          " + "| joints(rad) gripper " * len(results)
    row = f"{name:<10}" + "".join(f"| {r['joint_error']:<11.4f} {r['gripper_error']:<7.4f} " for r in results)
    return "\n".join([head, sub, row])
