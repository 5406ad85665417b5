"""LeRobotWriter -> reader round trip on a tiny dataset (3 episodes x 20 frames, 32x32, 2 cameras)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from contextvla.data import DatasetMeta, LeRobotDataset, LeRobotWriter
from contextvla.data import format as fmt
from contextvla.data.video import probe

FPS = 10
H = W = 32
LENGTHS = (20, 20, 20)
CAMS = ("front", "wrist")


def smooth_frames(length, seed, cam):
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    t = np.arange(length, dtype=np.float32)[:, None, None]
    base = 128 + 60 * np.sin((xx[None] + 1.5 * t + 7 * seed + 3 * cam) / 8.0) * np.cos((yy[None] - t) / 10.0)
    img = np.stack([base, 0.8 * base + 20, 255 - base], axis=-1)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def make_episodes():
    rng = np.random.default_rng(0)
    eps = []
    for e, n in enumerate(LENGTHS):
        ep = {f"observation.images.{c}": smooth_frames(n, e, i) for i, c in enumerate(CAMS)}
        ep["observation.state"] = rng.normal(size=(n, 4)).astype(np.float32)
        ep["action"] = rng.normal(size=(n, 3)).astype(np.float32)
        ep["next.reward"] = rng.random(n).astype(np.float32)
        eps.append(ep)
    return eps


FEATURES = {
    **{f"observation.images.{c}": {"dtype": "video", "shape": [H, W, 3]} for c in CAMS},
    "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "g"]},
    "action": {"dtype": "float32", "shape": [3]},
    "next.reward": {"dtype": "float32", "shape": [1]},
}
TASKS = ["pick the red cube", "open the drawer", "pick the red cube"]
CONVENTIONS = {"image_orientation": "upright", "gripper": "+1=close", "action_space": "ee_delta"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("rt") / "ds"
    eps = make_episodes()
    with LeRobotWriter(root, fps=FPS, features=FEATURES, robot_type="toy", conventions=CONVENTIONS) as w:
        for ep, task in zip(eps, TASKS):
            w.add_episode(ep, task=task)
    return root, eps


def test_layout_and_info(written):
    root, eps = written
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == FPS and info["robot_type"] == "toy"
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(LENGTHS) and info["total_tasks"] == 2
    assert info["chunks_size"] == 1000 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    front = info["features"]["observation.images.front"]
    assert front["dtype"] == "video" and front["shape"] == [H, W, 3]
    assert front["info"]["video.codec"] == "h264" and front["info"]["video.pix_fmt"] == "yuv420p"
    assert front["info"]["video.fps"] == FPS
    assert info["contextvla"]["conventions"] == CONVENTIONS
    # many episodes per file: one data parquet and one mp4 per camera
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.parquet")) == [
        "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"]
    for c in CAMS:
        p = probe(root / f"videos/observation.images.{c}/chunk-000/file-000.mp4")
        assert (p["codec"], p["pix_fmt"], p["frames"]) == ("h264", "yuv420p", sum(LENGTHS))
        assert p["duration"] == pytest.approx(sum(LENGTHS) / FPS)


def test_parquet_schemas(written):
    root, _ = written
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.column_names == ["observation.state", "action", "next.reward", "timestamp", "frame_index",
                                 "episode_index", "index", "task_index"]
    assert str(data.schema.field("observation.state").type).startswith("fixed_size_list<element: float>[4]")
    assert str(data.schema.field("timestamp").type) == "float"
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").num_row_groups == 3  # one per episode
    ts = data.column("timestamp").to_numpy()
    fi = data.column("frame_index").to_numpy()
    np.testing.assert_array_equal(ts, (fi / FPS).astype(np.float32))  # exactly i / fps
    np.testing.assert_array_equal(data.column("index").to_numpy(), np.arange(sum(LENGTHS)))
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == list(LENGTHS)
    assert [e["dataset_from_index"] for e in eps] == [0, 20, 40]
    assert [e["dataset_to_index"] for e in eps] == [20, 40, 60]
    assert [e["videos/observation.images.front/from_timestamp"] for e in eps] == [0.0, 2.0, 4.0]
    assert [e["videos/observation.images.wrist/to_timestamp"] for e in eps] == [2.0, 4.0, 6.0]
    assert eps[1]["tasks"] == ["open the drawer"]
    assert np.array(eps[0]["stats/observation.images.front/mean"]).shape == (3, 1, 1)
    assert eps[0]["stats/observation.state/count"] == [20]
    assert eps[0]["meta/episodes/chunk_index"] == 0 and eps[0]["meta/episodes/file_index"] == 0
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["pick the red cube", "open the drawer"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]  # pandas.read_parquet restores the task index


def test_values_round_trip_exact(written):
    root, eps = written
    ds = LeRobotDataset(root)
    assert len(ds) == sum(LENGTHS)
    meta = ds.meta
    assert meta.cameras == list(CAMS) and meta.fps == FPS and meta.conventions == CONVENTIONS
    assert meta.tasks == ["pick the red cube", "open the drawer"]
    for e, ep in enumerate(eps):
        start, end = ds.episode_bounds(e)
        assert end - start == LENGTHS[e]
        np.testing.assert_array_equal(ds._columns["observation.state"][start:end], ep["observation.state"])
        np.testing.assert_array_equal(ds._columns["action"][start:end], ep["action"])
        np.testing.assert_array_equal(ds._columns["next.reward"][start:end], ep["next.reward"])
    item = ds[25]
    assert item["task"] == "open the drawer"
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 5 and int(item["index"]) == 25
    assert float(item["timestamp"]) == pytest.approx(0.5)
    np.testing.assert_array_equal(item["observation.state"].numpy(), eps[1]["observation.state"][5])
    assert item["next.reward"].shape == ()
    assert item["observation.images.front"].shape == (3, H, W)


def test_frames_close_to_originals(written):
    root, eps = written
    ds = LeRobotDataset(root, keys=["observation.images.front", "observation.images.wrist"])
    for e, ep in enumerate(eps):
        start, end = ds.episode_bounds(e)
        for c in CAMS:
            key = f"observation.images.{c}"
            frames = ds.decode(key, np.arange(start, end))
            err = np.abs(frames.astype(np.float64) - ep[key]).mean() / 255.0
            assert err < 3 / 255, (e, c, err)


def test_episode_stats_and_dataset_stats(written):
    root, eps = written
    meta = DatasetMeta(root)
    st = meta.episode_stats(2)
    np.testing.assert_allclose(st["observation.state"]["mean"], eps[2]["observation.state"].mean(0), rtol=1e-6)
    np.testing.assert_allclose(st["action"]["q99"], np.quantile(eps[2]["action"].astype(np.float64), 0.99, axis=0))
    allstate = np.concatenate([ep["observation.state"] for ep in eps]).astype(np.float64)
    s = meta.stats["observation.state"]
    np.testing.assert_allclose(s["mean"], allstate.mean(0), rtol=1e-9)
    np.testing.assert_allclose(s["std"], allstate.std(0), rtol=1e-9)
    np.testing.assert_array_equal(s["min"], allstate.min(0))
    np.testing.assert_array_equal(s["max"], allstate.max(0))
    assert s["count"] == [sum(LENGTHS)]
    assert set(s) >= {"mean", "std", "min", "max", "q01", "q99", "count"}
    img = meta.stats["observation.images.front"]
    assert np.array(img["mean"]).shape == (3, 1, 1)
    frames = np.concatenate([ep["observation.images.front"] for ep in eps])
    np.testing.assert_allclose(np.array(img["mean"]).ravel(), frames.reshape(-1, 3).mean(0) / 255, atol=1e-9)


def test_writer_rolls_files_and_chunks(tmp_path):
    # tiny file-size limits and 2 files per chunk: every episode starts a new file
    eps = make_episodes()
    root = tmp_path / "rolled"
    with LeRobotWriter(root, fps=FPS, features=FEATURES, chunks_size=2, data_files_size_in_mb=1e-6,
                       video_files_size_in_mb=1e-6) as w:
        for ep, task in zip(eps, TASKS):
            w.add_episode(ep, task=task)
    vdir = root / "videos/observation.images.front"
    rel = sorted(p.relative_to(vdir).as_posix() for p in vdir.rglob("*.mp4"))
    assert rel == ["chunk-000/file-000.mp4", "chunk-000/file-001.mp4", "chunk-001/file-000.mp4"]
    assert len(list((root / "data").rglob("*.parquet"))) == 3
    ds = LeRobotDataset(root, keys=["observation.images.front", "action"])
    for e, ep in enumerate(eps):
        start, end = ds.episode_bounds(e)
        frames = ds.decode("observation.images.front", np.arange(start, end))
        assert np.abs(frames.astype(float) - ep["observation.images.front"]).mean() < 3
        np.testing.assert_array_equal(ds._columns["action"][start:end], ep["action"])
    assert DatasetMeta(root).episode_row(2)["videos/observation.images.front/from_timestamp"] == 0.0


def test_writer_input_errors(tmp_path):
    w = LeRobotWriter(tmp_path / "bad", fps=FPS, features=FEATURES)
    ep = make_episodes()[0]
    with pytest.raises(ValueError, match="missing.*action"):
        w.add_episode({k: v for k, v in ep.items() if k != "action"}, task="t")
    bad = dict(ep, action=ep["action"][:, :2])
    with pytest.raises(ValueError, match="'action' has shape"):
        w.add_episode(bad, task="t")
    nan = dict(ep, action=ep["action"].copy())
    nan["action"][3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN/inf at frame 3"):
        w.add_episode(nan, task="t")
    with pytest.raises(ValueError, match="task"):
        w.add_episode(ep)
    with pytest.raises(ValueError, match="even"):
        LeRobotWriter(tmp_path / "odd", fps=FPS,
                      features={"observation.images.a": {"dtype": "video", "shape": [31, 32, 3]}})
    w.add_episode(ep, task="ok")
    w.finalize()
    with pytest.raises(FileExistsError):
        LeRobotWriter(tmp_path / "bad", fps=FPS, features=FEATURES)
    assert fmt.load_info(tmp_path / "bad")["total_episodes"] == 1


def test_reads_image_features_stored_in_parquet(written, tmp_path):
    # LeRobot can also keep a camera as PNG bytes in the data parquet (dtype "image")
    import io
    import shutil

    import pyarrow as pa
    from PIL import Image

    root, eps = written
    copy = tmp_path / "img"
    shutil.copytree(root, copy)
    frames = np.concatenate([ep["observation.images.front"] for ep in eps])
    pngs = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        pngs.append({"bytes": buf.getvalue(), "path": None})
    path = copy / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    col = pa.array(pngs, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    pq.write_table(table.add_column(0, "observation.images.front", col), path)
    info = json.loads((copy / "meta/info.json").read_text())
    info["features"]["observation.images.front"]["dtype"] = "image"
    (copy / "meta/info.json").write_text(json.dumps(info))
    from contextvla.data import MultiFrameDataset

    ds = MultiFrameDataset(copy, num_frames=3, frame_stride=2, action_horizon=2)
    item = ds[24]  # episode 1, frame 4: frames 0, 2, 4 of that episode
    got = (item["observation.images.front"].numpy().transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(got, eps[1]["observation.images.front"][[0, 2, 4]])  # PNG is lossless
    assert item["observation.images.wrist"].shape == (3, 3, H, W)


def test_full_resolution_colour_is_a_writer_option_recorded_in_info(tmp_path):
    """``video_pix_fmt="yuv444p"`` keeps one colour sample per pixel (what 4:2:0 smears at small image sizes,
    ``contextvla bench codec``): the mp4 holds it, info.json says it, and the frames are closer to the input."""
    eps = make_episodes()[:1]
    err = {}
    for pix_fmt in ("yuv420p", "yuv444p"):
        root = tmp_path / pix_fmt
        with LeRobotWriter(root, fps=FPS, features=FEATURES, video_pix_fmt=pix_fmt) as w:
            w.add_episode(eps[0], task=TASKS[0])
        info = json.loads((root / "meta/info.json").read_text())
        assert info["features"]["observation.images.front"]["info"]["video.pix_fmt"] == pix_fmt
        assert probe(root / "videos/observation.images.front/chunk-000/file-000.mp4")["pix_fmt"] == pix_fmt
        ds = LeRobotDataset(root, delta_timestamps={"observation.images.front": [0.0]})
        frame = (ds[5]["observation.images.front"][0].permute(1, 2, 0).numpy() * 255.0)
        err[pix_fmt] = float(np.abs(frame - eps[0]["observation.images.front"][5]).mean())
    assert err["yuv444p"] < err["yuv420p"]
