"""The ``contextvla`` command line.

Each sub-command lives next to the code it drives, in a module exposing
``add_arguments(parser)`` and ``run(args) -> int``; this file only maps names to modules
(imported lazily, so ``contextvla --help`` stays fast and an optional extra is only needed
by the command that uses it).
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("contextvla.train.cli", "train a policy on a LeRobot v3 dataset"),
    "generate": ("contextvla.sim.cli",
                 "generate scripted demonstrations of built-in tasks (or a mixture) as a LeRobot v3 dataset"),
    "dataset": ("contextvla.data.cli", "inspect a LeRobot v3 dataset; declare its conventions (annotate)"),
    "eval": ("contextvla.eval.cli", "evaluate a checkpoint / expert / random policy on a task"),
    "inspect": ("contextvla.inspect.cli", "what a contextvla checkpoint's context token carries (attention, "
                                          "phase probe, success without it)"),
    "bench": ("contextvla.bench.cli", "latency, training and data-loader benchmarks (JSON output)"),
    "mikasa": ("contextvla.mikasa.cli", "MIKASA-Robo-VLA in its side environment: probe env ids, oracle demos, "
                                        "evaluation through the server"),
    "serve": ("contextvla.serve.cli", "serve a policy over websockets (openpi protocol)"),
    "export": ("contextvla.export", "write a plain policy directory from a checkpoint (--merge: fold LoRA in)"),
    "fit-fast": ("contextvla.tokenizers.cli", "fit a FAST action tokenizer on a dataset's action chunks"),
    "reproduce": ("contextvla.apps.reproduce", "train and evaluate the paper-style table on the built-in tasks"),
    "demo": ("contextvla.apps.demo", "the quickstart: ContextVLA vs single-frame on pnp-twice (or --task)"),
    "validate": ("contextvla.apps.validate", "the quickstart's recipe on every built-in task and camera setup"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(prog="contextvla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules: dict[str, object] = {}
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("contextvla"):
                continue  # command not built in this version
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)  # type: ignore[attr-defined]
        modules[name] = module
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(modules[args.command].run(args) or 0)  # type: ignore[attr-defined]


if __name__ == "__main__":
    sys.exit(main())
