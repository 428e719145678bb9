"""Draw docs/figures/speed.png from the speed tables already written in docs/precision.md and docs/zoo.md.

    python benchmarks/plot_speed.py            # reads the two pages, writes docs/figures/speed.png

The numbers are not measured here: they are parsed from the markdown tables (found by their header row), so the
figure follows the pages when a table is updated. Where each table comes from:

- (a) docs/precision.md, "fp32 / bf16" per epoch or step: ``python benchmarks/precision_speed.py --repeats 3``;
- (b) docs/precision.md, stage times of the parity study: ``python benchmarks/precision_parity.py --out logs/parity
  --n-jobs 2 --params eval.eval_freq:-1 eval.n_eval_envs:1``;
- (c) docs/zoo.md, stages of the main command: ``bash benchmarks/time_main_command.sh --venv .venv``;
- (d) docs/zoo.md, a 50-episode box-close evaluation: ``python benchmarks/eval_speed.py --n-envs 2``.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (page, the start of the table's header row)
TABLES = {
    "precision": ("precision.md", "| what | fp32 | bf16 |"),
    "stages": ("precision.md", "| stage (reduced budget"),
    "main": ("zoo.md", "| stage | settings | now | before"),
    "eval": ("zoo.md", "| path | cold s | warm s |"),
}


def read_table(page: Path, header: str) -> list[list[str]]:
    """The body rows (cells stripped of markdown emphasis and code marks) of the first table in ``page`` whose header
    row starts with ``header``."""
    lines = page.read_text().splitlines()
    for n, line in enumerate(lines):
        if line.startswith(header):
            rows = []
            for row in lines[n + 2 :]:
                if not row.startswith("|"):
                    break
                rows.append([re.sub(r"[*`]", "", c).strip() for c in row.strip().strip("|").split("|")])
            return rows
    raise SystemExit(f"{page}: no table whose header starts with {header!r} (was the table renamed?)")


def seconds(cell: str) -> float | None:
    """``"1.45 s"``, ``"4.04 ms"``, ``"~900 s"``, ``"1,897 s"``, ``"21.48"`` (a column in seconds) -> seconds;
    None for ``"-"`` or an empty cell."""
    m = re.search(r"([\d,]+(?:\.\d+)?)\s*(ms|s)?\b", cell.replace("~", ""))
    if m is None:
        return None
    value = float(m.group(1).replace(",", ""))
    return value / 1000.0 if m.group(2) == "ms" else value


def short(label: str) -> str:
    """A row's name for an axis: its text before the first comma or parenthesis, the rest on a second line."""
    head, _, rest = re.sub(r"\s*\(.*?\)", "", label).partition(",")
    rest = rest.strip()
    return head if not rest else f"{head}\n{rest if len(rest) <= 36 else rest[:35] + '…'}"


