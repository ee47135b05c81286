"""Demonstrations in LeRobot's dataset format (v3.0, and v2.1), for train.py --task lerobot --data DIR (issue 21).

--data names the dataset folder and, after a '#', the action manifold A: `DIR` alone takes the action
feature as R^n; `DIR#action=R6xS3xR1` splits it, in order, into blocks R^k (Euclidean) and S^k (unit vectors
of k + 1 coordinates, normalised on reading). An S3 block is read as a unit quaternion, whose sign is
arbitrary: every quaternion is pinned to the hemisphere of the training episodes' Frechet mean, the rule of
envs/kitchen.py (Sec. III-C). --obs state feeds observation.state; --obs cameras (the default) adds every
video feature, decoded with PyAV at the size it was recorded at, under the name that follows
observation.images. or observation. (dots made underscores). To = 2, Tp = 16, Ta = 8, as on the arm.

The layout read, every path from meta/info.json's templates (LeRobot's own names; v3.0 first):

    meta/info.json      codebase_version, fps, chunks_size, data_path, video_path,
                        features {name: {dtype, shape, names}} with action, observation.state and the videos
    meta/episodes/chunk-CCC/file-FFF.parquet   a row per episode: episode_index, length, data/chunk_index,
                        data/file_index, dataset_from_index, dataset_to_index, and per video feature K
                        videos/K/chunk_index, videos/K/file_index, videos/K/from_timestamp
    data/chunk-CCC/file-FFF.parquet            a row per frame: action, observation.state (lists of floats),
                        timestamp, frame_index, episode_index, index, task_index; episodes share files
    videos/K/chunk-CCC/file-FFF.mp4            camera K, episodes one after another: the frame of a row is the
                        one shown at from_timestamp + timestamp (to LeRobot's tolerance, 1e-4 s)
    v2.1: meta/episodes.jsonl (episode_index, length) and a parquet and an mp4 per episode at data_path and
                        video_path (episode_chunk = episode_index // chunks_size), each video from 0 s.

`evaluate` scores open loop on the last --holdout episodes, as envs/yam.py: at every Ta-th step a chunk from
the recorded observations, against the recorded actions: the mean |error| of the Euclidean coordinates (the
dataset's units) and the mean geodesic distance of the spherical blocks (rad; up to sign for quaternions).

Exports: TASKS (the "lerobot" Task: its action manifold, action_manifold(options), is named in --data),
To, Tp, Ta, parse_data, parse_manifold, read_info, load_episodes, camera_name, pin_quaternions, training_data,
evaluate, table.
"""
import json
import pathlib

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

import envs
from manifolds import Euclidean, Product, Sphere, flip_to_hemisphere, pin_sign

To, Tp, Ta = 2, 16, 8
EPOCHS = 50  # untuned, as the arm's
TOLERANCE_S = 1e-4  # LeRobot's default tolerance between a row's timestamp and its video frame
IMAGE_PREFIX = "observation.images."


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


def read_info(folder):
    """meta/info.json of a LeRobot dataset, its version checked."""
    path = pathlib.Path(folder) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; --data must be a LeRobot dataset folder (meta/info.json, "
                                "data/, videos/)")
    try:
        info = json.loads(path.read_text())
    except ValueError as error:
        raise ValueError(f"{path} is not JSON: {error}") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith(("v3.", "v2.")):
        raise ValueError(f"{path}: codebase_version {version!r}; LeRobot datasets v2.1 and v3.0 are read")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise ValueError(f"{path} has no {key!r}")
    return info


def _feature(info, folder, name):
    feature = info["features"].get(name)
    if feature is None:
        raise ValueError(f"{folder}/meta/info.json has no feature {name!r} (it has {', '.join(info['features'])})")
    return feature


