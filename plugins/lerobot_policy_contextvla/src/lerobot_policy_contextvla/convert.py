"""Checkpoints both ways between LeRobot's layout and contextvla's (``lerobot-contextvla``).

    lerobot-contextvla to-contextvla outputs/train/run/checkpoints/last/pretrained_model ckpt_cv
    contextvla eval --task pick-place --policy ckpt_cv          # or: contextvla serve --checkpoint ckpt_cv
    lerobot-contextvla to-lerobot runs/demo/final ckpt_lr
    lerobot-rollout --policy.path=ckpt_lr ...                   # any LeRobot command taking --policy.path

LeRobot's layout (``lerobot-train --policy.type=contextvla``): ``config.json`` (this plugin's
config, the resolved contextvla config under ``core``), ``model.safetensors`` (the inner model's
tensors under ``model.``), ``policy_preprocessor.json`` / ``policy_postprocessor.json`` with the
normalization statistics in their step files. contextvla's: ``config.json`` (``ContextVLAConfig``),
``model.safetensors``, ``stats.json``; normalization inside the model.

Normalization is carried over so that both stacks compute the same floats: LeRobot's steps are
contextvla's ``normalization_style="lerobot"`` (mean/std with eps 1e-8 on the way in, ``x * std +
mean`` on the way out; quantiles over ``q99 - q01``). A contextvla checkpoint in the ``openpi``
style (eps 1e-6 both ways) with mean/std goes to LeRobot exactly as ``std + 1e-6`` (in float32, as
contextvla computes it) with the step's eps 0. What has no exact counterpart (``openpi``-style
quantiles; a LeRobot step with another eps; LeRobot's MIN_MAX, which contextvla lacks) is refused
unless ``approximate=True`` (``--approximate``), which prints what differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
import torch
from lerobot.configs import NormalizationMode
from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline

from contextvla import ContextVLAPolicy as CorePolicy
from contextvla.normalize import EPS as OPENPI_EPS
from contextvla.normalize import LEROBOT_EPS

from .configuration_contextvla import ACTION_KEY, IDENTITY, STATE_KEY, ContextVLAConfig, features_from_core
from .modeling_contextvla import ContextVLAPolicy
from .processor_contextvla import make_contextvla_pre_post_processors

PREPROCESSOR = "policy_preprocessor.json"
TYPE_OF = {STATE_KEY: "STATE", ACTION_KEY: "ACTION"}
TO_OURS = {NormalizationMode.MEAN_STD: "mean_std", NormalizationMode.QUANTILES: "quantile",
           NormalizationMode.IDENTITY: "identity"}
TO_LEROBOT = {v: k for k, v in TO_OURS.items()}


class InexactConversion(ValueError):
    """The two stacks would not compute the same floats; pass approximate=True to convert anyway."""


def _refuse(msg: str, approximate: bool) -> None:
    if not approximate:
        raise InexactConversion(msg + " (approximate=True / --approximate converts anyway)")
    print(f"warning: {msg}", file=sys.stderr)


def _normalizer(directory: Path) -> NormalizerProcessorStep:
    if not (directory / PREPROCESSOR).is_file():
        raise FileNotFoundError(f"{directory / PREPROCESSOR} not found: not a LeRobot policy checkpoint directory "
                                "(lerobot-train writes it next to config.json in pretrained_model/)")
    pre = PolicyProcessorPipeline.from_pretrained(directory, config_filename=PREPROCESSOR)
    steps = [s for s in pre.steps if isinstance(s, NormalizerProcessorStep)]
    if len(steps) != 1:
        raise ValueError(f"{directory / PREPROCESSOR}: expected one normalizer_processor step, found {len(steps)}")
    return steps[0]


def to_contextvla(lerobot_dir: str | Path, out: str | Path, *, approximate: bool = False) -> Path:
    """A LeRobot checkpoint of this plugin -> a contextvla checkpoint directory (``contextvla eval/serve``)."""
    src = Path(lerobot_dir)
    policy = ContextVLAPolicy.from_pretrained(src)
    step = _normalizer(src)
    modes, stats = {}, {}
    for key, ftype in TYPE_OF.items():
        mode = step.norm_map.get(ftype, NormalizationMode.IDENTITY)
        if mode not in TO_OURS:
            _refuse(f"{key}: LeRobot normalization {mode.value} has no contextvla counterpart", approximate)
            mode = NormalizationMode.IDENTITY
        modes[key] = TO_OURS[mode]
        if modes[key] != "identity":
            if key not in (step.stats or {}):
                raise ValueError(f"{src / PREPROCESSOR}: no statistics for {key!r} (normalization {mode.value})")
            stats[key] = {n: torch.as_tensor(v).float().flatten().tolist() for n, v in step.stats[key].items()}
    if stats and step.eps != LEROBOT_EPS:
        _refuse(f"the normalizer's eps is {step.eps}, contextvla's lerobot style uses {LEROBOT_EPS}", approximate)
    cfg = policy.model.config.replace(normalization=modes, normalization_style="lerobot")
    core = CorePolicy(cfg, stats or None, load_backbone_weights=False)
    core.load_state_dict(policy.model.state_dict(), strict=True)
    return core.save_pretrained(out)


def _lerobot_stats(core: CorePolicy, approximate: bool) -> tuple[dict[str, dict[str, torch.Tensor]], float]:
    """(statistics for LeRobot's steps, the steps' eps) computing what ``core`` computes."""
    cfg, raw = core.config, core.normalizer.stats
    out: dict[str, dict[str, torch.Tensor]] = {}
    openpi = cfg.normalization_style == "openpi"
    eps = 0.0 if openpi and "mean_std" in cfg.normalization.values() else LEROBOT_EPS
    for key, mode in cfg.normalization.items():
        if mode == "identity" or key not in raw:
            continue
        t = {n: torch.tensor(v, dtype=torch.float32) for n, v in raw[key].items()}
        if openpi and mode == "mean_std":
            t["std"] = t["std"] + OPENPI_EPS  # float32, as contextvla's (x - mean) / (std + eps)
        if openpi and mode == "quantile":
            _refuse(f"{key}: openpi-style quantile normalization (q99 - q01 + 1e-6) has no exact LeRobot step", approximate)
        if eps == 0.0 and mode == "quantile":
            _refuse(f"{key}: quantiles next to openpi mean/std would divide by q99 - q01 without eps", approximate)
        out[key] = t
    return out, eps


def to_lerobot(contextvla_dir: str | Path, out: str | Path, *, approximate: bool = False) -> Path:
    """A contextvla checkpoint -> this plugin's LeRobot checkpoint (``--policy.path`` in LeRobot's tools)."""
    core = CorePolicy.from_pretrained(contextvla_dir)
    inputs, outputs = features_from_core(core.config)
    mapping = {"VISUAL": NormalizationMode.IDENTITY}
    for key, ftype in TYPE_OF.items():
        mapping[ftype] = TO_LEROBOT[core.config.normalization.get(key, "identity")]
    stats, eps = _lerobot_stats(core, approximate)
    plain = core.config.replace(normalization=dict(IDENTITY))
    cfg = ContextVLAConfig(preset=core.config.preset, core=plain.to_dict(), input_features=inputs,
                           output_features=outputs, normalization_mapping=mapping, device="cpu")
    policy = ContextVLAPolicy(cfg, skip_init_from=True)
    policy.model.load_state_dict(core.state_dict(), strict=True)
    d = Path(out)
    policy.save_pretrained(d)
    pre, post = make_contextvla_pre_post_processors(cfg, dataset_stats=stats)
    for step in pre.steps:
        if isinstance(step, NormalizerProcessorStep):
            step.eps = eps
    pre.save_pretrained(d)
    post.save_pretrained(d)
    return d


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lerobot-contextvla", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, helptext in (("to-contextvla", "a LeRobot checkpoint of --policy.type=contextvla -> contextvla's layout"),
                           ("to-lerobot", "a contextvla checkpoint -> LeRobot's layout (for --policy.path)")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("src", type=Path)
        s.add_argument("out", type=Path)
        s.add_argument("--approximate", action="store_true", help="convert even where the floats would differ")
    args = p.parse_args(argv)
    fn = to_contextvla if args.cmd == "to-contextvla" else to_lerobot
    try:
        d = fn(args.src, args.out, approximate=args.approximate)
    except (FileNotFoundError, ValueError) as e:
        print(f"lerobot-contextvla {args.cmd}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"command": args.cmd, "from": str(args.src), "to": str(d)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

