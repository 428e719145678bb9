"""What a published grid cost: the run time of its committed runs, per method and per stage.

Reads every ``DIR/runs/<env>/<method>/seed_<s>/summary.json`` that ``zoo/benchmark.py --publish DIR`` committed and
prints markdown tables: per grid and method, the runs, how many trained in fp32 / bf16, the median and summed run
time (``total_seconds``: one process with one torch thread, from start to summary), and the summed time of each
stage (``timings``). A run resumed after a session's end reports only its last segment, so where a grid has resumed
runs its sums are lower bounds; they are counted in their own column. The grids ran two at a time on 2 cores, so
their wall time is about half the summed run time.

    python benchmarks/analysis/grid_cost.py docs/benchmark/grid docs/benchmark/budget docs/benchmark/lire_bpt \\
        docs/benchmark/walker_walk docs/benchmark/grid_uncapped
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

STAGES = ["score", "reward", "iql", "evaluate"]


def read_runs(grid: Path) -> pd.DataFrame:
    """One row per published run of ``grid``: method, precision, resumed, total seconds and the stages' seconds."""
    paths = sorted(grid.glob("runs/*/*/seed_*/summary.json"))
    if not paths:
        raise ValueError(f"{grid}: no runs/<env>/<method>/seed_<s>/summary.json (not a published grid)")
    rows = []
    for path in paths:
        try:
            summary = json.loads(path.read_text())
            seconds = float(summary["total_seconds"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a run summary with total_seconds ({exc})") from None
        timings = summary.get("timings") or {}
        rows.append({"grid": grid.name, "env": path.parts[-4], "method": path.parts[-3],
                     "precision": (summary.get("precision") or {}).get("policy") or "fp32",
                     "resumed": summary.get("resumed_at_step") is not None, "seconds": seconds,
                     **{stage: float(timings.get(stage, 0.0)) for stage in STAGES}})  # fmt: skip
    return pd.DataFrame(rows)


def report(runs: pd.DataFrame) -> str:
    lines = ["| grid | method | runs | fp32 / bf16 | resumed | median min a run | run hours | "
             + " | ".join(f"{s} h" for s in STAGES) + " |", "|---" * (7 + len(STAGES)) + "|"]  # fmt: skip
    for (grid, method), g in runs.groupby(["grid", "method"], sort=False):
        lines.append(_row(grid, method, g))
    lines += ["", "| grid | runs | resumed | run hours | wall hours, two at a time |", "|---|---|---|---|---|"]
    for grid, g in runs.groupby("grid", sort=False):
        bound = ">= " if g.resumed.any() else ""
        lines.append(f"| {grid} | {len(g)} | {int(g.resumed.sum())} | {bound}{g.seconds.sum() / 3600:.1f} | "
                     f"{bound}{g.seconds.sum() / 7200:.1f} |")  # fmt: skip
    return "\n".join(lines)


def _row(grid: str, method: str, g: pd.DataFrame) -> str:
    fp32 = int((g.precision == "fp32").sum())
    stages = " | ".join(f"{g[s].sum() / 3600:.2f}" for s in STAGES)
    return (f"| {grid} | {method} | {len(g)} | {fp32} / {len(g) - fp32} | {int(g.resumed.sum())} | "
            f"{g.seconds.median() / 60:.1f} | {g.seconds.sum() / 3600:.2f} | {stages} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grids", type=Path, nargs="+", help="published grid folders (zoo/benchmark.py --publish)")
    args = parser.parse_args(argv)
    try:
        runs = pd.concat([read_runs(grid) for grid in args.grids], ignore_index=True)
    except ValueError as exc:
        print(f"grid_cost.py: error: {exc}", file=sys.stderr)
        return 2
    print(report(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
