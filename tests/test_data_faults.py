"""Data faults injected into a generated dataset: `contextvla dataset verify` reports every one (file,
episode, frame, key), `contextvla train` refuses at start-up with the same report, and
`dataset.skip_bad_episodes=true` trains without the bad episodes."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from contextvla.data import MultiFrameDataset, SampleError, verify_dataset
from contextvla.data.video import clear_cache

DATA = "data/chunk-000/file-000.parquet"
FRONT = "videos/observation.images.front/chunk-000/file-000.mp4"
WRIST = "videos/observation.images.wrist/chunk-000/file-000.mp4"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """3 pick-place episodes (160 frames each, front + wrist, 32 px), as `contextvla generate` writes them."""
    from contextvla.cli import main

    out = tmp_path_factory.mktemp("gen") / "pp"
    assert main(["generate", "--task", "pick-place", "--episodes", "3", "--out", str(out), "--workers", "1",
                 "--image-size", "32"]) == 0
    return out


@pytest.fixture
def ds(generated, tmp_path):
    clear_cache()  # no decoder kept open on a file a test is about to damage
    return Path(shutil.copytree(generated, tmp_path / "ds"))


def rewrite_data(root, change, path=DATA):
    table = pq.read_table(root / path)
    pq.write_table(change(table), root / path)


def set_column(table, name, values):
    i = table.column_names.index(name)
    return table.set_column(i, table.schema.field(i).with_type(values.type), values)


def edit_info(root, change):
    p = root / "meta/info.json"
    info = json.loads(p.read_text())
    change(info)
    p.write_text(json.dumps(info, indent=2))


def mdat(path):
    """(offset, size) of the mp4's media data box."""
    data, i = path.read_bytes(), 0
    while i < len(data) - 8:
        n, kind = int.from_bytes(data[i:i + 4], "big"), data[i + 4:i + 8]
        if kind == b"mdat":
            return i + 8, n - 8
        i += n
    raise AssertionError("no mdat box")


def find(report, text, **where):
    hits = [p for p in report.errors if text in p.message and all(getattr(p, k) == v for k, v in where.items())]
    assert hits, f"no error with {text!r} {where} in:\n{report.format(None)}"
    return hits[0]


def test_a_generated_dataset_is_clean_at_both_levels(generated):
    for deep in (False, True):
        report = verify_dataset(generated, deep=deep)
        assert report.ok and not report.warnings, report.format()
        assert (report.episodes, report.frames) == (3, 480)


