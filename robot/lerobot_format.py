"""Write recorded episodes as a LeRobot dataset (v3.0), for robot/record.py --format lerobot; envs/lerobot.py reads it.

One episode per file, so that each is written atomically: its videos, then its frames, then its row of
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

episode e is in chunk e // 1000, file e % 1000. Exports: Writer.
"""
import io
import json
import pathlib

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from atomic import write_atomically

CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CODEC, PIXELS = "libx264", "yuv420p"
INDEX_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}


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
