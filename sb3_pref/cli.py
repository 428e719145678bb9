"""``sb3-pref`` command line: collect | augment | train | label | enjoy | benchmark.

Each subcommand's arguments and behaviour live next to the stage they drive; this file only
wires them together, importing a stage's module when its subcommand is chosen.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module with add_arguments(parser) and run(args) -> int, help)
SUBCOMMANDS = {
    "collect": ("sb3_pref.data.collect_cli", "collect an offline dataset (scripted experts, SAC replay buffer or a policy)"),
    "augment": ("sb3_pref.augment.cli", "train the score ensemble and augment preference pairs (CUDA and baselines)"),
    "train": ("sb3_pref.zoo_cli", "run the whole pipeline and train a policy (same as zoo/train.py)"),
    "label": ("sb3_pref.label.cli", "label segment pairs by hand in a local web page"),
    "enjoy": ("sb3_pref.zoo.enjoy", "evaluate a trained run and record a video (same as zoo/enjoy.py)"),
    "benchmark": ("sb3_pref.zoo.benchmark", "run a grid of tasks x methods x seeds and aggregate it (zoo/benchmark.py)"),
}


def build_parser(argv: list[str] | None = None) -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog="sb3-pref", description="Offline preference-based RL for Stable-Baselines3.")
    sub = parser.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    modules = {}
    argv = sys.argv[1:] if argv is None else argv
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        # Only the chosen subcommand's module is imported, so `sb3-pref collect` never loads torch-heavy stages.
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            modules[name] = module
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser, modules = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    args._argv = argv[argv.index(args.command) + 1 :]  # the subcommand's own arguments (resume.json stores them)
    from sb3_pref.utils import DataError

    try:
        return int(modules[args.command].run(args) or 0)
    except (DataError, FileExistsError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"sb3-pref {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
