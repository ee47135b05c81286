"""envs/lerobot.py and envs/lerobot_format.py: LeRobot datasets read (v3.0 with episodes sharing files, v2.1) from a
layout this file writes itself with pyarrow and PyAV as LeRobot's documentation and code lay it out, the action
manifold named in --data with quaternions pinned, bad input named by file and feature, the writer's atomic
episodes, and record (simulated YAM) -> train -> evaluate as a user types them."""
import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="LeRobot datasets need the lerobot extra: pip install -e '.[lerobot]'")
av = pytest.importorskip("av", reason="LeRobot datasets need the lerobot extra: pip install -e '.[lerobot]'")
import pyarrow.parquet as pq  # noqa: E402

import envs  # noqa: E402
from envs import lerobot  # noqa: E402
from envs import lerobot_format  # noqa: E402
from conftest import TINY, run  # noqa: E402

FPS, SIZE = 10, (16, 16)


def frames_of(episode, length):
    """Solid frames that name their episode and step: red 20 k, green 60 episode."""
    frames = np.zeros((length, *SIZE, 3), np.uint8)
    frames[..., 0] = 20 * np.arange(length)[:, None, None]
    frames[..., 1] = 60 * episode
    return frames


def mp4(path, frames, codec="libx264"):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = SIZE[1], SIZE[0], "yuv420p"
        if codec == "libsvtav1":  # LeRobot's own encoder settings
            stream.options = {"crf": "30", "g": "2", "preset": "12"}
        for k, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = k
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def parquet(path, columns):
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), path)


def episodes_of(lengths, seed=0):
    """(action (T, 8): position, a quaternion of random sign, gripper; state (T, 7)) per episode."""
    rng = np.random.default_rng(seed)
    out = []
    for length in lengths:
        q = np.array([0.9, 0.1, 0.3, 0.2]) + 0.05 * rng.normal(size=(length, 4))
        q *= rng.choice([-1, 1], (length, 1)) / np.linalg.norm(q, axis=1, keepdims=True)
        out.append((np.concatenate([rng.normal(size=(length, 3)), q, rng.uniform(size=(length, 1))], 1)
                    .astype(np.float32), rng.normal(size=(length, 7)).astype(np.float32)))
    return out


