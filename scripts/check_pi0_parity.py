"""Does ``mode="single"`` compute what LeRobot 0.6.1's own pi0 computes? (issue 13)

    PYTHONPATH=src python scripts/check_pi0_parity.py [--lerobot-env DIR] [--reference DIR] [--keep DIR]

Two processes. ``scripts/pi0_parity_reference.py`` runs in a side environment with LeRobot
0.6.1 (Python 3.12): it builds LeRobot's ``PI0Policy`` at small dimensions, draws every parameter
from a seeded normal, saves it with LeRobot's ``save_pretrained`` (with LeRobot's own pre/post
processors and a tiny tokenizer) and writes its inputs and outputs. This script (the project's
Python 3.11 venv) loads that directory with ``contextvla.weights.pi0.load_pi0(strict=True)`` and
compares, for the same images, token ids, state, noise and time:

- fp32, ``single``: ``PI0Pytorch.sample_actions`` and the training loss (``PI0Pytorch.forward``
  with explicit noise/time) against ours (``encode`` + the flow head); target max |diff| <= 1e-5;
- end to end: LeRobot's preprocessor -> ``predict_action_chunk`` -> postprocessor (raw state in,
  raw actions out, normalization statistics read from LeRobot's processor files, one camera at
  24x40 so ``resize_with_pad`` runs) against our ``predict_action_chunk`` on the raw batch;
- the prompt ids of LeRobot's tokenizer step against ours, ``resize_with_pad`` on six sizes;
- bf16: LeRobot's ``to_bfloat16_for_selected_params`` against ``load_pi0(dtype="bfloat16")``:
  every parameter's dtype must agree; the actions / loss are reported next to LeRobot's own
  bf16-vs-fp32 deviation (LeRobot runs eager attention, we run SDPA: both round differently in
  bf16) and must stay within 2% of the fp32 actions' largest magnitude / of the fp32 loss;
- parameter names: LeRobot's real-dimension ``PI0Pytorch`` (meta device) == the key fixture
  ``tests/fixtures/pi0_keys.json`` and maps one-to-one onto our ``pi0`` preset;
- the mode rules on the same weights: ``contextvla`` with a fully padded history equals
  ``contextvla`` with ``num_frames=1`` (to float rounding: absolute positions shift); on
  PaliGemma neither equals ``single`` (in blocks < n the current frame does not see the text):
  the diff is reported and must be > 1e-5; ``full`` with ``num_frames=1`` equals ``single`` exactly.

Prints ONE line with the measured max |diff|s; exits 1 if a check fails (its name is printed),
2 if the side environment is missing.

Side environment: ``make lerobot`` builds it (the LeRobot plugin's environment; LeRobot's pinned
transformers 5.5.4 sits in ``.side/lerobot061/pi0-reference``, which this script puts first on the
reference's PYTHONPATH when it exists). By hand, for this script alone (once; ``pip`` takes torch's
CUDA build from PyPI, ~5 GB, it runs on the CPU)::

    PYENV_VERSION=3.12.1 python3.12 -m venv .side/lerobot061
    P=.side/lerobot061/bin/pip
    $P install torch==2.13.0 "transformers>=5.4,<5.6" "numpy>=2.0,<2.3" safetensors "huggingface-hub>=1.6,<2"
    $P install --no-deps lerobot==0.6.1 torchvision==0.28.0
    $P install "draccus>=0.11.6,<0.12" einops packaging termcolor Pillow gymnasium opencv-python-headless \\
        requests tqdm pyyaml

``pip`` then warns that lerobot 0.6.1 asks for torch<2.12 and torchvision<0.27: its pi0 code runs
on 2.13. If a machine-wide pip constraint file blocks these versions, run the installs with
``PIP_CONSTRAINT=`` (or ``pip --isolated``). ``--lerobot-env`` (default ``$CONTEXTVLA_LEROBOT_ENV``,
else ``.side/lerobot061`` in the repository: ``contextvla.side_envs``) names the environment;
``tests/test_pi0_parity.py`` runs this script when it exists and skips otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from contextvla.side_envs import lerobot_env

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ENV = str(lerobot_env())
TOL = 1e-5
BF16_REL = 0.02  # two bf16 implementations (eager vs SDPA attention) differ by bf16 rounding: ~1% measured
LEROBOT_VOCAB = 257152  # hard-coded by LeRobot's PaliGemmaWithExpertModel


def run_reference(env: Path, out: Path) -> None:
    python = env / "bin" / "python"
    if not python.is_file():
        print(f"no LeRobot side environment at {env} (see this script's docstring for the recipe)")
        sys.exit(2)
    cmd = [str(python), str(ROOT / "scripts" / "pi0_parity_reference.py"), str(out)]
    # `make lerobot` puts LeRobot's pinned transformers (<5.6) in an overlay: the env's own is contextvla's
    overlay = env / "pi0-reference"
    pythonpath = str(overlay) if overlay.is_dir() else ""
    done = subprocess.run(cmd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "2"})
    if done.returncode:
        sys.exit(f"the LeRobot side failed ({' '.join(cmd)}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")


def dims_overrides(info: dict) -> dict:
    d = info["dims"]
    gemma = dict(num_hidden_layers=d["depth"], num_attention_heads=d["heads"], num_key_value_heads=d["kv_heads"],
                 head_dim=d["head_dim"])
    return dict(
        backbone=dict(vision=dict(hidden_size=d["vision_width"], intermediate_size=d["vision_mlp"],
                                  num_hidden_layers=d["vision_layers"], num_attention_heads=d["vision_heads"],
                                  patch_size=d["patch"]),
                      text=dict(hidden_size=d["text_width"], intermediate_size=d["text_mlp"], **gemma),
                      vocab_size=LEROBOT_VOCAB),
        expert=dict(hidden_size=d["expert_width"], intermediate_size=d["expert_mlp"], **gemma))


def load(ckpt: Path, info: dict, **overrides):
    from contextvla.weights.pi0 import load_pi0

    return load_pi0(ckpt, strict=True, **{"dtype": "float32", **dims_overrides(info), **overrides}).eval()


def maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    return float((a.double() - b.double()).abs().max())


@torch.no_grad()
def model_outputs(policy, ref: dict, info: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalized padded actions from ``sample_actions``' inputs, and the loss at (noise, time)."""
    images = torch.stack([ref[f"image.{c}"] for c in info["cameras"]], dim=1)[:, None]  # (B, 1, V, 3, H, W)
    b = images.shape[0]
    obs = {"images": images, "frame_pad": torch.zeros(b, 1, dtype=torch.bool), "text_ids": ref["tokens"],
           "text_valid": ref["token_mask"].bool()}
    prefix = policy.encode(obs)
    state = ref["state_normalized"]
    actions = policy.head.predict(policy.backbone, prefix, state, ref["noise"].clone())
    mask = torch.zeros_like(ref["actions_normalized"])
    mask[..., : info["action_dim"]] = 1.0
    loss = policy.head.loss(policy.backbone, prefix, state, ref["actions_normalized"], mask, noise=ref["noise"],
                            t=ref["time"])
    return actions, loss


