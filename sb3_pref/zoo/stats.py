"""Statistics of a benchmark grid (``zoo/benchmark.py`` writes them with its tables): rliable's aggregate metrics.

Over tasks x seeds, per method (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice", through the
``rliable`` package, ``pip install 'sb3-pref[stats]'``):

- the interquartile mean (IQM) and the mean of the metric with 95 % stratified-bootstrap confidence intervals (the
  runs are resampled with replacement within each task; percentile intervals);
- the probability of improvement of CUDA over each other method, P(CUDA > X): the Mann-Whitney probability that a
  run of CUDA scores higher than a run of X on the same task (ties count one half), averaged over tasks, with its
  stratified-bootstrap interval;
- performance profiles: the fraction of runs (all tasks) whose score exceeds tau, with pointwise bootstrap bands.

Per task: mean +/- sample std over seeds (``sample_std``: ddof=1, none for one seed; as table.md) and the paired
difference of each method to MR-linear over the seeds both finished: its mean and a 95 % t-interval
(mean +/- t(0.975, n-1) s / sqrt(n)).

Equal runs per task: the stratified bootstrap resamples a (runs x tasks) matrix, so each method's aggregate uses
the seeds it finished on *every* task of the group (its "complete seeds"); a pairwise probability of improvement
uses the seeds both methods completed. A seed missing on one task drops that seed from the method's aggregate (the
per-task tables keep it); ``stats.md`` lists every seed left out. A method with no complete seed is left out of the
aggregate (its per-task rows stay). Tasks are grouped by metric (success rate; return where a task has no success
signal): IQM and mean are only computed over tasks of one metric.

The estimators are rliable's (``rliable.metrics``: ``aggregate_iqm``, ``aggregate_mean``,
``probability_of_improvement``). The bootstrap is ``stratified_bootstrap`` here, rliable's scheme step for step
(``rliable.library.StratifiedBootstrap`` / ``StratifiedIndependentBootstrap`` resampled through arch's percentile
``conf_int``): each repetition draws, for every array, a (runs x tasks) matrix of run indices with
``choice(n_runs, shape)``, the statistic is computed on the resampled arrays, and the interval is
``np.percentile(..., [2.5, 97.5])`` of the repetitions. rliable's own functions are not called because (1) they draw
from NumPy's global random state (their ``random_state`` argument reaches arch but not rliable's ``update_indices``),
so a fixed seed needs ``np.random.seed``, and (2) ``rliable.library`` imports arch, and rliable 1.2.0 pins
``arch<8``, whose 7.x releases fail to import under pandas 3. With the same seed the numbers are rliable's exactly
(``tests/test_benchmark_stats.py`` compares them when ``rliable.library`` imports).

Deterministic: every bootstrap starts from ``numpy.random.RandomState(seed)`` (``BOOTSTRAP_SEED``), per method and
per pair, so a method's interval does not depend on which other methods are in the grid.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from sb3_pref.utils import atomic_path
from sb3_pref.zoo import task_stats
from sb3_pref.zoo.task_stats import BOOTSTRAP_SEED, CONFIDENCE, DEFAULT_REPS, Scores

CHALLENGER = "cuda"  # the method whose probability of improvement over the others is reported
BASELINE = "mr-linear"  # the per-task paired differences are against this method
PROFILE_POINTS = 101
METRIC_NAMES = {"success_rate": "success rate", "mean_return": "return"}
FILES = ("stats.json", "stats.md", "aggregate.png", "improvement.png", "profiles.png")


def sample_std(values: Iterable[float]) -> float | None:
    """The sample standard deviation (ddof=1) of ``values``; None for fewer than two values, where it is undefined."""
    v = np.asarray(list(values), dtype=np.float64)
    return float(v.std(ddof=1)) if v.size >= 2 else None


class StatsUnavailable(ImportError):
    """rliable is not installed."""


def require_rliable() -> Any:
    """``rliable.metrics``; ``StatsUnavailable`` with the install hint without it."""
    try:
        from rliable import metrics
    except ImportError as exc:
        raise StatsUnavailable(f"the benchmark statistics need rliable: pip install 'sb3-pref[stats]' ({exc})") from exc
    return metrics


def _float(x: Any) -> float | None:
    """A finite float, or None (missing, NaN)."""
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _json(x: Any) -> Any:
    """NumPy -> plain Python for json; NaN and inf -> None."""
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _float(x)
    return x


def scores_by_seed(rows: Iterable[Mapping[str, Any]], metric_of: Mapping[str, str]) -> dict[tuple[str, str], dict[int, float]]:
    """(env, method) -> {seed: final score}, the score being ``metric_of[env]``; runs without one are left out (a
    later row of the same env, method and seed replaces an earlier one)."""
    out: dict[tuple[str, str], dict[int, float]] = {}
    for r in rows:
        env = r["env"]
        if env not in metric_of:
            continue
        value = _float(r.get(metric_of[env]))
        if value is None:
            continue
        out.setdefault((env, r["method"]), {})[int(r["seed"])] = value
    return out


def stratified_bootstrap(
    func: Callable[..., np.ndarray],
    arrays: tuple[np.ndarray, ...],
    reps: int,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> tuple[np.ndarray, np.ndarray]:
    """``func(*arrays)`` (k values) and its (2, k) percentile interval over ``reps`` stratified-bootstrap repetitions:
    each (runs x tasks) array is resampled independently, runs with replacement within each task (rliable's
    ``get_interval_estimates``; with one array, ``StratifiedBootstrap``, with several,
    ``StratifiedIndependentBootstrap``); the draws come from ``RandomState(seed)``. With one run per task every
    resample is the sample itself, an interval of no width that says nothing: the interval is NaN then."""
    rng = np.random.RandomState(seed)
    point = np.atleast_1d(np.asarray(func(*arrays), dtype=np.float64))
    if min(a.shape[0] for a in arrays) < 2:
        return point, np.full((2, point.size), np.nan)
    columns = [np.arange(a.shape[1])[None, :] for a in arrays]
    values = np.empty((reps, point.size))
    for i in range(reps):
        sample = [a[rng.choice(a.shape[0], a.shape, replace=True), c] for a, c in zip(arrays, columns, strict=True)]
        values[i] = func(*sample)
    alpha = (1.0 - confidence) / 2
    interval = np.empty((2, point.size))
    for j in range(point.size):
        interval[0, j], interval[1, j] = np.percentile(values[:, j], [100 * alpha, 100 * (1 - alpha)])
    return point, interval


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) + P(X = Y) / 2 per task, averaged over tasks, for (runs x tasks) scores ``x`` and ``y``: rliable's
    ``metrics.probability_of_improvement`` (the Mann-Whitney U of x over y / (n_x n_y)), to the last bit, counted
    over all pairs of runs instead of by scipy's ``mannwhitneyu`` (which costs ~3 ms a task, too slow to bootstrap)."""
    a, b = x[:, None, :], y[None, :, :]
    u = np.sum(a > b, axis=(0, 1)) + 0.5 * np.sum(a == b, axis=(0, 1))
    return float(np.mean(u / (x.shape[0] * y.shape[0])))


