"""The benchmarks run on the tiny preset and write well-formed JSON (no timing assertions)."""

import json

import pytest

from contextvla.bench import latency, train_report, train_step
from contextvla.cli import main


def test_latency_bench_writes_json_and_png(tmp_path, capsys):
    out = tmp_path / "lat.json"
    rc = main(["bench", "latency", "--preset", "tiny", "--frames", "4", "--reps", "2", "--warmup", "1",
               "--extra-rows", "full+cache", "--phase-reps", "1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "contextvla+cache" in printed and "mem+cache" in printed and "speedup vs full" in printed
    res = json.loads(out.read_text())
    assert res["benchmark"] == "latency" and res["preset"] == "tiny" and res["reps"] == 2
    flow = res["heads"]["flow"]
    assert set(flow["rows"]) == {"single", "full", "contextvla", "contextvla+cache", "mem", "mem+cache", "full+cache"}
    for name, row in flow["rows"].items():
        assert row["median_ms"] > 0 and row["p90_ms"] >= row["median_ms"] and len(row["samples_ms"]) == 2
        assert flow["ratios"][name]["speedup_vs_full"] > 0 and flow["ratios"][name]["vs_single"] > 0
    cache = flow["rows"]["contextvla+cache"]
    assert cache["prepare_median_ms"] > 0 and cache["cache_hits"] == cache["calls"] - 1  # all but the first
    assert cache["max_abs_diff_vs_uncached"] <= 1e-5
    assert flow["rows"]["full+cache"]["max_abs_diff_vs_uncached"] <= 1e-5
    mem = flow["rows"]["mem+cache"]
    assert mem["prepare_median_ms"] > 0 and mem["cache_hits"] == mem["calls"] - 1
    assert mem["max_abs_diff_vs_uncached"] <= 1e-5 and flow["config"]["mem_temporal_layers"] == [0, 1]
    assert set(flow["targets"]) == {"cache_speedup_vs_full >= 3", "cache_vs_single <= 1.15"}
    assert set(flow["phases"]["contextvla"]) >= {"vision_ms", "past_blocks_ms", "current_blocks_lt_n_ms",
                                                 "current_blocks_ge_n_ms", "expert_ms"}
    assert flow["phases"]["mem"]["past_blocks_ms"] > 0  # mem+cache's past is prepared off the path (cache_hits above)
    assert flow["config"]["num_frames"] == 4 and flow["config"]["tokens_per_frame"] == 32
    assert res["paper_table5_ms"]["contextvla+cache"] == 96.3
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_latency_covers_the_fast_and_dit_heads():
    res = latency.run_latency("tiny", frames=2, reps=1, warmup=0, heads=("fast", "dit"), log=None,
                              overrides={"fast_max_decode_len": 8})
    for head in ("fast", "dit"):
        rows = res["heads"][head]["rows"]
        assert set(rows) == {"single", "full", "contextvla", "contextvla+cache", "mem", "mem+cache"}, head
        assert rows["contextvla+cache"]["max_abs_diff_vs_uncached"] <= 1e-5, head
        assert rows["mem+cache"]["max_abs_diff_vs_uncached"] <= 1e-5, head


def test_latency_unknown_head_is_reported_not_fatal():
    res = latency.run_latency("tiny", frames=2, reps=1, warmup=0, heads=("nope",), log=None)
    assert "error" in res["heads"]["nope"]
    assert "skipped" in latency.format_table(res)


def test_train_bench_in_process_writes_json_and_png(tmp_path):
    out = tmp_path / "train.json"
    rc = main(["bench", "train", "--preset", "tiny", "--frames", "4", "--batch", "2", "--steps", "1", "--warmup", "0",
               "--in-process", "--memory-steps", "1", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["benchmark"] == "train" and res["batch"] == 2 and res["timing"] == "interleaved"
    assert list(res["rows"]) == ["single", "full", "contextvla-n1", "contextvla-n2", "mem"]
    assert "contextvla-n4" in res["skipped"]  # tiny has 4 blocks: n must be < 4
    for row in res["rows"].values():
        assert row["median_ms"] > 0 and row["peak_rss_mb"] > 0 and row["params"] > 0
    assert res["rows"]["single"]["num_frames"] == 1 and res["rows"]["full"]["past_layers"] == 4
    assert res["rows"]["contextvla-n1"]["past_layers"] == 1
    assert res["rows"]["mem"]["num_frames"] == 4 and res["rows"]["mem"]["past_layers"] == 0
    assert "n2_speedup_vs_full >= 3" in res["targets"]
    assert out.with_suffix(".png").exists()


def test_train_bench_measures_each_config_in_a_subprocess():
    res = train_step.run_train("tiny", frames=2, batch=1, steps=1, warmup=0, rows=["contextvla-n2"],
                               timing="isolated", log=None)
    row = res["rows"]["contextvla-n2"]
    assert res["memory_isolated"] and row["timing"] == "isolated" and row["median_ms"] > 0
    assert row["rss_delta_mb"] is not None and row["peak_rss_mb"] >= row["rss_delta_mb"]


def test_bench_data_calls_the_loader_benchmark(tmp_path, monkeypatch, capsys):
    import contextvla.data.bench as data_bench

    seen = {}

    def fake(root, **kw):
        seen.update(kw, root=root)
        return {"samples_per_s": 123.0, "num_frames": kw["num_frames"]}

    monkeypatch.setattr(data_bench, "loader_throughput", fake)
    out = tmp_path / "data.json"
    assert main(["bench", "data", "--workers", "0", "--frames", "3", "--out", str(out)]) == 0
    assert seen["num_workers"] == 0 and seen["num_frames"] == 3 and seen["root"] is None
    assert json.loads(out.read_text()) == {"benchmark": "data", "samples_per_s": 123.0, "num_frames": 3}
    monkeypatch.delattr(data_bench, "loader_throughput")
    assert main(["bench", "data", "--out", str(out)]) == 1
    assert "not available" in capsys.readouterr().err


def test_bench_without_subcommand_prints_help():
    assert main(["bench"]) == 2


@pytest.mark.parametrize("xs,median,p90", [([3.0, 1.0, 2.0], 2.0, 2.8), ([5.0], 5.0, 5.0)])
def test_summarize(xs, median, p90):
    s = latency.summarize(xs)
    assert s["median_ms"] == pytest.approx(median) and s["p90_ms"] == pytest.approx(p90)
    assert s["samples_ms"] == xs


def test_qwen_presets_skip_the_mem_rows_with_the_reason():
    res = latency.run_latency("qwen_tiny", frames=2, reps=1, warmup=0, phases=False, log=None)
    flow = res["heads"]["flow"]
    assert "mem" not in flow["rows"] and "SigLIP" in flow["skipped_rows"]["mem+cache"]
    assert "mem+cache: skipped" in latency.format_table(res)
    tr = train_step.run_train("qwen_tiny", frames=2, batch=1, steps=1, warmup=0, rows=["mem"], isolate=False, log=None)
    assert tr["rows"] == {} and "SigLIP" in tr["skipped"]["mem"]


def test_flops_are_counted_on_the_meta_device(tmp_path, capsys):
    from contextvla.bench import flops

    out = tmp_path / "flops.json"
    assert main(["bench", "flops", "--preset", "tiny", "--frames", "4", "--out", str(out)]) == 0
    assert "mem+cache" in capsys.readouterr().out
    res = json.loads(out.read_text())
    calls, train = res["calls"], res["train"]
    assert set(calls) == {"single", "full", "contextvla", "contextvla+cache", "mem", "mem+cache"}
    cost = {k: v["flops"] for k, v in calls.items()}
    assert cost["full"] > cost["contextvla"] > cost["contextvla+cache"] > cost["single"]
    # mem's critical path adds only the current frame's attention to the cached keys of its patches
    assert calls["single"]["flops"] < calls["mem+cache"]["flops"] < calls["mem"]["flops"]
    assert calls["mem+cache"]["prepared_flops"] > 0 and calls["mem+cache"]["cache_bytes"] > 0
    assert set(train) == {"single", "full", "contextvla-n2", "mem"}
    assert all(r["flops"] > r["forward_flops"] > 0 and r["saved_bytes"] > 0 for r in train.values())
    # with one frame, mem is single: the same FLOPs
    one = flops.run_flops("tiny", frames=1, log=None)["calls"]
    assert one["mem"]["flops"] == one["single"]["flops"]
    # a sweep over frame counts: one result per count and a plot
    assert main(["bench", "flops", "--preset", "tiny", "--frames", "2,4", "--out", str(tmp_path / "sweep.json")]) == 0
    sweep = json.loads((tmp_path / "sweep.json").read_text())["sweep"]
    assert [r["frames"] for r in sweep] == [2, 4]
    assert sweep[0]["calls"]["mem"]["flops"] < sweep[1]["calls"]["mem"]["flops"]
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_train_bench_regimes_checkpointing_and_the_memory_model():
    """Rows = regimes x modes x checkpointing, prepared as the trainer prepares them; each row carries the
    memory model's prediction, which matches the bytes autograd saved (uncheckpointed rows)."""
    pytest.importorskip("peft")
    res = train_step.run_train("tiny", frames=2, batch=[1, 2], steps=1, warmup=0, compress_layers=[2],
                               regimes=["lora", "expert-only"], checkpointing=[False, True], isolate=False,
                               count_saved=True, dtype="bfloat16",
                               rows=["lora/full", "lora/contextvla-n2", "lora/contextvla-n2+ckpt",
                                     "expert-only/full/b2"],
                               log=None)
    assert set(res["rows"]) == {"lora/full/b1", "lora/full/b2", "lora/contextvla-n2/b1", "lora/contextvla-n2/b2",
                                "lora/contextvla-n2+ckpt/b1", "lora/contextvla-n2+ckpt/b2", "expert-only/full/b2"}
    lora, eo = res["rows"]["lora/full/b2"], res["rows"]["expert-only/full/b2"]
    assert lora["regime"] == "lora" and not lora["checkpointing"] and lora["batch"] == 2
    assert lora["trainable"] < lora["params"] and eo["trainable"] < lora["trainable"] + 10 ** 6
    for name, row in res["rows"].items():
        assert row["model_peak_mb"] > row["model_weights_mb"] > 0, name
        if not row["checkpointing"]:
            assert row["saved_in_forward_mb"] == pytest.approx(row["model_saved_in_forward_mb"], rel=0.05), name
    assert res["rows"]["lora/contextvla-n2+ckpt/b1"]["saved_in_forward_mb"] < res["rows"]["lora/contextvla-n2/b1"][
        "saved_in_forward_mb"]
    assert "lora/contextvla-n2/b1" in res["ratios"]
    assert "lora/contextvla-n2/b1: n2_speedup_vs_full >= 3" in res["targets"]
    assert "lora" in train_report.format_table(res)
    skipped = train_step.run_train("tiny", frames=2, batch=1, steps=1, warmup=0, regimes=["lora"], rows=["lora/full"],
                                   dtype="bfloat16", max_predicted_gb=1e-6, log=None)
    assert not skipped["rows"] and "predicts" in skipped["skipped"]["lora/full"]
    with pytest.raises(ValueError, match="regime"):
        train_step.run_train("tiny", regimes=["qlora"], log=None)


def test_bench_memory_table_comparison_and_plot(tmp_path):
    pytest.importorskip("peft")
    measured = tmp_path / "m.json"
    res = train_step.run_train("tiny", frames=4, batch=1, steps=1, warmup=0, compress_layers=[2], regimes=["lora"],
                               checkpointing=[False], rows=["full", "contextvla-n2"], isolate=False, count_saved=True,
                               dtype="bfloat16", log=None)
    train_report.write_outputs(res, measured)
    out = tmp_path / "mem.json"
    assert main(["bench", "memory", "--preset", "tiny", "--frames", "4", "--measured", str(measured),
                 "--out", str(out)]) == 0
    mem = json.loads(out.read_text())
    regimes = {r["regime"] for r in mem["gpu_table"]}
    assert regimes == {"full-ft", "lora", "lora-frozen-vision", "expert-only"}
    row = next(r for r in mem["gpu_table"] if r["regime"] == "lora" and r["mode"] == "full" and r["checkpointing"])
    assert row["peak_gb_b4"] > row["peak_gb_b1"] > row["weights_gb"] and row["max_batch_within_budget"] > 4
    assert {m["row"] for m in mem["measured"]} == {"lora/full", "lora/contextvla-n2"}
    assert all(0.95 < m["saved_ratio"] < 1.05 for m in mem["measured"])
    curves = mem["history"]["gpu_bf16_batch1_activations_gb"]["lora"]
    assert curves["full"][0] == curves["contextvla"][0] and curves["full"][-1] > curves["contextvla"][-1]
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
