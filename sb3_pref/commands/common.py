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
