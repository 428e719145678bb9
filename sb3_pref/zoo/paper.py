"""The CUDA paper's results, for the side-by-side tables of ``zoo/benchmark.py`` (``paper.md``).

Transcribed from the paper (``../shared/paper``): Table 2 (MetaWorld success, mean ± std over its seeds), Table 3
(DMControl returns),
Table 8 (KL divergence of the augmented pairs from random pairs), Table 10 (agreement of the augmented pairs
with the ground-truth returns) and Table 12 (Pearson correlation of the learned per-step reward with the
ground-truth reward on box-close, by number of labels and label corruption). The paper's data are LiRE's SAC
replay buffers; ours are scripted-expert mixtures (docs/datasets.md), so the comparison is of the pattern.
Averages are recomputed over the tasks shown: the paper's printed avg for MR-exp (0.33) does not match its own
cells (mean 0.36); the other averages match within the cells' rounding.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

TASKS = (
    "button-press-topdown", "box-close", "dial-turn", "sweep", "button-press-topdown-wall", "sweep-into",
    "drawer-open", "lever-pull",
)  # fmt: skip

# Table 2: (mean, std) per task, in TASKS order; keys are our benchmark method names
TABLE2: dict[str, tuple[tuple[float, float], ...]] = {
    "gt": ((0.69, 0.11), (0.75, 0.02), (0.51, 0.04), (0.68, 0.06), (0.30, 0.05), (0.43, 0.05), (0.20, 0.16), (0.25, 0.19)),
    "mr-linear": ((0.33, 0.23), (0.44, 0.35), (0.40, 0.14), (0.95, 0.04), (0.13, 0.09), (0.25, 0.08), (0.16, 0.16),
                  (0.51, 0.06)),
    "mr-exp": ((0.03, 0.03), (0.35, 0.37), (0.30, 0.29), (0.92, 0.11), (0.05, 0.05), (0.31, 0.11), (0.15, 0.05),
               (0.79, 0.24)),
    "pt": ((0.11, 0.19), (0.01, 0.03), (0.26, 0.27), (0.47, 0.04), (0.02, 0.04), (0.33, 0.12), (0.02, 0.01), (0.84, 0.07)),
    "ipl": ((0.10, 0.07), (0.01, 0.01), (0.11, 0.06), (0.06, 0.07), (0.01, 0.01), (0.14, 0.04), (0.19, 0.10), (0.03, 0.03)),
    "oprl": ((0.12, 0.06), (0.04, 0.03), (0.54, 0.11), (0.94, 0.06), (0.00, 0.00), (0.26, 0.08), (0.94, 0.06),
             (0.54, 0.12)),
    "dppo": ((0.04, 0.04), (0.10, 0.11), (0.27, 0.22), (0.10, 0.16), (0.01, 0.01), (0.23, 0.07), (0.36, 0.11),
             (0.10, 0.12)),
    "random": ((0.54, 0.21), (0.60, 0.18), (0.81, 0.10), (0.79, 0.16), (0.28, 0.15), (0.34, 0.10), (0.07, 0.06),
               (0.83, 0.08)),
    "confidence": ((0.37, 0.26), (0.33, 0.36), (0.38, 0.17), (0.85, 0.28), (0.13, 0.07), (0.19, 0.07), (0.09, 0.08),
                   (0.53, 0.15)),  # SURF (offline)
    "seqrank": ((0.34, 0.26), (0.01, 0.02), (0.26, 0.12), (0.35, 0.33), (0.02, 0.04), (0.25, 0.08), (0.27, 0.13),
                (0.17, 0.25)),
    "lire": ((0.57, 0.21), (0.79, 0.18), (0.82, 0.16), (0.68, 0.33), (0.28, 0.07), (0.33, 0.09), (0.01, 0.06),
             (0.82, 0.28)),
    "cuda": ((0.59, 0.27), (0.64, 0.23), (0.90, 0.06), (0.88, 0.07), (0.29, 0.11), (0.36, 0.09), (0.04, 0.06),
             (0.84, 0.05)),
}

# Table 3: DMControl returns (mean, std), in DMC_TASKS order
DMC_TASKS = ("hopper-hop", "walker-walk", "humanoid-walk")
TABLE3: dict[str, tuple[tuple[float, float], ...]] = {
    "gt": ((157.95, 9.64), (839.6, 36.57), (250.9, 11.62)),
    "mr-linear": ((127.69, 26.22), (635.02, 94.35), (89.92, 12.78)),
    "confidence": ((127.60, 29.00), (696.56, 78.61), (100.95, 15.21)),  # SURF
    "seqrank": ((80.84, 27.67), (698.81, 91.71), (80.68, 14.67)),
    "lire": ((99.14, 12.28), (822.27, 50.83), (104.08, 17.45)),
    "cuda": ((132.50, 19.68), (784.64, 34.21), (148.06, 35.94)),
}

# Tables 8 (KL) and 10 (agreement), in TASKS order; CS = confidence, UF = uncertainty, BS+CS = bucket_confidence,
# BS+UF = cuda
TABLE8: dict[str, tuple[float, ...]] = {
    "confidence": (0.4291, 0.3166, 0.1411, 0.2902, 0.3836, 0.2686, 0.2566, 0.3122),
    "uncertainty": (0.0617, 0.0287, 0.0360, 0.0354, 0.0545, 0.0261, 0.0403, 0.0486),
    "bucket_confidence": (0.0302, 0.0126, 0.0141, 0.0216, 0.0273, 0.0115, 0.0232, 0.0466),
    "cuda": (0.0305, 0.0124, 0.0138, 0.0248, 0.0257, 0.0109, 0.0227, 0.0477),
}
TABLE10: dict[str, tuple[float, ...]] = {
    "confidence": (0.9990, 0.9853, 0.9621, 0.9905, 0.9967, 0.9400, 0.9951, 0.9951),
    "uncertainty": (0.9809, 0.9119, 0.9000, 0.9290, 0.9742, 0.8025, 0.9564, 0.9543),
    "bucket_confidence": (0.9706, 0.8883, 0.8576, 0.9205, 0.9638, 0.7510, 0.9457, 0.9520),
    "cuda": (0.9696, 0.8910, 0.8575, 0.9207, 0.9627, 0.7525, 0.9453, 0.9522),
}

# Table 12 (box-close): labels -> Pearson at corruption 0.00, 0.01, 0.05, 0.10, 0.20
TABLE12_CORRUPTION = (0.0, 0.01, 0.05, 0.10, 0.20)
TABLE12: dict[int, tuple[float, ...]] = {
    100: (0.70, 0.67, 0.31, 0.21, 0.27),
    500: (0.75, 0.70, 0.69, 0.69, 0.27),
    1000: (0.86, 0.87, 0.86, 0.69, 0.11),
    2000: (0.87, 0.86, 0.89, 0.79, 0.68),
    10000: (0.95, 0.95, 0.92, 0.90, 0.86),
}

PAPER_LABELS = {"confidence": "CS", "uncertainty": "UF", "bucket_confidence": "BS+CS", "cuda": "BS+UF"}  # its row names


def paper_value(table: Mapping[str, tuple[Any, ...]], method: str, env: str) -> Any:
    """The paper's entry of ``method`` on ``env``, or None (a method or task the table does not have)."""
    tasks = DMC_TASKS if table is TABLE3 else TASKS
    if method not in table or env not in tasks:
        return None
    return table[method][tasks.index(env)]


