"""MIKASA-Robo adapter, the parts that run without the benchmark: the catalog, the side-process runner
(hangs, crashes, env errors become failed records), the evaluation through a real ``PolicyServer``
and the real client on a fake env (tests/mikasa_fake_client.py), and the dataset conversion.
The benchmark itself: tests/test_mikasa_side.py (needs ``make mikasa``)."""

import json
from pathlib import Path

import numpy as np
import pytest

from contextvla.mikasa import catalog, records, runner

TESTS = Path(__file__).resolve().parent
ENV_ID = "RememberColor3-VLA-v0"


def test_catalog_ids_families_oracles():
    assert len(catalog.ENV_IDS) == 97 and len(set(catalog.ENV_IDS)) == 97
    assert len(catalog.BENCHMARK_IDS) == 90 and not set(catalog.BENCHMARK_IDS) & catalog.NOT_IN_WRAPPER_TABLE
    assert {catalog.family(i) for i in catalog.ENV_IDS} == set(catalog.FAMILIES)
    assert len(catalog.ORACLE_IDS) == 56
    assert catalog.has_oracle("RememberColor3-Long-VLA-v0") and not catalog.has_oracle("RememberColor3-VLA-v0")
    assert catalog.has_oracle("BatteriesCheckerHard-6-VLA-v0") and not catalog.has_oracle("ShellGameTouch-VLA-v0")
    assert set(catalog.NOT_OFFLINE) <= set(catalog.BENCHMARK_IDS)
    with pytest.raises(KeyError, match="not a MIKASA"):
        catalog.family("Pick-v0")
    with pytest.raises(ValueError, match="not in its benchmark's wrapper table"):
        catalog.check_env_id("ShellGamePick-VLA-v0")
    with pytest.raises(ValueError, match="unknown MIKASA-Robo VLA env id"):
        catalog.check_env_id("RememberColour3-VLA-v0")
    for env_id, why in catalog.NOT_OFFLINE.items():
        with pytest.raises(ValueError, match="cannot run offline"):
            catalog.check_env_id(env_id)
        assert why
    conv = catalog.conventions()
    assert conv["gripper"] == "+1=open" and conv["fps"] == 20 and conv["action_space"] == "ee_delta_pose"


def test_records_round_trip(capsys):
    records.emit("episode", env_id=ENV_ID, seed=np.int64(3), success=np.bool_(True), x=np.zeros(2))
    line = capsys.readouterr().out
    rec = records.parse(line.rstrip("\n"))
    assert rec == {"kind": "episode", "env_id": ENV_ID, "seed": 3, "success": True, "x": [0.0, 0.0]}
    assert records.parse("[mani_skill] some library line") is None
    assert records.parse(records.PREFIX + "{not json") is None
    assert records.short_error(RuntimeError("a\n\n b")) == "RuntimeError: a | b"


def test_missing_side_environment_says_how_to_build_it(monkeypatch, tmp_path):
    monkeypatch.setenv("CONTEXTVLA_MIKASA_ENV", str(tmp_path / "nowhere"))
    with pytest.raises(runner.SideEnvMissing, match="make mikasa"):
        runner.side_python()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny random policy for MIKASA's interface: two cameras at 32 px, 7-D state and action, its conventions."""
    from contextvla import ContextVLAConfig, ContextVLAPolicy

    cfg = ContextVLAConfig.from_preset(
        "tiny", state_dim=7, action_dim=7, max_state_dim=8, max_action_dim=8, num_frames=2, frame_stride=1,
        normalization={"observation.state": "identity", "action": "identity"},
        conventions={k: v for k, v in catalog.conventions().items() if k in ("image_orientation", "gripper",
                                                                                "action_space", "fps")})
    d = tmp_path_factory.mktemp("mikasa_ckpt")
    ContextVLAPolicy(cfg).save_pretrained(d)
    return d


def test_evaluation_through_the_server_hang_crash_and_results(fake_side, checkpoint, tmp_path):
    from contextvla.mikasa.evaluate import evaluate_env

    s0 = catalog.START_SEED
    fake_side.setenv("FAKE_HANG_SEED", str(s0 + 1))
    fake_side.setenv("FAKE_CRASH_SEED", str(s0 + 3))
    res = evaluate_env(checkpoint, ENV_ID, episodes=5, out_dir=tmp_path, videos=1, idle_timeout=20,
                       client_module="mikasa_fake_client", name="tiny")
    assert [e.seed for e in res.episodes] == [s0 + i for i in range(5)]
    # even seeds succeed at step 3 in the fake; 4242424243 hung (killed), 4242424245 crashed
    assert [e.success for e in res.episodes] == [True, False, True, False, True]
    errors = res.env_info["episode_errors"]
    assert set(errors) == {"1", "3"}
    assert f"{ENV_ID}, seed {s0 + 1}" in errors["1"] and "no output after 20 s" in errors["1"]
    assert f"seed {s0 + 3}" in errors["3"] and "exit code 3" in errors["3"]
    ok = res.episodes[0]
    assert ok.length == 3 and ok.policy_calls >= 1 and ok.latency_median_ms > 0
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["success"]["k"] == 3 and saved["env"]["episode_errors"] == errors
    assert (tmp_path / "episodes.csv").is_file() and (tmp_path / ok.video).is_file()
    from contextvla.eval.video import read_mp4

    assert read_mp4(tmp_path / ok.video).shape[0] == ok.length + 1