def lerobot_loss(losses: torch.Tensor, info: dict) -> torch.Tensor:
    return losses[..., : info["action_dim"]].mean()  # PI0Policy.forward: mean over the real action dims


def raw_batch(ref: dict, info: dict, other_size: bool, frames: int = 1, pad_history: bool = False) -> dict:
    cams = info["cameras"]
    batch = {"observation.state": ref["state"], "task": list(info["tasks"])}
    g = torch.Generator().manual_seed(5)
    for i, c in enumerate(cams):
        img = ref["image_other_size"] if (other_size and i == 1) else ref[f"image.{c}"]
        past = [torch.rand(img.shape, generator=g) for _ in range(frames - 1)]
        batch[f"observation.images.{c}"] = torch.stack(past + [img], dim=1)
        if pad_history:
            pad = torch.ones(img.shape[0], frames, dtype=torch.bool)
            pad[:, -1] = False
            batch[f"observation.images.{c}_is_pad"] = pad
    return batch


def check_tokens(policy, ref: dict, info: dict) -> tuple[int, int]:
    from contextvla.text import tokenize_prompts

    ids, valid = tokenize_prompts(policy.tokenizer, info["tokenizer_tasks"], info["tokenizer_max_length"])
    theirs, mask = ref["all_tokens"], ref["all_token_mask"].bool()
    same = 0
    for i in range(len(info["tokenizer_tasks"])):
        n = int(mask[i].sum())
        same += int(int(valid[i].sum()) == n and torch.equal(ids[i, :n], theirs[i, :n]))
    return same, len(info["tokenizer_tasks"])