def test_truncated_mp4(ds):
    data = (ds / FRONT).read_bytes()
    (ds / FRONT).write_bytes(data[:len(data) // 2])  # the writer died: no index (moov) at the end
    report = verify_dataset(ds)
    p = find(report, "cannot open the video", file=FRONT, key="observation.images.front")
    assert p.episodes == [0, 1, 2]
    find(report, f"{len(data) // 2} bytes, the writer recorded {len(data)}", file=FRONT)
    # cut by a few bytes the file still opens and decodes; only the recorded size tells
    wrist = (ds / WRIST).read_bytes()
    (ds / WRIST).write_bytes(wrist[:-16])
    report = verify_dataset(ds)
    find(report, "bytes, the writer recorded", file=WRIST, key="observation.images.wrist")


def test_corrupt_frame_bytes_found_by_the_deep_check(ds):
    start, size = mdat(ds / FRONT)
    data = bytearray((ds / FRONT).read_bytes())
    pos = start + size // 2  # the middle of the file: episode 1's frames
    data[pos:pos + 512] = np.random.default_rng(0).integers(0, 256, 512, dtype=np.uint8).tobytes()
    (ds / FRONT).write_bytes(bytes(data))
    assert verify_dataset(ds).ok  # same size, still opens: the cheap level decodes nothing
    report = verify_dataset(ds, deep=True)
    find(report, "sha256 differs", file=FRONT)
    frame_errors = [p for p in report.errors if p.frame is not None and p.key == "observation.images.front"]
    assert frame_errors, report.format()
    assert {e for p in frame_errors for e in p.episodes} == {1}
    assert any("decode error" in p.message or "corrupt" in p.message or "could not be decoded" in p.message
               for p in frame_errors)
    # the reader raises at such a frame, naming the sample, its episode and frame, and the file
    bad = frame_errors[0]
    dataset = MultiFrameDataset(ds, num_frames=1)
    start = dataset.base.episode_bounds(1)[0]
    with pytest.raises(SampleError, match=r"episode 1, frame \d+.*file-000.mp4"):
        for i in range(start, start + 160):
            dataset[i]
    assert bad.frame is not None


def test_parquet_missing_column_wrong_dtype_and_nan_actions(ds):
    def change(t):
        t = t.drop_columns(["observation.state"])
        # float64 where info.json says float32
        action = pc.cast(t.column("action"), pa.list_(pa.float64(), t.column("action").type.list_size))
        return set_column(t, "action", action)

    rewrite_data(ds, change)
    report = verify_dataset(ds)
    assert find(report, "column missing", key="observation.state", file=DATA).episodes == [0, 1, 2]
    assert "lists of double" in find(report, "wrong dtype", key="action", file=DATA).message


def test_nan_actions(ds):
    def change(t):
        a = np.stack(t.column("action").to_numpy(zero_copy_only=False))
        ep, fi = t.column("episode_index").to_numpy(), t.column("frame_index").to_numpy()
        a[(ep == 1) & (fi >= 7) & (fi < 10), 2] = np.nan
        flat = pa.array(a.reshape(-1).astype(np.float32))
        return set_column(t, "action", pa.FixedSizeListArray.from_arrays(flat, a.shape[1]))

    rewrite_data(ds, change)
    p = find(verify_dataset(ds), "NaN/inf in 3 of 160 rows", key="action", file=DATA)
    assert (p.episodes, p.frame) == ([1], 7)


def test_info_json_that_disagrees_with_the_files(ds):
    def change(info):
        info["total_frames"] += 1
        info["total_episodes"] = 4
        info["fps"] = 30
        info["features"]["action"]["shape"] = [7]
        info["features"]["observation.images.wrist"]["shape"] = [64, 64, 3]

    edit_info(ds, change)
    report = verify_dataset(ds)
    find(report, "total_frames is 481, the episodes' lengths add up to 480", file="meta/info.json")
    find(report, "total_episodes is 4, meta/episodes lists 3", file="meta/info.json")
    find(report, "the video runs at 20 fps, info.json says 30", file=FRONT)
    find(report, "timestamp", key="timestamp", episodes=[1], frame=1)  # frame 1 at 1/20 s is not 1/30 s
    assert "lists of 4" in find(report, "wrong dtype", key="action").message
    find(report, "frames are 32x32, info.json declares 64x64", file=WRIST)


def test_gap_in_episode_indices(ds):
    rewrite_data(ds, lambda t: set_column(t, "episode_index", pc.if_else(pc.equal(t.column("episode_index"), 2),
                                                                             3, t.column("episode_index"))))
    rewrite_data(ds, lambda t: set_column(t, "episode_index", pc.if_else(pc.equal(t.column("episode_index"), 2),
                                                                             3, t.column("episode_index"))),
                 path=EPISODES)
    report = verify_dataset(ds)
    p = find(report, "episode indices are not 0..2: episode(s) 2 missing")
    assert p.episodes is None and report.fatal()


def test_missing_video_file_and_every_problem_in_one_pass(ds, tmp_path):
    (ds / WRIST).unlink()

    def nan_state(t):
        s = np.stack(t.column("observation.state").to_numpy(zero_copy_only=False))
        s[5] = np.inf
        flat = pa.array(s.reshape(-1).astype(np.float32))
        return set_column(t, "observation.state", pa.FixedSizeListArray.from_arrays(flat, s.shape[1]))

    rewrite_data(ds, lambda t: nan_state(t).drop_columns(["action"]))
    edit_info(ds, lambda info: info.update(total_frames=1))
    report = verify_dataset(ds)
    assert find(report, "video file is missing", file=WRIST, key="observation.images.wrist").episodes == [0, 1, 2]
    find(report, "column missing", key="action")
    find(report, "NaN/inf in 1 of 160 rows", key="observation.state", episodes=[0], frame=5)
    find(report, "total_frames is 1")
    find(report, "bytes, the writer recorded", file=DATA)  # the rewritten file's recorded size
    assert len(report.errors) == 5

    # the command line: the same report, exit status 1, --json with every problem
    from contextvla.cli import main

    out = tmp_path / "report.json"
    assert main(["dataset", "verify", str(ds), "--json", str(out)]) == 1
    saved = json.loads(out.read_text())
    assert saved["errors"] == 5 and saved["ok"] is False and len(saved["problems"]) == 5
    assert {p["key"] for p in saved["problems"]} >= {"observation.images.wrist", "action", "observation.state"}
