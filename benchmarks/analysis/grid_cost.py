"""What a published grid cost: the run time of its committed runs, per method and per stage.

Reads every ``DIR/runs/<env>/<method>/seed_<s>/summary.json`` that ``zoo/benchmark.py --publish DIR`` committed and
prints markdown tables: per grid and method, the runs, how many trained in fp32 / bf16, the median and summed run
time (``total_seconds``: one process with one torch thread, from start to summary), and the summed time of each
stage (``timings``). A run resumed after a session's end reports only its last segment, so where a grid has resumed
runs its sums are lower bounds; they are counted in their own column. The wall time assumes ``--parallel`` runs at a
time (2: the published grids ran two at a time on 2 cores). The tables are ``sb3_pref.zoo.analysis.grid_cost_report``.

    python benchmarks/analysis/grid_cost.py docs/benchmark/grid docs/benchmark/budget docs/benchmark/lire_bpt \\
        docs/benchmark/walker_walk docs/benchmark/grid_uncapped
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from sb3_pref.zoo.analysis import grid_cost_report, read_grid_runs

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grids", type=Path, nargs="+", help="published grid folders (zoo/benchmark.py --publish)")
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time, for the wall time (default: 2)")
    args = parser.parse_args(argv)
    try:
        runs = pd.concat([read_grid_runs(grid) for grid in args.grids], ignore_index=True)
        report = grid_cost_report(runs, parallel=args.parallel)
    except ValueError as exc:
        print(f"grid_cost.py: error: {exc}", file=sys.stderr)
        return 2
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
