"""Demonstrations in LeRobot's dataset format (v3.0, and v2.1), for train.py --task lerobot --data DIR (issue 21).

--data names the dataset folder and, after a '#', the action manifold A: `DIR` alone takes the action
feature as R^n; `DIR#action=R6xS3xR1` splits it, in order, into blocks R^k (Euclidean) and S^k (unit vectors
of k + 1 coordinates, normalised on reading). An S3 block is read as a unit quaternion, whose sign is
arbitrary: every quaternion is pinned to the hemisphere of the training episodes' Frechet mean, the rule of
envs/kitchen.py (Sec. III-C). --obs state feeds observation.state; --obs cameras (the default) adds every
video feature, decoded with PyAV at the size it was recorded at, under the name that follows
observation.images. or observation. (dots made underscores). To = 2, Tp = 16, Ta = 8, as on the arm.

The format (meta/info.json, the parquet files, the videos) is read by envs/lerobot_format.py.

`evaluate` scores open loop on the last --holdout episodes, as envs/yam.py: at every Ta-th step a chunk from
the recorded observations, against the recorded actions: the mean |error| of the Euclidean coordinates (the
dataset's units) and the mean geodesic distance of the spherical blocks (rad; up to sign for quaternions).

Exports: TASKS (the "lerobot" Task: its action manifold, action_manifold(options), is named in --data),
To, Tp, Ta, parse_data, parse_manifold, pin_quaternions, training_data,
evaluate, table.
"""
import pathlib

import numpy as np
import torch

import envs
from envs.lerobot_format import feature, load_episodes, read_info
from manifolds import Euclidean, Product, Sphere, flip_to_hemisphere, pin_sign

To, Tp, Ta = 2, 16, 8
EPOCHS = 50  # untuned, as the arm's


def parse_data(data):
    """'DIR[#action=SPEC]' -> (the dataset folder, SPEC or None)."""
    folder, _, spec = str(data).partition("#")
    if not spec:
        return pathlib.Path(folder), None
    key, _, value = spec.partition("=")
    if key != "action" or not value:
        raise ValueError(f"--data {data}: after '#' give action=SPEC, e.g. {folder}#action=R3xS3xR1")
    return pathlib.Path(folder), value


def parse_manifold(spec, dim, where):
    """SPEC ('R3xS3xR1', None for R^dim) -> (A, blocks): blocks [(kind 'R' or 'S', slice of the action)]."""
    if spec is None:
        return Euclidean(dim), [("R", slice(0, dim))]
    factors, blocks, start = [], [], 0
    for token in spec.split("x"):
        if len(token) < 2 or token[0] not in "RS" or not token[1:].isdigit() or int(token[1:]) < 1:
            raise ValueError(f"{where}: action={spec}: {token!r} is not R<k> or S<k> (blocks joined by x)")
        k = int(token[1:])
        factors.append(Euclidean(k) if token[0] == "R" else Sphere(k))
        size = factors[-1].ambient_dim
        blocks.append((token[0], slice(start, start + size)))
        start += size
    if start != dim:
        raise ValueError(f"{where}: action={spec} has {start} coordinates, the action feature {dim}")
    return (factors[0] if len(factors) == 1 else Product(*factors)), blocks


def pin_quaternions(actions, blocks, mean=None):
    """actions (N, D) with each S3 block normalised and flipped onto the hemisphere of its Frechet mean (computed
    here when `mean` is None, manifolds.pin_sign); other sphere blocks normalised. Returns
    (actions, means), the means a list per S3 block."""
    actions, means = actions.copy(), []
    for kind, block in blocks:
        if kind != "S":
            continue
        x = actions[:, block]
        actions[:, block] = x / np.linalg.norm(x, axis=1, keepdims=True)
        if block.stop - block.start == 4:
            q = torch.as_tensor(actions[:, block])
            if mean is None:
                q, centre = pin_sign(q)
            else:
                centre = torch.as_tensor(mean[len(means)])
                q = flip_to_hemisphere(q, centre)
            actions[:, block] = q.numpy()
            means.append(centre.numpy())
    return actions, means


def _check_spheres(actions, blocks, where):
    for kind, block in blocks:
        norms = np.linalg.norm(actions[:, block], axis=1)
        if kind == "S" and np.abs(norms - 1).max() > 1e-2:
            raise ValueError(f"{where}: action[{block.start}:{block.stop}] is named S{block.stop - block.start - 1} "
                             f"but its norms run {norms.min():.3g}..{norms.max():.3g}, not 1")


