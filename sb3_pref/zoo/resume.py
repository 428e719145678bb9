"""Resume points of a zoo run: a killed run continues from its last one (docs/zoo.md#resuming-a-killed-run).

A resume point is ``resume_<step>.pt`` (tensors only: the weights and optimizer states of ``get_parameters()``
and the random streams' states) plus ``resume.json`` (plain JSON: the step, the model's plain attributes such as
its training counters, the command line and directory the run started from, the losses summed since the last log
line, the best evaluation so far, the dataset's fingerprint and the sha256 of ``resume_<step>.pt`` and
``config.yml``). Both are written by rename,
the json last, so a kill at any moment leaves the previous point or the new one whole. A run writes one after
every in-training evaluation (``--resume-freq``) and removes them when it finishes.

Resuming never unpickles and never runs code from the run folder: the tensors load with
``torch.load(weights_only=True)`` into a model built from the run's configuration, every field of ``resume.json``
is checked, the files it hashes must match, and flags that grant trust (``--trust-pickle``, ``--allow-mismatch``,
``--import``) are never taken from the stored command line: the user types them again. It then cuts
``evaluations.npz`` and ``progress.csv`` back to the point and runs the remaining gradient steps, so the run ends
with the weights and evaluations of a run that was never interrupted.
"""

from __future__ import annotations

import argparse
import copy
import csv
import io
import json
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.utils import DataError, atomic_path, file_sha256

RESUME_JSON = "resume.json"
EVALUATIONS = "evaluations.npz"
PROGRESS = "progress.csv"
CONFIG = "config.yml"
STEP_COLUMN = "time/total_timesteps"
FORMAT = 2  # 1: resume_<step>.zip, an SB3 zip (pickles); no longer read

#: model attributes every resume point records, checked by type and range (SB3's training counters and the
#: observation statistics' flag); the point records every other plain-JSON attribute too (e.g. DPPO's fitted
#: predictor's ``window_length_``), checked against the freshly built model's
COUNTERS = {"num_timesteps": int, "_n_updates": int, "_episode_num": int, "_current_progress_remaining": float,
            "_obs_stats_fitted": bool}  # fmt: skip
#: attributes that describe this process, not the training, or are in the tensors: never recorded or restored
_NOT_STATE = {"verbose", "start_time", "tensorboard_log", "_total_timesteps", "_num_timesteps_at_start", "_resume_rng"}
#: flags that grant trust or run code: a resume takes them from the user's command line, never from resume.json
TRUST_FLAGS = {"trust_pickle": "--trust-pickle", "allow_mismatch": "--allow-mismatch"}
_MAX_INT = 2**62


@dataclass(frozen=True)
class ResumePoint:
    """What ``resume.json`` records, with the tensors of ``resume_<step>.pt`` (``state``) loaded and checked."""

    run_dir: Path
    step: int
    n_timesteps: int
    state_file: Path
    state: dict[str, Any]
    attributes: dict[str, Any]
    argv: list[str]
    cwd: str
    loss_sums: list[float] | None
    loss_count: int
    best_mean_reward: float
    dataset_fingerprint: str | None


