"""Reference policies for the harness, and :func:`load_policy` (spec string -> policy).

All follow the evaluator's policy contract (docs/CONTRACTS.md): ``reset()`` and
``select_action(obs) -> torch.Tensor (1, D)`` (un-normalized), with ``obs`` holding
``observation.images.<camera>`` float (1, C, H, W) in [0, 1], ``observation.state`` (1, S) and
``task`` [str].

- :class:`RandomPolicy`: uniform actions in the env's action space (the floor of any table).
- :class:`ExpertPolicy`: the built-in task's scripted expert (``contextvla.sim.make_expert``),
  which reads the simulator's ground truth; its success rate is the ceiling.
- :class:`LastFrameNearestNeighbour`: a memoryless baseline built from a LeRobot dataset. It
  finds the dataset frame whose *current* image (downsampled) and state are nearest to the
  current observation and replays that frame's recorded action chunk (``n_action_steps`` of
  it, then looks again). It sees one frame only, so on tasks where one frame is ambiguous it
  must fail where the demonstrations diverge -- evidence that the task needs history.
- checkpoints: ``ContextVLAPolicy.from_pretrained(dir)``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..io_keys import IMAGE_PREFIX, STATE_KEY


class RandomPolicy:
    """Uniform random actions in ``action_space`` (infinite bounds are replaced by +-1).

    Without ``seed`` it draws from torch's global RNG, which the harness seeds per episode, so a
    seeded evaluation is reproducible either way.
    """

    name = "random"

    def __init__(self, action_space: Any, seed: int | None = None):
        low = np.asarray(action_space.low, dtype=np.float32).reshape(-1)
        high = np.asarray(action_space.high, dtype=np.float32).reshape(-1)
        self.low = torch.from_numpy(np.where(np.isfinite(low), low, -1.0).astype(np.float32))
        self.high = torch.from_numpy(np.where(np.isfinite(high), high, 1.0).astype(np.float32))
        self._seed = seed
        self._gen = torch.Generator().manual_seed(seed) if seed is not None else None

    def reset(self) -> None:
        pass

    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        u = torch.rand(1, self.low.numel(), generator=self._gen)
        return self.low + u * (self.high - self.low)


class ExpertPolicy:
    """The scripted expert of a built-in task, behind the policy interface.

    It reads ground truth from ``env`` (the same env instance the harness steps), so it only works
    on built-in tasks; its conventions are the env's.
    """

    name = "expert"

    def __init__(self, env: Any):
        try:
            from contextvla.sim import make_expert
        except ImportError as e:
            raise ImportError(f"the scripted experts need contextvla.sim ({e})") from e
        if str(getattr(env, "name", "")).startswith("libero") or type(env).__name__.lower().startswith("libero"):
            raise ValueError("there is no scripted expert for LIBERO tasks (use a checkpoint, random or nn:<dataset>)")
        self.env = env
        self.expert = make_expert(env)
        self.conventions = dict(getattr(getattr(env, "unwrapped", env), "conventions", {}) or {})

    def reset(self) -> None:
        self.expert.reset()

    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        a = np.asarray(self.expert.act(None), dtype=np.float32).reshape(1, -1)
        return torch.from_numpy(a)


class HandoverPolicy:
    """The scripted expert drives until it enters phase ``until_phase`` (e.g. ``carry_to_b`` on
    pnp-twice: the first grasp is done), then ``policy`` takes over for the rest of the episode.

    The policy sees every frame from the start (its ``select_action`` runs every step and its
    action is discarded while the expert drives), so its history is exactly what it would have
    been; its action queue is cleared at the handover so it re-plans from the current state. This
    isolates memory from manipulation: a memoryless policy handed the cube mid-transport cannot
    know which plate it came from.
    """

    def __init__(self, policy: Any, env: Any, until_phase: str = "carry_to_b"):
        self.policy = policy
        self.expert = ExpertPolicy(env)
        self.until_phase = until_phase
        self.name = f"{getattr(policy, 'name', type(policy).__name__)}+handover"
        self.config = getattr(policy, "config", None)
        self.handed_over_at: int | None = None
        self._step = 0

    def reset(self) -> None:
        self.expert.reset()
        self.policy.reset()
        self.handed_over_at = None
        self._step = 0

    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        step, self._step = self._step, self._step + 1
        if self.handed_over_at is None:
            expert_action = self.expert.select_action(obs)
            if self.expert.expert.phase != self.until_phase:
                self.policy.select_action(obs)  # keeps the policy's history as at deployment
                return expert_action
            self.handed_over_at = step
            queue = getattr(self.policy, "_queue", None)
            if queue is not None:
                queue.clear()  # re-plan from this frame instead of finishing a stale chunk
        return self.policy.select_action(obs)


class HandoverFactory:
    """A picklable ``(env) -> HandoverPolicy`` for a checkpoint (for ``evaluate(..., workers > 1)``)."""

    def __init__(self, checkpoint: str | Path, until_phase: str = "carry_to_b", streaming: bool = False):
        self.checkpoint = str(checkpoint)
        self.until_phase = until_phase
        self.streaming = bool(streaming)

    def __call__(self, env: Any) -> HandoverPolicy:
        policy, _ = load_policy(self.checkpoint, env, streaming=self.streaming)
        return HandoverPolicy(policy, env, until_phase=self.until_phase)


def image_features(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, C, H, W) float in [0, 1] -> (N, C * size * size): area-averaged thumbnails."""
    return F.adaptive_avg_pool2d(images.float(), (size, size)).flatten(1)


