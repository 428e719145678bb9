"""``sb3-pref benchmark`` / ``python zoo/benchmark.py``: the grid's flags, handed to ``sb3_pref.zoo.benchmark.run``."""

from __future__ import annotations

import argparse
import sys

from sb3_pref.zoo.benchmark import BUILTIN_ORDER, DEFAULT_BOOTSTRAP_REPS, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="zoo/benchmark.py",
        description="Benchmark grid: tasks x methods x seeds through sb3-pref train, then tables and figures.",
    )
    add_arguments(p)
    return p

def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags (``sb3-pref benchmark`` and ``zoo/benchmark.py``)."""
    p.add_argument("--envs", nargs="+", required=True, help="tasks")
    p.add_argument(
        "--methods", nargs="+", default=["mr-linear", "cuda", "confidence", "gt"],
        help=f"of {', '.join(BUILTIN_ORDER)}, or X+<augmentation method> (see parse_method)",
    )  # fmt: skip
    p.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="MODULE",
        help="import MODULE (your augmenters, reward models, algorithms) here and in every run",
    )  # fmt: skip
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--out", type=str, default="benchmark", help="output folder")
    p.add_argument("-n", "--n-timesteps", type=int, default=None, help="IQL gradient steps per run (default: the yml's)")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default=None,
                   help="zoo/train.py --precision for every run (default: the yml's, auto)")
    p.add_argument("--n-jobs", type=int, default=1, help="runs in parallel (local backend)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cpu_count // n_jobs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", type=str, default=None, help="Ray cluster address (default: start or join a local one)")
    p.add_argument("--dataset-dir", type=str, default=None, help="use <dir>/<env>.npz as each task's dataset when it exists")
    p.add_argument("--aggregate-only", action="store_true", help="only aggregate the finished runs")
    p.add_argument("--dry-run", action="store_true", help="print each pending run's command and exit")
    p.add_argument(
        "--no-prepare", action="store_true",
        help="do not collect (or load) each task's default dataset once before the runs start",
    )  # fmt: skip
    p.add_argument("--metric", choices=("auto", "success_rate", "mean_return"), default="auto",
                   help="auto: success_rate where the task defines success, else mean_return")  # fmt: skip
    p.add_argument("--bootstrap-reps", type=int, default=None, metavar="N",
                   help=f"bootstrap repetitions of the statistics (stats.md; default {DEFAULT_BOOTSTRAP_REPS})")  # fmt: skip
    p.add_argument("--challenger", default=None, metavar="METHOD",
                   help="the method whose probability of improvement over each other method stats.md reports "
                        "(default cuda); one of --methods")  # fmt: skip
    p.add_argument("--baseline", default=None, metavar="METHOD",
                   help="the method stats.md's per-task paired differences are taken against (default mr-linear); "
                        "one of --methods")  # fmt: skip
    p.add_argument("--results", type=str, default=None, metavar="CSV",
                   help="aggregate the rows of this results.csv (e.g. a committed one) instead of the runs; implies "
                        "--aggregate-only")  # fmt: skip
    p.add_argument("--train-args", nargs=argparse.REMAINDER, default=[], help="further zoo/train.py arguments (put last)")

def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
