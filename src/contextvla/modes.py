"""The modes (``ContextVLAConfig.mode``) as one table, and the one function that plans a call's computation.

Each ``Mode`` says, as data, everything the rest of the package needs to know about a mode:

- ``below`` / ``above``: the attention rule in blocks < n and in blocks >= n (n = ``compress_layer``),
  ``NATIVE`` (the backbone's own prefix attention) or ``CAUSAL`` (the paper's rule: additionally no
  visual token sees a later frame or the text); ``context.attention_mask`` implements them;
- ``past``: how far the past frames go through the VLM blocks: ``NONE`` (never: the VLM sees the
  current frame and the text only), ``TO_N`` (blocks < n, then they leave) or ``ALL`` (every block);
- ``context_token``: at the block where the past leaves, its mean over valid tokens is kept as ONE
  token ``m`` in front of the current frame;
- ``vision_memory``: the history lives in the vision tower instead (MEM-style space-time layers;
  needs a backbone with the ``"vision_memory"`` trait, ``contextvla.backbones``);
- ``summary``: one line for tables and logs.

Whether the past can be computed before the current frame (and cached across control steps) is
not a column: it follows from the rules (``Mode.past_is_cacheable``): the past never attends to the
current frame or the text in the blocks it goes through when each of them uses ``CAUSAL``, or when
the backbone's own rule is causal. ``full`` is therefore cacheable on Qwen2.5-VL, not on PaliGemma.

``plan(cfg, native)`` turns a config and the backbone's native rule into a ``Plan``: which of the
four computation paths a call takes (``CURRENT``: the current frame only; ``SPLIT``: the past
through its blocks on its own, then the current frame + text attending to its keys/values;
``JOINT``: every frame, the current one and the text as one sequence; ``MEMORY``: the history
folded into the current frame's tokens by the vision tower, then ``CURRENT``'s VLM path). Training
and uncached inference (``context.encode``), the streaming cache (``inference.StreamingPolicy``)
and the latency benchmark (``bench latency``) all follow the same plan.

Adding a mode: one ``Mode`` entry below (and its tests; docs/CONTRACTS.md has the recipe).
Torch-free; imports nothing of ours (``contextvla.config`` reads it).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

NATIVE, CAUSAL = "native", "causal"  # attention rules (context.attention_mask)
NONE, TO_N, ALL = "none", "to_n", "all"  # how far the past frames go through the VLM blocks
CURRENT, SPLIT, JOINT, MEMORY = "current", "split", "joint", "memory"  # computation paths (plan)


@dataclass(frozen=True)
class Mode:
    name: str
    below: str  # attention rule in blocks < n
    above: str  # attention rule in blocks >= n
    past: str  # NONE | TO_N | ALL: VLM blocks the past frames go through
    context_token: bool  # the past's mean is kept as one token m where the past leaves
    vision_memory: bool  # the history lives in the vision tower (space-time layers)
    summary: str

    @property
    def reads_history(self) -> bool:
        """A batch carries the frame window (False: ``single``, which only ever reads the current frame)."""
        return self.past != NONE or self.vision_memory

    def rule(self, layer: int, compress_layer: int) -> str:
        """The attention rule of backbone block ``layer``."""
        return self.below if layer < compress_layer else self.above

    def past_layers(self, num_frames: int, compress_layer: int, num_layers: int) -> int:
        """VLM blocks the past frames go through (0 without a past)."""
        if num_frames == 1 or self.past == NONE:
            return 0
        return num_layers if self.past == ALL else compress_layer

    def past_is_cacheable(self, native: str, past_layers: int, compress_layer: int) -> bool:
        """True when the past never attends to the current frame or the text in the blocks it goes
        through, so it can be computed before the current frame arrives (and cached)."""
        if past_layers == 0 or native == "causal":
            return True
        return all(self.rule(i, compress_layer) == CAUSAL for i in range(past_layers))


MODES: dict[str, Mode] = {m.name: m for m in (
    #     name          below   above   past  context vision_memory
    Mode("single",      NATIVE, NATIVE, NONE, False, False,
         "the current frame and the text only: exactly the backbone (pi0 for pi0 weights)"),
    Mode("full",        NATIVE, NATIVE, ALL,  False, False,
         "all frames in every block with the backbone's own attention (the paper's uncompressed baseline)"),
    Mode("full_causal", CAUSAL, CAUSAL, ALL,  False, False,
         "all frames in every block under the paper's causal rule (cacheable)"),
    Mode("contextvla",  CAUSAL, NATIVE, TO_N, True,  False,
         "the method: causal rule below n, the past pooled into one context token m at block n"),
    Mode("drop",        CAUSAL, NATIVE, TO_N, False, False,
         "the ablation: as contextvla, the past discarded at block n without m"),
    Mode("mem",         NATIVE, NATIVE, NONE, False, True,
         "MEM-style video memory: the history stays in the vision tower; the VLM sees what single sees"),
)}
MODE_NAMES = tuple(MODES)


class _BlockRules(Mapping):
    """mode -> (rule in blocks < n, rule in blocks >= n): a read-only view of the table's rule columns."""

    def __getitem__(self, mode: str) -> tuple[str, str]:
        return MODES[mode].below, MODES[mode].above

    def __iter__(self) -> Iterator[str]:
        return iter(MODES)

    def __len__(self) -> int:
        return len(MODES)


BLOCK_RULES: Mapping[str, tuple[str, str]] = _BlockRules()  # also context.BLOCK_RULES


@dataclass(frozen=True)
class Plan:
    """How a policy call computes its prefix (see ``plan``)."""

    path: str  # CURRENT | SPLIT | JOINT | MEMORY
    past_layers: int  # VLM blocks the past frames go through
    context_token: bool  # SPLIT / JOINT: the past's mean becomes m at block past_layers

    @property
    def uses_past(self) -> bool:
        """The call reads past frames (in VLM blocks or in the vision tower)."""
        return self.path != CURRENT

    @property
    def caches_past(self) -> bool:
        """The past can be computed before the current frame arrives (False only for JOINT)."""
        return self.path != JOINT


def plan(cfg: Any, native: str) -> Plan:
    """The computation path of ``cfg`` (a ``ContextVLAConfig``) on a backbone whose own prefix rule is
    ``native`` ("bidirectional" or "causal"): the one place that chooses between the four paths."""
    mode = MODES[cfg.mode]
    layers = cfg.past_layers
    if cfg.uses_memory:
        path = MEMORY
    elif layers == 0:
        path = CURRENT
    elif mode.past_is_cacheable(native, layers, cfg.compress_layer):
        path = SPLIT
    else:
        path = JOINT
    return Plan(path=path, past_layers=layers, context_token=mode.context_token)
