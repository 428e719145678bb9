"""Small helpers shared by every stage: atomic writes, input checks, cache paths."""

from __future__ import annotations

import atexit
import contextlib
import os
import pickle
import tempfile
import threading
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


class DataError(ValueError):
    """Bad input: names the file (if any), the field and the offending value."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, field: str | None = None):
        where = []
        if path is not None:
            where.append(f"{os.fspath(path)}")
        if field is not None:
            where.append(f"field '{field}'")
        prefix = (": ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)
        self.path = None if path is None else os.fspath(path)
        self.field = field


def to_json(value: object) -> object:
    """``value`` as plain JSON data: numpy scalars and arrays as numbers and lists, non-finite floats as None,
    paths as strings, tuples as lists, and anything else as its ``repr``."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return repr(value)


def data_root() -> Path:
    """Cache folder for datasets and stage outputs (``$SB3_PREF_DATA``, default ``~/.cache/sb3_pref``)."""
    root = Path(os.environ.get("SB3_PREF_DATA", Path.home() / ".cache" / "sb3_pref")).expanduser()
    if root.exists() and not root.is_dir():
        raise DataError("is not a folder (set SB3_PREF_DATA to a folder for the dataset cache)", root, "SB3_PREF_DATA")
    return root


def make_dirs(path: str | os.PathLike) -> Path:
    """``mkdir -p`` that fails with one ``DataError`` naming the folder (read-only, a file in the way, ...)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create this folder ({exc.strerror or exc})", path) from exc
    return path


# Temporary files of atomic_path: ".<name>.<random>.tmp<suffix>" beside the target.
TMP_SUFFIX = ".tmp"
STALE_SECONDS = 3600.0


def remove_stale_temps(folder: str | os.PathLike, older_than: float = STALE_SECONDS) -> list[Path]:
    """Delete what a killed writer left: ``atomic_path`` temp files in ``folder`` older than ``older_than`` seconds
    (a live writer's file is younger). Returns the removed paths."""
    import re
    import time

    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = re.compile(r"^\..+\.[A-Za-z0-9_]{8}" + re.escape(TMP_SUFFIX) + r"(\.[^.]+)?$")
    now, removed = time.time(), []
    for path in folder.iterdir():
        try:
            if pattern.match(path.name) and path.is_file() and now - path.stat().st_mtime > older_than:
                path.unlink()
                removed.append(path)
        except OSError:
            continue
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, force: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block succeeds.

    With ``force=False`` an existing ``path`` raises ``FileExistsError`` before anything is written.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} already exists; pass force=True (--force on the command line) to overwrite it")
    make_dirs(path.parent)
    try:
        suffix = TMP_SUFFIX + "".join(path.suffixes[-1:])
        fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=suffix, dir=path.parent)
    except OSError as exc:
        raise DataError(f"cannot write here ({exc.strerror or exc})", path) from exc
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates files 0600; give the result the permissions a plain open() would have.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def obs_stats(observations: np.ndarray, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std (+ ``eps``, as CORL) for standardising observations."""
    obs = np.asarray(observations, dtype=np.float64)
    return obs.mean(0).astype(np.float32), (obs.std(0) + eps).astype(np.float32)


def check_array(
    value: object,
    field: str,
    *,
    ndim: int | None = None,
    length: int | None = None,
    finite: bool = True,
    path: str | os.PathLike | None = None,
    dtype: type | np.dtype | None = None,
) -> np.ndarray:
    """Convert ``value`` to an array and check its rank, length and finiteness, naming ``field`` on failure."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing cast becomes inf, refused below
            arr = np.asarray(value) if dtype is None else np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataError(f"cannot convert to a numeric array ({exc})", path, field) from exc
    if arr.dtype == object:
        raise DataError("holds non-numeric values (dtype object)", path, field)
    if ndim is not None and arr.ndim != ndim:
        raise DataError(f"expected {ndim}-d array, got shape {arr.shape}", path, field)
    if length is not None and arr.shape[0] != length:
        raise DataError(f"expected {length} rows, got {arr.shape[0]}", path, field)
    if finite and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DataError(f"contains NaN or inf (first at index {tuple(int(i) for i in bad)})", path, field)
    return arr


# What an untrusted pickle may hold: numpy arrays and scalars, builtin containers and scalars. Everything else
# (functions, arbitrary classes: the way a pickle runs code) is refused unless the caller trusts the file.
_SAFE_GLOBALS = {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"), ("builtins", "frozenset"),
    ("builtins", "int"), ("builtins", "float"), ("builtins", "complex"), ("builtins", "bool"), ("builtins", "str"),
    ("builtins", "bytes"), ("builtins", "bytearray"), ("builtins", "slice"), ("builtins", "range"),
    ("collections", "OrderedDict"), ("_codecs", "encode"), ("copyreg", "_reconstructor"),
}  # fmt: skip


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        if module == "numpy.dtypes" and name.endswith("DType"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def read_pickle(path: str | os.PathLike, trust: bool = False) -> object:
    """Unpickle ``path``. Unless ``trust``, through a restricted unpickler that builds only numpy arrays, numpy
    scalars and builtin containers: a pickle that names any other class or function (which is how a pickle runs
    code) fails with a ``DataError`` naming it. ``trust=True`` (``--trust-pickle``) loads anything: only for files
    you made or trust."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", path)
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh) if trust else _RestrictedUnpickler(fh).load()
    except pickle.UnpicklingError as exc:
        if str(exc).startswith("refusing to load "):
            raise DataError(
                f"the pickle holds {str(exc)[len('refusing to load '):]}, which an untrusted pickle may not "
                "(only numpy arrays and builtin containers load by default); if you trust this file, pass "
                "trust_pickle=True (--trust-pickle on the command line)",
                path,
            ) from exc
        raise DataError(f"not a readable pickle file (UnpicklingError: {exc})", path) from exc
    except Exception as exc:
        raise DataError(f"not a readable pickle file ({type(exc).__name__}: {exc})", path) from exc


# ---------------------------------------------------------------------- closing renderers before teardown
_TO_CLOSE: weakref.WeakSet[Any] = weakref.WeakSet()  # objects that rendered and are not closed yet
_EXIT_HOOK: list[bool] = []


def _close_pending() -> None:
    for obj in list(_TO_CLOSE):
        try:
            obj.close()
        except Exception:  # noqa: BLE001 - best effort at exit; the process is ending anyway
            pass


def close_at_exit(obj: Any, pending: bool = True) -> None:
    """Close ``obj`` (an env or renderer holding MuJoCo GL contexts) before interpreter teardown if it is still open
    then; ``pending=False`` (from its ``close``) forgets it.

    Without this, something that rendered and was never closed prints teardown tracebacks at exit under osmesa
    (mujoco's and dm_control's context destructors run after the modules they call are gone). The hook runs with
    ``threading``'s exit callbacks, before ``concurrent.futures`` stops the thread dm_control renders on.
    """
    if not pending:
        _TO_CLOSE.discard(obj)
        return
    if not _EXIT_HOOK:
        register = getattr(threading, "_register_atexit", atexit.register)
        try:
            register(_close_pending)
        except RuntimeError:  # already shutting down
            return
        _EXIT_HOOK.append(True)
    _TO_CLOSE.add(obj)

