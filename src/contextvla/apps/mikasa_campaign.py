"""``contextvla mikasa campaign``: the methods compared on MIKASA-Robo-VLA task families, from the
benchmark's own oracle demonstrations to its own evaluation, resumable across sessions.

Per family (env id), in order: ``episodes`` oracle demonstrations (``mikasa.demos.make_demos``: raw episodes
are kept and reused), then one training run per method and training seed (``experiments.train_runs``:
a finished run is reused, a cut one continues from its last checkpoint), each evaluated as soon as it is
trained on the benchmark's seeds (``mikasa.evaluate.evaluate_env``: ``START_SEED + i``, the benchmark's success
signal, one video). Seed-major, then family, so an interrupted campaign holds whole families of a seed.
The report (``mikasa_campaign_report``) is rewritten after every evaluation from the records on disk.

The recipe (``Recipe``) was fixed before any run and is the same for every method (docs/mikasa.md,
"Campaign"); it is written to ``protocol.json``, and a finished run trained with other settings is
refused instead of mixed in. Output under ``--out`` (default ``results/mikasa``):
``data/<env id>`` (+ ``.raw``), ``runs/<env id>/<method>/s<seed>``, ``eval/<env id>/<method>/s<seed>``,
``protocol.json``, ``results.md`` / ``results.json`` / ``results.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..mikasa import catalog

# Three kinds of memory, each with an oracle that runs offline (docs/mikasa.md "Env ids").
FAMILIES = {
    # its docstring and instruction say "any order"; its success code (wrong_order_touched) demands the cue's order
    "SeqOfColors3-VLA-v0": "a sequence shown one colour at a time (1-5 steps each): those 3 of 9 in order, "
                           "then a button",
    "BunchOfColors3-VLA-v0": "a set shown at once (for 1-5 steps): touch those 3 of 9 in any order, then a button",
    "RememberShape3-Long-VLA-v0": "an object property over a long delay (600-step episodes)",
}
METHODS = ("single", "contextvla", "drop", "mem")  # full where the budget allows: --methods ...,full


@dataclass(frozen=True)
class Recipe:
    """One recipe for every method and family, fixed before the runs."""

    preset: str = "cpu-demo"  # train preset: batch 32, AdamW 1e-3, warmup, cosine; the `demo` policy
    steps: int = 3000
    frames: int = 8  # history frames of the multi-frame methods (single: one)
    frame_stride: int = 24  # 8 x 24 steps = 8.4 s at 20 Hz, about an episode (docs/mikasa.md, "Campaign")
    compress_layer: int = 2
    n_action_steps: int = 5
    max_text_len: int = 48  # the instructions are 20-30 words
    image_size: int = 64
    video_pix_fmt: str = "yuv444p"  # the dataset's videos: 4:2:0 smears the cue cubes' colour (mikasa.convert)
    demos: int = 100
    max_attempts: int = 200
    eval_episodes: int = catalog.EPISODES_PER_TASK
    checkpoint_every: int = 250

    def overrides(self, method: str, seed: int) -> list[str]:
        from .reproduce import method_overrides

        return [*method_overrides(method, self.frames, self.compress_layer), f"policy.frame_stride={self.frame_stride}",
                f"policy.n_action_steps={self.n_action_steps}", f"policy.max_text_len={self.max_text_len}",
                f"seed={seed}", "overwrite=true", f"checkpoint.every={self.checkpoint_every}",
                "checkpoint.keep_last=1"]


class CampaignError(ValueError):
    """Bad arguments, or records on disk that contradict the requested settings."""


@dataclass(frozen=True)
class Cell:
    env_id: str
    method: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.env_id}/{self.method}/s{self.seed}"


@dataclass
class Settings:
    out: Path
    env_ids: list[str]
    methods: list[str]
    seeds: list[int]
    recipe: Recipe = field(default_factory=Recipe)
    jobs: int = 1
    videos: int = 1
    idle_timeout: float = 300.0
    client_module: str = "client"  # the side module that runs evaluation episodes (tests: a fake env)
    max_steps: int | None = None  # shorter episodes: smoke runs only (recorded)

    @property
    def eval_seeds(self) -> list[int]:
        return [catalog.START_SEED + i for i in range(self.recipe.eval_episodes)]


def plan(s: Settings) -> list[Cell]:
    return [Cell(e, m, seed) for seed in s.seeds for e in s.env_ids for m in s.methods]


def data_dir(s: Settings, env_id: str) -> Path:
    return s.out / "data" / env_id


def run_dir(s: Settings, c: Cell) -> Path:
    return s.out / "runs" / c.env_id / c.method / f"s{c.seed}"


def eval_dir(s: Settings, c: Cell) -> Path:
    return s.out / "eval" / c.env_id / c.method / f"s{c.seed}"


def evaluated(s: Settings, c: Cell) -> bool:
    from .experiments import read_json

    return read_json(eval_dir(s, c) / "results.json").get("seeds") == s.eval_seeds


def protocol_record(s: Settings) -> dict[str, Any]:
    return {"benchmark": "MIKASA-Robo-VLA (mikasa-robo-suite 1.0.0)", "recipe": asdict(s.recipe),
            "families": {e: FAMILIES.get(e, catalog.family(e)) for e in s.env_ids}, "methods": s.methods,
            "seeds": s.seeds, "eval_seeds": [s.eval_seeds[0], s.eval_seeds[-1]], "max_steps_override": s.max_steps}


def check_protocol(s: Settings) -> None:
    """A campaign directory holds one recipe: refuse to add runs of another one."""
    from .experiments import read_json

    old = read_json(s.out / "protocol.json")
    new = protocol_record(s)
    for key in ("recipe", "eval_seeds", "max_steps_override"):
        if old and old.get(key) != new[key]:
            raise CampaignError(f"{s.out} holds a campaign with {key} {old.get(key)}, not {new[key]}: "
                                "use another --out")
    from .experiments import checkout_id

    new["checkouts"] = sorted(set(old.get("checkouts", [])) | {checkout_id()} - {None})  # the code of every run
    if old:  # families, methods and seeds accumulate
        new["families"] = {**old.get("families", {}), **new["families"]}
        new["methods"] = list(dict.fromkeys([*old.get("methods", []), *new["methods"]]))
        new["seeds"] = sorted(set(old.get("seeds", [])) | set(new["seeds"]))
    s.out.mkdir(parents=True, exist_ok=True)
    (s.out / "protocol.json").write_text(json.dumps(new, indent=2) + "\n")


def ensure_demos(s: Settings, env_id: str) -> Path:
    from ..mikasa.demos import make_demos
    from .experiments import read_json

    path = data_dir(s, env_id)
    info = read_json(path / "meta" / "info.json")
    if info:
        if info["total_episodes"] != s.recipe.demos:
            raise CampaignError(f"{path} holds {info['total_episodes']} demonstrations, the recipe {s.recipe.demos}: "
                                "remove it or use another --out")
        fmts = {f.get("info", {}).get("video.pix_fmt") for f in info["features"].values() if f["dtype"] == "video"}
        if fmts != {s.recipe.video_pix_fmt}:
            raise CampaignError(f"{path} holds {'/'.join(sorted(map(str, fmts)))} videos, the recipe "
                                f"{s.recipe.video_pix_fmt}: remove it (its raw episodes are reused) or use "
                                "another --out")
        return path
    print(f"[demos] {env_id}: {s.recipe.demos} oracle demonstrations at {s.recipe.image_size} px")
    return make_demos([env_id], s.recipe.demos, path, max_attempts=s.recipe.max_attempts,
                      image_size=s.recipe.image_size, overwrite=True, pix_fmt=s.recipe.video_pix_fmt)


def evaluate(s: Settings, c: Cell) -> None:
    import torch

    from ..mikasa.evaluate import evaluate_env

    print(f"  eval {c.key}: {len(s.eval_seeds)} episodes, seeds {s.eval_seeds[0]}..{s.eval_seeds[-1]}", flush=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the policy's calls: one thread, as every training job (the side env renders beside it)
    try:
        evaluate_env(run_dir(s, c) / "final", c.env_id, episodes=len(s.eval_seeds), seed=s.eval_seeds[0],
                     out_dir=eval_dir(s, c), name=c.method, videos=s.videos, idle_timeout=s.idle_timeout,
                     client_module=s.client_module, max_steps=s.max_steps, log=eval_dir(s, c) / "client.log")
    finally:
        torch.set_num_threads(threads)


def run_campaign(s: Settings) -> str:
    from . import mikasa_campaign_report as campaign_report
    from .experiments import TrainRun, keep_training_record, train_runs

    check_protocol(s)
    cells = plan(s)
    for seed in s.seeds:
        for env_id in s.env_ids:
            group = [c for c in cells if c.seed == seed and c.env_id == env_id]
            if all(evaluated(s, c) for c in group):
                continue
            data = ensure_demos(s, env_id)
            by_key = {c.key: c for c in group}

            def finished(tr: TrainRun, by_key=by_key) -> None:
                c = by_key[tr.name]
                if not evaluated(s, c):
                    evaluate(s, c)
                keep_training_record(run_dir(s, c), eval_dir(s, c))  # results/ keeps no run directories
                campaign_report.write(s.out)

            runs = [TrainRun(c.key, data, run_dir(s, c), s.recipe.overrides(c.method, c.seed))
                    for c in group if not evaluated(s, c)]
            train_runs(runs, preset=s.recipe.preset, steps=s.recipe.steps, jobs=s.jobs, threads_per_job=1,
                       check_settings=True, on_finish=finished)
    return campaign_report.write(s.out)


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("results/mikasa"))
    p.add_argument("--env-id", action="append", default=None,
                   help=f"families (repeat; default {', '.join(FAMILIES)})")
    p.add_argument("--methods", default=",".join(METHODS), help=f"default {','.join(METHODS)} (full: add it)")
    p.add_argument("--seeds", default="0", help="training seeds (default 0; the ranking protocol: 0,1,2)")
    p.add_argument("--jobs", type=int, default=1, help="training runs side by side (one thread each)")
    p.add_argument("--videos", type=int, default=1, help="videos per evaluation (default 1)")
    p.add_argument("--idle-timeout", type=float, default=300.0)
    p.add_argument("--dry-run", action="store_true", help="print the plan and what is done, run nothing")
    p.add_argument("--report", action="store_true", help="only rewrite results.md / .json / .png from the records")


def settings_from_args(args: argparse.Namespace) -> Settings:
    env_ids = args.env_id or list(FAMILIES)
    for e in env_ids:
        catalog.check_env_id(e)
        if not catalog.has_oracle(e):
            raise CampaignError(f"{e} has no motion-planning oracle (no demonstrations); these do: "
                                f"{', '.join(catalog.ORACLE_IDS)}")
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in (*METHODS, "full")]
    if bad or not methods:
        raise CampaignError(f"unknown methods {bad}; known: {', '.join((*METHODS, 'full'))}")
    seeds = [int(x) for x in args.seeds.split(",") if x != ""]
    return Settings(out=args.out, env_ids=env_ids, methods=methods, seeds=seeds, jobs=args.jobs, videos=args.videos,
                    idle_timeout=args.idle_timeout)


def describe(s: Settings) -> str:
    r = s.recipe
    cells = plan(s)
    lines = [f"contextvla mikasa campaign -> {s.out}",
             f"  recipe: train preset {r.preset}, {r.steps} steps, {r.frames} frames x stride {r.frame_stride} "
             f"(single: 1), n = {r.compress_layer}, n_action_steps {r.n_action_steps}, {r.demos} demonstrations at "
             f"{r.image_size} px, {r.eval_episodes} evaluation episodes (seeds {s.eval_seeds[0]}..)",
             f"  families: {', '.join(s.env_ids)}; methods {', '.join(s.methods)}; seeds {s.seeds}",
             f"  {len(cells)} run(s), {sum(evaluated(s, c) for c in cells)} already evaluated"]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..mikasa.demos import DemoError
    from . import mikasa_campaign_report as campaign_report
    from .experiments import TrainRunError

    try:
        s = settings_from_args(args)
    except (CampaignError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.report:
        print(campaign_report.write(s.out))
        return 0
    print(describe(s))
    if args.dry_run:
        return 0
    t0 = time.perf_counter()
    try:
        print(run_campaign(s))
    except (CampaignError, DemoError, TrainRunError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2 if isinstance(e, CampaignError) else 1
    print(f"wall time {(time.perf_counter() - t0) / 60:.1f} min; files in {s.out}")
    return 0

