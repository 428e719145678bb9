"""Redraw a benchmark's curves.png and bars.png (zoo/benchmark.py's own plotting) from its committed results.

    python benchmarks/analysis/plot_benchmark.py                          # docs/benchmark/: bars.png, and curves.png if it can
    python benchmarks/analysis/plot_benchmark.py --dir docs/benchmark/other
    python benchmarks/analysis/plot_benchmark.py --runs /tmp/bench        # the folder the benchmark wrote its runs/ into
    python benchmarks/analysis/plot_benchmark.py --stats                  # also stats.json, stats.md and their figures

Reads ``<dir>/results.csv`` (one row per run, as ``zoo/benchmark.py`` writes it). The bars (final evaluation, mean
+/- std over seeds) need nothing else. The learning curves need every run's evaluations: ``<runs>/<run>/evaluations.npz``
(``run`` is the results.csv column, relative to ``--runs``, default ``--dir``), or else ``<dir>/curves.csv`` (one row
per run and evaluation: env, method, seed, step, return, success), which this script writes whenever it read the
curves from the runs, so that a results folder copied without its runs/ can still be redrawn. With neither, curves.png
is left as it is (and the script says so).

``--stats`` also writes the statistics of ``zoo/benchmark.py`` (``sb3_pref.zoo.stats``, rliable: stats.json,
stats.md, aggregate.png, improvement.png, profiles.png) from results.csv, as ``zoo/benchmark.py --results`` does.

Tasks keep their results.csv order; methods follow the paper's row order (as ``zoo/benchmark.py`` orders them).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CURVE_COLUMNS = ["env", "method", "seed", "step", "return", "success"]


def load_benchmark() -> Any:
    """The benchmark module (``sb3_pref.zoo.benchmark``, behind ``zoo/benchmark.py``)."""
    return importlib.import_module("sb3_pref.zoo.benchmark")


def _value(x: Any) -> Any:
    """NaN cells of the CSV -> None, as summary.json has them."""
    return None if isinstance(x, float) and math.isnan(x) else x


def read_rows(folder: Path, runs: Path) -> tuple[list[dict[str, Any]], str]:
    """results.csv rows with the curves of ``collect_results`` (``curve_steps``, ``curve_return``, ``curve_success``)
    where they can be found; and where the curves came from."""
    import pandas as pd

    frame = pd.read_csv(folder / "results.csv")
    rows = [{k: _value(v) for k, v in r.items()} for r in frame.to_dict("records")]
    found = 0
    for row in rows:
        npz = runs / str(row["run"]) / "evaluations.npz"
        if row.get("run") and npz.exists():
            with np.load(npz) as data:
                row["curve_steps"] = data["timesteps"].tolist()
                row["curve_return"] = data["results"].mean(axis=1).tolist()
                if "successes" in data.files and data["successes"].size:
                    row["curve_success"] = data["successes"].mean(axis=1).tolist()
            found += 1
    if found:
        return rows, f"{found} runs' evaluations.npz under {runs}"
    csv = folder / "curves.csv"
    if not csv.exists():
        return rows, ""
    curves = pd.read_csv(csv)
    for row in rows:
        mine = curves[(curves["env"] == row["env"]) & (curves["method"] == row["method"]) & (curves["seed"] == row["seed"])]
        if len(mine):
            mine = mine.sort_values("step")
            row["curve_steps"] = mine["step"].astype(int).tolist()
            row["curve_return"] = mine["return"].tolist()
            if mine["success"].notna().all():
                row["curve_success"] = mine["success"].tolist()
            found += 1
    return rows, f"{csv} ({found} runs)" if found else ""


def write_curves_csv(rows: list[dict[str, Any]], path: Path) -> None:
    import pandas as pd

    from sb3_pref.utils import atomic_path

    table = [
        {"env": r["env"], "method": r["method"], "seed": r["seed"], "step": step, "return": ret,
         "success": r["curve_success"][i] if r.get("curve_success") else None}
        for r in rows if r.get("curve_steps")
        for i, (step, ret) in enumerate(zip(r["curve_steps"], r["curve_return"], strict=True))
    ]  # fmt: skip
    with atomic_path(path) as tmp:
        pd.DataFrame(table, columns=CURVE_COLUMNS).to_csv(tmp, index=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dir", default=str(ROOT / "docs" / "benchmark"), help="the folder of results.csv")
    parser.add_argument("--runs", default=None, help="the folder the 'run' paths are relative to (default: --dir)")
    parser.add_argument("--metric", default="auto", help="as zoo/benchmark.py --metric")
    parser.add_argument("--stats", action="store_true", help="also the statistics (stats.md; needs rliable)")
    parser.add_argument("--bootstrap-reps", type=int, default=None, help="as zoo/benchmark.py --bootstrap-reps")
    args = parser.parse_args(argv)
    folder = Path(args.dir)
    runs = Path(args.runs) if args.runs else folder
    if not (folder / "results.csv").exists():
        print(f"plot_benchmark.py: error: {folder / 'results.csv'} not found", file=sys.stderr)
        return 2
    bench = load_benchmark()
    rows, source = read_rows(folder, runs)
    envs = list(dict.fromkeys(r["env"] for r in rows))
    present = list(dict.fromkeys(r["method"] for r in rows))
    methods = [m for m in bench.method_names() if m in present] + [m for m in present if m not in bench.method_names()]
    table = bench.aggregate(rows, envs, methods, args.metric)
    bench._plot_bars(table, envs, methods, folder / "bars.png")
    print(f"wrote {folder / 'bars.png'} ({len(rows)} runs, {len(envs)} tasks, {len(methods)} methods)")
    if args.stats:
        from sb3_pref.zoo import stats

        metric_of = {env: bench._metric(rows, env, args.metric) for env in envs}
        reps = args.bootstrap_reps or stats.DEFAULT_REPS
        try:
            written = stats.write(folder, rows, envs, methods, metric_of, reps, bench.LABELS, bench._method_colors(methods))
        except stats.StatsUnavailable as exc:
            print(f"plot_benchmark.py: error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {', '.join(str(p) for p in written.values())} ({reps} bootstrap repetitions)")
    if not source:
        print(f"no learning curves: neither the runs' evaluations.npz (under {runs}) nor {folder / 'curves.csv'} "
              f"exist; {folder / 'curves.png'} left as it is")  # fmt: skip
        return 0
    bench._plot_curves(rows, envs, methods, folder / "curves.png")
    print(f"wrote {folder / 'curves.png'} from {source}")
    if "evaluations.npz" in source:
        write_curves_csv(rows, folder / "curves.csv")
        print(f"wrote {folder / 'curves.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
