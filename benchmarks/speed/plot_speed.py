"""Draw docs/figures/speed.png from the speed benchmarks' CSVs (benchmarks/results/speed/*.csv, ``harness.py``).

    python benchmarks/speed/plot_speed.py                       # every CSV there -> docs/figures/speed.png
    python benchmarks/speed/plot_speed.py --results /tmp/speed --out /tmp/speed.png

One panel per benchmark: its latest run (per ``--tag``, so both sides of an A/B run show), one bar per case at the
median over the run's blocks, the best block marked, and the machine the run measured (CPU model and flags, BLAS,
load average) in the panel's title. Nothing is measured here, and no number is taken from the docs: re-run a
benchmark (``python benchmarks/speed/<name>.py``) and the figure follows its new rows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from statistics import median

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import RESULTS, ROOT, HarnessError, read_csv


#: the benchmarks that write their own tables rather than harness rows (their scripts print their results)
OWN_FORMAT = ("gemm_routes.csv", "sac_update.csv")


def latest_runs(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The rows of the latest run of each tag (a run: the rows one ``Recorder.write`` appended, same ``utc`` and
    ``commit``)."""
    latest: dict[str, tuple[str, str]] = {}
    for r in rows:
        key = (r["utc"], r["commit"])
        if r["tag"] not in latest or key > latest[r["tag"]]:
            latest[r["tag"]] = key
    return [r for r in rows if (r["utc"], r["commit"]) == latest[r["tag"]]]


def summarize_cases(rows: list[dict[str, str]]) -> dict[str, dict[str, float]]:
    """Per case (``case [tag]`` when the rows hold several tags), in the rows' order: ``median`` and ``best`` over
    the blocks of each block's best seconds, and ``blocks``."""
    tags = {r["tag"] for r in rows}
    per_block: dict[str, dict[str, float]] = {}
    for r in rows:
        name = r["case"] if len(tags) == 1 else f"{r['case']} [{r['tag'] or 'untagged'}]"
        blocks = per_block.setdefault(name, {})
        blocks[r["block"]] = min(float(r["seconds"]), blocks.get(r["block"], float("inf")))
    return {name: {"median": median(b.values()), "best": min(b.values()), "blocks": float(len(b))}
            for name, b in per_block.items()}  # fmt: skip


def machine_line(rows: list[dict[str, str]]) -> str:
    """The machine of ``rows`` (one line per distinct machine), with the load average's range over the rows."""
    machines = sorted({(r["cpu_model"], r["cpu_count"], r["cpu_flags"], r["torch_blas"], r["gpu"]) for r in rows})
    loads = [float(r["load_1m"]) for r in rows if r["load_1m"] not in ("", "nan")]
    load = f", load {min(loads):.1f}-{max(loads):.1f}" if loads else ""
    parts = [f"{m} ({n} CPUs, {flags}, BLAS {blas}{'' if gpu == 'none' else ', ' + gpu})"
             for m, n, flags, blas, gpu in machines]  # fmt: skip
    return "; ".join(parts) + load


def read_results(folder: Path) -> dict[str, list[dict[str, str]]]:
    """Each benchmark's rows of its latest runs, from every ``*.csv`` of ``folder``."""
    paths = sorted(folder.glob("*.csv")) if folder.is_dir() else []
    if not paths:
        raise HarnessError(f"{folder}: no speed CSV (run a benchmark of benchmarks/speed/ first)")
    out: dict[str, list[dict[str, str]]] = {}
    for path in paths:
        if path.name in OWN_FORMAT:
            print(f"plot_speed.py: {path.name} skipped (its script writes a table of its own)", file=sys.stderr)
            continue
        rows = read_csv(path)
        for name in dict.fromkeys(r["benchmark"] for r in rows):
            out[name] = latest_runs([r for r in rows if r["benchmark"] == name])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="the folder of the benchmarks' CSVs")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "speed.png")
    args = parser.parse_args(argv)
    try:
        results = read_results(args.results)
    except HarnessError as exc:
        print(f"plot_speed.py: error: {exc}", file=sys.stderr)
        return 2

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from sb3_pref.utils import atomic_path

    n_cols = 2 if len(results) > 1 else 1
    n_rows = -(-len(results) // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(6.5 * n_cols, 0.6 + 2.6 * n_rows), layout="constrained",
                             squeeze=False)  # fmt: skip
    for ax in axes.flat[len(results) :]:
        ax.set_visible(False)
    for ax, (name, rows) in zip(axes.flat, results.items(), strict=False):
        cases = summarize_cases(rows)
        scale, unit = (1e3, "ms") if max(c["median"] for c in cases.values()) < 1.0 else (1.0, "s")
        y = np.arange(len(cases))
        medians = [c["median"] * scale for c in cases.values()]
        ax.barh(y, medians, 0.6, color="#4c72b0", label="median over blocks")
        ax.plot([c["best"] * scale for c in cases.values()], y, "k|", markersize=12, label="best block")
        for i, value in enumerate(medians):
            ax.text(value, i, f" {value:.3g}", va="center", fontsize=7)
        ax.set_yticks(y, [c if len(c) <= 48 else c[:30] + "…" + c[-17:] for c in cases], fontsize=7)
        ax.invert_yaxis()
        ax.set_xlim(0, max(medians) * 1.2)
        ax.set_xlabel(f"{unit} per measurement", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.legend(fontsize=6, loc="lower right")
        commits = ", ".join(sorted({r["commit"] for r in rows}))
        ax.set_title(f"{name} ({commits})\n{machine_line(rows)}", fontsize=7)
        print(f"{name}: " + "; ".join(f"{case} = {c['median'] * scale:.3g} {unit} (best {c['best'] * scale:.3g}, "
                                      f"{int(c['blocks'])} blocks)" for case, c in cases.items()))  # fmt: skip
    fig.suptitle(f"Speed benchmarks (benchmarks/speed/, rows of {args.results.name}/*.csv)", fontsize=9)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
