"""``contextvla mikasa campaign`` end to end without the benchmark: demonstrations from a stand-in for the
oracle (raw episodes written as the oracle writes them, converted by the real ``convert``), real training
runs of the tiny preset, evaluation through a real server and the real client on the fake env
(tests/mikasa_fake_client.py: even seeds succeed), the report; then the resume and the recipe check."""

import json
from pathlib import Path

import numpy as np
import pytest

from contextvla.apps import mikasa_campaign as campaign
from contextvla.apps import mikasa_campaign_report as campaign_report
from contextvla.mikasa import catalog, demos

TESTS = Path(__file__).resolve().parent
ENV_ID = "SeqOfColors3-VLA-v0"  # has an oracle
RECIPE = campaign.Recipe(preset="tiny", steps=2, frames=2, frame_stride=1, compress_layer=1, n_action_steps=2,
                         max_text_len=32, image_size=32, demos=2, max_attempts=2, eval_episodes=2,
                         checkpoint_every=1)


def fake_demos(calls):
    def make(env_ids, episodes, out, **kw):
        from contextvla.mikasa.convert import write_dataset

        calls.append((tuple(env_ids), episodes, kw["image_size"], kw["pix_fmt"]))
        rng = np.random.default_rng(0)
        paths = []
        for seed in range(episodes):
            n, size = 6, kw["image_size"]
            p = demos.raw_dir(out) / env_ids[0] / f"seed_{seed}.npz"
            p.parent.mkdir(parents=True, exist_ok=True)
            np.savez(p, front=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     wrist=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     state=rng.standard_normal((n, 7)).astype(np.float32),
                     action=rng.uniform(-1, 1, (n, 7)).astype(np.float32), reward=np.zeros(n, np.float32),
                     success=np.arange(n) == n - 1, task=np.array("touch the cubes in order"),
                     env_id=np.array(env_ids[0]), seed=np.array(seed), image_size=np.array(size),
                     state_max_diff=np.array(0.0))
            paths.append(p)
        return write_dataset(paths, out, overwrite=kw.get("overwrite", False), pix_fmt=kw["pix_fmt"])

    return make


def settings(out, methods=("single", "contextvla")):
    return campaign.Settings(out=out, env_ids=[ENV_ID], methods=list(methods), seeds=[0], recipe=RECIPE,
                             client_module="mikasa_fake_client", idle_timeout=60, videos=1)


@pytest.mark.slow
def test_campaign_demos_train_evaluate_report_then_resume(fake_side, tmp_path):
    calls = []
    fake_side.setattr(demos, "make_demos", fake_demos(calls))
    s = settings(tmp_path / "camp")
    md = campaign.run_campaign(s)
    assert calls == [((ENV_ID,), 2, 32, "yuv444p")]
    for m in ("single", "contextvla"):
        res = json.loads((tmp_path / "camp" / "eval" / ENV_ID / m / "s0" / "results.json").read_text())
        assert res["seeds"] == [catalog.START_SEED, catalog.START_SEED + 1]
        assert [e["success"] for e in res["per_episode"]] == [True, False]  # the fake env: even seeds succeed
        cfg = json.loads((tmp_path / "camp" / "runs" / ENV_ID / m / "s0" / "final" / "config.json").read_text())
        assert cfg["mode"] == m and cfg["frame_stride"] == 1 and cfg["n_action_steps"] == 2
        rec = json.loads((tmp_path / "camp" / "eval" / ENV_ID / m / "s0" / "train_time.json").read_text())
        assert rec["seconds"] > 0 and "seed=0" in rec["overrides"]  # kept beside the evaluation: runs/ is not
    assert cfg["num_frames"] == 2 and cfg["compress_layer"] == 1
    assert "| contextvla | 50% [" in md and "(1)" in md  # one success of two, per seed
    saved = json.loads((tmp_path / "camp" / "results.json").read_text())
    assert {p["b"] for p in saved["paired"]} == {"single"} and (tmp_path / "camp" / "results.png").exists()

    # resumed: nothing is generated, trained or evaluated again
    fake_side.setattr(campaign, "evaluate", lambda s, c: pytest.fail(f"{c.key} evaluated again"))
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "camp" / "runs").rglob("model.safetensors")}
    assert campaign.run_campaign(s) == md and len(calls) == 1
    assert before == {p: p.stat().st_mtime_ns for p in (tmp_path / "camp" / "runs").rglob("model.safetensors")}

    # another recipe in the same directory is refused, naming what differs
    other = settings(tmp_path / "camp")
    other.recipe = campaign.Recipe(**{**RECIPE.__dict__, "steps": 3})
    with pytest.raises(campaign.CampaignError, match="recipe"):
        campaign.run_campaign(other)

    # so is a dataset whose videos were written in another pixel format (the raw episodes would be reused)
    info_path = tmp_path / "camp" / "data" / ENV_ID / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.images.front"]["info"]["video.pix_fmt"] = "yuv420p"
    info_path.write_text(json.dumps(info))
    with pytest.raises(campaign.CampaignError, match="yuv420p/yuv444p videos, the recipe yuv444p"):
        campaign.ensure_demos(s, ENV_ID)


def test_campaign_refuses_ids_without_an_oracle_and_unknown_methods():
    from argparse import Namespace

    args = dict(out=Path("x"), methods="single", seeds="0", jobs=1, videos=1, idle_timeout=1.0)
    with pytest.raises(campaign.CampaignError, match="no motion-planning oracle"):
        campaign.settings_from_args(Namespace(env_id=["RememberColor3-VLA-v0"], **args))
    with pytest.raises(campaign.CampaignError, match="unknown methods"):
        campaign.settings_from_args(Namespace(env_id=None, **{**args, "methods": "single,magic"}))
    s = campaign.settings_from_args(Namespace(env_id=None, **args))
    assert s.env_ids == list(campaign.FAMILIES) and all(catalog.has_oracle(e) for e in s.env_ids)


def test_recipe_overrides_are_the_documented_ones():
    r = campaign.Recipe()
    assert r.overrides("single", 0)[0] == "policy.mode=single"
    ctx = r.overrides("contextvla", 1)
    assert {"policy.mode=contextvla", "policy.num_frames=8", "policy.compress_layer=2", "policy.frame_stride=24",
            "policy.n_action_steps=5", "policy.max_text_len=48", "seed=1"} <= set(ctx)


def test_report_pairs_by_seed_and_marks_missing_seeds(tmp_path):
    out = tmp_path / "camp"
    s = campaign.Settings(out=out, env_ids=[ENV_ID], methods=["contextvla", "drop"], seeds=[0, 1], recipe=RECIPE)
    campaign.check_protocol(s)
    assert len(json.loads((out / "protocol.json").read_text())["checkouts"]) == 1  # the code that ran is recorded
    eval_seeds = s.eval_seeds
    for m, seed, wins in (("contextvla", 0, [1, 1]), ("contextvla", 1, [1, 0]), ("drop", 0, [0, 0])):
        d = out / "eval" / ENV_ID / m / f"s{seed}"
        d.mkdir(parents=True)
        (d / "results.json").write_text(json.dumps({"seeds": eval_seeds,
                                                    "per_episode": [{"success": bool(w)} for w in wins]}))
    md = campaign_report.write(out)
    assert "| contextvla | 75% [" in md and "(2/1)" in md
    assert "| drop | 0% [0-0] (0) (1 of 2 seeds) |" in md
    (pair,) = json.loads((out / "results.json").read_text())["paired"]
    assert pair["seed_ids"] == [0] and pair["diff"] == 1.0  # paired on the seed both have