def _values(rows: Iterable[Mapping[str, Any]], method: str, env: str, key: str) -> np.ndarray:
    out = [r.get(key) for r in rows if r["method"] == method and r["env"] == env]
    return np.array([float(v) for v in out if v is not None and np.isfinite(float(v))], dtype=np.float64)


def _ours(values: np.ndarray, digits: int, spread: bool = True) -> str:
    if values.size == 0:
        return "-"
    text = f"{values.mean():.{digits}f}"
    if not spread or values.size < 2:  # a sample std needs two runs
        return f"{text} (n={values.size})"
    return f"{text} ± {values.std(ddof=1):.{digits}f} (n={values.size})"


def to_markdown(rows: list[Mapping[str, Any]], envs: list[str], methods: list[str], labels: Mapping[str, str]) -> str:
    """paper.md: our results next to the paper's on the same rows (Tables 2, 3, 8, 10, 12)."""
    dmc = [e for e in envs if e in DMC_TASKS]
    envs = [e for e in envs if e in TASKS]  # Tables 2, 8, 10 and 12 cover the paper's 8 MetaWorld tasks
    name = {m: labels.get(m, m) for m in methods}
    lines = ["# Side by side with the paper", "",
             "Ours: mean ± std over our seeds (sample std, ddof = 1) and the number of runs; paper: its tables. The paper "
             "trains on LiRE's SAC replay buffers, we on scripted-expert mixtures (MetaWorld) and our own SAC replay "
             "buffers (DMControl; docs/datasets.md).", ""]  # fmt: skip
    if dmc:
        lines += _table3(rows, dmc, methods, name)
    if not envs:
        if not dmc:
            lines.append("No task of the paper's Tables 2 and 3 in this benchmark.")
        return "\n".join(lines) + "\n"

    head = ["method", "", *envs, "avg"]
    lines += ["## Success rate (Table 2)", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        ours = [_values(rows, m, e, "success_rate") for e in envs]
        if not any(v.size for v in ours):
            continue
        means = [v.mean() for v in ours if v.size]
        avg = f"{np.mean(means):.2f}" if len(means) == len(envs) else "-"
        lines.append("| " + " | ".join([name[m], "ours", *[_ours(v, 2) for v in ours], avg]) + " |")
        paper = [paper_value(TABLE2, m, e) for e in envs]
        if any(p is not None for p in paper):
            cells = ["-" if p is None else f"{p[0]:.2f} ± {p[1]:.2f}" for p in paper]
            pavg = f"{np.mean([p[0] for p in paper]):.2f}" if all(p is not None for p in paper) else "-"
            lines.append("| " + " | ".join(["", "paper", *cells, pavg]) + " |")

    sections = (("KL divergence from random pairs (Table 8)", "kl", TABLE8, 4),
                ("Agreement with the ground-truth returns (Table 10)", "agreement", TABLE10, 4))  # fmt: skip
    for title, key, table, digits in sections:
        body = []
        for m in methods:
            ours = [_values(rows, m, e, key) for e in envs]
            if m not in table and not any(v.size for v in ours):
                continue
            if any(v.size for v in ours):
                means = [v.mean() for v in ours if v.size]
                avg = f"{np.mean(means):.{digits}f}" if len(means) == len(envs) else "-"
                body.append("| " + " | ".join([name[m], "ours", *[_ours(v, digits, False) for v in ours], avg]) + " |")
            if m in table:
                paper = [paper_value(table, m, e) for e in envs]
                first = "" if any(v.size for v in ours) else name[m]
                pavg = f"{np.mean(paper):.{digits}f}"
                body.append("| " + " | ".join([first, f"paper ({PAPER_LABELS[m]})", *[f"{p:.{digits}f}" for p in paper],
                                               pavg]) + " |")  # fmt: skip
        if body:
            lines += ["", f"## {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head), *body]

    body = []
    for m in methods:
        ours = [_values(rows, m, e, "reward_pearson") for e in envs]
        if any(v.size for v in ours):
            body.append("| " + " | ".join([name[m], "ours", *[_ours(v, 2) for v in ours]]) + " |")
    if body:
        head12 = ["method", "", *envs]
        paper12 = ", ".join(f"{n:,} labels {v[0]:.2f}" for n, v in TABLE12.items())
        lines += ["", "## Pearson correlation of the learned reward with the ground truth (Table 12)", "",
                  "Per-step learned reward against the ground-truth reward over the whole dataset. The paper reports it "
                  f"for box-close only, without label corruption: {paper12}. Our runs use 500 labels; their reward "
                  "models for CUDA and the other augmentations train on the ~10,500 refined pairs.", "",
                  "| " + " | ".join(head12) + " |", "|" + "---|" * len(head12), *body]  # fmt: skip
    return "\n".join(lines) + "\n"


def _table3(rows: list[Mapping[str, Any]], envs: list[str], methods: list[str], name: Mapping[str, str]) -> list[str]:
    head = ["method", "", *envs]
    lines = ["## Return on DMControl (Table 3)", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        ours = [_values(rows, m, e, "mean_return") for e in envs]
        if any(v.size for v in ours):
            lines.append("| " + " | ".join([name[m], "ours", *[_ours(v, 1) for v in ours]]) + " |")
        paper = [paper_value(TABLE3, m, e) for e in envs]
        if any(p is not None for p in paper):
            first = "" if any(v.size for v in ours) else name[m]
            cells = ["-" if p is None else f"{p[0]:.1f} ± {p[1]:.1f}" for p in paper]
            lines.append("| " + " | ".join([first, "paper", *cells]) + " |")
    return [*lines, ""]