def grouped_barh(ax, labels, series, unit_scale, unit, colors, fmt="{:.2f}"):
    """Horizontal bars, one group per label, one bar per (name, values) of ``series``."""
    import numpy as np

    y = np.arange(len(labels))
    h = 0.8 / len(series)
    top = max(v for _, values in series for v in values if v is not None)
    for i, ((name, values), color) in enumerate(zip(series, colors, strict=True)):
        pos = y - 0.4 + h * (i + 0.5)
        shown = [0.0 if v is None else v * unit_scale for v in values]
        ax.barh(pos, shown, h, label=name, color=color)
        for p, v in zip(pos, values, strict=True):
            if v is not None:
                ax.text(v * unit_scale + top * unit_scale * 0.01, p, fmt.format(v * unit_scale), va="center", fontsize=7)
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(unit, fontsize=8)
    ax.set_xlim(0, top * unit_scale * 1.18)
    ax.tick_params(axis="x", labelsize=7)
    ax.legend(fontsize=7, loc="lower right")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--docs", default=str(ROOT / "docs"), help="the folder of precision.md and zoo.md")
    parser.add_argument("--out", default=str(ROOT / "docs" / "figures" / "speed.png"))
    args = parser.parse_args(argv)
    docs = Path(args.docs)
    tables = {key: read_table(docs / page, header) for key, (page, header) in TABLES.items()}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_pref.utils import atomic_path

    fp32, bf16 = "#4c72b0", "#dd8452"
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.2), layout="constrained")

    # (a) fp32 / bf16 per epoch or step, as speed-ups against the target
    ax = axes[0][0]
    rows = tables["precision"]
    labels = [short(r[0]) for r in rows]
    ratios = [float(r[3].rstrip("x")) for r in rows]  # the page's ratio: the median over interleaved blocks
    targets = [float(m.group(1)) if (m := re.search(r">=\s*([\d.]+)x", r[4])) else None for r in rows]
    ax.barh(range(len(rows)), ratios, 0.6, color=bf16)
    for i, (ratio, target, r) in enumerate(zip(ratios, targets, rows, strict=True)):
        ax.text(max(ratio, target or 0.0) + 0.06, i, f"{ratio:.2f}x\n({r[1]} -> {r[2]})", va="center", fontsize=7)
        if target is not None:
            ax.plot([target, target], [i - 0.38, i + 0.38], color="black", lw=1.5, ls="--")
    ax.plot([], [], color="black", ls="--", label="the issue's target")
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_yticks(range(len(rows)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, max(max(ratios), *(t for t in targets if t)) * 1.45)
    ax.set_xlabel("bf16 speed-up (fp32 / bf16, median over interleaved blocks)", fontsize=8)
    ax.tick_params(axis="x", labelsize=7)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("(a) bf16 vs fp32, one epoch or step\nbenchmarks/precision_speed.py (docs/precision.md)", fontsize=9)

    # (b) stage times of the parity study
    ax = axes[0][1]
    rows = tables["stages"]
    grouped_barh(ax, [short(r[0]) for r in rows], [("fp32", [seconds(r[1]) for r in rows]),
                 ("bf16", [seconds(r[2]) for r in rows])], 1.0, "seconds (one torch thread per run)",
                 [fp32, bf16], fmt="{:.0f} s")  # fmt: skip
    ax.set_title("(b) pipeline stages at the reduced budget, fp32 vs bf16\n"
                 "benchmarks/precision_parity.py (docs/precision.md)", fontsize=9)  # fmt: skip

    # (c) the main command's stages, now vs before
    ax = axes[1][0]
    rows = [r for r in tables["main"] if r[0].lower() != "total"]
    total = next((r for r in tables["main"] if r[0].lower() == "total"), None)
    grouped_barh(ax, [short(r[0]) for r in rows], [("now (bf16, batched evaluation)", [seconds(r[2]) for r in rows]),
                 ("before (fp32, 12 Dec)", [seconds(r[3]) for r in rows])], 1 / 60, "minutes", [bf16, fp32],
                 fmt="{:.1f}")  # fmt: skip
    title = "(c) zoo/train.py --algo iql --env box-close, paper settings"
    if total is not None:
        title += f": {total[2]} (before {total[3]})"
    ax.set_title(title + "\nbenchmarks/time_main_command.sh (docs/zoo.md)", fontsize=9)

    # (d) a 50-episode evaluation
    ax = axes[1][1]
    rows = tables["eval"]
    grouped_barh(ax, [short(r[0]) for r in rows], [("cold (env copies, workers)", [seconds(r[1]) for r in rows]),
                 ("warm (evaluator reused)", [seconds(r[2]) for r in rows])], 1.0, "seconds", [fp32, bf16],
                 fmt="{:.1f} s")  # fmt: skip
    ax.set_title("(d) a 50-episode box-close evaluation\nbenchmarks/eval_speed.py --n-envs 2 (docs/zoo.md)", fontsize=9)

    fig.suptitle("Speed on our 2-core CPU machine (numbers from the tables of docs/precision.md and docs/zoo.md)",
                 fontsize=10)  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    for key, rows in tables.items():
        print(f"{key}: " + "; ".join(f"{r[0]} = {' / '.join(r[1:4])}" for r in rows))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
