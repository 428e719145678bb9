"""Flags that several commands share."""

from __future__ import annotations

import argparse
from typing import Any


def add_import_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="MODULE",
        help="import MODULE first (repeatable): a module of yours that registers augmenters, reward models or "
        "algorithms (docs/adding-an-augmenter.md); installed packages can use the sb3_pref.plugins entry point",
    )  # fmt: skip
    parser.add_argument(
        "--gym-packages", dest="imports", action="extend", nargs="+", metavar="MODULE",
        help="rl-zoo's name for --import: modules to import first (e.g. ones that register gymnasium envs)",
    )  # fmt: skip


class NotApplicable(argparse.Action):
    """An rl-zoo flag that has no meaning here: parsed (so that the command line reads), then refused with one line
    by ``refuse_not_applicable`` before any work."""

    def __init__(self, option_strings: list[str], dest: str, reason: str = "", **kwargs: Any) -> None:
        self.reason = reason
        kwargs.setdefault("nargs", "?")
        kwargs.setdefault("metavar", "VALUE")
        super().__init__(option_strings, dest, default=None, help=f"not applicable: {reason}", **kwargs)

    def __call__(self, parser: Any, namespace: argparse.Namespace, values: Any, option_string: str | None = None) -> None:
        refused = dict(getattr(namespace, "_not_applicable", None) or {})
        refused[option_string or self.option_strings[0]] = self.reason
        namespace._not_applicable = refused


def refuse_not_applicable(args: argparse.Namespace) -> str | None:
    """The one-line error for the first not-applicable flag given, or None."""
    for flag, reason in (getattr(args, "_not_applicable", None) or {}).items():
        return f"{flag} does not apply: {reason}"
    return None


def add_trust_arguments(parser: Any, mismatch: bool = True) -> None:
    parser.add_argument(
        "--trust-pickle", action="store_true", default=False,
        help="load pickled inputs (LiRE .pkl datasets, Uni-RLHF/PT label pickles) in full; by default only numpy "
        "arrays and builtin containers load, because a pickle can run code (docs/formats.md#pickles)",
    )  # fmt: skip
    if mismatch:
        parser.add_argument(
            "--allow-mismatch", action="store_true", default=False,
            help="use a labels file although it records another dataset's fingerprint",
        )  # fmt: skip
