"""What a contextvla policy's context token m carries (``contextvla inspect``).

- :mod:`~contextvla.inspect.attention`: attention probabilities recomputed from the model's own block
  calls (recorded with forward hooks; no model code changed) and the mass on ``m`` per block / head;
- :mod:`~contextvla.inspect.trace`: one policy call on one window with its block calls; probe features;
- :mod:`~contextvla.inspect.probe`: phase labels and an L2 logistic-regression probe split by episode.
"""
