"""Task-level statistics of a benchmark grid: what a claim covers when the *tasks* are the random unit.

``stats.py`` follows rliable: the stratified bootstrap resamples seeds within each task and keeps the tasks fixed, so
its intervals say how far the result could move with other training seeds *on these tasks*. Whether a method wins on
tasks of this kind in general is a different question, whose unit is the task. This module answers it two ways:

- a **hierarchical bootstrap**: each repetition draws the tasks with replacement, then the seeds with replacement
  within each drawn task (paired statistics resample the seeds the two methods share, jointly); percentile
  intervals. It treats both tasks and seeds as random.
- a **Wilcoxon signed-rank test** over the per-task means of the challenger and the baseline (scipy's
  ``wilcoxon``, two-sided; tasks whose means are equal are dropped, the ``"wilcox"`` rule). It treats only the
  tasks as random, each task's mean as one observation.

With 8 tasks the smallest two-sided Wilcoxon p-value is 2 / 2**8 = 0.0078; a test over fewer tasks with zero
differences dropped can be far weaker. Deterministic: every bootstrap starts from ``RandomState(seed)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

# The bootstrap's defaults, shared with (and re-exported by) sb3_pref.zoo.stats, which writes this module's results
# into stats.json and stats.md.
DEFAULT_REPS = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95
Scores = dict[tuple[str, str], dict[int, float]]  # (env, method) -> {seed: score}

MIN_TASKS = 3  # fewer tasks: no task-level comparison (stats.md says so)

UNITS = {
    "stratified": "seeds within each task (tasks fixed): covers other training seeds on these tasks",
    "hierarchical": "tasks, then seeds within each task: covers other tasks of this kind and other seeds",
    "wilcoxon": "tasks (each task's mean over seeds is one observation): covers other tasks of this kind",
}


def _percentile_interval(values: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2
    lo, hi = np.percentile(values, [100 * alpha, 100 * (1 - alpha)])
    return float(lo), float(hi)


def hierarchical_bootstrap(
    func: Callable[[list[tuple[np.ndarray, ...]]], float],
    tasks: Sequence[tuple[np.ndarray, ...]],
    reps: int = DEFAULT_REPS,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
    paired: bool = False,
) -> tuple[float, tuple[float, float]]:
    """``func(tasks)`` and its percentile interval when tasks and then seeds are resampled.

    ``tasks`` holds, per task, a tuple of 1-D arrays of per-seed scores (one array per method). Each repetition
    draws ``len(tasks)`` tasks with replacement, then, within each drawn task, each array's seeds with replacement
    (independently per array, as rliable's ``StratifiedIndependentBootstrap``; with ``paired`` the arrays must have
    equal length and share one draw, for per-seed differences)."""
    if reps < 1:
        raise ValueError(f"the number of bootstrap repetitions must be >= 1, got {reps}")
    if not tasks:
        raise ValueError("no task to resample")
    if paired and any(len({a.size for a in t}) != 1 for t in tasks):
        raise ValueError("a paired bootstrap needs the same seeds for every method of a task")
    point = float(func(list(tasks)))
    rng = np.random.RandomState(seed)
    values = np.empty(reps)
    n = len(tasks)
    for i in range(reps):
        sample = []
        for t in rng.choice(n, n, replace=True):
            arrays = tasks[t]
            if paired:
                idx = rng.choice(arrays[0].size, arrays[0].size, replace=True)
                sample.append(tuple(a[idx] for a in arrays))
            else:
                sample.append(tuple(a[rng.choice(a.size, a.size, replace=True)] for a in arrays))
        values[i] = func(sample)
    return point, _percentile_interval(values, confidence)


def _mean_difference(tasks: list[tuple[np.ndarray, ...]]) -> float:
    return float(np.mean([np.mean(x - y) for x, y in tasks]))


def _improvement(tasks: list[tuple[np.ndarray, ...]]) -> float:
    """P(X > Y) + P(X = Y) / 2 within each task, averaged over tasks (rliable's probability of improvement)."""
    out = []
    for x, y in tasks:
        a, b = x[:, None], y[None, :]
        out.append((np.sum(a > b) + 0.5 * np.sum(a == b)) / (x.size * y.size))
    return float(np.mean(out))


def wilcoxon_task_means(x_means: np.ndarray, y_means: np.ndarray) -> dict[str, Any]:
    """Two-sided Wilcoxon signed-rank test of per-task means ``x_means`` against ``y_means``."""
    from scipy import stats

    d = np.asarray(x_means, dtype=np.float64) - np.asarray(y_means, dtype=np.float64)
    nonzero = int(np.count_nonzero(d))
    out: dict[str, Any] = {"n_tasks": int(d.size), "n_nonzero": nonzero, "up": int(np.sum(d > 0)),
                           "down": int(np.sum(d < 0)), "statistic": None, "p_value": None}  # fmt: skip
    if nonzero == 0:
        out["note"] = "every task mean is equal: no test"
        return out
    res = stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided")
    out["statistic"], out["p_value"] = float(res.statistic), float(res.pvalue)
    return out


def compute_task_level(
    scores: Scores,
    envs: Sequence[str],
    challenger: str,
    baseline: str,
    reps: int = DEFAULT_REPS,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> dict[str, Any]:
    """Task-level comparison of ``challenger`` with ``baseline`` on ``envs`` (``scores``: (env, method) -> {seed:
    score}, as ``stats.scores_by_seed``). Tasks where either method has no run are left out and listed."""
    used, missing = [], []
    paired_tasks, unpaired_tasks = [], []
    for env in envs:
        x, y = scores.get((env, challenger), {}), scores.get((env, baseline), {})
        both = sorted(set(x) & set(y))
        if not both:
            missing.append(env)
            continue
        used.append(env)
        paired_tasks.append((np.array([x[s] for s in both]), np.array([y[s] for s in both])))
        unpaired_tasks.append((np.array([x[s] for s in sorted(x)]), np.array([y[s] for s in sorted(y)])))
    out: dict[str, Any] = {"challenger": challenger, "baseline": baseline, "envs": used, "left_out": missing,
                           "bootstrap": {"reps": reps, "seed": seed, "confidence": confidence}, "units": UNITS}  # fmt: skip
    if len(used) < MIN_TASKS:  # a population of one or two tasks: resampling them says nothing about others
        out["note"] = (f"{len(used)} task(s) with runs of both: a comparison with tasks as the unit needs at least "
                       f"{MIN_TASKS}")  # fmt: skip
        return out
    diff, diff_ci = hierarchical_bootstrap(_mean_difference, paired_tasks, reps, seed, confidence, paired=True)
    poi, poi_ci = hierarchical_bootstrap(_improvement, unpaired_tasks, reps, seed, confidence)
    out["mean_difference"] = {"value": diff, "ci": list(diff_ci), "unit": "hierarchical"}
    out["probability_of_improvement"] = {"value": poi, "ci": list(poi_ci), "unit": "hierarchical"}
    x_means = np.array([t[0].mean() for t in unpaired_tasks])
    y_means = np.array([t[1].mean() for t in unpaired_tasks])
    out["task_means"] = {e: {challenger: float(a), baseline: float(b)} for e, a, b in zip(used, x_means, y_means, strict=True)}
    out["wilcoxon"] = {**wilcoxon_task_means(x_means, y_means), "unit": "wilcoxon"}
    return out


def _fmt(x: float | None, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:+.{digits}f}" if x < 0 or digits == 3 else f"{x:.{digits}f}"


def to_markdown(result: Mapping[str, Any]) -> str:
    """The task-level table (``stats.md``'s "Tasks as the unit" section)."""
    c, b = result["challenger"], result["baseline"]
    lines = [f"### Tasks as the unit: {c} against {b}", ""]
    if "mean_difference" not in result:
        return "\n".join([*lines, result.get("note", f"No task with runs of both {c} and {b}.") + ".", ""])
    conf = round(100 * result["bootstrap"]["confidence"])
    d, p, w = result["mean_difference"], result["probability_of_improvement"], result["wilcoxon"]
    lines += [
        "| statistic | estimate | what is random |", "|---|---|---|",
        f"| mean paired difference {c} - {b}, hierarchical bootstrap | {d['value']:+.3f} "
        f"[{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}] ({conf} %) | {UNITS['hierarchical']} |",
        f"| P({c} > {b}), hierarchical bootstrap | {p['value']:.3f} [{p['ci'][0]:.3f}, {p['ci'][1]:.3f}] ({conf} %) "
        f"| {UNITS['hierarchical']} |",
        f"| Wilcoxon signed-rank over {w['n_tasks']} task means (two-sided) | "
        + (f"p = {w['p_value']:.3f} (W = {w['statistic']:g}; {w['up']} up, {w['down']} down, "
           f"{w['n_tasks'] - w['n_nonzero']} equal)" if w["p_value"] is not None else w.get("note", "n/a"))
        + f" | {UNITS['wilcoxon']} |",
        "",
        f"Tasks: {', '.join(result['envs'])}"
        + (f"; left out (no run of both): {', '.join(result['left_out'])}" if result["left_out"] else "") + ".",
        "",
    ]  # fmt: skip
    return "\n".join(lines)
