"""LeRobot's dataset format, read (v3.0, and v2.1) and written (v3.0): `load_episodes` for envs/lerobot.py,
`Writer` for robot/record.py --format lerobot.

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

Written (v3.0). One episode per file, so that each is written atomically: its videos, then its frames, then its row of
meta/episodes (the episode exists once that file is renamed into place), then meta/info.json and
meta/tasks.parquet, both rebuilt from every episode so far (a crash before them is repaired by the next episode):

    meta/info.json                         codebase_version "v3.0", fps, robot_type, total_episodes, total_frames,
                                           total_tasks, chunks_size, data_files_size_in_mb, video_files_size_in_mb,
                                           data_path, video_path, splits, features
    meta/tasks.parquet                     task_index, with the task strings as its (pandas) index "task"
    meta/episodes/chunk-CCC/file-FFF.parquet   episode_index, tasks, length, data/chunk_index, data/file_index,
                                           dataset_from_index, dataset_to_index, videos/K/{chunk_index,
                                           file_index, from_timestamp, to_timestamp}, meta/episodes/{chunk_index,
                                           file_index}
    data/chunk-CCC/file-FFF.parquet        a row per step: every vector feature, timestamp (frame_index / fps),
                                           frame_index, episode_index, index, task_index
    videos/K/chunk-CCC/file-FFF.mp4        H.264, yuv420p, a frame every 1 / fps s from 0

episode e is in chunk e // 1000, file e % 1000.

Exports: read_info, feature, load_episodes, camera_name, Writer, encode.
"""
import io
import json
import pathlib

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from atomic import write_atomically

TOLERANCE_S = 1e-4  # LeRobot's default tolerance between a row's timestamp and its video frame
IMAGE_PREFIX = "observation.images."

CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CODEC, PIXELS = "libx264", "yuv420p"
INDEX_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}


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


def feature(info, folder, name):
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
    action_shape = tuple(feature(info, folder, "action")["shape"])
    state_shape = tuple(feature(info, folder, "observation.state")["shape"])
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