def _is_int(value: Any, low: int = 0, high: int = _MAX_INT) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and low <= value <= high


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _plain(value: Any, depth: int = 0) -> bool:
    """JSON data that reads back as it was written: None, bool, int, finite float, str, lists and str-keyed dicts."""
    if value is None or isinstance(value, (bool, int, str)):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    if depth > 8:
        return False
    if isinstance(value, list):
        return all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 200 else text[:200] + "..."


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def read_resume_point(run_dir: str | os.PathLike) -> ResumePoint | None:
    """The run's resume point; None if it has none. A damaged or changed point raises ``DataError`` (one line,
    naming the file and field) before anything is written; nothing in it is unpickled."""
    run_dir = Path(run_dir)
    path = run_dir / RESUME_JSON
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the resume point ({_first_line(exc)})", path) from exc
    if not isinstance(data, dict):
        raise DataError(f"must hold a JSON object, got {type(data).__name__}", path)
    if data.get("format") != FORMAT:
        if "model" in data and "format" not in data:
            raise DataError(
                "an older resume point (an SB3 zip, which resuming no longer unpickles); start the run again", path
            )
        raise DataError(f"must be {FORMAT}, got {data.get('format')!r}", path, "format")

    def field(name: str, ok: Any, what: str) -> Any:
        value = data.get(name)
        if not ok(value):
            raise DataError(f"must be {what}, got {_short(value)}", path, name)
        return value

    n_timesteps = field("n_timesteps", lambda v: _is_int(v, 1), "a positive integer")
    step = field("step", lambda v: _is_int(v, 1, n_timesteps), f"an integer in [1, n_timesteps={n_timesteps}]")
    state_name = f"resume_{step}.pt"
    field("state", lambda v: v == state_name, f"{state_name!r} (the file of step {step})")
    argv = field("argv", lambda v: isinstance(v, list) and all(isinstance(a, str) for a in v), "a list of strings")
    cwd = field("cwd", lambda v: isinstance(v, str) and os.path.isabs(v), "an absolute directory")
    sums = field("loss_sums", lambda v: v is None or (isinstance(v, list) and len(v) <= 64 and all(_is_number(x) for x in v)),
                 "null or a list of at most 64 numbers")  # fmt: skip
    count = field("loss_count", lambda v: _is_int(v, 0, step), f"an integer in [0, step={step}]")
    best = field("best_mean_reward", lambda v: v is None or _is_number(v), "null or a number")
    fp = field("dataset_fingerprint", lambda v: v is None or (isinstance(v, str) and re.fullmatch(r"[0-9a-f]{8,128}", v)),
               "null or a hex fingerprint")  # fmt: skip
    attributes = field("attributes", lambda v: isinstance(v, dict) and set(COUNTERS) <= set(v) and len(v) <= 256
                       and all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,99}", k) and k not in _NOT_STATE for k in v),
                       f"an object of at most 256 attribute names with at least {sorted(COUNTERS)}")  # fmt: skip
    for name, kind in COUNTERS.items():
        value = attributes[name]
        if kind is bool:
            ok = isinstance(value, bool)
        elif kind is float:
            ok = _is_number(value) and 0.0 <= value <= 1.0
        else:
            ok = _is_int(value, 0, step) and (name != "num_timesteps" or value == step)
        if not ok:
            what = {bool: "true or false", float: "a number in [0, 1]"}.get(kind, f"an integer in [0, step={step}]")
            if name == "num_timesteps":
                what = f"the step ({step})"
            raise DataError(f"must be {what}, got {_short(value)}", path, f"attributes.{name}")
    hashes = field("sha256", lambda v: isinstance(v, dict) and set(v) == {state_name, CONFIG}
                   and all(isinstance(h, str) and re.fullmatch(r"[0-9a-f]{64}", h) for h in v.values()),
                   f"an object with the sha256 of {state_name} and {CONFIG}")  # fmt: skip
    for name, digest in hashes.items():
        if not (run_dir / name).is_file():
            raise DataError(f"names {name}, which is not in {run_dir}", path, "sha256")
        if file_sha256(run_dir / name) != digest:
            raise DataError(f"{name} does not match its recorded sha256: the run folder was changed after the "
                            "point was written; start the run again", path, "sha256")  # fmt: skip
    state = _load_state(run_dir / state_name)
    return ResumePoint(
        run_dir, step, n_timesteps, run_dir / state_name, state, dict(attributes), list(argv), cwd, sums, count,
        -math.inf if best is None else float(best), fp,
    )  # fmt: skip


def _load_state(path: Path) -> dict[str, Any]:
    """``resume_<step>.pt``: tensors and builtin containers only (``weights_only=True``: nothing else unpickles)."""
    import torch

    try:
        with warnings.catch_warnings():  # torch warns about a foreign pickle protocol before it refuses the file
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DataError(f"cannot read the resume point's tensors ({_first_line(exc)})", path) from exc
    if not (isinstance(state, dict) and set(state) == {"parameters", "rng"} and isinstance(state["parameters"], dict)
            and all(isinstance(k, str) and isinstance(v, dict) for k, v in state["parameters"].items())
            and isinstance(state["rng"], dict)):  # fmt: skip
        raise DataError("must hold {'parameters': {name: state_dict}, 'rng': {...}}", path)
    return state