class Data:
    """A dataset as the task reads it: its folder, action manifold, blocks and the episodes split for --holdout."""

    def __init__(self, options):
        self.folder, spec = parse_data(options.data)
        self.info, episodes = load_episodes(self.folder, cameras=options.obs == "cameras")
        self.manifold, self.blocks = parse_manifold(spec, episodes[0]["action"].shape[1], f"--data {options.data}")
        if options.obs == "cameras" and set(episodes[0]) == {"action", "state"}:
            images = [k for k, f in self.info["features"].items() if f.get("dtype") == "image"]
            raise ValueError(f"{self.folder}/meta/info.json has no video feature" + (
                f" (its image features {', '.join(images)}, PNG in parquet, are not read)" if images else "")
                + "; train with --obs state")
        for episode in episodes:
            _check_spheres(episode["action"], self.blocks, f"{self.folder}")
        if not 0 <= options.holdout < len(episodes):
            raise ValueError(f"--holdout {options.holdout} leaves no training episode of the {len(episodes)} in "
                             f"{self.folder}")
        cut = len(episodes) - options.holdout
        train = np.concatenate([e["action"] for e in episodes[:cut]])
        _, self.means = pin_quaternions(train, self.blocks)
        for episode in episodes:
            episode["action"] = pin_quaternions(episode["action"], self.blocks, self.means)[0]
        self.train, self.held_out, self.obs = episodes[:cut], episodes[cut:], options.obs

    def windows(self, episodes):
        """(obs, chunks) of every window of episodes: obs (N, To, d) or {"state", camera: (N, To, H, W, 3)}."""
        ends = np.cumsum([len(e["action"]) for e in episodes])
        stacked = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
        actions = stacked.pop("action")
        obs = stacked["state"] if self.obs == "state" else stacked
        return envs.windows(obs, actions, ends, To, Tp)


def training_data(options):
    """Every window of the training episodes: obs (N, To, d) or a dict of (N, To, ...), chunks (N, Tp, D)."""
    return _windows(options)


def _windows(options):
    data = Data(options)
    return data.windows(data.train)


def evaluate(policy, options):
    """Open-loop scores on the held-out episodes (see the module docstring)."""
    data = Data(options)
    if not data.held_out:
        raise ValueError("--task lerobot is scored open loop on held-out episodes: train with --holdout K")
    obs, chunks = data.windows(data.held_out)
    ends = np.cumsum([len(e["action"]) for e in data.held_out])
    starts = np.concatenate([np.arange(start, end, Ta) for start, end in zip(np.r_[0, ends[:-1]], ends)])
    batch = {k: v[starts] for k, v in obs.items()} if isinstance(obs, dict) else obs[starts]
    chunk, recorded = np.asarray(policy(batch))[:, :Ta], chunks[starts][:, :Ta]  # (B, Ta, D) each
    euclidean, spherical = [], []
    for kind, block in data.blocks:
        a, b = chunk[..., block], recorded[..., block]
        if kind == "R":
            euclidean.append(np.abs(a - b).reshape(-1))
            continue
        a = torch.as_tensor(a / np.linalg.norm(a, axis=-1, keepdims=True))
        b = torch.as_tensor(b)
        if block.stop - block.start == 4:  # q and -q are one rotation
            a = flip_to_hemisphere(a, b)
        spherical.append(Sphere(block.stop - block.start - 1).dist(a, b).numpy().reshape(-1))
    mean = lambda parts: float(np.concatenate(parts).mean()) if parts else float("nan")  # noqa: E731
    return {"euclidean_error": mean(euclidean), "sphere_error": mean(spherical), "chunks": len(starts)}


def table(name, results):
    """Open-loop errors per NFE: mean |error| of the Euclidean coordinates, geodesic error of the spheres (rad)."""
    columns = (("R^k |err|", "euclidean_error", 9, ".4f"), ("S^k (rad)", "sphere_error", 9, ".4f"),
               ("chunks", "chunks", 6, "d"))
    return envs.nfe_table(name, results, tuple(c for c in columns if not np.isnan(results[0][c[1]])))


def action_manifold(options):
    """The action manifold that --data names (DIR#action=SPEC), from meta/info.json's action shape alone."""
    folder, spec = parse_data(options.data)
    info = read_info(folder)
    return parse_manifold(spec, feature(info, folder, "action")["shape"][0], f"--data {options.data}")[0]


class LeRobotTask(envs.Task):
    """envs.Task whose --data is a folder with the action manifold after a '#'."""

    def check_data(self, options):
        folder, _ = parse_data(options.data)
        if not folder.exists():
            raise FileNotFoundError(f"--data {options.data}: no such folder {folder}")


TASKS = {"lerobot": LeRobotTask(
    "lerobot", None, To, Tp, Ta, EPOCHS, data="data/lerobot", obs_kinds=("cameras", "state"),
    windows=training_data, evaluate=evaluate, table=table, holdout=True, manifold_of=action_manifold)}