def check_resize(ref: dict, info: dict) -> float:
    from contextvla.image_resize import resize_with_pad

    h = w = info["dims"]["image"]
    worst = 0.0
    for i in range(len(info["resize_shapes"])):
        x = ref[f"resize_in.{i}"].permute(0, 3, 1, 2)  # LeRobot resizes channels-last
        worst = max(worst, maxdiff(resize_with_pad(x, h, w), ref[f"resize_out.{i}"].permute(0, 3, 1, 2)))
    return worst


def check_dtypes(policy, info: dict) -> tuple[int, int]:
    from contextvla.weights.pi0_keys import map_pi0_key

    params = dict(policy.named_parameters(remove_duplicate=False))
    same = total = 0
    for key, dtype in info["bf16_dtypes"].items():
        ours = map_pi0_key(key, "lerobot")
        if ours is None:  # the expert's lm_head: not a parameter of ours
            continue
        total += 1
        same += int(str(params[ours].dtype).replace("torch.", "") == dtype)
    return same, total


def check_real_keys(info: dict) -> tuple[bool, bool]:
    """(fixture == LeRobot's real-dims state dict, LeRobot's keys map one-to-one onto our pi0 preset)."""
    from contextvla import ContextVLAConfig, ContextVLAPolicy
    from contextvla.weights.pi0_keys import map_pi0_key

    real = info["real_keys"]
    fixture = json.loads((ROOT / "tests" / "fixtures" / "pi0_keys.json").read_text())["keys"]
    with torch.device("meta"):
        ours = ContextVLAPolicy(ContextVLAConfig.from_preset("pi0", tokenizer="bytes"), load_backbone_weights=False)
    shapes = {k: list(v.shape) for k, v in ours.state_dict().items()}
    hit = {}
    for key, shape in real.items():
        target = map_pi0_key(key, "lerobot")
        if target is None:
            if "gemma_expert.lm_head." not in key:
                return fixture == real, False
            continue
        if shapes.get(target) != shape or target in hit:
            return fixture == real, False
        hit[target] = key
    return fixture == real, set(hit) == set(shapes)


