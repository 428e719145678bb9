"""Resume points of a zoo run: a killed ``zoo/train.py`` run continues from its last one (docs/zoo.md#resuming).

A resume point is ``resume_<step>.zip`` (the model with its optimizer and random streams, ``OfflineAlgorithm.save``)
plus ``resume.json``, which names it and holds what the zip does not: the step, the command line and directory the
run started from, the training losses accumulated since the last log line and the best evaluation so far. Both are
written by rename, the json last, so a kill at any moment leaves the previous point or the new one whole. A run
writes one after every in-training evaluation (``--resume-freq``) and removes them when it finishes.

Resuming rebuilds the pipeline's stages from the stage cache (or recomputes them: they are deterministic), loads
the model, cuts ``evaluations.npz`` and ``progress.csv`` back to the point and runs the remaining gradient steps,
so the run ends with the weights and evaluations of a run that was never interrupted.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.utils import DataError, atomic_path

RESUME_JSON = "resume.json"
EVALUATIONS = "evaluations.npz"
PROGRESS = "progress.csv"
STEP_COLUMN = "time/total_timesteps"


@dataclass(frozen=True)
class ResumePoint:
    """What ``resume.json`` records (``model`` is the zip it names, in the run folder)."""

    run_dir: Path
    step: int
    model: Path
    argv: list[str]
    cwd: str
    loss_sums: list[float] | None
    loss_count: int
    best_mean_reward: float


def read_resume_point(run_dir: str | os.PathLike) -> ResumePoint | None:
    """The run's resume point; None if it has none. A damaged ``resume.json`` raises ``DataError`` naming the field."""
    run_dir = Path(run_dir)
    path = run_dir / RESUME_JSON
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the resume point ({exc})", path) from exc
    if not isinstance(data, dict):
        raise DataError(f"must hold a JSON object, got {type(data).__name__}", path)

    def field(name: str, ok: Any, what: str) -> Any:
        value = data.get(name)
        if not ok(value):
            raise DataError(f"must be {what}, got {value!r}", path, name)
        return value

    step = field("step", lambda v: isinstance(v, int) and not isinstance(v, bool) and v > 0, "a positive integer")
    model = field("model", lambda v: isinstance(v, str) and v and Path(v).name == v, "a file name in the run folder")
    argv = field("argv", lambda v: isinstance(v, list) and all(isinstance(a, str) for a in v), "a list of strings")
    cwd = field("cwd", lambda v: isinstance(v, str) and v, "a directory")
    sums = field("loss_sums", lambda v: v is None or (isinstance(v, list) and all(_is_number(x) for x in v)),
                 "null or a list of numbers")  # fmt: skip
    count = field("loss_count", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "an integer >= 0")
    best = field("best_mean_reward", lambda v: v is None or _is_number(v), "null or a number")
    if not (run_dir / model).is_file():
        raise DataError(f"names {model}, which is not in {run_dir}", path, "model")
    return ResumePoint(run_dir, step, run_dir / model, list(argv), cwd, sums, count, -math.inf if best is None else best)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def write_resume_point(run_dir: Path, model: Any, argv: list[str], cwd: str, best_mean_reward: float) -> Path:
    """Save ``model`` as ``resume_<step>.zip`` and point ``resume.json`` at it; older points are then removed."""
    step = int(model.num_timesteps)
    name = f"resume_{step}.zip"
    with atomic_path(run_dir / name) as tmp:
        model.save(tmp)
    sums = getattr(model, "_loss_sums", None)
    data = {
        "step": step,
        "model": name,
        "argv": list(argv),
        "cwd": cwd,
        "loss_sums": None if sums is None else [float(x) for x in sums.tolist()],
        "loss_count": int(getattr(model, "_loss_count", 0)),
        "best_mean_reward": float(best_mean_reward) if math.isfinite(best_mean_reward) else None,
    }
    with atomic_path(run_dir / RESUME_JSON) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    for old in run_dir.glob("resume_*.zip"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return run_dir / name


def remove_resume_points(run_dir: Path) -> None:
    """What a finished run no longer needs: its resume points."""
    (run_dir / RESUME_JSON).unlink(missing_ok=True)
    for old in run_dir.glob("resume_*.zip"):
        old.unlink(missing_ok=True)


def make_resume_callback(run_dir: Path, freq: int, argv: list[str], cwd: str, eval_callback: Any = None) -> Any:
    """An SB3 callback writing a resume point every ``freq`` gradient steps. Put it after ``eval_callback`` (whose
    best mean return it records) in the callback list, so a point taken at an evaluation step includes it."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ResumeCallback(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls % freq == 0:
                best = -math.inf if eval_callback is None else float(eval_callback.best_mean_reward)
                write_resume_point(run_dir, self.model, argv, cwd, best)
            return True

    return ResumeCallback()


def restore_evaluations(run_dir: Path, step: int) -> dict[str, list[Any]]:
    """The evaluations of ``evaluations.npz`` up to ``step`` as ``BatchedEvalCallback``'s lists; the file is cut
    back to them (evaluations after the point are run again)."""
    path = run_dir / EVALUATIONS
    keys = {"timesteps": "evaluations_timesteps", "results": "evaluations_results", "ep_lengths": "evaluations_length",
            "successes": "evaluations_successes"}  # fmt: skip
    if not path.is_file():
        return {attr: [] for attr in keys.values()}
    try:
        with np.load(path) as npz:
            data = {k: npz[k] for k in keys if k in npz}
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the evaluations ({exc})", path) from exc
    keep = np.asarray(data.get("timesteps", []), dtype=np.int64) <= step
    out = {attr: [row.tolist() for row in data[k][keep]] if k in data else [] for k, attr in keys.items()}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: data[k][keep] for k in data})
    return out


def cut_progress(run_dir: Path, step: int) -> bool:
    """Keep the rows of ``progress.csv`` logged at or before ``step`` (byte for byte); rows after it are logged
    again by the resumed run. True if a training row (``train/n_updates``) was logged at ``step`` itself."""
    path = run_dir / PROGRESS
    if not path.is_file():
        return False
    lines = path.read_text().splitlines(keepends=True)
    if not lines:
        return False
    header = next(csv.reader([lines[0]]))
    if STEP_COLUMN not in header:
        raise DataError(f"has no column {STEP_COLUMN!r}; cannot cut it back to step {step}", path)
    col = header.index(STEP_COLUMN)
    updates = header.index("train/n_updates") if "train/n_updates" in header else None
    kept, train_row_at_step = [lines[0]], False
    for line in lines[1:]:
        row = next(csv.reader(io.StringIO(line)), [])
        try:
            row_step = int(float(row[col]))
        except (IndexError, ValueError):
            continue
        if row_step <= step:
            kept.append(line)
            if row_step == step and updates is not None and updates < len(row) and row[updates] != "":
                train_row_at_step = True
    with atomic_path(path) as tmp:
        tmp.write_text("".join(kept))
    return train_row_at_step


def open_progress(path: Path) -> Any:
    """SB3's ``CSVOutputFormat`` continuing an existing ``progress.csv`` (its header and rows kept), where SB3's
    own truncates the file."""
    from stable_baselines3.common.logger import CSVOutputFormat

    writer = CSVOutputFormat.__new__(CSVOutputFormat)
    existing = path.read_text() if path.is_file() else ""
    # r+ at the end, not a+: SB3 rewrites the header in place when a new key appears, which append mode forbids
    writer.file = open(path, "r+" if existing else "w+")  # closed by the logger
    writer.file.seek(0, os.SEEK_END)
    writer.keys = next(csv.reader([existing.splitlines()[0]])) if existing.strip() else []
    writer.separator, writer.quotechar = ",", '"'
    return writer
