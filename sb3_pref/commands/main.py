"""``sb3-pref`` command line: collect | actions | augment | train | label | enjoy | benchmark.

Each subcommand's flags are in its own module of ``sb3_pref.commands``, which hands the parsed arguments to the
layer below; this file only wires them together, importing a subcommand's module when it is chosen.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sb3_pref.utils import DataError, one_line

# subcommand -> (module with add_arguments(parser) and run(args) -> int, help)
SUBCOMMANDS = {
    "collect": ("sb3_pref.commands.collect", "collect an offline dataset (scripted experts, SAC replay buffer or a policy)"),
    "actions": ("sb3_pref.commands.actions", "a dataset as its env's actions: export its record, or rebuild it by replay"),
    "augment": ("sb3_pref.commands.augment", "train the score ensemble and augment preference pairs (CUDA and baselines)"),
    "train": ("sb3_pref.commands.train", "run the whole pipeline and train a policy (same as zoo/train.py)"),
    "label": ("sb3_pref.commands.label", "label segment pairs by hand in a local web page"),
    "enjoy": ("sb3_pref.commands.enjoy", "evaluate a trained run and record a video (same as zoo/enjoy.py)"),
    "benchmark": ("sb3_pref.commands.benchmark", "run a grid of tasks x methods x seeds and aggregate it (zoo/benchmark.py)"),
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
    try:
        return int(modules[args.command].run(args) or 0)
    except (DataError, FileExistsError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"sb3-pref {args.command}: error: {one_line(msg)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