def _t_interval(d: np.ndarray) -> tuple[float, float]:
    """95 % t-interval of the mean of ``d``; NaN with fewer than two values."""
    if d.size < 2:
        return float("nan"), float("nan")
    from scipy import stats

    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, d.size - 1)) * float(d.std(ddof=1)) / math.sqrt(d.size)
    return float(d.mean()) - half, float(d.mean()) + half




def _matrix(scores: Scores, envs: list[str], method: str, seeds: list[int]) -> np.ndarray:
    """(seeds x envs) scores of ``method``."""
    return np.array([[scores[(e, method)][s] for e in envs] for s in seeds], dtype=np.float64)


def _profile(matrices: Mapping[str, np.ndarray], metric: str, reps: int, seed: int) -> dict[str, Any]:
    """Performance profiles: per method, the fraction of runs with score > tau (rliable's ``score_distributions``)
    and its pointwise interval; tau on [0, 1] for success rates, [min(0, lowest), highest] for returns."""
    if not matrices:
        return {}
    if metric == "success_rate":
        lo, hi = 0.0, 1.0
    else:
        values = np.concatenate([m.ravel() for m in matrices.values()])
        lo, hi = min(0.0, float(values.min())), float(values.max())
        hi = hi if hi > lo else lo + 1.0
    taus = np.linspace(lo, hi, PROFILE_POINTS)

    def distribution(x: np.ndarray) -> np.ndarray:
        return np.mean(x.reshape(1, -1) > taus[:, None], axis=1)

    profile: dict[str, Any] = {"tau": taus}
    for m, matrix in matrices.items():
        curve, band = stratified_bootstrap(distribution, (matrix,), reps, seed)
        profile[m] = {"fraction": curve, "ci_low": band[0], "ci_high": band[1]}
    return profile


