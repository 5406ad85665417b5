"""Evaluation: seeded episodes of a policy on a task, statistics, videos, comparisons.

    from contextvla.eval import evaluate, compare
    res = evaluate("expert", "pnp-twice", episodes=20, out_dir="outputs/eval/expert")
    print(res.line())                      # success k/n [95% CI], partial, length, latency
    compare(["expert", "random"], "pnp-twice", episodes=20, out_dir="outputs/eval/cmp")

Command line: ``contextvla eval`` (:mod:`contextvla.eval.cli`).
"""

from .compare import bar_chart, compare, markdown_table, write_comparison
from .harness import (
    ConventionMismatchError,
    EnvContractError,
    EpisodeResult,
    EvalResult,
    IncompatiblePolicyError,
    check_conventions,
    conventions_of,
    evaluate,
    make_env,
    run_episode,
    to_policy_observation,
)
from .policies import ExpertPolicy, LastFrameNearestNeighbour, RandomPolicy, load_policy
from .stats import latency_summary, mcnemar_exact_p, rate_summary, wilson_interval
from .video import VideoWriter, read_mp4, tile_cameras, write_mp4

__all__ = [
    "ConventionMismatchError",
    "EnvContractError",
    "EpisodeResult",
    "EvalResult",
    "ExpertPolicy",
    "IncompatiblePolicyError",
    "LastFrameNearestNeighbour",
    "RandomPolicy",
    "VideoWriter",
    "bar_chart",
    "check_conventions",
    "compare",
    "conventions_of",
    "evaluate",
    "latency_summary",
    "load_policy",
    "make_env",
    "markdown_table",
    "mcnemar_exact_p",
    "rate_summary",
    "read_mp4",
    "run_episode",
    "tile_cameras",
    "to_policy_observation",
    "wilson_interval",
    "write_comparison",
    "write_mp4",
]
