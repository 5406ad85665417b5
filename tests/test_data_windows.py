"""Multi-frame window semantics: padding, masks, stride, episode boundaries, decode-once."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from contextvla.data import LeRobotWriter, MultiFrameDataset, clamp_window, frame_deltas
from contextvla.data import video as video_mod

FPS = 10
H = W = 32
LENGTHS = (12, 20, 9)  # uneven, one shorter than the window span
CAMS = ("front", "wrist")


def level(global_frame, cam):
    """Each frame of the dataset is a flat gray image whose level encodes its global index."""
    return 16 + 3 * global_frame + 5 * cam


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("win") / "ds"
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [H, W, 3]} for c in CAMS}
    features["observation.state"] = {"dtype": "float32", "shape": [2]}
    features["action"] = {"dtype": "float32", "shape": [2]}
    g = 0
    with LeRobotWriter(root, fps=FPS, features=features) as w:
        for e, n in enumerate(LENGTHS):
            idx = np.arange(g, g + n)
            ep = {f"observation.images.{c}": np.broadcast_to(level(idx, i)[:, None, None, None], (n, H, W, 3))
                  .astype(np.uint8) for i, c in enumerate(CAMS)}
            # state/action encode (episode, frame): 100 * e + k
            code = (100 * e + np.arange(n)).astype(np.float32)
            ep["observation.state"] = np.stack([code, -code], 1)
            ep["action"] = np.stack([code + 0.5, np.full(n, e, np.float32)], 1)
            w.add_episode(ep, task=f"task {e}")
            g += n
    return root


def decoded_globals(images, cam):
    """Global frame indices recovered from decoded flat frames (T, C, H, W) in [0, 1]."""
    lv = images.mean(dim=(1, 2, 3)).numpy() * 255
    return np.rint((lv - 16 - 5 * cam) / 3).astype(int)


def test_index_arithmetic():
    assert frame_deltas(4, 2) == [-6, -4, -2, 0]
    rows, pad = clamp_window(11, [-6, -4, -2, 0], 10, 20)
    np.testing.assert_array_equal(rows, [10, 10, 10, 11])
    np.testing.assert_array_equal(pad, [True, True, True, False])
    rows, pad = clamp_window(18, [0, 1, 2, 3], 10, 20)
    np.testing.assert_array_equal(rows, [18, 19, 19, 19])
    np.testing.assert_array_equal(pad, [False, False, True, True])
    with pytest.raises(ValueError):
        clamp_window(20, [0], 10, 20)


@pytest.mark.parametrize("num_frames,stride,horizon", [(4, 1, 5), (3, 3, 4), (8, 2, 10)])
def test_windows_match_lerobot_semantics(root, num_frames, stride, horizon):
    ds = MultiFrameDataset(root, num_frames=num_frames, frame_stride=stride, action_horizon=horizon)
    assert len(ds) == sum(LENGTHS)
    starts = np.cumsum((0,) + LENGTHS)
    for idx in range(len(ds)):
        e = int(np.searchsorted(starts, idx, side="right") - 1)
        t, n = idx - starts[e], LENGTHS[e]
        item = ds[idx]
        want = [t - (num_frames - 1 - i) * stride for i in range(num_frames)]
        want_pad = np.array([w < 0 for w in want])
        want_frames = starts[e] + np.clip(want, 0, n - 1)
        for ci, c in enumerate(CAMS):
            img = item[f"observation.images.{c}"]
            assert img.shape == (num_frames, 3, H, W) and img.dtype == torch.float32
            assert 0.0 <= img.min() and img.max() <= 1.0
            np.testing.assert_array_equal(decoded_globals(img, ci), want_frames)  # never another episode
            np.testing.assert_array_equal(item[f"observation.images.{c}_is_pad"].numpy(), want_pad)
        np.testing.assert_array_equal(item["observation.state"].numpy(), [100 * e + t, -(100 * e + t)])
        chunk = np.arange(t, t + horizon)
        np.testing.assert_array_equal(item["action"][:, 0].numpy(), 100 * e + np.minimum(chunk, n - 1) + 0.5)
        np.testing.assert_array_equal(item["action"][:, 1].numpy(), np.full(horizon, e))  # same episode only
        np.testing.assert_array_equal(item["action_is_pad"].numpy(), chunk >= n)
        assert item["action"].shape == (horizon, 2) and item["action_is_pad"].dtype == torch.bool
        assert item["task"] == f"task {e}"
        assert int(item["episode_index"]) == e and int(item["frame_index"]) == t and int(item["index"]) == idx
        assert float(item["timestamp"]) == pytest.approx(t / FPS)


def test_per_episode_video_offsets(root):
    # the three episodes share one mp4 per camera; episode e starts at from_timestamp = start_e / fps
    ds = MultiFrameDataset(root, num_frames=1, action_horizon=1)
    meta = ds.meta
    assert [meta.episode_row(e)["videos/observation.images.wrist/from_timestamp"] for e in range(3)] == \
        [0.0, 1.2, 3.2]
    assert len(list((root / "videos").rglob("*.mp4"))) == 2
    for idx in (0, 11, 12, 31, 32, 40):
        assert decoded_globals(ds[idx]["observation.images.wrist"], 1)[0] == idx


def test_decode_once_per_camera_window(root):
    ds = MultiFrameDataset(root, num_frames=8, frame_stride=2, action_horizon=4)
    ds[30]  # warm the decoder cache
    for idx in (5, 25, 30, 40):
        video_mod.reset_counters()
        ds[idx]
        assert video_mod.COUNTERS["seeks"] == len(CAMS)  # one seek per camera window, not per frame
        assert video_mod.COUNTERS["windows"] == len(CAMS)
        assert video_mod.COUNTERS["opens"] == 0  # containers stay open
        # decoded forward from one keyframe: at most the window span (+ the keyframe distance)
        assert video_mod.COUNTERS["decoded_frames"] <= len(CAMS) * (14 + 1 + video_mod.DEFAULT_GOP)


def test_cache_frames_equals_decoding_and_decodes_each_episode_once(root):
    plain = MultiFrameDataset(root, num_frames=8, frame_stride=2, action_horizon=4)
    cached = MultiFrameDataset(root, num_frames=8, frame_stride=2, action_horizon=4, cache_frames=True)
    assert cached.base.frame_cache_bytes == sum(LENGTHS) * H * W * 3 * len(CAMS)
    video_mod.reset_counters()
    order = [13, 5, 31, 12, 25, 40, 0, 19, 32]  # every episode, out of order
    items = {i: cached[i] for i in order}
    # one sequential decode per (episode, camera), however many windows were read
    assert video_mod.COUNTERS["windows"] == len(LENGTHS) * len(CAMS)
    assert video_mod.COUNTERS["decoded_frames"] <= sum(LENGTHS) * len(CAMS) + len(LENGTHS) * len(CAMS)
    video_mod.reset_counters()
    for i in order:
        ref = plain[i]
        for c in CAMS:
            key = f"observation.images.{c}"
            assert torch.equal(items[i][key], ref[key]), (i, c)
            assert torch.equal(items[i][f"{key}_is_pad"], ref[f"{key}_is_pad"])
    cached[7]
    assert video_mod.COUNTERS["windows"] == len(order) * len(CAMS)  # only the plain reads decoded
    with pytest.raises(ValueError, match="not all in episode 0"):
        cached.base.decode("observation.images.front", np.array([10, 12]))


def test_subset_of_cameras_and_episodes(root):
    ds = MultiFrameDataset(root, num_frames=2, action_horizon=2, cameras=["wrist"], episodes=[2])
    assert len(ds) == LENGTHS[2] and ds.cameras == ["wrist"]
    item = ds[0]
    assert "observation.images.front" not in item
    assert int(item["episode_index"]) == 2 and int(item["index"]) == 32
    with pytest.raises(ValueError,
                       match=r"camera 'top' is not in the dataset.*available cameras: \['front', 'wrist'\]"):
        MultiFrameDataset(root, num_frames=2, cameras=["top"])


def test_resize_while_decoding(root):
    ds = MultiFrameDataset(root, num_frames=2, action_horizon=1, image_size=(16, 24))
    assert ds[3]["observation.images.front"].shape == (2, 3, 16, 24)


def test_dataloader_with_workers(root):
    ds = MultiFrameDataset(root, num_frames=4, frame_stride=1, action_horizon=3)
    ds[0]  # the parent has decoded before forking: workers must not inherit its decoder state
    loader = DataLoader(ds, batch_size=8, shuffle=True, num_workers=2, generator=torch.Generator().manual_seed(0),
                        timeout=60)
    seen = []
    for batch in loader:
        assert batch["observation.images.front"].shape[1:] == (4, 3, H, W)
        assert isinstance(batch["task"], list)
        seen += batch["index"].tolist()
    assert sorted(seen) == list(range(sum(LENGTHS)))
