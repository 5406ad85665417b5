"""Load Qwen2.5-VL weights (the official ContextVLA checkpoint or a plain Qwen2.5-VL one) into ``Qwen25VLBackbone``.

The official model (huiwon-jang/ContextVLA ``qwen_fast/src/models/modeling_contextvla.py``,
transformers 4.53) is ``Qwen2_5_VLForConditionalGeneration`` in the pre-4.52 module layout (``.visual``
beside ``.model`` = the decoder) with every decoder layer wrapped in ``LayerWrapper`` (attribute
``layer``), ``embed_tokens`` / ``lm_head`` replaced by untied 153713-row copies (FAST ids
151665..153712), saved with ``safetensors.torch.save_model`` / ``load_sharded_checkpoint``.
Three layouts are recognised (``<X>`` copied unchanged; targets are names inside our
``backbone.vlm``, i.e. ``backbone.vlm.<target>`` in a ``ContextVLAPolicy``):

=================================  ==================================  ==========================================
official ContextVLA (contextvla)   HF < 4.52 (hf_legacy)                target = installed HF (hf)
=================================  ==================================  ==========================================
``visual.<X>``                     ``visual.<X>``                      ``model.visual.<X>``
``model.embed_tokens.weight``      ``model.embed_tokens.weight``       ``model.language_model.embed_tokens.weight``
``model.layers.<i>.layer.<X>``     ``model.layers.<i>.<X>``            ``model.language_model.layers.<i>.<X>``
``model.norm.weight``              ``model.norm.weight``               ``model.language_model.norm.weight``
``lm_head.weight``                 ``lm_head.weight`` (absent if tied) ``lm_head.weight``
=================================  ==================================  ==========================================

``<X>`` inside a decoder layer: ``self_attn.{q,k,v}_proj.{weight,bias}``, ``self_attn.o_proj.weight``,
``mlp.{gate,up,down}_proj.weight``, ``input_layernorm.weight``, ``post_attention_layernorm.weight``;
inside ``visual``: ``patch_embed.proj.weight``, ``blocks.<j>.{norm1,norm2}.weight``,
``blocks.<j>.attn.{qkv,proj}.{weight,bias}``, ``blocks.<j>.mlp.{gate,up,down}_proj.{weight,bias}``,
``merger.ln_q.weight``, ``merger.mlp.{0,2}.{weight,bias}``. A leading ``module.`` (DDP) is dropped.
RoPE ``inv_freq`` buffers (``*.rotary_emb.*``, ``visual.rotary_pos_emb.*``) are ignored if present.

Strict: every parameter of the backbone must be covered, every checkpoint tensor must map onto
one, shapes must match -- otherwise ``CheckpointError`` names the keys (nothing is copied then).
Tied embeddings (``backbone.tie_word_embeddings=True``, e.g. the Qwen2.5-VL-3B base): a file
without ``lm_head.weight`` is fine; one with it must equal ``embed_tokens``.

FAST rows. Our FAST head maps FAST token ``t`` to id ``vocab_size - 1 - fast.skip_tokens - t``
(counting down); the official code uses ``151665 + t`` (counting up, ``<robot_action_t>``). With
the ``qwen_3b`` preset (vocab 153713, ``fast.skip_tokens=0``) both use ids 151665..153712, in
opposite order, so for the official layout the loader reverses those rows of ``embed_tokens``
and ``lm_head`` (``reverse_fast_rows="auto"``); ``None`` keeps the file's order (what the library
model loaded from the same file computes), ``(first_id, count)`` reverses another range.

What the weights do NOT carry over: the official procedure around them. Its attention (one causal
mask) and its mean pooling are ours on Qwen2.5-VL, but its positions (sliced to the compressed length
after the context token is prepended at index 0), its Qwen chat template with
``<|vision_start|>``/``<|vision_end|>`` around each image, its prompt (the raw task) and its end token
(``<|im_end|>``) are not, so the loaded model starts from the official weights but is not the official
inference procedure. ``scripts/check_official_contextvla.py`` runs the official code on the same
weights: equal to 3e-6 on our token sequence, and what each of these differences changes (docs/parity.md,
"Parity with the official ContextVLA code").
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

OFFICIAL_VOCAB = 153713
OFFICIAL_FAST_RANGE = (151665, 2048)  # first id, count: <robot_action_0> .. <robot_action_2047>
EMBED = "model.language_model.embed_tokens.weight"
LM_HEAD = "lm_head.weight"

_IGNORED = re.compile(r"(^|\.)(rotary_emb|rotary_pos_emb)\.(original_)?inv_freq$")
_LAYER = re.compile(r"^model\.layers\.(\d+)\.(layer\.)?(.+)$")


class CheckpointError(ValueError):
    """A checkpoint that does not fit the backbone (names the offending keys)."""


@dataclass
class LoadReport:
    layout: str  # "contextvla" | "hf_legacy" | "hf"
    loaded: int  # tensors copied
    ignored: list[str] = field(default_factory=list)  # known non-parameter keys skipped
    reversed_rows: tuple[int, int] | None = None  # (first_id, count) of embed/lm_head rows reversed
    expanded_from: int | None = None  # rows copied from a smaller vocabulary (``expand_vocab``)


# ----------------------------------------------------------------------------------------------
# names
# ----------------------------------------------------------------------------------------------
def detect_layout(keys: list[str]) -> str:
    keys = [k.removeprefix("module.") for k in keys]
    if any(k.startswith(("model.visual.", "model.language_model.")) for k in keys):
        return "hf"
    if any(_LAYER.match(k) and _LAYER.match(k).group(2) for k in keys):
        return "contextvla"
    return "hf_legacy"


def target_key(key: str, layout: str) -> str | None:
    """A checkpoint key -> its name in the installed ``Qwen2_5_VLForConditionalGeneration``;
    ``""`` for a known non-parameter (ignored), ``None`` when it fits no rule (unexpected)."""
    key = key.removeprefix("module.")
    if _IGNORED.search(key):
        return ""
    if key == LM_HEAD:
        return LM_HEAD
    if layout == "hf":
        return key if key.startswith(("model.visual.", "model.language_model.")) else None
    if key.startswith("visual."):
        return "model." + key
    m = _LAYER.match(key)
    if m:
        wrapped = m.group(2) is not None
        if wrapped != (layout == "contextvla"):
            return None  # a wrapped key in an unwrapped file, or the reverse
        return f"model.language_model.layers.{m.group(1)}.{m.group(3)}"
    if key in ("model.embed_tokens.weight", "model.norm.weight"):
        return "model.language_model." + key[len("model."):]
    return None


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------
def checkpoint_files(source: str | Path) -> list[Path]:
    """The weight files of a checkpoint: a ``.safetensors`` / ``.bin`` file, a directory (sharded with
    ``model.safetensors.index.json`` / ``pytorch_model.bin.index.json``, or single-file), or a hub id
    (downloaded with ``huggingface_hub.snapshot_download``; needs network access)."""
    path = Path(source)
    if path.is_file():
        return [path]
    if not path.is_dir():
        try:
            from huggingface_hub import snapshot_download

            path = Path(snapshot_download(str(source), allow_patterns=["*.safetensors", "*.json", "*.bin"]))
        except Exception as e:  # report what was tried
            raise FileNotFoundError(f"{source!r} is neither a checkpoint file, a directory nor a reachable hub "
                                    f"repository ({type(e).__name__}: {e})") from e
    for index in ("model.safetensors.index.json", "pytorch_model.bin.index.json"):
        if (path / index).is_file():
            shards = sorted(set(json.loads((path / index).read_text())["weight_map"].values()))
            return [path / s for s in shards]
    for single in ("model.safetensors", "pytorch_model.bin"):
        if (path / single).is_file():
            return [path / single]
    found = sorted(path.glob("*.safetensors"))
    if found:
        return found
    raise FileNotFoundError(f"{path}: no model.safetensors(.index.json), pytorch_model.bin(.index.json) or "
                            "*.safetensors file")


def _tensors(files: list[Path], with_data: bool, only: set[str] | None = None) -> Iterator[tuple[str, Any]]:
    """(key, tensor) or, without data, (key, shape) for every tensor of the files (or those in ``only``),
    one tensor at a time for safetensors files."""
    for f in files:
        if f.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(f), framework="pt") as handle:
                for key in handle.keys():  # noqa: SIM118 -- safe_open is not a dict
                    if only is None or key in only:
                        yield key, handle.get_tensor(key) if with_data else tuple(handle.get_slice(key).get_shape())
        else:
            state = torch.load(str(f), map_location="cpu", weights_only=True)
            for key, t in state.items():
                if only is None or key in only:
                    yield key, t if with_data else tuple(t.shape)


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------
def _short(items: list[str], n: int = 8) -> str:
    return ", ".join(items[:n]) + (f", ... ({len(items)} in all)" if len(items) > n else "")


def _layer_count(names) -> int:
    idx = {int(m.group(1)) for n in names if (m := re.match(r"^model\.language_model\.layers\.(\d+)\.", n))}
    return max(idx) + 1 if idx else 0


def load_checkpoint(backbone: nn.Module, source: str | Path, *,
                    reverse_fast_rows: tuple[int, int] | str | None = "auto",
                    expand_vocab: int | None = None) -> LoadReport:
    """Copy a Qwen2.5-VL checkpoint (any layout above) into ``backbone.vlm``.

    ``reverse_fast_rows``: ``"auto"`` = ``OFFICIAL_FAST_RANGE`` for the official layout with the
    official vocabulary, else nothing; ``None``: never; ``(first_id, count)``: that range.
    ``expand_vocab=k``: the file's vocabulary may be smaller than ours (e.g. the 151936-row base
    Qwen2.5-VL-3B into the 153713-row ``qwen_3b`` preset): its first ``k`` rows of ``embed_tokens`` /
    ``lm_head`` are copied, the others keep their initialisation (the official expansion uses 151664).
    """
    vlm = backbone.vlm
    files = checkpoint_files(source)
    shapes = dict(_tensors(files, with_data=False))
    layout = detect_layout(list(shapes))
    params = dict(vlm.named_parameters(remove_duplicate=False))
    tied = vlm.lm_head.weight is vlm.model.language_model.embed_tokens.weight

    mapping: dict[str, str] = {}
    taken: set[str] = set()
    ignored, unexpected, bad_shape = [], [], []
    for key, shape in shapes.items():
        name = target_key(key, layout)
        if name == "":
            ignored.append(key)
            continue
        if name is None or name not in params:
            unexpected.append(key)
            continue
        if name in taken:
            unexpected.append(f"{key} (a second tensor for {name})")
            continue
        want = tuple(params[name].shape)
        vocab_rows = name in (EMBED, LM_HEAD) and expand_vocab is not None
        smaller_vocab = vocab_rows and len(shape) == 2 and shape[1] == want[1] and expand_vocab <= shape[0] <= want[0]
        if shape != want and not smaller_vocab:
            hint = " (vocab_size differs: set backbone.vocab_size, or expand_vocab=...)" \
                if name in (EMBED, LM_HEAD) else ""
            bad_shape.append(f"{key}: checkpoint {shape} vs model {want}{hint}")
            continue
        mapping[key] = name
        taken.add(name)
    covered = taken
    missing = [n for n in params if n not in covered and not (tied and n == LM_HEAD)]
    if tied and EMBED not in covered and LM_HEAD in covered:  # a tied file may keep only lm_head
        missing = [n for n in missing if n != EMBED]
    problems = []
    if missing:
        hint = ""
        if missing == [LM_HEAD]:
            hint = " -- the file ties lm_head to embed_tokens: set backbone.tie_word_embeddings=True"
        n_ckpt, n_model = _layer_count(mapping.values()), _layer_count(params)
        if n_ckpt and n_ckpt != n_model:
            hint += f" -- the checkpoint has {n_ckpt} decoder layers, the config {n_model}"
        problems.append(f"missing (in the model, not in the checkpoint): {_short(missing)}{hint}")
    if unexpected:
        problems.append(f"unexpected (in the checkpoint, no place in the model): {_short(unexpected)}")
    if bad_shape:
        problems.append(f"shape mismatch: {_short(bad_shape)}")
    if tied and {EMBED, LM_HEAD} <= covered:  # a tied backbone takes both only if they are one tensor
        pair = dict(_tensors(files, with_data=True, only={k for k, n in mapping.items() if n in (EMBED, LM_HEAD)}))
        embed, head = (next(v for k, v in pair.items() if mapping[k] == n) for n in (EMBED, LM_HEAD))
        if not torch.equal(embed, head):
            problems.append("lm_head.weight differs from embed_tokens.weight but the backbone ties them "
                            "(set backbone.tie_word_embeddings=False)")
    if problems:
        raise CheckpointError(f"{source} ({layout} layout) does not fit the Qwen2.5-VL backbone: "
                              + "; ".join(problems))

    if reverse_fast_rows == "auto":
        reverse_fast_rows = OFFICIAL_FAST_RANGE if layout == "contextvla" and \
            params[EMBED].shape[0] == OFFICIAL_VOCAB else None
    if reverse_fast_rows is not None:
        first, count = reverse_fast_rows
        if first < 0 or first + count > params[EMBED].shape[0]:
            raise CheckpointError(f"reverse_fast_rows={reverse_fast_rows} is outside the vocabulary "
                                  f"({params[EMBED].shape[0]} rows)")

    vocab_rows = [shapes[k][0] for k, n in mapping.items() if n in (EMBED, LM_HEAD)]
    expanded_from = vocab_rows[0] if vocab_rows and vocab_rows[0] != params[EMBED].shape[0] else None
    with torch.no_grad():
        for key, value in _tensors(files, with_data=True, only=set(mapping)):
            param = params[mapping[key]]  # tied: embed_tokens and lm_head are one parameter (checked equal above)
            if tuple(value.shape) != tuple(param.shape):  # expand_vocab: a smaller vocabulary
                param[:expand_vocab].copy_(value[:expand_vocab])
            else:
                param.copy_(value)
        if reverse_fast_rows is not None:
            first, count = reverse_fast_rows
            done = set()
            for name in (EMBED, LM_HEAD):
                p = params[name]
                if p.data_ptr() not in done:  # tied: one tensor
                    done.add(p.data_ptr())
                    p[first: first + count] = p[first: first + count].flip(0).clone()
    return LoadReport(layout=layout, loaded=len(mapping), ignored=ignored,
                      reversed_rows=tuple(reverse_fast_rows) if reverse_fast_rows is not None else None,
                      expanded_from=expanded_from)
