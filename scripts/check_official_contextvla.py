"""Run the official ContextVLA code (huiwon-jang/ContextVLA on GitHub, ``qwen_fast/``: Qwen2.5-VL-3B + FAST)
and ``contextvla`` (``qwen2_5_vl`` backbone, ``contextvla`` mode, FAST head) on the same weights and the same
8-frame x 3-view input at tiny Qwen dims, and measure where they differ.

    python scripts/check_official_contextvla.py [--side DIR] [--json out.json]
    # --side: default $CONTEXTVLA_OFFICIAL_ENV or .side/contextvla-official

Prints ONE line: the max |diff| of the logits at the FAST positions when the official forward is run on our
token sequence with our position policy (``aligned``; exit 1 above ``--tol``), then the max |diff| each
official rule contributes on its own, and the official procedure as a whole. ``--json`` writes every number.

Side environment (the official code pins transformers 4.53.2; this project needs 5.x), e.g.::

    python3.11 -m venv .side/contextvla-official/venv
    .side/contextvla-official/venv/bin/pip install torch==2.13.0 transformers==4.53.2 safetensors==0.6.2 \\
        tokenizers==0.21.4 numpy==1.26.4
    git clone <huiwon-jang/ContextVLA> .side/contextvla-official/ContextVLA   # tested at commit 325d6aa

The official side (``scripts/official_contextvla_side.py``, run with the side interpreter) draws the weights,
saves them as its trainer does and reloads them through its own ``from_pretrained``; this side loads the same
files with ``weights/qwen.load_checkpoint`` (official layout, FAST rows reversed). Both get the
same pixels (our ``patchify``, which the tests check against Qwen's image processor), the same text ids (our
byte tokenizer's: the Qwen tokenizer cannot be downloaded here; the chat template's own tokens use their Qwen2
vocabulary ids) and the same FAST tokens (teacher forcing). The logits compared are those at the K + 1
positions that predict the K FAST tokens and the token after them, over the whole 153713-id vocabulary (ours
mapped to the official FAST numbering).

Variants (official rules turned on one at a time from ``aligned``, see ``VARIANTS``): ``slice`` (positions
re-indexed by slicing after compression), ``delimiters`` (``<|vision_start|>``/``<|vision_end|>`` around each
image, pooled with the past), ``template`` (the Qwen2.5-VL chat template's system / user / assistant text),
``template+context_at_start`` (the context token at sequence index 0, before the system text), ``prompt`` (the
raw task as the prompt: no "Task: ..., State: ...;" and no "Action: "), ``end`` (``<|im_end|>`` "\\n" after
the actions instead of "|" eos), ``history_pad`` (the official code ignores ``*_is_pad``: it sees the
repeated first frame LeRobot pads with; ours masks it), and ``official`` (all of them together).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from contextvla.side_envs import official_env

DEFAULT_SIDE = str(official_env())
OFFICIAL_VOCAB, FAST_FIRST, FAST_COUNT = 153713, 151665, 2048
CAMERAS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]  # the official 3 views, frame-major
TASKS = ["pick up the red cube", "open the top drawer!"]  # equal byte length: no padding
ALIGNED = dict(positions="keep", delimiters=False, template=False, context_at="before_current", prompt="ours",
               end="ours", pixels="pixel_values")
VARIANTS = [
    ("aligned", {}),
    ("slice", dict(positions="slice")),
    ("delimiters", dict(delimiters=True)),
    ("template", dict(template=True)),
    ("template+context_at_start", dict(template=True, context_at="start")),
    ("prompt", dict(prompt="official")),
    ("end", dict(end="official")),
    ("history_pad", dict(pixels="pixel_values_repeated_first")),
    ("official", dict(positions="slice", delimiters=True, template=True, context_at="start", prompt="official",
                      end="official")),
]
WHAT = {
    "slice": "positions sliced to the compressed length (tokens re-indexed from 0; m gets position 0)",
    "delimiters": "<|vision_start|>/<|vision_end|> around every image, pooled into m with the past",
    "template": "Qwen chat template: system + user turn before the images, assistant header before the actions",
    "template+context_at_start": "m at sequence index 0 (before the system text) instead of before the current frame",
    "prompt": "raw task as prompt (no 'Task: ..., State: ...;', no 'Action: ')",
    "end": "<|im_end|> '\\n' after the actions instead of '|' eos (targets only: causal)",
    "history_pad": "padded history frames: official attends to LeRobot's repeated frame, ours masks it",
    "official": "the official procedure, all of the above",
}


def side_paths(side: Path) -> tuple[Path, Path]:
    python, qwen_fast = side / "venv" / "bin" / "python", side / "ContextVLA" / "qwen_fast"
    missing = [str(p) for p in (python, qwen_fast / "src" / "models" / "layer_wrapper.py") if not p.exists()]
    if missing:
        raise FileNotFoundError(f"side environment incomplete ({', '.join(missing)} missing): see this script's "
                                "docstring")
    return python, qwen_fast


def our_policy(fast_dir: str):
    from contextvla import ContextVLAConfig, ContextVLAPolicy

    cfg = ContextVLAConfig.from_preset(
        "qwen_tiny", normalization={"observation.state": "identity", "action": "identity"}, num_frames=8,
        cameras=CAMERAS, compress_layer=2, mode="contextvla", action_head="fast", fast_tokenizer=fast_dir,
        fast_skip_tokens=0, max_text_len=64, backbone={"vocab_size": OFFICIAL_VOCAB, "tie_word_embeddings": False})
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg).eval()


def dims_of(cfg) -> dict:
    b = cfg.backbone
    v, t = b.vision, b.text
    return dict(
        vision=dict(layers=v.num_hidden_layers, hidden=v.hidden_size, intermediate=v.intermediate_size,
                    heads=v.num_attention_heads, patch=v.patch_size, window=b.window_size,
                    fullatt=list(b.fullatt_block_indexes)),
        text=dict(layers=t.num_hidden_layers, hidden=t.hidden_size, intermediate=t.intermediate_size,
                  heads=t.num_attention_heads, kv_heads=t.num_key_value_heads, eps=t.rms_norm_eps,
                  rope_theta=t.rope_theta),
        merge=b.spatial_merge_size, temporal_patch=b.temporal_patch_size, mrope_section=list(b.mrope_section))


def make_batch(cfg, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    batch = {f"observation.images.{c}": torch.rand(2, cfg.num_frames, 3, h, w, generator=g) for c in cfg.cameras}
    # states whose 256-bin codes all have 3 digits, so both prompts have the same length (no padding)
    batch["observation.state"] = torch.rand(2, cfg.state_dim, generator=g) * 1.1 - 0.15
    batch["task"] = list(TASKS)
    return batch


def repeated_first(batch: dict, cfg) -> dict:
    """What LeRobot gives at an episode start: frame 0 is a copy of frame 1, flagged in ``*_is_pad``."""
    out = dict(batch)
    for cam in cfg.cameras:
        key = f"observation.images.{cam}"
        out[key] = batch[key].clone()
        out[key][:, 0] = batch[key][:, 1]
        out[key + "_is_pad"] = torch.tensor([[True] + [False] * (cfg.num_frames - 1)] * 2)
    return out


def our_logits(policy, batch: dict, fast: torch.Tensor) -> torch.Tensor:
    """Teacher-forced logits at the positions predicting FAST_1..FAST_K and the end marker, in the official
    FAST numbering: (B, K + 1, vocab)."""
    head = policy.head
    obs = policy.prepare_observation(batch)
    prefix = policy.encode(obs)
    ids = torch.tensor([head.action_prefix_ids + head.to_vocab(row) + [head.end_id, head.eos_id]
                        for row in fast.tolist()])
    p, k = len(head.action_prefix_ids), fast.shape[1]
    logits = head.teacher_logits(policy.backbone, prefix, ids)[:, p - 1: p + k]
    rows = slice(FAST_FIRST, FAST_FIRST + FAST_COUNT)
    out = logits.clone()
    out[..., rows] = logits[..., rows].flip(-1)  # our FAST t = id 153712 - t, official 151665 + t
    return out


def request(policy, batch: dict, fast: torch.Tensor, seed: int, workdir: Path) -> None:
    cfg, head, bb = policy.config, policy.head, policy.backbone
    obs = policy.prepare_observation(batch)
    if not bool(obs["text_valid"].all()):
        raise RuntimeError("the two prompts differ in length: padding is not compared")
    tokenizer = policy.tokenizer
    pieces = [dict(our_prompt=obs["text_ids"][i].tolist(), action_prefix=list(head.action_prefix_ids),
                   fast=fast[i].tolist(), our_end=[head.end_id, head.eos_id],
                   official_prompt=list(tokenizer.encode(batch["task"][i]))) for i in range(2)]
    pixel_values, grid = bb.patchify(obs["images"].flatten(0, 2))
    padded = policy.prepare_observation(repeated_first(batch, cfg))["images"]
    save_file({"pixel_values": pixel_values.contiguous(), "image_grid_thw": grid.contiguous(),
               "pixel_values_repeated_first": bb.patchify(padded.flatten(0, 2))[0].contiguous()},
              str(workdir / "inputs.safetensors"))
    variants = [{**ALIGNED, **change, "name": name} for name, change in VARIANTS]
    (workdir / "request.json").write_text(json.dumps(dict(
        dims=dims_of(cfg), seed=seed, compress_layer=cfg.compress_layer, frames=cfg.num_frames,
        views=len(cfg.cameras), tokens_per_image=bb.tokens_per_image, grid=list(bb.grid), pieces=pieces,
        variants=variants), indent=1))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--side", type=Path, default=Path(os.environ.get("CONTEXTVLA_OFFICIAL_ENV", DEFAULT_SIDE)))
    p.add_argument("--tol", type=float, default=1e-5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fast-tokens", type=int, default=12, help="K: FAST tokens per sample (teacher forcing)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    try:
        python, qwen_fast = side_paths(args.side)
    except FileNotFoundError as e:
        print(f"official ContextVLA: {e}")
        return 2
    commit = subprocess.run(["git", "-C", str(qwen_fast.parent), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "unknown commit"

    from contextvla.tokenizers.fast import FASTTokenizer, smooth_action_chunks
    from contextvla.weights.qwen import load_checkpoint

    with tempfile.TemporaryDirectory(prefix="official-contextvla-") as tmp:
        work = Path(tmp)
        FASTTokenizer.fit(smooth_action_chunks(300, 8, 3, seed=0), vocab_size=256, scale=10.0).save(work / "fast")
        policy = our_policy(str(work / "fast"))
        batch = make_batch(policy.config, args.seed)
        g = torch.Generator().manual_seed(args.seed + 1)
        fast = torch.randint(0, policy.head.fast.vocab_size, (2, args.fast_tokens), generator=g)
        request(policy, batch, fast, args.seed, work)
        done = subprocess.run([str(python), str(Path(__file__).with_name("official_contextvla_side.py")), str(work),
                               str(qwen_fast)], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ""})
        if done.returncode != 0:
            sys.stderr.write(done.stdout + done.stderr)
            print(f"official side failed (exit {done.returncode})")
            return 2
        side = json.loads((work / "side.json").read_text())
        report = load_checkpoint(policy.backbone, work / "official_ckpt")
        theirs = load_file(str(work / "logits.safetensors"))
        with torch.no_grad():
            ours = our_logits(policy, batch, fast)
            ours_padded = our_logits(policy, repeated_first(batch, policy.config), fast)
    diffs = {}
    for name, _ in VARIANTS:
        mine = ours_padded if name == "history_pad" else ours
        diffs[name] = float((theirs[name] - mine).abs().max())
    diffs_vs_template = float((theirs["template+context_at_start"] - theirs["template"]).abs().max())
    checks = side["checks"]
    ok_checks = checks["official_reload_exact"] and all(all(v) for v in checks.values() if isinstance(v, list))
    aligned = diffs["aligned"]
    scale = float(ours.abs().max())
    result = dict(official_commit=commit, aligned=aligned, tol=args.tol, logit_scale=scale, diffs=diffs,
                  context_at_start_vs_template=diffs_vs_template, what=WHAT, side=side,
                  loader=dict(layout=report.layout, loaded=report.loaded, reversed_rows=report.reversed_rows))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    rest = ", ".join(f"{k} {v:.3g}" for k, v in diffs.items() if k not in ("aligned", "official"))
    passed = aligned <= args.tol and ok_checks
    print(f"official ContextVLA {commit} (transformers {side['transformers']}, sdpa) vs contextvla (qwen2_5_vl, "
          f"contextvla, fp32, tiny, 8 frames x 3 views): aligned max|diff| {aligned:.3g} (tol {args.tol:g}, "
          f"logits up to "
          f"{scale:.3g}) {'PASS' if passed else 'FAIL'}; each official rule alone: {rest} "
          f"(context at start vs template {diffs_vs_template:.3g}); official procedure {diffs['official']:.3g}"
          + ("" if ok_checks else f"; side checks failed: {checks}"))
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