def info_json(folder, version, lengths, **paths):
    vector = lambda n: {"dtype": "float32", "shape": [n], "names": None}  # noqa: E731
    features = {"action": vector(8), "observation.state": vector(7),
                "observation.images.top": {"dtype": "video", "shape": [*SIZE, 3],
                                           "names": ["height", "width", "channels"]},
                **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("frame_index", "episode_index",
                                                                             "index", "task_index")},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None}}
    (folder / "meta").mkdir(parents=True, exist_ok=True)
    (folder / "meta" / "info.json").write_text(json.dumps(
        {"codebase_version": version, "fps": FPS, "chunks_size": 1000, "features": features, **paths,
         "total_episodes": len(lengths), "total_frames": sum(lengths), "total_tasks": 1, "robot_type": None,
         "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "splits": {"train": f"0:{len(lengths)}"}}))


def frame_columns(action, state, episode, start):
    n = len(action)
    return {"action": pa.array(list(action), pa.list_(pa.float32(), 8)),
            "observation.state": pa.array(list(state), pa.list_(pa.float32(), 7)),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS), "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.full(n, episode)), "index": pa.array(start + np.arange(n)),
            "task_index": pa.array(np.zeros(n, np.int64))}


def write_v3(folder, episodes):
    """LeRobot v3.0 as LeRobot writes it: episodes 0 and 1 share data/chunk-000/file-000.parquet and one H.264 mp4
    (the second from from_timestamp on); the last is alone in file-001, its video AV1 as LeRobot encodes it."""
    info_json(folder, "v3.0", [len(a) for a, _ in episodes],
              data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
              video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    files = [[0, 1], [2]]
    rows, start = [], 0
    for file_index, members in enumerate(files):
        columns, frames, seconds = [], [], 0.0
        for e in members:
            action, state = episodes[e]
            columns.append(frame_columns(action, state, e, start))
            rows.append({"episode_index": e, "tasks": ["push"], "length": len(action), "data/chunk_index": 0,
                         "data/file_index": file_index, "dataset_from_index": start,
                         "dataset_to_index": start + len(action), "videos/observation.images.top/chunk_index": 0,
                         "videos/observation.images.top/file_index": file_index,
                         "videos/observation.images.top/from_timestamp": seconds,
                         "videos/observation.images.top/to_timestamp": seconds + len(action) / FPS,
                         "stats/action/mean": [0.0] * 8})
            frames.append(frames_of(e, len(action)))
            start, seconds = start + len(action), seconds + len(action) / FPS
        parquet(folder / f"data/chunk-000/file-{file_index:03d}.parquet",
                {k: pa.concat_arrays([c[k] for c in columns]) for k in columns[0]})
        mp4(folder / f"videos/observation.images.top/chunk-000/file-{file_index:03d}.mp4", np.concatenate(frames),
            ("libx264", "libsvtav1")[file_index])
    pq.write_table(pa.Table.from_pylist(rows), _made(folder / "meta/episodes/chunk-000/file-000.parquet"))
    pandas = {"index_columns": ["task"], "column_indexes": [], "columns": [  # LeRobot reads the tasks with pandas
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    tasks = pa.table({"task_index": [0], "task": ["push"]})
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(pandas)}), folder / "meta/tasks.parquet")
    return folder


def _made(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_v21(folder, episodes):
    """LeRobot v2.1: meta/episodes.jsonl, a parquet and an mp4 per episode."""
    info_json(folder, "v2.1", [len(a) for a, _ in episodes],
              data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
              video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    lines, stats, start = [], [], 0
    for e, (action, state) in enumerate(episodes):
        parquet(folder / f"data/chunk-000/episode_{e:06d}.parquet", frame_columns(action, state, e, start))
        mp4(folder / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4", frames_of(e, len(action)))
        lines.append(json.dumps({"episode_index": e, "tasks": ["push"], "length": len(action)}))
        stats.append(json.dumps({"episode_index": e, "stats": {k: {  # v2.1's per-episode statistics
            "min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
            "count": [len(x)]} for k, x in (("action", action), ("observation.state", state))}}))
        start += len(action)
    (folder / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (folder / "meta" / "episodes_stats.jsonl").write_text("\n".join(stats) + "\n")
    (folder / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push"}) + "\n")
    return folder


LENGTHS = (12, 9, 11)


@pytest.fixture(scope="module")
def v3(tmp_path_factory):
    return write_v3(tmp_path_factory.mktemp("lerobot") / "v3", episodes_of(LENGTHS))


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_episodes_frames_and_vectors_are_read_where_the_metadata_puts_them(v3, tmp_path, version):
    folder = v3 if version == "v3.0" else write_v21(tmp_path / "v21", episodes_of(LENGTHS))
    info, episodes = lerobot_format.load_episodes(folder)
    assert info["codebase_version"] == version and [len(e["action"]) for e in episodes] == list(LENGTHS)
    for e, (episode, (action, state)) in enumerate(zip(episodes, episodes_of(LENGTHS))):
        np.testing.assert_array_equal(episode["action"], action)
        np.testing.assert_array_equal(episode["state"], state)
        # frame k of episode e, also after another episode in the same mp4: red 20 k, green 60 e, to the codecs'
        # error (under half a step, so that no other frame would pass)
        np.testing.assert_allclose(episode["top"][:, 8, 8, 0], 20 * np.arange(len(action)), atol=9)
        np.testing.assert_allclose(episode["top"][:, 8, 8, 1], 60 * e, atol=9)
    assert set(lerobot_format.load_episodes(folder, cameras=False)[1][0]) == {"action", "state"}
    assert [lerobot_format.camera_name(k) for k in ("observation.images.top", "observation.image", "observation.images.a.b")] \
        == ["top", "image", "a_b"]


def test_the_action_manifold_is_named_in_data_and_quaternions_are_pinned(v3):
    task = envs.load("lerobot")
    assert str(lerobot.parse_manifold(None, 8, "")[0]) == "Euclidean(8)"
    options = task.options(data=f"{v3}#action=R3xS3xR1", obs="state", holdout=1)
    obs, chunks = task.training_data(options)
    assert repr(task.manifold(options)) == "Product(Euclidean(3), Sphere(3), Euclidean(1))"
    assert obs.shape == (21, 2, 7) and chunks.shape == (21, 16, 8)
    q, raw = chunks[:, 0, 3:7], np.concatenate([a for a, _ in episodes_of(LENGTHS)[:2]])[:, 3:7]
    np.testing.assert_allclose(np.abs(q), np.abs(raw), atol=1e-6)  # the same rotations, q or -q
    mean = np.array([0.9, 0.1, 0.3, 0.2]) / np.linalg.norm([0.9, 0.1, 0.3, 0.2])
    assert (q @ mean > 0).all() and (raw @ mean < 0).any()  # all on one hemisphere, the raw ones were not
    cameras, _ = task.training_data(task.options(data=str(v3), holdout=1))
    assert cameras["top"].shape == (21, 2, *SIZE, 3)
    assert repr(task.manifold(task.options(data=str(v3)))) == "Euclidean(8)"
    for spec, message in (("R3xS3", "action=R3xS3 has 7 coordinates, the action feature 8"),
                          ("R3xQ3xR1", "'Q3' is not R<k> or S<k>"), ("R2xS3xR2", r"action\[2:6\] is named S3")):
        with pytest.raises(ValueError, match=message):
            task.training_data(task.options(data=f"{v3}#action={spec}", obs="state"))
    with pytest.raises(ValueError, match="after '#' give action=SPEC"):
        lerobot.parse_data(f"{v3}#R3")
    with pytest.raises(FileNotFoundError, match="no such folder"):
        task.check_data(task.options(data="/nonexistent#action=R8"))


def test_bad_input_names_the_file_and_the_feature(tmp_path):
    def fresh(name):
        return write_v3(tmp_path / name, episodes_of(LENGTHS))
    with pytest.raises(FileNotFoundError, match=r"meta/info.json: no such file"):
        lerobot_format.load_episodes(tmp_path / "none")
    folder = fresh("no-state")
    info = json.loads((folder / "meta/info.json").read_text())
    del info["features"]["observation.state"]
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"info.json has no feature 'observation.state'"):
        lerobot_format.load_episodes(folder)
    folder = fresh("short")  # meta/episodes says 12 rows, the data file holds fewer of episode 0
    rows = pq.read_table(folder / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows[0]["length"], rows[0]["dataset_to_index"] = 14, 14
    pq.write_table(pa.Table.from_pylist(rows), folder / "meta/episodes/chunk-000/file-000.parquet")
    with pytest.raises(ValueError, match=r"file-000.parquet: episode 0 should have 14 rows .* do not match"):
        lerobot_format.load_episodes(folder)
    folder = fresh("wide")  # the data's action rows are 7 long, info.json says 8
    table = pq.read_table(folder / "data/chunk-000/file-001.parquet")
    narrow = pa.array([row[:7] for row in table.column("action").to_pylist()], pa.list_(pa.float32()))
    pq.write_table(table.set_column(0, "action", narrow), folder / "data/chunk-000/file-001.parquet")
    with pytest.raises(ValueError, match=r"file-001.parquet: the rows of the feature 'action' have lengths \[7\]"):
        lerobot_format.load_episodes(folder)
    folder = fresh("broken-video")
    (folder / "videos/observation.images.top/chunk-000/file-001.mp4").write_bytes(b"not an mp4")
    with pytest.raises(ValueError, match=r"file-001.mp4: the video of the feature 'observation.images.top' cannot"):
        lerobot_format.load_episodes(folder)
    assert len(lerobot_format.load_episodes(folder, cameras=False)[1]) == 3  # --obs state never opens it
    folder = fresh("late")  # the second episode's video said to start later than its frames
    rows = pq.read_table(folder / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows[1]["videos/observation.images.top/from_timestamp"] += 0.05
    pq.write_table(pa.Table.from_pylist(rows), folder / "meta/episodes/chunk-000/file-000.parquet")
    with pytest.raises(ValueError, match=r"file-000.mp4: the feature 'observation.images.top' has no frame at 1.25"):
        lerobot_format.load_episodes(folder)


def test_the_writer_round_trips_and_writes_each_episode_atomically(tmp_path, monkeypatch):
    vectors = {"action": [f"a{i}" for i in range(8)], "observation.state": [f"s{i}" for i in range(7)]}
    writer = lerobot_format.Writer(tmp_path, FPS, vectors, {"observation.images.top": SIZE}, robot_type="test")
    made = episodes_of((6, 5))
    for e, (action, state) in enumerate(made):
        writer.save_episode({"action": action, "observation.state": state,
                             "observation.images.top": frames_of(e, len(action))}, "push" if e else "pull")
    info, episodes = lerobot_format.load_episodes(tmp_path)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (2, 11, 2, FPS)
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": ["pull", "push"]}
    for e, (episode, (action, _)) in enumerate(zip(episodes, made)):
        np.testing.assert_array_equal(episode["action"], action)
        np.testing.assert_allclose(episode["top"][:, 8, 8, :2], np.stack([20 * np.arange(len(action)),
                                                                           np.full(len(action), 60 * e)], 1), atol=4)
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    real = pq.write_table

    def crash_on_frames(table, where, **options):  # a crash while the third episode's frames are written
        return 1 / 0 if "action" in table.column_names else real(table, where, **options)
    monkeypatch.setattr(pq, "write_table", crash_on_frames)
    with pytest.raises(ZeroDivisionError):
        writer.save_episode({"action": made[0][0], "observation.state": made[0][1],
                             "observation.images.top": frames_of(2, 6)}, "push")
    monkeypatch.undo()
    after = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert [p for p in after if p not in before] == [
        "videos/observation.images.top/chunk-000/file-002.mp4"]  # an mp4 of no episode, whole, that the next replaces
    assert len(lerobot_format.load_episodes(tmp_path)[1]) == 2 and not list(tmp_path.rglob("*.tmp"))
    (tmp_path / "meta/info.json").unlink()  # as if a crash came between an episode's row and info.json
    writer.save_episode({"action": made[1][0], "observation.state": made[1][1],
                         "observation.images.top": frames_of(2, 5)}, "push")
    info, episodes = lerobot_format.load_episodes(tmp_path)
    assert (info["total_episodes"], info["total_frames"], len(episodes)) == (3, 16, 3)  # rebuilt from every episode
    with pytest.raises(ValueError, match="recorded with other fps"):
        lerobot_format.Writer(tmp_path, 30, vectors, {"observation.images.top": SIZE})
    with pytest.raises(ValueError, match="fps is a whole number"):
        lerobot_format.Writer(tmp_path / "other", 7.5, vectors, {})


def test_a_lerobot_dataset_trains_and_evaluates_open_loop(v3, tmp_path):
    data = f"{v3}#action=R3xS3xR1"
    run("train.py", "--task", "lerobot", "--data", data, "--holdout", "1", "--max-steps", "2", "--batch-size", "8",
        *TINY, "--out", str(tmp_path / "run"))
    out = run("eval.py", "--ckpt", str(tmp_path / "run"), "--nfe", "1", "--threads", "1").stdout
    scores = json.loads((tmp_path / "run" / "eval.json").read_text())["results"][0]
    assert "R^k |err|" in out and scores["chunks"] == 2  # the held-out 11 steps: chunks at 0 and 8
    assert np.isfinite(scores["euclidean_error"]) and 0 <= scores["sphere_error"] <= np.pi / 2


def test_the_yam_records_to_lerobot_and_trains_on_it(tmp_path, capsys):
    pytest.importorskip("can", reason="robot/ needs python-can: pip install -e '.[robot]'")
    from robot import record
    from robot.lockstep import World
    data = tmp_path / "yam"
    # --sim with the arms, motors and cameras in lock step on one simulated clock (robot/lockstep.py's World): the
    # same recording however busy this machine is
    record.main(["--sim", "--out", str(data), "--episodes", "2", "--seconds", "2.5", "--image-size", "16", "16",
                 "--format", "lerobot", "--task", "wave"], world=World())
    assert "2 episodes saved" in capsys.readouterr().out
    info, episodes = lerobot_format.load_episodes(data)
    assert info["fps"] == 10 and info["robot_type"] == "i2rt_yam" and [len(e["state"]) for e in episodes] == [25, 25]
    assert info["features"]["action"]["names"] == ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]
    assert (np.abs(np.diff(episodes[0]["state"], axis=0)).max(0)[:6] > 1e-3).all()  # the leader moved every joint
    assert np.ptp(episodes[0]["wrist"].reshape(25, -1).mean(1)) > 1  # and the wrist camera saw the gripper move
    assert pq.read_table(data / "meta/tasks.parquet").column("task").to_pylist() == ["wave"]
    run("train.py", "--task", "lerobot", "--data", str(data), "--holdout", "1", "--max-steps", "2", "--batch-size",
        "8", *TINY, "--out", str(tmp_path / "run"))
    out = run("eval.py", "--ckpt", str(tmp_path / "run"), "--nfe", "1", "--threads", "1").stdout
    scores = json.loads((tmp_path / "run" / "eval.json").read_text())["results"][0]
    assert scores["chunks"] == 4 and np.isfinite(scores["euclidean_error"])  # 25 held-out steps: 0, 8, 16, 24
    assert "R^k |err|" in out and "S^k" not in out  # R^7: no spherical block to score