def _group(
    metrics: Any, scores: Scores, key: str, envs: list[str], methods: list[str], reps: int, seed: int, challenger: str
) -> dict[str, Any]:
    """The aggregate statistics over the tasks ``envs`` (all scored by ``key``)."""
    group: dict[str, Any] = {"metric": key, "envs": envs, "methods": {}, "excluded": {}, "left_out": {}}

    def iqm_and_mean(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    def improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.array([probability_of_improvement(x, y)])

    complete: dict[str, list[int]] = {}  # method -> the seeds it finished on every task
    for method in methods:
        per_task = {e: set(scores.get((e, method), {})) for e in envs}
        common = sorted(set.intersection(*per_task.values())) if per_task else []
        if not common:
            finished = ", ".join(f"{e}: {sorted(s) or 'none'}" for e, s in per_task.items())
            group["excluded"][method] = f"no seed finished on every task ({finished})"
            continue
        left = {e: sorted(s - set(common)) for e, s in per_task.items() if s - set(common)}
        if left:
            group["left_out"][method] = left
        complete[method] = common
        matrix = _matrix(scores, envs, method, common)
        points, intervals = stratified_bootstrap(iqm_and_mean, (matrix,), reps, seed)
        group["methods"][method] = {
            "seeds": common, "n_runs": int(matrix.size),
            "iqm": {"value": points[0], "ci": intervals[:, 0]}, "mean": {"value": points[1], "ci": intervals[:, 1]},
        }  # fmt: skip
    # the probability of improvement of the challenger over each other method, over the seeds both completed
    poi: dict[str, Any] = {}
    for other in methods if challenger in complete else []:
        if other == challenger or other not in complete:
            continue
        both = sorted(set(complete[challenger]) & set(complete[other]))
        if not both:
            poi[other] = {"value": None, "ci": [None, None], "seeds": [], "note": "no seed in common"}
            continue
        x, y = _matrix(scores, envs, challenger, both), _matrix(scores, envs, other, both)
        points, intervals = stratified_bootstrap(improvement, (x, y), reps, seed)
        poi[other] = {"value": points[0], "ci": intervals[:, 0], "seeds": both}
    group["probability_of_improvement"] = {"of": challenger, "over": poi}
    group["profiles"] = _profile({m: _matrix(scores, envs, m, s) for m, s in complete.items()}, key, reps, seed)
    return group


def _per_task(scores: Scores, env: str, metric: str, methods: list[str], baseline: str) -> dict[str, Any]:
    """Mean +/- sample std over the seeds of each method on ``env``, and its paired difference to ``baseline``."""
    entry: dict[str, Any] = {"metric": metric, "methods": {}, "vs": baseline, "paired": {}}
    base = scores.get((env, baseline), {})
    for method in methods:
        runs = scores.get((env, method), {})
        v = np.array([runs[s] for s in sorted(runs)], dtype=np.float64)
        entry["methods"][method] = {
            "seeds": sorted(runs), "values": v, "n": int(v.size),
            "mean": float(v.mean()) if v.size else None, "std": sample_std(v),
        }  # fmt: skip
        if method == baseline or not base:
            continue
        both = sorted(set(runs) & set(base))
        d = np.array([runs[s] - base[s] for s in both], dtype=np.float64)
        entry["paired"][method] = {
            "seeds": both, "n": int(d.size), "mean": float(d.mean()) if d.size else None, "ci": _t_interval(d),
            # every seed the same difference (e.g. both methods always succeed): a t-interval of no width
            "equal": bool(d.size >= 2 and np.ptp(d) == 0),
        }  # fmt: skip
    return entry


def compute(
    rows: list[Mapping[str, Any]],
    envs: list[str],
    methods: list[str],
    metric_of: Mapping[str, str],
    reps: int = DEFAULT_REPS,
    seed: int = BOOTSTRAP_SEED,
    challenger: str = CHALLENGER,
    baseline: str = BASELINE,
) -> dict[str, Any]:
    """The statistics (a JSON-ready dict; ``stats.json``) of the finished runs ``rows`` (``collect_results`` rows or
    results.csv rows) on tasks ``envs`` and ``methods``; ``metric_of[env]`` is the row key scored on each task."""
    if reps < 1:
        raise ValueError(f"the number of bootstrap repetitions must be >= 1, got {reps}")
    metrics = require_rliable()
    scores = scores_by_seed(rows, metric_of)
    notes: list[str] = []
    groups = []
    for key in dict.fromkeys(metric_of[e] for e in envs):
        group = _group(metrics, scores, key, [e for e in envs if metric_of[e] == key], methods, reps, seed, challenger)
        groups.append(group)
        kind = METRIC_NAMES.get(key, key)
        for method, left in group["left_out"].items():
            where = "; ".join(f"seed {', '.join(map(str, s))} on {e}" for e, s in left.items())
            notes.append(f"{method}: its aggregate over the {kind} tasks uses seeds {group['methods'][method]['seeds']} "
                         f"(finished on every task); left out: {where}")  # fmt: skip
        for method, why in group["excluded"].items():
            notes.append(f"{method}: left out of the {kind} aggregate, {why}")
        single = [m for m, e in group["methods"].items() if len(e["seeds"]) == 1]
        if single:
            notes.append(f"{', '.join(single)}: one seed on every {kind} task, so no interval (a stratified bootstrap "
                         "of one run per task has no spread); it needs two seeds")  # fmt: skip
    return _json({
        "bootstrap": {
            "reps": reps, "seed": seed, "confidence": CONFIDENCE,
            "method": "stratified bootstrap (runs resampled within each task; rliable's scheme), percentile intervals",
        },
        "metric": {e: metric_of[e] for e in envs}, "methods": methods, "aggregate": groups,
        "per_task": {e: _per_task(scores, e, metric_of[e], methods, baseline) for e in envs}, "notes": notes,
        "task_level": _task_level(scores, envs, metric_of, methods, reps, seed, challenger, baseline),
    })  # fmt: skip


def _task_level(scores: Scores, envs: list[str], metric_of: Mapping[str, str], methods: list[str], reps: int,
                seed: int, challenger: str, baseline: str) -> list[dict[str, Any]]:  # fmt: skip
    """``task_stats.compute_task_level`` of challenger against baseline, per metric (the tasks of one metric form
    one population); none when either method is not in the grid."""
    if challenger not in methods or baseline not in methods or challenger == baseline:
        return []
    out = []
    for key in dict.fromkeys(metric_of[e] for e in envs):
        result = task_stats.compute_task_level(scores, [e for e in envs if metric_of[e] == key], challenger, baseline,
                                               reps, seed)  # fmt: skip
        out.append({"metric": key, **result})
    return out


# ------------------------------------------------------------------------------------------------------ tables
def per_task_cell(mean: float | None, std: float | None, n: int, digits: int) -> str:
    """'mean ± sample std (n=N)'; without the std for one seed; '-' for none."""
    if not n:
        return "-"
    spread = "" if std is None or not math.isfinite(std) else f" ± {std:.{digits}f}"
    return f"{mean:.{digits}f}{spread} (n={n})"


def _num(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _ci(ci: list[float | None] | None, digits: int) -> str:
    if not ci or ci[0] is None or ci[1] is None:
        return "-"
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _digits(metric: str) -> int:
    return 2 if metric == "success_rate" else 1


def to_markdown(stats: Mapping[str, Any], labels: Mapping[str, str] | None = None) -> str:
    """stats.md: the aggregate, probability-of-improvement, per-task and paired-difference tables, and the notes."""
    labels = labels or {}
    name = lambda m: labels.get(m, m)  # noqa: E731
    b = stats["bootstrap"]
    conf = f"{b['confidence']:.0%}"
    lines = [
        "# Benchmark statistics",
        "",
        f"{conf} confidence intervals by rliable's stratified bootstrap (runs resampled within each task; "
        f"{b['reps']} repetitions, seed {b['seed']}; percentile intervals). IQM: the mean of the middle 50 % of all "
        "runs (tasks x seeds). Each method's aggregate uses the seeds it finished on every task of the table (the "
        "stratified bootstrap needs as many runs on each task); seeds left out are listed under Notes.",
        "",
    ]
    for g in stats["aggregate"]:
        metric, digits = g["metric"], _digits(g["metric"])
        mname = METRIC_NAMES.get(metric, metric)
        lines += [f"## Aggregate {mname} over {', '.join(g['envs'])}", "",
                  f"| Method | runs | seeds | IQM | IQM {conf} CI | Mean | Mean {conf} CI |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for m, e in g["methods"].items():
            lines.append(
                f"| {name(m)} | {e['n_runs']} | {', '.join(map(str, e['seeds']))} | {_num(e['iqm']['value'], digits)} | "
                f"{_ci(e['iqm']['ci'], digits)} | {_num(e['mean']['value'], digits)} | {_ci(e['mean']['ci'], digits)} |"
            )
        for m in g["excluded"]:
            lines.append(f"| {name(m)} | 0 | - | - | - | - | - |")
        poi = g["probability_of_improvement"]
        if poi["over"]:
            ch = name(poi["of"])
            lines += ["", f"Probability of improvement of {ch} ({mname}): P({ch} > X) + P({ch} = X) / 2 for a run "
                      "of each on the same task, averaged over the tasks; 0.5 is a tie.", "",
                      f"| X | P({ch} > X) | {conf} CI | seeds |", "|---|---|---|---|"]  # fmt: skip
            for m, e in poi["over"].items():
                seeds = ", ".join(map(str, e["seeds"])) or "-"
                lines.append(f"| {name(m)} | {_num(e['value'], 2)} | {_ci(e['ci'], 2)} | {seeds} |")
        lines.append("")
    envs = list(stats["per_task"])
    if envs:
        methods = stats["methods"]
        head = [f"{e} ({METRIC_NAMES.get(stats['per_task'][e]['metric'], 'return')})" for e in envs]
        lines += ["## Per task: mean ± sample std (ddof=1) over seeds", "", "| Method | " + " | ".join(head) + " |",
                  "|" + "---|" * (len(envs) + 1)]  # fmt: skip
        for m in methods:
            cells = []
            for e in envs:
                t = stats["per_task"][e]["methods"][m]
                d = _digits(stats["per_task"][e]["metric"])
                cells.append(per_task_cell(t["mean"], t["std"], t["n"], d))
            lines.append(f"| {name(m)} | " + " | ".join(cells) + " |")
        baseline = stats["per_task"][envs[0]]["vs"]
        paired = [m for m in methods if any(m in stats["per_task"][e]["paired"] for e in envs)]
        if paired:
            lines += ["", f"## Per task: paired difference to {name(baseline)}", "",
                      f"Method minus {name(baseline)} over the seeds both finished (same seed, same dataset and "
                      f"labels): mean [{conf} t-interval] (n seeds); an interval needs two seeds. Where every seed "
                      "gives the same difference (often both methods succeed in every episode) the t-interval has "
                      "no width; it is shown as 'same on every seed', which is no evidence of a difference.", "",
                      "| Method | " + " | ".join(envs) + " |", "|" + "---|" * (len(envs) + 1)]  # fmt: skip
            for m in paired:
                cells = []
                for e in envs:
                    p = stats["per_task"][e]["paired"].get(m)
                    d = _digits(stats["per_task"][e]["metric"])
                    if not p or not p["n"]:
                        cells.append("-")
                        continue
                    ci = "same on every seed" if p.get("equal") else _ci(p["ci"], d)
                    cells.append(f"{p['mean']:+.{d}f} {ci} (n={p['n']})")
                lines.append(f"| {name(m)} | " + " | ".join(cells) + " |")
        lines.append("")
    if stats.get("task_level"):
        lines += ["## Tasks as the unit", "",
                  "The intervals above resample seeds within each task and keep the tasks fixed (rliable's stratified "
                  "bootstrap): they cover other training seeds on these tasks. Below, the tasks are the random unit: "
                  "a hierarchical bootstrap (tasks, then seeds within each drawn task) and a Wilcoxon signed-rank "
                  "test over the per-task means (sb3_pref/zoo/task_stats.py).", ""]  # fmt: skip
        for t in stats["task_level"]:
            body = task_stats.to_markdown({**t, "challenger": name(t["challenger"]), "baseline": name(t["baseline"])})
            mname = METRIC_NAMES.get(t["metric"], t["metric"])
            lines += [body.replace("### Tasks as the unit:", f"### {mname.capitalize()}:", 1)]
    lines += ["## Notes", ""]
    lines += [f"- {n}" for n in stats["notes"]] or ["- Every method finished every seed on every task: no run was left out."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------- figures
def _figure(n_rows: int, n_cols: int, width: float, height: float) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(n_rows, n_cols, figsize=(width * n_cols, height * n_rows), squeeze=False)


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _interval_bar(ax: Any, y: float, estimate: Mapping[str, Any], color: Any) -> None:
    """The 95 % interval as a bar (none where it is undefined) and the point estimate as a black tick."""
    lo, hi = estimate["ci"]
    if lo is not None and hi is not None:
        ax.barh(y, hi - lo, left=lo, height=0.6, color=color, alpha=0.75)
    ax.plot([estimate["value"]] * 2, [y - 0.3, y + 0.3], color="black", lw=1.5)


def plot_aggregate(stats: Mapping[str, Any], path: Path, labels: Mapping[str, str], colors: Mapping[str, Any]) -> None:
    """aggregate.png: IQM and mean per method, the point estimate and its 95 % interval (one row per metric)."""
    groups = [g for g in stats["aggregate"] if g["methods"]]
    n = max((len(g["methods"]) for g in groups), default=1)
    fig, axes = _figure(max(1, len(groups)), 2, 3.6, 0.5 + 0.38 * n)
    for row, g in zip(axes, groups, strict=False):
        methods = list(g["methods"])[::-1]  # the first method on top
        for ax, key, title in ((row[0], "iqm", "IQM"), (row[1], "mean", "Mean")):
            for y, m in enumerate(methods):
                e = g["methods"][m][key]
                _interval_bar(ax, y, e, colors.get(m))
            ax.set_yticks(range(len(methods)), [labels.get(m, m) for m in methods] if key == "iqm" else [""] * len(methods))
            ax.set_xlabel(f"{title} ({METRIC_NAMES.get(g['metric'], g['metric'])})")
            ax.grid(axis="x", alpha=0.3)
            ax.tick_params(labelsize=8)
    if not groups:
        axes[0][0].text(0.5, 0.5, "no method finished a seed on every task", ha="center", va="center")
    _save(fig, path)


def plot_improvement(stats: Mapping[str, Any], path: Path, labels: Mapping[str, str], colors: Mapping[str, Any]) -> bool:
    """improvement.png: P(CUDA > X) and its 95 % interval for each other method X; False (nothing written) when
    there is no pair to compare."""
    groups = [
        g for g in stats["aggregate"]
        if any(e["value"] is not None for e in g["probability_of_improvement"]["over"].values())
    ]  # fmt: skip
    if not groups:
        return False
    n = max(len(g["probability_of_improvement"]["over"]) for g in groups)
    fig, axes = _figure(len(groups), 1, 6.0, 0.8 + 0.38 * n)
    for ax, g in zip(axes[:, 0], groups, strict=True):
        poi = g["probability_of_improvement"]
        others = [m for m, e in poi["over"].items() if e["value"] is not None][::-1]
        ch = labels.get(poi["of"], poi["of"])
        for y, m in enumerate(others):
            _interval_bar(ax, y, poi["over"][m], colors.get(m))
        ax.axvline(0.5, color="grey", ls="--", lw=1)
        ax.set_xlim(0, 1)
        ax.set_yticks(range(len(others)), [f"P({ch} > {labels.get(m, m)})" for m in others])
        ax.set_xlabel(f"probability of improvement ({METRIC_NAMES.get(g['metric'], g['metric'])})")
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(labelsize=8)
    _save(fig, path)
    return True


def plot_profiles(stats: Mapping[str, Any], path: Path, labels: Mapping[str, str], colors: Mapping[str, Any]) -> None:
    """profiles.png: the fraction of runs with score > tau per method, with its 95 % pointwise band."""
    groups = [g for g in stats["aggregate"] if g["profiles"]]
    fig, axes = _figure(1, max(1, len(groups)), 4.6, 3.4)
    for ax, g in zip(axes[0], groups, strict=False):
        tau = np.array(g["profiles"]["tau"], dtype=np.float64)
        for m in g["methods"]:
            p = g["profiles"][m]
            ax.plot(tau, p["fraction"], color=colors.get(m), label=labels.get(m, m), lw=1.5)
            if None not in p["ci_low"]:  # no band for a method with one seed
                ax.fill_between(tau, p["ci_low"], p["ci_high"], color=colors.get(m), alpha=0.15, lw=0)
        mname = METRIC_NAMES.get(g["metric"], g["metric"])
        ax.set_xlabel(f"{mname} τ")
        ax.set_ylabel(f"fraction of runs with {mname} > τ")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.legend(fontsize=7)
    if not groups:
        axes[0][0].text(0.5, 0.5, "no method finished a seed on every task", ha="center", va="center")
    _save(fig, path)


def write(
    out: Path,
    rows: list[Mapping[str, Any]],
    envs: list[str],
    methods: list[str],
    metric_of: Mapping[str, str],
    reps: int = DEFAULT_REPS,
    labels: Mapping[str, str] | None = None,
    colors: Mapping[str, Any] | None = None,
    challenger: str = CHALLENGER,
    baseline: str = BASELINE,
) -> dict[str, Path]:
    """stats.json, stats.md, aggregate.png, improvement.png (when ``challenger`` and another method have runs) and
    profiles.png under ``out``; returns the paths written."""
    labels, colors = labels or {}, colors or {}
    stats = compute(rows, envs, methods, metric_of, reps, challenger=challenger, baseline=baseline)
    paths = {name: out / name for name in FILES}
    with atomic_path(paths["stats.json"]) as tmp:
        tmp.write_text(json.dumps(stats, indent=1, allow_nan=False) + "\n")
    with atomic_path(paths["stats.md"]) as tmp:
        tmp.write_text(to_markdown(stats, labels))
    plot_aggregate(stats, paths["aggregate.png"], labels, colors)
    if not plot_improvement(stats, paths["improvement.png"], labels, colors):
        del paths["improvement.png"]
    plot_profiles(stats, paths["profiles.png"], labels, colors)
    return paths