class LastFrameNearestNeighbour:
    """Nearest current-frame (+ state) neighbour in a dataset -> its recorded action chunk.

    Distance: mean squared pixel difference of ``feature_size`` x ``feature_size`` RGB thumbnails of
    ``camera`` + ``state_weight`` x mean squared difference of the standardized states. The matched
    frame's actions ``a[t : t + chunk]`` (padded with the episode's last action) are executed for
    ``n_action_steps`` control steps, then the policy looks again.

    Build it with :meth:`from_dataset`, or directly from arrays (``keys`` from
    :meth:`features_of`-compatible thumbnails).
    """

    name = "nn-last-frame"

    def __init__(self, thumbnails: torch.Tensor, states: torch.Tensor | None, chunks: torch.Tensor, *,
                 camera: str, feature_size: int = 16, state_weight: float = 1.0, n_action_steps: int | None = None,
                 state_mean: torch.Tensor | None = None, state_std: torch.Tensor | None = None,
                 conventions: Mapping[str, Any] | None = None, source: str | None = None):
        if thumbnails.ndim != 2 or chunks.ndim != 3 or thumbnails.shape[0] != chunks.shape[0]:
            raise ValueError(f"need thumbnails (N, F) and chunks (N, H, D) with the same N, got "
                             f"{tuple(thumbnails.shape)} and {tuple(chunks.shape)}")
        self.camera = camera
        self.feature_size = int(feature_size)
        self.chunk = int(chunks.shape[1])
        self.n_action_steps = int(n_action_steps or self.chunk)
        if not 1 <= self.n_action_steps <= self.chunk:
            raise ValueError(f"n_action_steps={self.n_action_steps} must be in [1, chunk={self.chunk}]")
        self.chunks = chunks.float()
        self.use_state = states is not None and state_weight > 0
        self.state_weight = float(state_weight)
        parts = [thumbnails.float() / thumbnails.shape[1] ** 0.5]
        if self.use_state:
            states = states.float()
            self.state_mean = states.mean(0) if state_mean is None else state_mean.float()
            self.state_std = (states.std(0) if state_std is None else state_std.float()).clamp_min(1e-6)
            parts.append(self._state_part(states))
        self.keys = torch.cat(parts, dim=1)
        self.conventions = {k: v for k, v in dict(conventions or {}).items() if v is not None}
        self.source = source
        self._queue: deque[torch.Tensor] = deque()
        self.last_match: int | None = None

    def _state_part(self, states: torch.Tensor) -> torch.Tensor:
        z = (states - self.state_mean) / self.state_std
        return z * (self.state_weight / z.shape[1]) ** 0.5

    def describe(self) -> dict[str, Any]:
        return {"dataset": self.source, "frames": int(self.keys.shape[0]), "camera": self.camera,
                "feature_size": self.feature_size, "use_state": self.use_state, "state_weight": self.state_weight,
                "chunk": self.chunk, "n_action_steps": self.n_action_steps}

    def reset(self) -> None:
        self._queue.clear()
        self.last_match = None

    def query(self, obs: Mapping[str, Any]) -> int:
        """Index of the nearest dataset frame for the current observation."""
        key = IMAGE_PREFIX + self.camera
        if key not in obs:
            raise ValueError(f"observation has no {key!r} (the nearest-neighbour baseline was built on it)")
        img = torch.as_tensor(obs[key]).float().cpu()
        if img.ndim == 3:
            img = img[None]
        parts = [image_features(img, self.feature_size) / (3 * self.feature_size ** 2) ** 0.5]
        if self.use_state:
            s = torch.as_tensor(obs[STATE_KEY]).float().cpu().reshape(1, -1)
            if s.shape[1] != self.state_mean.numel():
                raise ValueError(f"state has {s.shape[1]} dims, the dataset {self.state_mean.numel()}")
            parts.append(self._state_part(s))
        q = torch.cat(parts, dim=1)
        d = torch.cdist(q, self.keys).squeeze(0)
        return int(torch.argmin(d))

    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        if not self._queue:
            i = self.query(obs)
            self.last_match = i
            self._queue.extend(self.chunks[i, : self.n_action_steps])
        return self._queue.popleft().reshape(1, -1).clone()

    @classmethod
    def from_dataset(cls, root: str | Path, *, camera: str | None = None, feature_size: int = 16,
                     use_state: bool = True, state_weight: float = 1.0, chunk: int = 10,
                     n_action_steps: int | None = 5, episodes: Sequence[int] | None = None,
                     frame_step: int = 1, progress: bool = False) -> LastFrameNearestNeighbour:
        """Build the index from a LeRobot v3 dataset (read with :mod:`contextvla.data`).

        ``camera``: which view to match (default ``front`` if present, else the first);
        ``frame_step``: index every k-th frame only (memory/time for large datasets).
        """
        from contextvla.data.reader import DatasetMeta, LeRobotDataset

        meta = DatasetMeta(root)
        cams = meta.cameras
        if not cams:
            raise ValueError(f"dataset {root} has no camera (video) features")
        camera = camera or ("front" if "front" in cams else cams[0])
        vkey = meta.camera_key(camera)
        keys = ["action"] + ([STATE_KEY] if use_state and STATE_KEY in meta.features else [])
        numeric = LeRobotDataset(root, keys=keys, episodes=episodes, meta=meta)
        video = LeRobotDataset(root, keys=[vkey], episodes=episodes, meta=meta)
        # actions / states grouped by episode, in frame order (one cheap pass: no video decoded)
        per_ep: dict[int, dict[int, tuple[torch.Tensor, torch.Tensor | None]]] = {}
        for idx in range(len(numeric)):
            item = numeric[idx]
            per_ep.setdefault(int(item["episode_index"]), {})[int(item["frame_index"])] = (
                item["action"].reshape(-1).float(), item[STATE_KEY].reshape(-1).float() if STATE_KEY in keys else None)
        thumbs, states, chunks = [], [], []
        eps = list(numeric.episodes)
        if progress:
            from tqdm.auto import tqdm

            eps = tqdm(eps, desc=f"indexing {Path(root).name}", unit="ep")
        step = max(1, int(frame_step))
        for ep in eps:
            frames_of = per_ep.get(int(ep), {})
            if not frames_of:
                continue
            ordered = [frames_of[k] for k in sorted(frames_of)]
            acts = torch.stack([a for a, _ in ordered])
            n = len(ordered)
            keep = np.arange(0, n, step)
            offs = np.minimum(keep[:, None] + np.arange(chunk)[None], n - 1)
            chunks.append(acts[torch.from_numpy(offs)])
            if STATE_KEY in keys:
                states.append(torch.stack([s for _, s in ordered])[torch.from_numpy(keep)])
            start, end = video.episode_bounds(ep)
            frames = video.decode(vkey, np.arange(start, end)[keep])
            thumbs.append(image_features(LeRobotDataset.frames_to_tensor(frames), feature_size))
        thumbnails = torch.cat(thumbs)
        return cls(thumbnails, torch.cat(states) if states else None, torch.cat(chunks), camera=camera,
                   feature_size=feature_size, state_weight=state_weight if states else 0.0,
                   n_action_steps=n_action_steps, conventions=meta.conventions, source=str(root))