def check_point(point: ResumePoint, n_timesteps: int, dataset_fingerprint: str | None = None) -> None:
    """The point fits the run its command line and ``config.yml`` describe (the same length, the same data)."""
    path = point.run_dir / RESUME_JSON
    if point.n_timesteps != n_timesteps:
        raise DataError(f"must be the run's n_timesteps ({n_timesteps}), got {point.n_timesteps}", path, "n_timesteps")
    fp = point.dataset_fingerprint
    if dataset_fingerprint is not None and fp is not None and fp != dataset_fingerprint:
        raise DataError(f"the run trained on dataset {fp}; its command line now names dataset {dataset_fingerprint}",
                        path, "dataset_fingerprint")  # fmt: skip


def check_trust_flags(stored: argparse.Namespace, typed: argparse.Namespace, run_dir: Path) -> None:
    """Trust and import flags come from the user's command line only: each one the run was started with must be
    typed again, and none it was started without may be added. ``stored`` then holds the typed ones."""
    for name, flag in TRUST_FLAGS.items():
        had, has = bool(getattr(stored, name, False)), bool(getattr(typed, name, False))
        if had and not has:
            raise DataError(f"the run was started with {flag}; --resume never takes it from {RESUME_JSON}: "
                            f"type it again (--resume {run_dir} {flag})")  # fmt: skip
        if has and not had:
            raise DataError(f"the run was started without {flag}; resume it without {flag}")
        setattr(stored, name, has)
    had_imports, typed_imports = list(getattr(stored, "imports", None) or []), list(getattr(typed, "imports", None) or [])
    for module in had_imports:
        if module not in typed_imports:
            raise DataError(f"the run was started with --import {module}; --resume never takes it from {RESUME_JSON}: "
                            f"type it again (--resume {run_dir} --import {module})")  # fmt: skip
    for module in typed_imports:
        if module not in had_imports:
            raise DataError(f"the run was started without --import {module}; resume it without it")
    stored.imports = typed_imports


def trust_arguments(argv: list[str]) -> list[str]:
    """The trust and import flags of a command line the user gave (e.g. a benchmark job's), to type them again
    after ``--resume RUN_DIR``."""
    out: list[str] = []
    for i, arg in enumerate(argv):
        if arg in TRUST_FLAGS.values():
            out.append(arg)
        elif arg == "--import" and i + 1 < len(argv):
            out += [arg, argv[i + 1]]
        elif arg.startswith("--import="):
            out.append(arg)
    return out


def check_run_files(run_dir: Path) -> None:
    """``progress.csv`` and ``evaluations.npz`` can be cut back to a point (checked before anything is written)."""
    _read_progress(run_dir / PROGRESS)
    _read_evaluations(run_dir / EVALUATIONS)


def save_state(model: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """The tensors (``get_parameters()`` and the random streams) and the plain-JSON attributes of ``model`` (those
    ``save`` would write, less the excluded ones and those of this process)."""
    rng = model._rng_state() if hasattr(model, "_rng_state") else {}
    tensors = {"parameters": model.get_parameters(), "rng": rng}
    excluded = set(model._excluded_save_params()) | _NOT_STATE
    attributes = {name: value for name, value in vars(model).items() if name not in excluded and _plain(value)}
    attributes.update({name: kind(getattr(model, name)) for name, kind in COUNTERS.items()})
    return tensors, attributes


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value)) if _plain(value) or isinstance(value, tuple) else value


def _restore_attributes(model: Any, point: ResumePoint) -> None:
    """Set the point's attributes on ``model``: each one it has must hold a plain value of the same type; one it
    lacks must not name anything of its class (a method, a property)."""
    where = point.run_dir / RESUME_JSON
    fresh = vars(model)
    for name, value in point.attributes.items():
        if name in fresh:
            current = fresh[name]
            try:
                if _as_json(current) == value:
                    continue
            except (TypeError, ValueError):
                pass
            if not _plain(current) or not (current is None or value is None or type(current) is type(value)):
                raise DataError(f"must be like the model's {type(current).__name__} {name}, got {_short(value)}",
                                where, f"attributes.{name}")  # fmt: skip
        elif hasattr(type(model), name):
            raise DataError(f"names {type(model).__name__}.{name}, which is not a model attribute", where,
                            f"attributes.{name}")  # fmt: skip
        setattr(model, name, value)


