"""contextvla's evaluation harness on a LeRobot checkpoint, through LeRobot's own pipeline.

    python -m lerobot_policy_contextvla.evaluate --policy outputs/train/run/checkpoints/last/pretrained_model \\
        --task pick-place --episodes 10 --seed 0 --out eval_lerobot

Each control step goes ``observation -> LeRobot preprocessor -> ContextVLAPolicy.select_action ->
LeRobot postprocessor -> env``, the policy loaded with LeRobot's ``from_pretrained`` and the
processors with ``make_pre_post_processors(pretrained_path=...)``, exactly as ``lerobot-record`` /
``lerobot-rollout`` run it; episodes, seeds, success and ``results.json`` are the harness's
(``contextvla.eval.harness.evaluate``), so the numbers compare one to one with
``contextvla eval --task ... --policy <the same weights in contextvla's layout>`` (``--streaming``
there runs the same cached path as this one's default).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Mapping

import torch


class LeRobotPipelinePolicy:
    """The harness's policy contract (``reset`` / ``select_action``) over LeRobot's pre -> policy -> post."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, name: str = "lerobot"):
        self.policy, self.pre, self.post, self.name = policy, preprocessor, postprocessor, name
        self.config = policy.model.config  # cameras, image_size, conventions: what the harness checks

    @classmethod
    def from_pretrained(cls, directory: str | Path, *, streaming: bool = True, device: str = "cpu",
                        n_action_steps: int | None = None) -> "LeRobotPipelinePolicy":
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        overrides = [f"--streaming={str(streaming).lower()}", f"--device={device}"]
        if n_action_steps is not None:
            overrides.append(f"--n_action_steps={n_action_steps}")
        cfg = PreTrainedConfig.from_pretrained(directory, cli_overrides=overrides)
        policy = get_policy_class(cfg.type).from_pretrained(directory, config=cfg).eval()
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(directory),
                                             preprocessor_overrides={"device_processor": {"device": device}})
        return cls(policy, pre, post, name=Path(directory).name)

    @property
    def device(self) -> torch.device:
        return self.policy.model.device

    @property
    def action_queue(self):
        """The actions left from the last chunk (the harness counts chunk switches with it)."""
        return self.policy.stream._queue if self.policy.config.streaming else self.policy.model._queue

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        return self.post(self.policy.select_action(self.pre(dict(obs))))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lerobot_policy_contextvla.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, type=Path, help="a LeRobot checkpoint directory of --policy.type=contextvla")
    p.add_argument("--task", required=True, help="a built-in task (pick-place, pnp-twice, ...)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=None, help="the env's camera size (default the task's)")
    p.add_argument("--max-steps", type=int, default=None, help="end episodes after this many steps (default the task's)")
    p.add_argument("--no-streaming", action="store_true", help="the uncached path (the same actions, slower)")
    p.add_argument("--out", type=Path, default=None, help="write results.json (and the harness's files) here")
    p.add_argument("--videos", type=int, default=0)
    args = p.parse_args(argv)
    from contextvla.eval.harness import evaluate

    policy = LeRobotPipelinePolicy.from_pretrained(args.policy, streaming=not args.no_streaming)
    env_kwargs = {"image_size": args.image_size} if args.image_size else {}
    res = evaluate(policy, args.task, episodes=args.episodes, seed=args.seed, out_dir=args.out, videos=args.videos,
                   max_steps=args.max_steps,
                   progress=False, env_kwargs=env_kwargs, policy_name=f"lerobot:{policy.name}")
    print(json.dumps({"task": args.task, "policy": str(args.policy), "episodes": args.episodes, "seed": args.seed,
                      "success_rate": res.success_rate, "successes": res.successes}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