def load_policy(spec: str, env: Any = None, device: str | torch.device | None = None, streaming: bool = False,
                **kwargs: Any) -> tuple[Any, str]:
    """(policy, display name) for a spec string.

    - ``random`` -> :class:`RandomPolicy` over ``env.action_space``
    - ``expert`` -> :class:`ExpertPolicy` on ``env`` (built-in tasks)
    - ``nn:<dataset dir>`` -> :class:`LastFrameNearestNeighbour` built from that LeRobot dataset
    - anything else -> a checkpoint directory for ``ContextVLAPolicy.from_pretrained``

    ``kwargs``: options of :meth:`LastFrameNearestNeighbour.from_dataset` for ``nn:`` (``use_state``,
    ``chunk``, ``n_action_steps``, ...), config overrides for a checkpoint (``n_action_steps=1``, ...).
    ``streaming=True`` (checkpoints only) wraps the policy in
    :class:`~contextvla.inference.StreamingPolicy`: the past frames' work is cached across control
    steps as in deployment, so the measured latency is the deployed one (same actions).
    """
    if streaming and (spec in ("random", "expert") or spec.startswith("nn:")):
        raise ValueError(f"streaming applies to checkpoint policies; {spec!r} is not a checkpoint")
    if spec in ("random", "expert") and kwargs:
        raise ValueError(f"policy {spec!r} takes no options (got {sorted(kwargs)})")
    if spec == "random":
        if env is None:
            raise ValueError("the random policy needs the env (for its action space)")
        return RandomPolicy(env.action_space), "random"
    if spec == "expert":
        if env is None:
            raise ValueError("the expert policy needs the env")
        return ExpertPolicy(env), "expert"
    if spec.startswith("nn:"):
        root = spec[3:]
        return LastFrameNearestNeighbour.from_dataset(root, **kwargs), f"nn-last-frame({Path(root).name})"
    path = Path(spec).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"policy {spec!r}: not 'random', 'expert', 'nn:<dataset>' or a checkpoint directory")
    from contextvla.policy import ContextVLAPolicy  # lazy: the model code is only needed for checkpoints

    policy = ContextVLAPolicy.from_pretrained(path, map_location=device or "cpu", **kwargs)
    policy.eval()
    if streaming:
        from contextvla.inference.streaming import StreamingPolicy

        return StreamingPolicy(policy), path.name
    return policy, path.name