def restore_state(model: Any, point: ResumePoint) -> None:
    """Put the point's weights, optimizer states, counters and random streams into ``model``, a fresh model built
    as the run built it; tensors that do not fit it are refused."""
    import torch

    where = point.state_file
    params = point.state["parameters"]
    expected = model.get_parameters()
    if set(params) != set(expected):
        raise DataError(f"holds the parameters {sorted(params)}, the model has {sorted(expected)}", where)
    for name, state in expected.items():
        if not isinstance(state, dict) or "state" in state or "param_groups" in state:
            continue  # an optimizer: load_state_dict checks its groups
        for key, tensor in state.items():
            got = params[name].get(key)
            if not isinstance(got, torch.Tensor) or got.shape != tensor.shape or got.dtype != tensor.dtype:
                shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
                raise DataError(f"{name}.{key} is {shape}, the model's is {tuple(tensor.shape)} {tensor.dtype}", where)
    try:
        model.set_parameters(params, exact_match=True, device=model.device)
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise DataError(f"does not fit the model ({_first_line(exc)})", where) from exc
    _restore_attributes(model, point)
    rng = dict(point.state["rng"])
    try:
        if "torch" in rng:
            torch.random.set_rng_state(rng.pop("torch"))
        cuda_state = rng.pop("torch_cuda", None)
        if cuda_state is not None and model.device.type == "cuda":
            torch.cuda.set_rng_state(cuda_state, model.device)
    except (RuntimeError, TypeError) as exc:
        raise DataError(f"holds a random state torch cannot use ({_first_line(exc)})", where, "rng") from exc
    for name, entry in rng.items():  # the batch samplers' generators, taken when they are built
        if not (isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[0], str)
                and isinstance(entry[1], torch.Tensor) and entry[1].dtype == torch.uint8):  # fmt: skip
            raise DataError(f"must be (device type, uint8 tensor), got {type(entry).__name__}", where, f"rng.{name}")
    model._resume_rng = rng or None


def point_state(model: Any) -> dict[str, Any]:
    """What a resume point of ``model`` holds, copied as it is now (the model may train on before it is written):
    its step, tensors, attributes and the losses summed since the last log line."""
    tensors, attributes = save_state(model)
    sums = getattr(model, "_loss_sums", None)
    return {
        "step": int(model.num_timesteps),
        "tensors": copy.deepcopy(tensors),  # one deepcopy: parameters sharing a storage share the copy's
        "attributes": copy.deepcopy(attributes),
        "loss_sums": None if sums is None else [float(x) for x in sums.tolist()],
        "loss_count": int(getattr(model, "_loss_count", 0)),
    }


def write_resume_point(
    run_dir: Path, state: dict[str, Any], argv: list[str], cwd: str, best_mean_reward: float, n_timesteps: int,
    dataset_fingerprint: str | None = None,
) -> Path:  # fmt: skip
    """Save a model's ``point_state`` as ``resume_<step>.pt`` and point ``resume.json`` at it; older points are
    then removed."""
    import torch

    step = state["step"]
    name = f"resume_{step}.pt"
    with atomic_path(run_dir / name) as tmp:
        torch.save(state["tensors"], tmp)
    data = {
        "format": FORMAT,
        "step": step,
        "n_timesteps": int(n_timesteps),
        "state": name,
        "attributes": state["attributes"],
        "argv": list(argv),
        "cwd": cwd,
        "loss_sums": state["loss_sums"],
        "loss_count": state["loss_count"],
        "best_mean_reward": float(best_mean_reward) if math.isfinite(best_mean_reward) else None,
        "dataset_fingerprint": dataset_fingerprint,
        "sha256": {name: file_sha256(run_dir / name), CONFIG: file_sha256(run_dir / CONFIG)},
    }
    with atomic_path(run_dir / RESUME_JSON) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    for old in [*run_dir.glob("resume_*.pt"), *run_dir.glob("resume_*.zip")]:
        if old.name != name:
            old.unlink(missing_ok=True)
    return run_dir / name


def remove_resume_points(run_dir: Path) -> None:
    """What a finished run no longer needs: its resume points."""
    (run_dir / RESUME_JSON).unlink(missing_ok=True)
    for old in [*run_dir.glob("resume_*.pt"), *run_dir.glob("resume_*.zip")]:
        old.unlink(missing_ok=True)


