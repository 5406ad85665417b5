"""What a contextvla policy's context token m carries: attention on m, a phase probe, success without m.

    from contextvla.inspect import inspect_checkpoint
    report = inspect_checkpoint("runs/ctx/final", "pnp-twice", episodes=20)   # the inspect.json dict

Command line: ``contextvla inspect`` (:mod:`contextvla.inspect.cli`). The parts, one per module:

- :mod:`~contextvla.inspect.attention`: attention probabilities recomputed from the model's own block
  calls (recorded with forward hooks; no model code changed) and the mass on ``m`` per block / head;
- :mod:`~contextvla.inspect.trace`: one policy call on one window with its block calls; probe features;
- :mod:`~contextvla.inspect.rollout`: scripted-expert episodes, the policy watching every step;
- :mod:`~contextvla.inspect.probe`: phase labels and an L2 logistic-regression probe split by episode;
- :mod:`~contextvla.inspect.ablation`: success as-is vs ``mode=drop`` on the same seeds (McNemar);
- :mod:`~contextvla.inspect.run`: the whole measurement as the ``inspect.json`` dict (its schema);
- :mod:`~contextvla.inspect.report`: the printed summary and ``inspect.png``, from that dict.
"""

from .run import NoContextTokenError, inspect_checkpoint, require_context_token

__all__ = ["NoContextTokenError", "inspect_checkpoint", "require_context_token"]
