"""Parameter names of pi0 / PaliGemma checkpoints, how they map onto ``ContextVLAPolicy``, and readers
for the files that come with them (config.json, normalization statistics, tokenizer).

Mapping table (pi0 keys shown without LeRobot's ``model.`` prefix; the openpi PyTorch layout is
the same without it). ``<X>`` is copied unchanged; ``<P>`` goes through the PaliGemma table below.

=====================================================================  ==========================================
pi0 checkpoint (LeRobot ``model.`` + / openpi PyTorch)                  ContextVLAPolicy
=====================================================================  ==========================================
``paligemma_with_expert.paligemma.<P>``                                ``backbone.vlm.<P'>``
``paligemma_with_expert.gemma_expert.model.<X>`` (layers, norm)        ``head.expert.<X>``
``paligemma_with_expert.gemma_expert.lm_head.weight``                  ignored: pi0 never reads it (the expert
                                                                       has ``embed_tokens = None``)
``state_proj.<X>``, ``action_in_proj.<X>``, ``action_out_proj.<X>``,   ``head.<same>.<X>``
``action_time_mlp_in.<X>``, ``action_time_mlp_out.<X>``
``time_mlp_in.<X>`` / ``time_mlp_out.<X>`` (alias LeRobot accepts)     ``head.action_time_mlp_in/out.<X>``
=====================================================================  ==========================================

PaliGemma table ``<P> -> <P'>`` (any ``transformers`` layout of ``PaliGemmaForConditionalGeneration``
-> the installed one, where ``SiglipVisionModel`` has no ``vision_model`` level any more):

==========================================================================  ===================================
``model.vision_tower.vision_model.<X>``, ``model.vision_tower.<X>``,         ``model.vision_tower.<X>``
``vision_tower.vision_model.<X>``, ``vision_tower.<X>``
``model.multi_modal_projector.<X>``, ``multi_modal_projector.<X>``           ``model.multi_modal_projector.<X>``
``model.language_model.<X>``, ``language_model.model.<X>``                   ``model.language_model.<X>``
``lm_head.weight``, ``language_model.lm_head.weight``                        ``lm_head.weight``
==========================================================================  ===================================

Tied weights: our ``backbone.vlm.lm_head.weight`` *is* ``...language_model.embed_tokens.weight``.
``safetensors.torch.save_model`` keeps only the name that sorts first, so files written with the
two tied (openpi, LeRobot < 0.6) carry ``paligemma.lm_head.weight`` and no ``embed_tokens``: it is
loaded into ``embed_tokens`` (and so into the tied ``lm_head``). LeRobot 0.6.1 does not tie them
(``pi_gemma.py`` replaces the language model after ``transformers`` tied it), so its files hold
both names as two different tensors; its own ``from_pretrained`` ends with ``embed_tokens`` from the
``embed_tokens`` key. pi0 (the flow head) never reads ``lm_head``, so ``embed_tokens`` is loaded and
the differing ``lm_head`` is listed in ``LoadReport.ignored`` (strict loading passes); a head that
reads ``lm_head`` (pi0-FAST) refuses such a file. Equal tensors under both names load either way.

Known non-parameter keys (never "unexpected", never required): the expert's ``lm_head`` above,
``*.rotary_emb.inv_freq`` / ``*.position_ids`` buffers (persisted by old ``transformers``), and the
normalization buffers of LeRobot < 0.4 (``normalize_inputs.*``, ``normalize_targets.*``,
``unnormalize_outputs.*``), which ``pi0.py`` reads as normalization statistics.

dtype rules (``FP32_RULES``), applied to our names when loading in bfloat16:

- ``lerobot`` (default): the whole vision tower and projector, every ``input_layernorm`` /
  ``post_attention_layernorm`` and both final norms stay float32 (LeRobot 0.6.1's
  ``PaliGemmaWithExpertModel.to_bfloat16_for_selected_params``: it keeps the full vision path in
  fp32 so stock ``transformers`` never mixes dtypes inside SigLIP).
- ``openpi``: only the SigLIP patch embedding (weight, bias), the position embedding and the
  same decoder norms stay float32 (openpi ``gemma_pytorch.py``; openpi patches SigLIP to cast
  its hidden states to bf16 after the embeddings, which stock ``transformers`` does not do).

Both references cast only ``paligemma_with_expert`` (``PI0Pytorch`` passes the precision to it
alone), so under both rules pi0's projections ``state_proj``, ``action_in_proj``,
``action_out_proj``, ``action_time_mlp_in`` / ``_out`` (``head.<name>.*`` here) stay float32: the
suffix is embedded in float32 and cast to the expert's dtype, the expert's output is cast back to
float32 for ``action_out_proj`` (``heads/flow.py``), as ``PI0Pytorch`` does.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open

from ..io_keys import ACTION_KEY as ACTION
from ..io_keys import STATE_KEY as STATE

LEROBOT, OPENPI, PALIGEMMA = "lerobot", "openpi", "paligemma"
_LEROBOT_MODES = {"MEAN_STD": "mean_std", "QUANTILES": "quantile", "IDENTITY": "identity"}
PI0_ROOT = "paligemma_with_expert."
HEAD_PROJECTIONS = ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out")
HEAD_ALIASES = {"time_mlp_in": "action_time_mlp_in", "time_mlp_out": "action_time_mlp_out"}
LEGACY_NORM_PREFIXES = ("normalize_inputs.", "normalize_targets.", "unnormalize_outputs.")
_BUFFER = re.compile(r"(^|\.)(rotary_emb\.(original_)?inv_freq|position_ids)$")

_PALIGEMMA_RULES = (
    (re.compile(r"^(model\.)?vision_tower\.(vision_model\.)?"), "model.vision_tower."),
    (re.compile(r"^(model\.)?multi_modal_projector\."), "model.multi_modal_projector."),
    (re.compile(r"^(model\.language_model|language_model\.model)\."), "model.language_model."),
    (re.compile(r"^(language_model\.)?lm_head\."), "lm_head."),
)


def paligemma_key(key: str) -> str | None:
    """A ``PaliGemmaForConditionalGeneration`` key (any layout) -> the installed layout, or None."""
    for pattern, repl in _PALIGEMMA_RULES:
        if pattern.match(key):
            return pattern.sub(repl, key, count=1)
    return None


def is_known_extra(key: str) -> bool:
    """Checkpoint keys that are expected and carry no parameter of ours."""
    bare = key[len("model."):] if key.startswith("model." + PI0_ROOT) else key
    return (bare.startswith(PI0_ROOT + "gemma_expert.lm_head.") or bool(_BUFFER.search(key))
            or key.startswith(LEGACY_NORM_PREFIXES))


def detect_layout(keys) -> str:
    """``lerobot`` (``model.paligemma_with_expert.*``) or ``openpi`` (``paligemma_with_expert.*``)."""
    keys = list(keys)
    if any(k.startswith("model." + PI0_ROOT) for k in keys):
        return LEROBOT
    if any(k.startswith(PI0_ROOT) for k in keys):
        return OPENPI
    hint = ""
    if any(k.startswith("backbone.vlm.") for k in keys):
        hint = " It looks like a contextvla checkpoint: use ContextVLAPolicy.from_pretrained."
    elif any(paligemma_key(k) for k in keys):
        hint = " It looks like a plain PaliGemma checkpoint: use contextvla.weights.pi0.load_paligemma."
    raise ValueError(f"not a pi0 checkpoint: no key starts with 'model.{PI0_ROOT}' (LeRobot) or "
                     f"'{PI0_ROOT}' (openpi PyTorch); first keys: {sorted(keys)[:3]}.{hint}")


def map_pi0_key(key: str, layout: str) -> str | None:
    """A pi0 checkpoint key -> our state-dict name (before tying), or None if it maps to nothing."""
    if layout == LEROBOT:
        if not key.startswith("model."):
            return None
        key = key[len("model."):]
    if key.startswith(PI0_ROOT + "paligemma."):
        inner = paligemma_key(key[len(PI0_ROOT + "paligemma."):])
        return None if inner is None else "backbone.vlm." + inner
    if key.startswith(PI0_ROOT + "gemma_expert.model."):
        rest = key[len(PI0_ROOT + "gemma_expert.model."):]
        return None if rest.startswith("embed_tokens.") else "head.expert." + rest
    name, _, rest = key.partition(".")
    name = HEAD_ALIASES.get(name, name)
    return f"head.{name}.{rest}" if name in HEAD_PROJECTIONS and rest else None


def map_paligemma_key(key: str) -> str | None:
    """A Hugging Face PaliGemma checkpoint key -> our state-dict name, or None."""
    inner = paligemma_key(key)
    return None if inner is None else "backbone.vlm." + inner


def reference_pi0_key(ours: str, layout: str = LEROBOT) -> str | None:
    """Inverse of ``map_pi0_key`` (the name a reference checkpoint uses), for messages and tests."""
    prefix = "model." if layout == LEROBOT else ""
    if ours.startswith("backbone.vlm.model.vision_tower."):
        rest = ours[len("backbone.vlm.model.vision_tower."):]
        return f"{prefix}{PI0_ROOT}paligemma.model.vision_tower.vision_model.{rest}"
    if ours.startswith("backbone.vlm."):
        return f"{prefix}{PI0_ROOT}paligemma.{ours[len('backbone.vlm.'):]}"
    if ours.startswith("head.expert."):
        return f"{prefix}{PI0_ROOT}gemma_expert.model.{ours[len('head.expert.'):]}"
    if ours.startswith("head.") and ours.split(".")[1] in HEAD_PROJECTIONS:
        return prefix + ours[len("head."):]
    return None


# ----------------------------------------------------------------------------------------------
# dtype rules
# ----------------------------------------------------------------------------------------------
_DECODER_NORMS = re.compile(r"(input_layernorm|post_attention_layernorm)\.|"
                            r"^(backbone\.vlm\.model\.language_model|head\.expert)\.norm\.")
_VISION_EMBEDDINGS = re.compile(r"vision_tower\.embeddings\.(patch_embedding|position_embedding)\.")


def _head_projection(name: str) -> bool:
    parts = name.split(".")
    return len(parts) > 2 and parts[0] == "head" and parts[1] in HEAD_PROJECTIONS


def _lerobot_fp32(name: str) -> bool:
    return ("vision_tower." in name or "multi_modal_projector." in name or bool(_DECODER_NORMS.search(name))
            or _head_projection(name))


def _openpi_fp32(name: str) -> bool:
    return bool(_VISION_EMBEDDINGS.search(name) or _DECODER_NORMS.search(name)) or _head_projection(name)


FP32_RULES: dict[str, Callable[[str], bool]] = {LEROBOT: _lerobot_fp32, OPENPI: _openpi_fp32}


# ----------------------------------------------------------------------------------------------
# files that come with checkpoints (see pi0.py for the search order)
# ----------------------------------------------------------------------------------------------
def find_stats(d: Path, ckpt: Any = None) -> tuple[dict | None, str | None, dict[str, str], str]:
    """(stats for ``observation.state`` / ``action``, the file they came from, normalization modes,
    normalization style: ``"lerobot"`` for LeRobot's processor files and buffers, else ``"openpi"``)."""
    stats, modes = {}, {}
    sources = []
    for name, step_name in (("policy_preprocessor.json", "normalizer_processor"),
                            ("policy_postprocessor.json", "unnormalizer_processor")):
        f = d / name
        if not f.is_file():
            continue
        for step in json.loads(f.read_text()).get("steps", []):
            if step.get("registry_name") == step_name and step.get("state_file") and (d / step["state_file"]).is_file():
                _merge_flat(stats, _read_flat(d / step["state_file"]))
                sources.append(step["state_file"])
                modes.update(lerobot_modes(step.get("config", {}).get("norm_map") or {}))
    if not sources:
        for f in sorted(d.glob("policy_*processor_step_*normalizer_processor.safetensors")):
            _merge_flat(stats, _read_flat(f))
            sources.append(f.name)
    if sources and stats:
        return stats, ", ".join(sources), modes, LEROBOT
    for f in (d / "stats.json", d / "meta" / "stats.json"):
        if f.is_file():
            s = stats_dict(json.loads(f.read_text()))
            if s:
                return s, str(f.relative_to(d)), {}, OPENPI
    found = sorted(d.glob("assets/**/norm_stats.json"))  # openpi asset ids may hold a "/": physical-intelligence/libero
    if len(found) > 1:
        raise ValueError(f"{d} has several openpi norm stats ({[str(f.relative_to(d)) for f in found]}); "
                         "pass stats=<path to the right norm_stats.json>")
    if found:
        s = stats_dict(json.loads(found[0].read_text()))
        if not s:
            raise ValueError(f"{found[0]}: no 'state' / 'actions' entries under 'norm_stats'")
        return s, str(found[0].relative_to(d)), {}, OPENPI
    if ckpt is not None:
        legacy = {}
        for k in ckpt.keys:
            if k.startswith(LEGACY_NORM_PREFIXES) and k.split(".")[1] in ("buffer_observation_state", "buffer_action"):
                feat = STATE if k.split(".")[1] == "buffer_observation_state" else ACTION
                t = ckpt.get(k).float().flatten()
                if bool(torch.isfinite(t).all()):  # LeRobot fills unset statistics with inf
                    legacy.setdefault(feat, {})[k.rsplit(".", 1)[1]] = t.tolist()
        if legacy:
            return legacy, "model.safetensors (LeRobot < 0.4 normalization buffers)", {}, LEROBOT
    return None, None, {}, OPENPI


def _read_flat(path: Path) -> dict[str, dict[str, list[float]]]:
    out: dict[str, dict[str, list[float]]] = {}
    with safe_open(str(path), framework="pt") as f:
        for k in f.keys():
            feat, _, stat = k.rpartition(".")
            if feat in (STATE, ACTION):
                out.setdefault(feat, {})[stat] = f.get_tensor(k).float().flatten().tolist()
    return out


def _merge_flat(into: dict, new: dict) -> None:
    for feat, d in new.items():
        for stat, v in d.items():
            into.setdefault(feat, {}).setdefault(stat, v)


def stats_dict(raw: dict) -> dict:
    """Our keys from LeRobot / contextvla stats (``observation.state``, ``action``) or openpi
    ``{"norm_stats": {"state", "actions"}}``; other features are dropped."""
    raw = raw.get("norm_stats", raw)
    out = {}
    for names, ours in (((STATE, "state"), STATE), ((ACTION, "actions"), ACTION)):
        entry = next((raw[n] for n in names if isinstance(raw.get(n), dict)), None)
        if entry is not None:
            out[ours] = {k: torch.as_tensor(v, dtype=torch.float64).flatten().tolist() for k, v in entry.items()
                         if v is not None}
    return out


def lerobot_modes(norm_map: dict) -> dict[str, str]:
    """LeRobot ``norm_map`` / ``normalization_mapping`` -> our modes. A mode we lack (MIN_MAX,
    QUANTILE10) is kept by name, so the config rejects it unless ``normalization=`` overrides it."""
    return {feat: _LEROBOT_MODES.get(norm_map[kind], norm_map[kind])
            for kind, feat in (("STATE", STATE), ("ACTION", ACTION)) if norm_map.get(kind) is not None}


def pi0_config_overrides(d: Path) -> dict[str, Any]:
    """Config fields a pi0 checkpoint's config.json declares (LeRobot or openpi), as our field names."""
    f = d / "config.json"
    if not f.is_file():
        return {}
    c = json.loads(f.read_text())
    out: dict[str, Any] = {}
    for key, want in (("paligemma_variant", "gemma_2b"), ("action_expert_variant", "gemma_300m")):
        if key in c and not str(c[key]).startswith(want):
            raise ValueError(f"{f}: {key}={c[key]!r}, but the pi0 preset is {want}")
    if "type" in c:  # LeRobot PreTrainedConfig
        if c["type"] != "pi0":
            raise ValueError(f"{f}: policy type {c['type']!r}; load_pi0 reads pi0 checkpoints only")
        for theirs, ours in (("chunk_size", "action_horizon"), ("n_action_steps", "n_action_steps"),
                             ("max_state_dim", "max_state_dim"), ("max_action_dim", "max_action_dim"),
                             ("tokenizer_max_length", "max_text_len"), ("num_inference_steps", "num_inference_steps"),
                             ("image_resolution", "image_size")):
            if c.get(theirs) is not None:
                out[ours] = c[theirs]
        feats = {**(c.get("input_features") or {}), **(c.get("output_features") or {})}
        cams = [k[len("observation.images."):] for k, v in feats.items()
                if k.startswith("observation.images.") and (v or {}).get("type", "VISUAL") == "VISUAL"]
        if cams:
            out["cameras"] = cams
        for feat, ours in ((STATE, "state_dim"), (ACTION, "action_dim")):
            if feats.get(feat, {}).get("shape"):
                out[ours] = int(feats[feat]["shape"][-1])
        modes = lerobot_modes(c.get("normalization_mapping") or {})
        if modes:
            out["normalization"] = modes
    else:  # openpi (examples/convert_jax_model_to_pytorch.py)
        if c.get("action_horizon") is not None:
            out["action_horizon"] = out["n_action_steps"] = int(c["action_horizon"])
        if c.get("action_dim") is not None:
            out["max_action_dim"] = out["max_state_dim"] = int(c["action_dim"])
    return out


def paligemma_config_overrides(d: Path) -> dict[str, Any]:
    """Backbone dimensions from a Hugging Face PaliGemma config.json, as our field names."""
    f = d / "config.json"
    if not f.is_file():
        return {}
    c = json.loads(f.read_text())
    if c.get("model_type", "paligemma") != "paligemma":
        raise ValueError(f"{f}: model_type {c.get('model_type')!r}, expected 'paligemma'")
    t, v = c.get("text_config") or {}, c.get("vision_config") or {}
    if t.get("model_type", "gemma") != "gemma":
        raise ValueError(f"{f}: text model {t.get('model_type')!r}; only Gemma (PaliGemma 1) backbones are supported")
    text = {k: t[k] for k in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                              "num_key_value_heads", "head_dim", "rope_theta", "rms_norm_eps") if k in t}
    vision = {k: v[k] for k in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                                "patch_size") if k in v}
    backbone: dict[str, Any] = {"text": text, "vision": vision}
    vocab = t.get("vocab_size", c.get("vocab_size"))
    if vocab is not None:
        backbone["vocab_size"] = int(vocab)
    out: dict[str, Any] = {"backbone": backbone}
    if "image_size" in v:
        out["image_size"] = [v["image_size"], v["image_size"]]
    return out


def find_tokenizer(d: Path) -> tuple[str | None, int | None]:
    for cand in (d, d / "tokenizer"):
        if any((cand / n).is_file() for n in ("tokenizer.json", "tokenizer.model", "tokenizer_config.json")):
            return str(cand), None
    f = d / "policy_preprocessor.json"
    if f.is_file():
        for step in json.loads(f.read_text()).get("steps", []):
            if step.get("registry_name") == "tokenizer_processor":
                cfg = step.get("config", {})
                name = cfg.get("tokenizer_name")
                if name and (d / name).is_dir():
                    name = str(d / name)
                return name, cfg.get("max_length")
    return None, None