def make_resume_callback(
    run_dir: Path, freq: int, argv: list[str], cwd: str, eval_callback: Any = None, n_timesteps: int = 0,
    dataset_fingerprint: str | None = None,
) -> Any:  # fmt: skip
    """An SB3 callback writing a resume point every ``freq`` gradient steps. Put it after ``eval_callback`` (whose
    best mean return it records) in the callback list, so a point taken at an evaluation step includes it; an
    evaluation of this step that runs beside the training is waited for (``BatchedEvalCallback.then``): the point,
    its state taken now, is written once the result is recorded."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ResumeCallback(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls % freq == 0:
                state = point_state(self.model)

                def write() -> None:
                    best = -math.inf if eval_callback is None else float(eval_callback.best_mean_reward)
                    write_resume_point(run_dir, state, argv, cwd, best, n_timesteps, dataset_fingerprint)

                if eval_callback is None:
                    write()
                else:
                    eval_callback.then(write)
            return True

    return ResumeCallback()


_EVAL_KEYS = {"timesteps": "evaluations_timesteps", "results": "evaluations_results", "ep_lengths": "evaluations_length",
              "successes": "evaluations_successes"}  # fmt: skip


def _read_evaluations(path: Path) -> dict[str, np.ndarray] | None:
    """``evaluations.npz`` (numpy arrays only, no pickles), checked: numeric arrays, one row per timestep."""
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as npz:
            data = {k: npz[k] for k in _EVAL_KEYS if k in npz}
    except Exception as exc:
        raise DataError(f"cannot read the evaluations ({_first_line(exc)})", path) from exc
    if "timesteps" not in data:
        raise DataError("has no array 'timesteps'", path, "timesteps")
    n = len(data["timesteps"]) if data["timesteps"].ndim == 1 else -1
    for key, value in data.items():
        if value.dtype.kind not in "biuf" or value.ndim < 1 or len(value) != n:
            raise DataError(f"must be a numeric array with one row per timestep ({n}), got {value.dtype} "
                            f"{value.shape}", path, key)  # fmt: skip
    return data


def restore_evaluations(run_dir: Path, step: int) -> dict[str, list[Any]]:
    """The evaluations of ``evaluations.npz`` up to ``step`` as ``BatchedEvalCallback``'s lists; the file is cut
    back to them (evaluations after the point are run again)."""
    path = run_dir / EVALUATIONS
    data = _read_evaluations(path)
    if data is None:
        return {attr: [] for attr in _EVAL_KEYS.values()}
    keep = np.asarray(data["timesteps"], dtype=np.int64) <= step
    out = {attr: [row.tolist() for row in data[k][keep]] if k in data else [] for k, attr in _EVAL_KEYS.items()}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: data[k][keep] for k in data})
    return out


def _read_progress(path: Path) -> list[tuple[str, list[str]]]:
    """``progress.csv``: (line, row) pairs, the header first, checked (text, CSV, a ``time/total_timesteps`` column)."""
    if not path.is_file():
        return []
    try:
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
        rows = [(line, next(csv.reader(io.StringIO(line)), [])) for line in lines]
    except (OSError, ValueError, csv.Error) as exc:
        raise DataError(f"cannot read the training log ({_first_line(exc)})", path) from exc
    if rows and STEP_COLUMN not in rows[0][1]:
        raise DataError(f"has no column {STEP_COLUMN!r}; cannot cut it back to a resume point", path)
    return rows


def cut_progress(run_dir: Path, step: int) -> bool:
    """Keep the rows of ``progress.csv`` logged at or before ``step`` (byte for byte); rows after it are logged
    again by the resumed run. True if a training row (``train/n_updates``) was logged at ``step`` itself."""
    path = run_dir / PROGRESS
    rows = _read_progress(path)
    if not rows:
        return False
    header = rows[0][1]
    col = header.index(STEP_COLUMN)
    updates = header.index("train/n_updates") if "train/n_updates" in header else None
    kept, train_row_at_step = [rows[0][0]], False
    for line, row in rows[1:]:
        try:
            row_step = int(float(row[col]))
        except (IndexError, ValueError, OverflowError):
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
