"""Draw docs/figures/pipeline.png: the pipeline's stages, what each reads from the registries, and the entry points
that all run them through ``sb3_pref.pipeline.Pipeline``.

    python benchmarks/analysis/plot_pipeline.py            # writes docs/figures/pipeline.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch
import itertools

STAGES = [
    ("dataset", "dataset_stage", "collect_dataset\nor a file"),
    ("labels", "labels_stage", "teacher, OPRL\nor a feedback file"),
    ("score", "score_stage", "7 x MR-exp\n(cached)"),
    ("augment", "augment_stage", "AUGMENTERS\n(cached)"),
    ("reward", "reward_stage", "REWARD_MODELS\n(cached)"),
    ("relabel", "relabel_stage", "r-hat for every\ntransition"),
    ("policy", "zoo: ALGOS", "IQL / IPL / DPPO\n+ evaluation"),
]
ENTRY = ["make_pref_env", "sb3-pref train\nzoo/train.py", "sb3-pref augment", "sb3-pref label\n--score-labels",
         "zoo/benchmark.py"]  # fmt: skip


def box(ax, x, y, w, h, text, color, size=9, weight="normal"):
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.02", fc=color, ec="#333", lw=1))
    ax.text(x, y, text, ha="center", va="center", fontsize=size, weight=weight)


def arrow(ax, a, b, style="-|>", color="#333"):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle=style, mutation_scale=12, color=color, lw=1.2))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[2] / "docs" / "figures" / "pipeline.png")
    args = p.parse_args(argv)
    fig, ax = plt.subplots(figsize=(13, 4.6))
    ax.set_xlim(0, 14)
    ax.set_ylim(0, 5)
    ax.axis("off")
    xs = [1 + 2 * i for i in range(len(STAGES))]
    for x, (name, fn, what) in zip(xs, STAGES, strict=False):
        box(ax, x, 2.6, 1.7, 0.75, name, "#cfe3f5" if name != "policy" else "#e8e8e8", 11, "bold")
        ax.text(x, 2.05, fn, ha="center", va="top", fontsize=7.5, family="monospace")
        ax.text(x, 1.65, what, ha="center", va="top", fontsize=8, color="#444")
    for a, b in itertools.pairwise(xs):
        arrow(ax, (a + 0.87, 2.6), (b - 0.87, 2.6))
    ax.text(5, 3.2, "lire+cuda: a ranking stage\n(LiRE's pairs) before score", ha="center", fontsize=7.5, color="#555")
    box(ax, 7, 4.35, 8.5, 0.55, "Pipeline(PipelineConfig).run()  —  config validated in full before any stage", "#fff2cc", 10)
    # The entry points, left and right of the Pipeline box, each an arrow into it.
    spots = [(0.8, 4.6), (0.8, 3.95), (13.2, 4.6), (13.2, 3.95), (13.2, 3.3)]
    for (x, y), name in zip(spots, ENTRY, strict=False):
        ax.text(x, y, name, ha="center", va="center", fontsize=7.5, family="monospace",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="#999"))  # fmt: skip
        edge = 2.75 if x < 7 else 11.25
        arrow(ax, (x + (0.75 if x < 7 else -0.75), y), (edge, 4.35), color="#999")
    arrow(ax, (7, 4.07), (7, 3.0), color="#b8860b")
    ax.text(7, 0.35, "one registry per kind of part: sb3_pref.augment.AUGMENTERS, sb3_pref.reward.REWARD_MODELS, "
            "sb3_pref.algos.ALGOS  (--import mymodule adds your own)", ha="center", fontsize=8.5, style="italic")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