class Writer:
    """A LeRobot v3.0 dataset in `folder`: vectors {feature: names} (float32), videos {feature: (H, W)}."""

    def __init__(self, folder, fps, vectors, videos, robot_type=None):
        if int(fps) != fps or fps < 1:
            raise ValueError(f"a LeRobot dataset's fps is a whole number, got {fps}")
        for feature, (height, width) in videos.items():
            if height % 2 or width % 2:
                raise ValueError(f"{feature}: {PIXELS} video needs an even height and width, got {height}x{width}")
        self.folder, self.fps, self.robot_type = pathlib.Path(folder), int(fps), robot_type
        self.features = {
            **{k: {"dtype": "float32", "shape": [len(names)], "names": list(names)} for k, names in vectors.items()},
            **{k: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                   "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": PIXELS,
                            "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3,
                            "has_audio": False}} for k, (h, w) in videos.items()},
            **INDEX_FEATURES}
        info_path = self.folder / "meta" / "info.json"
        if info_path.exists():
            old = json.loads(info_path.read_text())
            changed = [k for k in ("fps", "features") if old.get(k) != getattr(self, k)]
            if changed:
                raise ValueError(f"{info_path} was recorded with other {', '.join(changed)}; record into another "
                                 "folder")

    def episodes(self):
        """The rows of meta/episodes so far, in order."""
        rows = [row for path in sorted((self.folder / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
                for row in pq.read_table(path).to_pylist()]
        return sorted(rows, key=lambda row: row["episode_index"])

    def save_episode(self, arrays, task):
        """Write one episode, arrays {feature: (T, ...)} (the videos' frames uint8 (T, H, W, 3)); returns its
        meta/episodes file."""
        done = self.episodes()
        index = done[-1]["episode_index"] + 1 if done else 0
        start = done[-1]["dataset_to_index"] if done else 0
        length = len(next(iter(arrays.values())))
        missing = set(self.features) - set(INDEX_FEATURES) - set(arrays)
        if missing or any(len(a) != length for a in arrays.values()) or length == 0:
            raise ValueError(f"episode {index}: every feature needs the same number (> 0) of steps; missing "
                             f"{sorted(missing)}, lengths {[len(a) for a in arrays.values()]}")
        where = {"chunk_index": index // CHUNKS_SIZE, "file_index": index % CHUNKS_SIZE}
        tasks = self._tasks(done, task)
        row = {"episode_index": index, "tasks": [task], "length": length, "data/chunk_index": where["chunk_index"],
               "data/file_index": where["file_index"], "dataset_from_index": start,
               "dataset_to_index": start + length}
        for key, feature in self.features.items():
            if feature["dtype"] != "video":
                continue
            frames = np.asarray(arrays[key])
            if frames.dtype != np.uint8 or frames.shape[1:] != tuple(feature["shape"]):
                raise ValueError(f"{key}: frames must be uint8 {feature['shape']}, got {frames.dtype} "
                                 f"{frames.shape[1:]}")
            video = encode(frames, self.fps)
            write_atomically(self.folder / VIDEO_PATH.format(video_key=key, **where), lambda f: f.write(video))
            row.update({f"videos/{key}/chunk_index": where["chunk_index"], f"videos/{key}/file_index":
                        where["file_index"], f"videos/{key}/from_timestamp": 0.0,
                        f"videos/{key}/to_timestamp": length / self.fps})
        frame_index = np.arange(length)
        columns = {key: pa.array(list(np.asarray(arrays[key], np.float32)), pa.list_(pa.float32(), f["shape"][0]))
                   for key, f in self.features.items() if f["dtype"] == "float32" and key not in INDEX_FEATURES}
        columns.update({"timestamp": pa.array((frame_index / self.fps).astype(np.float32)),
                        "frame_index": pa.array(frame_index), "episode_index": pa.array(np.full(length, index)),
                        "index": pa.array(start + frame_index),
                        "task_index": pa.array(np.full(length, tasks.index(task)))})
        self._parquet(self.folder / DATA_PATH.format(**where), pa.table(columns))
        row.update({"meta/episodes/chunk_index": where["chunk_index"], "meta/episodes/file_index": where["file_index"]})
        path = self.folder / EPISODES_PATH.format(**where)
        self._parquet(path, pa.Table.from_pylist([row]))  # the episode exists from here on
        self._write_info(done + [row], tasks)
        return path

    def _tasks(self, done, task):
        """Every task string so far (in order of first use), written to meta/tasks.parquet."""
        tasks = list(dict.fromkeys([t for row in done for t in row["tasks"]] + [task]))
        pandas = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.0", "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
        table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)})
        self._parquet(self.folder / "meta" / "tasks.parquet",
                      table.replace_schema_metadata({"pandas": json.dumps(pandas)}))  # LeRobot reads it with pandas
        return tasks

    def _write_info(self, rows, tasks):
        frames = rows[-1]["dataset_to_index"]
        info = {"codebase_version": "v3.0", "robot_type": self.robot_type, "total_episodes": len(rows),
                "total_frames": frames, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": self.fps,
                "splits": {"train": f"0:{len(rows)}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if any(f["dtype"] == "video" for f in self.features.values()) else None,
                "features": self.features}
        write_atomically(self.folder / "meta" / "info.json", lambda f: f.write(json.dumps(info, indent=4).encode()))

    @staticmethod
    def _parquet(path, table):
        buffer = io.BytesIO()
        pq.write_table(table, buffer)
        write_atomically(path, lambda f: f.write(buffer.getvalue()))


def encode(frames, fps):
    """(T, H, W, 3) uint8 -> the bytes of an mp4 whose frame k is shown at k / fps s."""
    buffer = io.BytesIO()
    with av.open(buffer, "w", format="mp4") as container:
        stream = container.add_stream(CODEC, rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], PIXELS
        stream.options = {"crf": "18", "g": "2"}
        for k, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = k
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    return buffer.getvalue()