def _episode_rows(folder, info):
    """One dict per episode: episode_index, length and, in v3, the columns that locate its rows and frames."""
    if info["codebase_version"].startswith("v2."):
        path = folder / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file (a v2.1 dataset lists its episodes there)")
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    paths = sorted((folder / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not paths:
        raise FileNotFoundError(f"{folder}/meta/episodes/ has no chunk-*/file-*.parquet")
    rows = []
    for path in paths:
        table = _read_parquet(path)
        rows += [{k: v for k, v in row.items() if not k.startswith("stats/")} for row in table.to_pylist()]
    return sorted(rows, key=lambda row: row["episode_index"])


def _read_parquet(path, columns=None):
    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except Exception as error:  # a missing column is a KeyError or ArrowInvalid, a broken file ArrowInvalid
        raise ValueError(f"{path} cannot be read{' with columns ' + ', '.join(columns) if columns else ''}: "
                         f"{error}") from None


def _vectors(table, name, shape, path):
    """A column of (nested) lists or of scalars -> (rows, *shape) float64, every row's length checked."""
    if name not in table.column_names:
        raise ValueError(f"{path} has no column for the feature {name!r}")
    values, lengths = table.column(name).combine_chunks(), []
    while pa.types.is_list(values.type) or pa.types.is_large_list(values.type) or \
            pa.types.is_fixed_size_list(values.type):
        found = set(pc.list_value_length(values).to_pylist())
        lengths.append(found.pop() if len(found) == 1 else sorted(found))
        values = values.flatten()
    if lengths != list(shape) and not (not lengths and list(shape) in ([], [1])):
        raise ValueError(f"{path}: the rows of the feature {name!r} have lengths {lengths}, meta/info.json gives it "
                         f"the shape {list(shape)}")
    return np.asarray(values.to_numpy(zero_copy_only=False), float).reshape(len(table), *shape)


def _decode(path, name):
    """All frames of an mp4 -> (times (F,) s, frames (F, H, W, 3) uint8)."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            times, frames = [], []
            for frame in container.decode(stream):
                times.append(float(frame.pts * stream.time_base))
                frames.append(frame.to_ndarray(format="rgb24"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file (the video of the feature {name!r})") from None
    except Exception as error:
        raise ValueError(f"{path}: the video of the feature {name!r} cannot be decoded: {error}") from None
    if not frames:
        raise ValueError(f"{path}: the video of the feature {name!r} has no frame")
    return np.array(times), np.stack(frames)


def _frames_at(decoded, wanted, path, name):
    """The decoded frames shown at the times `wanted` (s), each within TOLERANCE_S of one."""
    times, frames = decoded
    order = np.argsort(times)
    times, frames = times[order], frames[order]
    after = np.clip(np.searchsorted(times, wanted), 0, len(times) - 1)
    before = np.clip(after - 1, 0, None)
    nearest = np.where(np.abs(times[before] - wanted) < np.abs(times[after] - wanted), before, after)
    off = np.abs(times[nearest] - wanted)
    if off.max() > TOLERANCE_S:
        k = int(np.argmax(off > TOLERANCE_S))
        raise ValueError(f"{path}: the feature {name!r} has no frame at {wanted[k]:.4f} s (the nearest is "
                         f"{times[nearest[k]]:.4f} s); the video and the data's timestamps disagree")
    return frames[nearest]


def camera_name(feature):
    """observation.images.front -> front, observation.image -> image: the name train.py's encoder gives the camera
    (a network's module names take no dots)."""
    for prefix in (IMAGE_PREFIX, "observation."):
        if feature.startswith(prefix):
            return feature[len(prefix):].replace(".", "_")
    return feature.replace(".", "_")


def load_episodes(folder, cameras=True):
    """(info, episodes) of a LeRobot dataset: each episode {"action": (T, D), "state": (T, d), camera: (T, H, W,
    3) uint8 for each video feature when cameras}, every length and shape checked against meta/info.json."""
    folder = pathlib.Path(folder)
    info = read_info(folder)
    action_shape = tuple(_feature(info, folder, "action")["shape"])
    state_shape = tuple(_feature(info, folder, "observation.state")["shape"])
    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"] if cameras else []
    v2 = info["codebase_version"].startswith("v2.")
    chunks_size = info.get("chunks_size", 1000)
    columns = ["action", "observation.state", "timestamp", "episode_index"]
    tables, decoded, episodes = {}, {}, []
    for row in _episode_rows(folder, info):
        index, length = int(row["episode_index"]), int(row["length"])
        if v2:
            where = {"episode_chunk": index // chunks_size, "episode_index": index}
            path, start = folder / info["data_path"].format(**where), 0
        else:
            path = folder / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                     file_index=row["data/file_index"])
            start = int(row["dataset_from_index"])
        if path not in tables:  # v3 locates an episode's rows by their global index, from the file's first
            table = _read_parquet(path, columns if v2 else [*columns, "index"])
            tables[path] = table, 0 if v2 else int(table.column("index").to_numpy().min())
        table, first = tables[path]
        rows = table.slice(max(start - first, 0), length)
        episode_column = rows.column("episode_index").to_numpy()
        if len(rows) != length or (episode_column != index).any():
            raise ValueError(f"{path}: episode {index} should have {length} rows from index {start} (meta/episodes), "
                             f"found {int((episode_column == index).sum())}; the lengths do not match")
        episode = {"action": _vectors(rows, "action", action_shape, path).reshape(length, -1),
                   "state": _vectors(rows, "observation.state", state_shape, path).reshape(length, -1)}
        timestamps = rows.column("timestamp").to_numpy().astype(float)
        for key in videos:
            if v2:
                video = folder / info["video_path"].format(episode_chunk=index // chunks_size, video_key=key,
                                                           episode_index=index)
                origin = 0.0
            else:
                if f"videos/{key}/chunk_index" not in row:
                    raise ValueError(f"{folder}/meta/episodes has no videos/{key}/chunk_index for the feature {key!r}")
                video = folder / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                           file_index=row[f"videos/{key}/file_index"])
                origin = float(row[f"videos/{key}/from_timestamp"])
            if video not in decoded:
                decoded[video] = _decode(video, key)
            frames = _frames_at(decoded[video], origin + timestamps, video, key)
            expected = _image_shape(info["features"][key])
            if expected is not None and frames.shape[1:] != expected:
                raise ValueError(f"{video}: the feature {key!r} has frames {frames.shape[1:]}, meta/info.json says "
                                 f"{expected}")
            episode[camera_name(key)] = frames
        for key in ("action", "state"):
            if not np.isfinite(episode[key]).all():
                raise ValueError(f"{path}: episode {index}: the feature {'observation.' * (key == 'state') + key!r} "
                                 "is not finite")
        episodes.append(episode)
    if not episodes:
        raise ValueError(f"{folder} has no episode")
    return info, episodes


def _image_shape(feature):
    """(H, W, 3) of a video feature from its shape and names (channels may come first), or None if unsaid."""
    shape, names = list(feature.get("shape", [])), feature.get("names") or []
    if len(shape) != 3:
        return None
    if names and names[0] in ("channel", "channels"):
        shape = shape[1:] + shape[:1]
    return tuple(shape)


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
    return parse_manifold(spec, _feature(info, folder, "action")["shape"][0], f"--data {options.data}")[0]


class LeRobotTask(envs.Task):
    """envs.Task whose --data is a folder with the action manifold after a '#'."""

    def check_data(self, options):
        folder, _ = parse_data(options.data)
        if not folder.exists():
            raise FileNotFoundError(f"--data {options.data}: no such folder {folder}")


TASKS = {"lerobot": LeRobotTask(
    "lerobot", None, To, Tp, Ta, EPOCHS, data="data/lerobot", obs_kinds=("cameras", "state"),
    windows=training_data, evaluate=evaluate, table=table, holdout=True, manifold_of=action_manifold)}
