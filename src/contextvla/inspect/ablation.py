"""Success with ``m`` unattendable: the checkpoint as it is vs the same weights in ``mode="drop"``.

Both go through the evaluation harness (:func:`contextvla.eval.evaluate`) on the same episode seeds
(``seed .. seed + episodes - 1``); ``mode=drop`` is applied the way ``contextvla eval --policy-arg
mode=drop`` applies it: as a config override of ``ContextVLAPolicy.from_pretrained`` (the harness's
``policy_kwargs``). ``drop`` is contextvla with the past discarded at block n and no ``m``
(``context.BLOCK_RULES``), so the weights, the frames and the rules below n are unchanged: a
difference in success is what ``m`` contributes. The episodes are paired by seed, so the exact
McNemar test (:func:`contextvla.eval.stats.mcnemar_exact_p`) applies.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

ARMS = (("as_is", {}), ("drop", {"mode": "drop"}))


def drop_eval(checkpoint: str | Path, task: str, *, episodes: int, seed: int, out_dir: str | Path | None = None,
              max_steps: int | None = None, workers: int = 1, device: str | None = None, progress: bool = True,
              env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``{"episodes", "seed", "seeds", "as_is": {...}, "drop": {...}, "mcnemar_p", "discordant"}`` where
    each arm has ``success`` / ``partial_success`` (k, n, rate, ci95) and ``successes`` per episode."""
    from contextvla.eval import evaluate, mcnemar_exact_p

    out = Path(out_dir) if out_dir is not None else None
    arms: dict[str, Any] = {}
    for name, overrides in ARMS:
        res = evaluate(str(checkpoint), task, episodes=episodes, seed=seed, videos=0, max_steps=max_steps,
                       policy_name=f"{Path(checkpoint).name}:{name}", task_name=task,
                       env_kwargs=dict(env_kwargs or {}), policy_kwargs=dict(overrides), device=device,
                       workers=workers, progress=progress, out_dir=out / name if out is not None else None)
        s = res.summary()
        arms[name] = {"policy_args": dict(overrides), "success": s["success"], "partial_success": s["partial_success"],
                      "successes": [bool(e.success) for e in res.episodes],
                      "results": f"{name}/results.json" if out is not None else None}  # relative to out_dir
    a, d = arms["as_is"]["successes"], arms["drop"]["successes"]
    return {"episodes": episodes, "seed": seed, "seeds": [seed + i for i in range(episodes)], **arms,
            "mcnemar_p": mcnemar_exact_p(a, d),
            "discordant": {"as_is_only": sum(x and not y for x, y in zip(a, d)),
                           "drop_only": sum(y and not x for x, y in zip(a, d))}}
