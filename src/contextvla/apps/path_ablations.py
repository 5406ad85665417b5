"""Path ablations of the ranking grid: the same trained weights evaluated with one path from the past closed.

In pi0's design the past reaches the actions two ways in ContextVLA: through ``m`` (and what the current
tokens took from the past) and through the action decoder's own attention to the past frames' keys in
blocks < n. Each entry closes one: ``m-masked`` (nothing attends to ``m``: ``mode=drop`` on contextvla
weights), ``past-hidden`` (``decoder_sees_past=False``), or both. ``apps.ranking`` runs them,
``apps.ranking_report`` shows them.
"""

from __future__ import annotations

from typing import Any

# Per method: (name, config overrides) of the evaluations with one path from the past closed.
PATH_ABLATIONS: dict[str, tuple[tuple[str, dict[str, Any]], ...]] = {
    "contextvla": (("m-masked", {"mode": "drop"}), ("past-hidden", {"decoder_sees_past": False}),
                   ("m-masked-past-hidden", {"mode": "drop", "decoder_sees_past": False})),
    "drop": (("past-hidden", {"decoder_sees_past": False}),),
}


def effective_ablations(method: str, decoder_hidden: bool) -> list[tuple[str, dict[str, Any]]]:
    """The ablations of ``method`` that change what a run computes, for a run trained with the decoder
    already kept from the past (``decoder_hidden``) or not: each closes a path not closed before."""
    seen, out = {(method, decoder_hidden)}, []
    for name, kw in PATH_ABLATIONS.get(method, ()):
        effect = (kw.get("mode", method), decoder_hidden or kw.get("decoder_sees_past", True) is False)
        if effect not in seen:
            seen.add(effect)
            out.append((name, kw))
    return out


def names() -> list[str]:
    """Every ablation's name, in table order."""
    return list(dict.fromkeys(n for abl in PATH_ABLATIONS.values() for n, _ in abl))
