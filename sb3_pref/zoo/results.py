"""The benchmark's results: one row per finished run (``results.csv``), read back from a results.csv, and the
table of mean +/- std per method and task (``table.csv``, ``table.md``)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pref.envs.make import env_suite
from sb3_pref.zoo import stats


LABELS = {
    "gt": "Ground Truth", "mr-linear": "MR-linear", "mr-exp": "MR-exp", "mr-exp+cuda": "MR-exp + CUDA", "pt": "PT",
    "pt+cuda": "PT + CUDA", "ipl": "IPL", "ipl+cuda": "IPL + CUDA", "oprl": "OPRL", "oprl+cuda": "OPRL + CUDA",
    "dppo": "DPPO", "dppo+cuda": "DPPO + CUDA", "random": "Random", "confidence": "Confidence (SURF offline)",
    "uncertainty": "Uncertainty", "bucket_confidence": "Bucket + confidence", "seqrank": "SeqRank", "lire": "LiRE",
    "cuda": "CUDA",
}  # fmt: skip


class BenchmarkError(ValueError):
    """Bad benchmark input."""


# ---------------------------------------------------------------------------------------------- aggregation
RESULT_COLUMNS = [
    "env", "method", "seed", "success_rate", "mean_return", "std_return", "agreement", "kl", "n_timesteps", "run",
    "reward_pearson",
]  # fmt: skip

def collect_results(jobs: list[Any]) -> list[dict[str, Any]]:
    """One row per finished run of ``jobs`` (``sb3_pref.zoo.benchmark.Job``): summary.json figures plus its
    learning curve."""
    rows = []
    for job in jobs:
        run = job.finished_run()
        if run is not None:
            rows.append(run_row(job.env, job.method, job.seed, run))
    return rows

def run_row(env: str, method: str, seed: int, run: Path, name: str | None = None) -> dict[str, Any]:
    """The results row of the run in folder ``run`` (its summary.json, and its curve from evaluations.npz if there);
    ``name``: the "run" column (default: the folder)."""
    try:
        summary = json.loads((run / "summary.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        why = f"{exc.msg}: line {exc.lineno}, column {exc.colno}" if isinstance(exc, json.JSONDecodeError) else exc
        raise BenchmarkError(f"{run / 'summary.json'}: not valid JSON ({why}); delete the run folder to rerun it") from exc
    if not isinstance(summary, dict):
        raise BenchmarkError(f"{run / 'summary.json'}: not a JSON object; delete the run folder to rerun it")
    row = {"env": env, "method": method, "seed": seed, "run": str(run) if name is None else name}
    for key in ("success_rate", "mean_return", "std_return", "agreement", "kl", "n_timesteps", "reward_pearson"):
        row[key] = summary.get(key)
    row.update(_curve(run / "evaluations.npz"))
    return row

def _curve(evals: Path) -> dict[str, list[Any]]:
    """``curve_steps``, ``curve_return`` (and ``curve_success``) of an EvalCallback's evaluations.npz, if it exists."""
    out: dict[str, list[Any]] = {}
    if evals.exists():
        with np.load(evals) as npz:
            out["curve_steps"] = npz["timesteps"].tolist()
            out["curve_return"] = npz["results"].mean(axis=1).tolist()
            if "successes" in npz.files and npz["successes"].size:
                out["curve_success"] = npz["successes"].mean(axis=1).tolist()
    return out

def read_results(path: Path, envs: list[str] | None = None, methods: list[str] | None = None,
                 seeds: list[int] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The rows of a results.csv (``--results``) on ``envs`` x ``methods`` x ``seeds`` (None: all), in file order;
    empty cells are None. A row whose "run" folder (relative to the CSV's folder) holds an
    evaluations.npz gets its learning curve."""
    if not path.is_file():
        raise BenchmarkError(f"--results {path}: no such file")
    frame = pd.read_csv(path)
    missing = [c for c in ("env", "method", "seed") if c not in frame.columns]
    if missing:
        raise BenchmarkError(
            f"--results {path}: no column {', '.join(missing)} (zoo/benchmark.py writes {', '.join(RESULT_COLUMNS)})"
        )
    rows = []
    for record in frame.to_dict("records"):
        row = {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in record.items()}
        row["seed"] = int(row["seed"])
        wanted = [(envs, row["env"]), (methods, row["method"]), (seeds, row["seed"])]
        if any(among and value not in among for among, value in wanted):
            continue
        if isinstance(row.get("run"), str) and row["run"]:
            row.update(_curve(path.parent / row["run"] / "evaluations.npz"))
        rows.append(row)
    return rows

def _metric(rows: list[dict[str, Any]], env: str, choice: str) -> str:
    if choice != "auto":
        return choice
    env_rows = [r for r in rows if r["env"] == env]
    if not env_rows:  # no runs yet: the suite's metric (a MetaWorld task has success)
        try:
            return "success_rate" if env_suite(env) == "metaworld" else "mean_return"
        except ValueError:
            return "mean_return"
    values = [r["success_rate"] for r in env_rows if r["success_rate"] is not None]
    return "success_rate" if values and not all(np.isnan(v) for v in values) else "mean_return"

def _stats(values: list[float | None]) -> tuple[float, float, int]:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    std = stats.sample_std(v)  # ddof=1; none for one seed
    return float(v.mean()), float("nan") if std is None else std, int(v.size)

def aggregate(rows: list[dict[str, Any]], envs: list[str], methods: list[str], metric: str = "auto") -> list[dict[str, Any]]:
    """Per method: mean and std over seeds per task, the average over tasks, and agreement / KL means."""
    table = []
    for method in methods:
        mrows = [r for r in rows if r["method"] == method]
        entry: dict[str, Any] = {"method": method}
        means = []
        for env in envs:
            key = _metric(rows, env, metric)
            mean, std, n = _stats([r[key] for r in mrows if r["env"] == env])
            entry[f"{env}_mean"], entry[f"{env}_std"], entry[f"{env}_n"], entry[f"{env}_metric"] = mean, std, n, key
            means.append(mean)
        finite = [m for m in means if np.isfinite(m)]
        entry["avg"] = float(np.mean(finite)) if len(finite) == len(envs) and finite else float("nan")
        entry["agreement"] = _stats([r["agreement"] for r in mrows])[0]
        entry["kl"] = _stats([r["kl"] for r in mrows])[0]
        table.append(entry)
    return table

def _fmt(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"

def to_markdown(table: list[dict[str, Any]], envs: list[str]) -> str:
    metrics = {env: (table[0][f"{env}_metric"] if table else "success_rate") for env in envs}
    head = [
        "Method (mean ± sample std over seeds)",
        *[f"{env} ({'success' if metrics[env] == 'success_rate' else 'return'})" for env in envs],
        "avg",
        "agreement",
        "KL",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in table:
        digits = {env: 2 if metrics[env] == "success_rate" else 1 for env in envs}
        cells = [LABELS.get(e["method"], e["method"])]
        for env in envs:
            n = e[f"{env}_n"]
            cells.append(stats.per_task_cell(e[f"{env}_mean"], e[f"{env}_std"], n, digits[env]))
        cells += [_fmt(e["avg"]), _fmt(e["agreement"]), _fmt(e["kl"], 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