def mode_rules(ckpt: Path, info: dict, ref: dict) -> dict[str, float]:
    """Actions of the same weights under the mode rules (normalized batch, same noise)."""
    noise = ref["noise"]
    out = {}
    with torch.no_grad():
        single = load(ckpt, info, mode="single").predict_action_chunk(raw_batch(ref, info, False), noise=noise.clone())
        cv = dict(mode="contextvla", compress_layer=info["dims"]["depth"] // 2)
        padded = load(ckpt, info, num_frames=4, **cv).predict_action_chunk(
            raw_batch(ref, info, False, frames=4, pad_history=True), noise=noise.clone())
        one = load(ckpt, info, num_frames=1, **cv).predict_action_chunk(raw_batch(ref, info, False),
                                                                        noise=noise.clone())
        full = load(ckpt, info, mode="full", num_frames=1).predict_action_chunk(raw_batch(ref, info, False),
                                                                                noise=noise.clone())
    out["contextvla padded vs 1 frame"] = maxdiff(padded, one)
    out["contextvla vs single"] = maxdiff(one, single)
    out["full(1 frame) vs single"] = maxdiff(full, single)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lerobot-env", type=Path, default=Path(os.environ.get("CONTEXTVLA_LEROBOT_ENV", DEFAULT_ENV)))
    p.add_argument("--reference", type=Path, help="reuse a directory pi0_parity_reference.py wrote")
    p.add_argument("--keep", type=Path, help="write the LeRobot side's directory here and keep it")
    p.add_argument("--json", type=Path, help="also write the measured numbers and checks here")
    args = p.parse_args()
    torch.set_num_threads(2)
    from safetensors.torch import load_file

    tmp = None
    if args.reference is not None:
        out = args.reference
    else:
        out = args.keep or Path(tmp := tempfile.mkdtemp(prefix="pi0_parity_"))
        run_reference(args.lerobot_env, out)
    try:
        info = json.loads((out / "reference.json").read_text())
        ref = load_file(str(out / "reference.safetensors"))
        ckpt = out / "ckpt"
        r: dict[str, float] = {}
        fails: list[str] = []

        policy = load(ckpt, info, mode="single")
        if policy.load_report.skipped:
            fails.append("strict load")
        actions, loss = model_outputs(policy, ref, info)
        r["actions"] = maxdiff(actions, ref["actions_fp32"])
        r["loss"] = maxdiff(loss, lerobot_loss(ref["losses_fp32"], info))
        with torch.no_grad():
            e2e = policy.predict_action_chunk(raw_batch(ref, info, True), noise=ref["noise"].clone())
        r["end-to-end"] = maxdiff(e2e, ref["actions_e2e"])
        tokens, n_tasks = check_tokens(policy, ref, info)
        r["resize"] = check_resize(ref, info)
        fails += [k for k in ("actions", "loss", "end-to-end", "resize") if not r[k] <= TOL]
        if tokens != n_tasks:
            fails.append("tokens")

        bf16 = load(ckpt, info, mode="single", dtype="bfloat16")
        dtypes, n_params = check_dtypes(bf16, info)
        b_actions, b_loss = model_outputs(bf16, ref, info)
        r["bf16 actions"] = maxdiff(b_actions, ref["actions_bf16"])
        r["bf16 loss"] = maxdiff(b_loss, lerobot_loss(ref["losses_bf16"], info))
        r["lerobot bf16 vs fp32 actions"] = maxdiff(ref["actions_bf16"], ref["actions_fp32"])
        r["lerobot bf16 vs fp32 loss"] = maxdiff(lerobot_loss(ref["losses_bf16"], info),
                                                 lerobot_loss(ref["losses_fp32"], info))
        if dtypes != n_params:
            fails.append("bf16 dtypes")
        if not r["bf16 actions"] <= BF16_REL * float(ref["actions_fp32"].abs().max()):
            fails.append("bf16 actions")
        if not r["bf16 loss"] <= BF16_REL * float(lerobot_loss(ref["losses_fp32"], info)):
            fails.append("bf16 loss")

        fixture_ok, one_to_one = check_real_keys(info)
        fails += [name for name, ok in (("fixture", fixture_ok), ("real keys", one_to_one)) if not ok]
        rules = mode_rules(ckpt, info, ref)
        if not rules["contextvla padded vs 1 frame"] <= TOL:
            fails.append("contextvla padded vs 1 frame")
        if not rules["contextvla vs single"] > TOL:
            fails.append("contextvla vs single (expected to differ)")
        if rules["full(1 frame) vs single"] != 0.0:
            fails.append("full(1 frame) vs single")

        if args.json is not None:
            args.json.write_text(json.dumps({
                "diffs": r, "rules": rules, "prompt_ids_equal": [tokens, n_tasks],
                "bf16_dtypes_equal": [dtypes, n_params],
                "real_keys": len(info["real_keys"]), "one_to_one": one_to_one, "fixture_equal": fixture_ok,
                "load_report": {"ignored": policy.load_report.ignored, "notes": policy.load_report.notes,
                                "stats_source": policy.load_report.stats_source},
                "fails": fails, "versions": info["versions"]}, indent=1) + "\n")
        v = info["versions"]
        print(f"pi0 parity vs lerobot {v['lerobot']} (transformers {v['transformers']}), max|diff|: "
              f"fp32 single actions {r['actions']:.1e} loss {r['loss']:.1e} end-to-end {r['end-to-end']:.1e} | "
              f"bf16 actions {r['bf16 actions']:.1e} loss {r['bf16 loss']:.1e} (lerobot's own bf16 vs fp32: "
              f"{r['lerobot bf16 vs fp32 actions']:.1e}, {r['lerobot bf16 vs fp32 loss']:.1e}), "
              f"dtypes {dtypes}/{n_params} | "
              f"prompt ids {tokens}/{n_tasks} equal | resize_with_pad {r['resize']:.1e} | "
              f"{len(info['real_keys'])} real-dims keys {'one-to-one' if one_to_one else 'NOT one-to-one'}, "
              f"fixture {'equal' if fixture_ok else 'DIFFERS'} | contextvla padded history vs 1 frame "
              f"{rules['contextvla padded vs 1 frame']:.1e}, vs single {rules['contextvla vs single']:.1e}; "
              f"full(1 frame) vs single {rules['full(1 frame) vs single']:.1e} | "
              + ("OK" if not fails else "FAIL: " + ", ".join(fails)))
        return 1 if fails else 0
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