def test_env_error_and_unreachable_server_fail_every_episode(fake_side, checkpoint, tmp_path):
    from contextvla.mikasa.evaluate import evaluate_env

    fake_side.setenv("FAKE_ENV_ERROR", "RuntimeError: Failed to find a supported physical device")
    res = evaluate_env(checkpoint, ENV_ID, episodes=2, idle_timeout=20, client_module="mikasa_fake_client")
    assert not any(res.successes)
    assert all("physical device" in why for why in res.env_info["episode_errors"].values())
    fake_side.delenv("FAKE_ENV_ERROR")
    res = evaluate_env(None, ENV_ID, server="ws://127.0.0.1:9", episodes=2, idle_timeout=20,
                       client_module="mikasa_fake_client")
    assert not any(res.successes)
    assert all("cannot reach the policy server at ws://127.0.0.1:9" in why
               for why in res.env_info["episode_errors"].values())


def test_incompatible_policy_is_refused_naming_both_sides(fake_side, tmp_path):
    from contextvla import ContextVLAConfig, ContextVLAPolicy
    from contextvla.eval.checks import ConventionMismatchError
    from contextvla.mikasa.evaluate import evaluate_env

    cfg = ContextVLAConfig.from_preset("tiny", state_dim=7, action_dim=7, max_state_dim=8, max_action_dim=8,
                                       normalization={"observation.state": "identity", "action": "identity"},
                                       conventions={"gripper": "+1=close"})
    ContextVLAPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ConventionMismatchError, match=r"gripper: env '\+1=open' vs policy '\+1=close'"):
        evaluate_env(tmp_path / "ckpt", ENV_ID, episodes=1, client_module="mikasa_fake_client")


def test_oracle_episodes_convert_to_lerobot(tmp_path):
    from contextvla.data import MultiFrameDataset
    from contextvla.mikasa.convert import write_dataset

    rng = np.random.default_rng(0)
    paths = []
    for seed, n in ((0, 6), (1, 4)):
        p = tmp_path / "raw" / f"seed_{seed}.npz"
        p.parent.mkdir(exist_ok=True)
        np.savez(p, front=rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                 wrist=rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                 state=rng.standard_normal((n, 7)).astype(np.float32),
                 action=rng.uniform(-1, 1, (n, 7)).astype(np.float32), reward=np.zeros(n, np.float32),
                 success=np.arange(n) == n - 1, task=np.array("touch the cube"), env_id=np.array(ENV_ID),
                 seed=np.array(seed), image_size=np.array(32), state_max_diff=np.array(0.0))
        paths.append(p)
    out = write_dataset(paths, tmp_path / "ds")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["total_frames"] == 10 and info["fps"] == 20
    assert info["contextvla"]["conventions"]["gripper"] == "+1=open"
    assert info["contextvla"]["mikasa"]["episodes"][1] == {"env_id": ENV_ID, "seed": 1, "length": 4,
                                                          "state_max_diff": 0.0}
    ds = MultiFrameDataset(out, num_frames=2, action_horizon=3)
    item = ds[0]
    assert item["observation.images.front"].shape == (2, 3, 32, 32) and item["action"].shape == (3, 7)
    with np.load(paths[0]) as z:
        np.testing.assert_allclose(item["action"][0].numpy(), z["action"][0], atol=1e-6)


def _blob_episode(path: Path, n: int = 4) -> tuple[int, int]:
    """An oracle episode whose front camera shows a 3x2-pixel pure-blue cube on an orange table (MIKASA at 64 px)."""
    front = np.zeros((n, 64, 64, 3), np.uint8)
    front[...] = (190, 100, 60)
    front[:, 36:38, 31:34] = (3, 3, 203)
    np.savez(path, front=front, wrist=front.copy(), state=np.zeros((n, 7), np.float32),
             action=np.zeros((n, 7), np.float32), reward=np.zeros(n, np.float32), success=np.arange(n) == n - 1,
             task=np.array("touch the blue cube"), env_id=np.array(ENV_ID), seed=np.array(0),
             image_size=np.array(64), state_max_diff=np.array(0.0))
    return 36, 31


def test_demonstration_videos_keep_the_colour_of_a_cube_a_few_pixels_wide(tmp_path):
    from contextvla.data import MultiFrameDataset
    from contextvla.mikasa.convert import write_dataset

    raw = tmp_path / "seed_0.npz"
    r, c = _blob_episode(raw)
    decoded = {}
    for fmt in ("yuv444p", "yuv420p"):
        out = write_dataset([raw], tmp_path / fmt, pix_fmt=fmt)
        info = json.loads((out / "meta" / "info.json").read_text())
        assert info["features"]["observation.images.front"]["info"]["video.pix_fmt"] == fmt
        img = MultiFrameDataset(out, num_frames=1, action_horizon=1)[1]["observation.images.front"][0]
        decoded[fmt] = (img[:, r:r + 2, c:c + 3].mean(dim=(1, 2)) * 255).numpy()
    assert np.abs(decoded["yuv444p"] - (3, 3, 203)).max() < 30  # still blue
    assert np.abs(decoded["yuv420p"] - (3, 3, 203)).max() > 60  # the writer's default smears it into the table
    default = write_dataset([raw], tmp_path / "default")
    assert json.loads((default / "meta" / "info.json").read_text())["features"]["observation.images.front"][
        "info"]["video.pix_fmt"] == "yuv444p"
