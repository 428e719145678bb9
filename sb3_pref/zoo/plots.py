"""The benchmark's figures: learning curves (``curves.png``), the bars of the table (``bars.png``) and the reward
model's correlation with the ground truth against success (``reward_quality.png``); one colour per method in all."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.results import LABELS, _metric


def _curve_stats(curves: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over the runs in ``curves`` at every evaluation step any of them reached: each step's
    statistics are over the runs that evaluated there (runs cut short, or with other steps, are not truncated)."""
    by_step: dict[int, list[float]] = {}
    for r in curves:
        for step, value in zip(r["curve_steps"], r[key], strict=False):
            if value is not None and np.isfinite(value):
                by_step.setdefault(int(step), []).append(float(value))
    steps = np.array(sorted(by_step), dtype=np.int64)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    std = np.array([np.std(by_step[s]) for s in steps])
    return steps, mean, std

def _method_colors(methods: list[str]) -> dict[str, Any]:
    """One colour per method, the same in curves.png and bars.png (matplotlib's default cycle, in table order)."""
    import matplotlib.pyplot as plt

    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}

CURVE_COLUMNS = 4  # task panels per row of curves.png and reward_quality.png; 8 in one row were too wide to read

def _task_panels(n_tasks: int) -> tuple[Any, Any]:
    """A figure with one panel per task, at most ``CURVE_COLUMNS`` per row (the unused panels hidden)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_cols = min(n_tasks, CURVE_COLUMNS)
    n_rows = -(-n_tasks // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.2 * n_cols, 3.4 * n_rows), squeeze=False)
    for ax in axes.flat[n_tasks:]:
        ax.set_visible(False)
    return fig, axes

def _save_task_panels(fig: Any, handles: list[Any], max_columns: int, path: Path) -> None:
    """The legend under the panels (when there is one), then the png, written atomically."""
    import matplotlib.pyplot as plt


    n_rows = fig.axes[0].get_subplotspec().get_gridspec().nrows
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), max_columns), fontsize=8)
    fig.tight_layout(rect=(0, 0.12 / n_rows, 1, 1))
    with atomic_path(path) as tmp:  # a one-panel figure is narrower than its legend: the tight box keeps all of it
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)

def _plot_curves(rows: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> None:
    """Per task: the mean over seeds of the evaluation curve (a marker at every evaluation), +/- one std over seeds
    (shaded), and the final evaluation's mean (a hollow diamond at the run's last step; other episodes)."""
    from matplotlib.lines import Line2D

    colors = _method_colors(methods)
    fig, axes = _task_panels(len(envs))
    shown: list[str] = []
    any_final = False
    for ax, env in zip(axes.flat, envs, strict=False):
        metric = _metric(rows, env, "auto")
        key = "curve_success" if metric == "success_rate" else "curve_return"
        for method in methods:
            mrows = [r for r in rows if r["env"] == env and r["method"] == method]
            curves = [r for r in mrows if r.get(key) and r.get("curve_steps")]
            color = colors[method]
            if curves:
                steps, mean, std = _curve_stats(curves, key)
                ax.plot(steps, mean, marker="o", markersize=4, color=color, label=LABELS.get(method, method))
                ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
                if method not in shown:
                    shown.append(method)
            finals = [(r["n_timesteps"], r[metric]) for r in mrows if r.get("n_timesteps") and r.get(metric) is not None]
            finals = [(t, v) for t, v in finals if np.isfinite(v)]
            if finals and curves:
                ax.plot(max(t for t, _ in finals), np.mean([v for _, v in finals]), marker="D", markersize=6,
                        markerfacecolor="none", markeredgecolor=color, linestyle="none")  # fmt: skip
                any_final = True
        ax.set_title(env)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("success rate" if key == "curve_success" else "return")
        ax.tick_params(labelsize=8)
    handles = [Line2D([], [], color=colors[m], marker="o", markersize=4, label=LABELS.get(m, m)) for m in shown]
    if any_final:
        handles.append(Line2D([], [], color="grey", marker="D", markerfacecolor="none", linestyle="none",
                              label="final evaluation (mean over seeds)"))  # fmt: skip
    _save_task_panels(fig, handles, 5, path)

def _plot_bars(table: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> None:
    """Per task and method: the final evaluation's mean over seeds, +/- one std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    colors = _method_colors([e["method"] for e in table])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(envs) * max(1, len(methods)) / 2), 3.6))
    width = 0.8 / max(1, len(table))
    x = np.arange(len(envs))
    for i, e in enumerate(table):
        means = np.nan_to_num([e[f"{env}_mean"] for env in envs])
        stds = np.nan_to_num([e[f"{env}_std"] for env in envs])
        ax.bar(
            x + (i - (len(table) - 1) / 2) * width,
            means,
            width,
            yerr=stds,
            capsize=2,
            color=colors[e["method"]],
            label=LABELS.get(e["method"], e["method"]),
        )
    metrics = {e[f"{env}_metric"] for e in table for env in envs}
    names = {"success_rate": "final success rate", "mean_return": "final return"}
    ax.set_xticks(x, envs)
    ax.set_ylabel(" / ".join(names.get(m, m) for m in sorted(metrics, reverse=True)) or "final success rate / return")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)

def _plot_reward_quality(rows: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> bool:
    """Per task, one point per run: the learned reward's Pearson correlation with GT over the dataset (x) against
    the run's final success rate or return (y), one colour per method; GT's runs (no learned reward) as a dashed
    line at their mean. False (nothing written) when no run has a ``reward_pearson``."""
    def pearson(r: dict[str, Any]) -> float | None:
        value = r.get("reward_pearson")
        return float(value) if value is not None and np.isfinite(float(value)) else None

    if not any(pearson(r) is not None for r in rows if r["env"] in envs):
        return False
    from matplotlib.lines import Line2D

    colors = _method_colors(methods)
    fig, axes = _task_panels(len(envs))
    shown: list[str] = []
    for ax, env in zip(axes.flat, envs, strict=False):
        metric = _metric(rows, env, "auto")
        task = [r for r in rows if r["env"] == env and r.get(metric) is not None and np.isfinite(r[metric])]
        for method in methods:
            points = [(pearson(r), r[metric]) for r in task if r["method"] == method and pearson(r) is not None]
            if points:
                xs, ys = zip(*points, strict=True)
                ax.plot(xs, ys, marker="o", linestyle="none", color=colors[method], label=LABELS.get(method, method))
                if method not in shown:
                    shown.append(method)
        gt = [r[metric] for r in task if r["method"] == "gt"]
        if gt:
            ax.axhline(float(np.mean(gt)), color="grey", linestyle="--", lw=1)
        ax.set_title(env)
        ax.set_xlabel("reward Pearson with GT")
        ax.set_ylabel("success rate" if metric == "success_rate" else "return")
        if metric == "success_rate":
            ax.set_ylim(-0.05, 1.05)
        ax.tick_params(labelsize=8)
    handles = [Line2D([], [], color=colors[m], marker="o", linestyle="none", label=LABELS.get(m, m)) for m in shown]
    handles.append(Line2D([], [], color="grey", linestyle="--", label="Ground Truth (mean over seeds)"))
    _save_task_panels(fig, handles, 6, path)
    return True
