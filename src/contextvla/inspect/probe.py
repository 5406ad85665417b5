"""A linear probe: can a feature vector tell the task phase, on episodes it was not fitted on?

:func:`fit_logistic` fits an L2-regularized multinomial logistic regression (softmax over the
classes seen in training; two classes is the binary case) on standardized features (mean / std
of the training samples), minimizing ``mean cross-entropy + l2 / 2 * ||W||^2`` (the bias is not
penalized) with full-batch L-BFGS in float64 (torch; deterministic, no sklearn). A training set
with one class gives the constant predictor.

:func:`probe` splits by episode -- the first ``episodes // 2`` episodes train, the rest test, so
no test sample shares an episode with a training sample -- and reports for the test set:
``accuracy``, ``balanced_accuracy`` (mean per-class recall over the classes present in the test
set), ``majority`` (accuracy of always predicting the training set's most frequent class) and
``majority_balanced`` (its balanced accuracy), with ``n_train`` / ``n_test``. Accuracies are None
when the test set is empty.

Task-phase labels (:func:`phase_label`), from the env's ground truth in the info that comes with
the observation:

- ``pnp-twice``: the cube has already been placed on B (``partial_success``, cumulative);
- ``cover-stack``: the cube has been covered (``partial_success``);
- ``clench``: completed close-open cycles so far (``info["cycles"]``), capped at 5 (the success
  count): classes 0..5. The expert cycles every 16 steps, so over a 120-step episode every count
  is visited for ~3 s of it and no class is sparse; counts above 5 would be the sparse ones, and
  whether 5 or 7 cycles are done changes nothing the policy must do;
- ``pick-place``: the cube has been lifted (``partial_success``);
- ``cue-place``: the cued pad (``info["cue"]``: 0, 1, 2), only on steps after the light went out
  (``info["cue_lit"]`` False): the fact the current frame no longer shows. Steps with the light on
  have no label (:func:`phase_label` returns None) and are left out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

CLENCH_CAP = 5
LABELS: dict[str, str] = {
    "pnp-twice": "placed on B so far (info['partial_success']): 0 = not yet, 1 = placed",
    "cover-stack": "cube covered so far (info['partial_success']): 0 = not yet, 1 = covered",
    "clench": f"completed close-open cycles so far (info['cycles']), capped at {CLENCH_CAP}: classes 0..{CLENCH_CAP}",
    "pick-place": "cube lifted so far (info['partial_success']): 0 = not yet, 1 = lifted",
    "cue-place": "the cued pad (info['cue']: 0, 1, 2), on steps after the light went out (info['cue_lit'] False)",
}


def phase_label(task: str, info: Mapping[str, Any]) -> int | None:
    """The phase class of a step from the env's info (see the module docstring); None: no label."""
    if task not in LABELS:
        raise KeyError(f"no phase label for task {task!r}; known: {', '.join(LABELS)}")
    if task == "clench":
        return min(int(info["cycles"]), CLENCH_CAP)
    if task == "cue-place":
        return None if info["cue_lit"] else int(info["cue"])
    return int(bool(info["partial_success"]))


@dataclass
class LogisticModel:
    classes: np.ndarray  # (C,) the class labels, sorted
    mean: np.ndarray  # (D,) standardization
    std: np.ndarray
    weight: np.ndarray | None  # (D, C) None: one class (constant predictor)
    bias: np.ndarray | None

    def predict(self, x: np.ndarray) -> np.ndarray:
        if self.weight is None:
            return np.full(len(x), self.classes[0])
        z = (np.asarray(x, np.float64) - self.mean) / self.std
        return self.classes[np.argmax(z @ self.weight + self.bias, axis=1)]


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2, max_iter: int = 500) -> LogisticModel:
    """L2-regularized multinomial logistic regression on standardized ``x`` (N, D), labels ``y`` (N,)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y)
    if x.ndim != 2 or len(x) != len(y) or len(y) == 0:
        raise ValueError(f"need x (N, D) and y (N,) with N >= 1, got {x.shape} and {y.shape}")
    classes = np.unique(y)
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    if len(classes) == 1:
        return LogisticModel(classes, mean, std, None, None)
    z = torch.from_numpy((x - mean) / std)
    target = torch.from_numpy(np.searchsorted(classes, y)).long()
    w = torch.zeros(x.shape[1], len(classes), dtype=torch.float64, requires_grad=True)
    b = torch.zeros(len(classes), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=max_iter, tolerance_grad=1e-9, tolerance_change=1e-12,
                            history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(z @ w + b, target) + 0.5 * l2 * (w * w).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    return LogisticModel(classes, mean, std, w.detach().numpy().copy(), b.detach().numpy().copy())


def balanced_accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean recall over the classes present in ``y_true``."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    return float(np.mean([np.mean(y_pred[y_true == c] == c) for c in np.unique(y_true)]))


def evaluate_probe(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
                   l2: float = 1e-2) -> dict[str, Any]:
    """Fit on the training samples, score on the test samples (keys in the module docstring)."""
    y_train, y_test = np.asarray(y_train), np.asarray(y_test)
    out: dict[str, Any] = {"accuracy": None, "balanced_accuracy": None, "majority": None,
                           "majority_balanced": None, "n_train": int(len(y_train)), "n_test": int(len(y_test))}
    if len(y_train) == 0:
        return out
    model = fit_logistic(x_train, y_train, l2=l2)
    if len(y_test) == 0:
        return out
    values, counts = np.unique(y_train, return_counts=True)
    majority = np.full(len(y_test), values[np.argmax(counts)])
    pred = model.predict(x_test)
    out.update(accuracy=float(np.mean(pred == y_test)), balanced_accuracy=balanced_accuracy(y_test, pred),
               majority=float(np.mean(majority == y_test)), majority_balanced=balanced_accuracy(y_test, majority))
    return out


def split_by_episode(episodes: Sequence[int], n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (train, test) masks over samples: episodes < n_episodes // 2 train, the others test."""
    ep = np.asarray(episodes)
    train = ep < n_episodes // 2
    return train, ~train


def probe(features: Mapping[str, np.ndarray], labels: Sequence[int], episodes: Sequence[int], n_episodes: int,
          l2: float = 1e-2) -> dict[str, dict[str, Any]]:
    """{feature name: :func:`evaluate_probe` result}; every feature on the same samples and split."""
    y = np.asarray(labels)
    train, test = split_by_episode(episodes, n_episodes)
    out = {}
    for name, x in features.items():
        x = np.asarray(x, np.float64).reshape(len(y), -1)
        out[name] = evaluate_probe(x[train], y[train], x[test], y[test], l2=l2)
    return out


def class_counts(labels: Sequence[int], mask: np.ndarray) -> dict[str, int]:
    values, counts = np.unique(np.asarray(labels)[mask], return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(values, counts)}
