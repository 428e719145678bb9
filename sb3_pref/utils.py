"""Small helpers shared by every stage: atomic writes, input checks, cache paths, the stage estimate line."""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import os
import pickle
import tempfile
import threading
import time
import weakref
from collections.abc import Iterator
from pathlib import Path
from types import FunctionType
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


MAX_MESSAGE_CHARS = 500


def shorten(text: object, limit: int = 80) -> str:
    """``str(text)`` cut to ``limit`` characters, with an ellipsis and how much was cut."""
    text = str(text)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


def one_line(message: object, limit: int = MAX_MESSAGE_CHARS) -> str:
    """An error message as the single line a command prints: newlines folded, at most ``limit`` characters."""
    text = str(message)
    if "\n" in text or "\r" in text:
        text = " ".join(part.strip() for part in text.splitlines() if part.strip())
    return shorten(text, limit)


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


def duration(seconds: float) -> str:
    """``12 s``, ``3.4 min``, ``2.1 h``."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


class StageEstimate:
    """The one line a long stage prints at its start: what it is and how long it should take, from the rate of its
    first units (``tick``; the line comes once ``min_seconds`` have passed, or at the end). The first ``warmup``
    units are not timed (worker processes starting up). ``verbose=False``: nothing.

    ``[sb3-pref] iql: 50000 gradient steps, about 4.2 min (198 steps/s over 204 steps)``
    """

    def __init__(
        self, name: str, what: str, total: int, unit: str, verbose: object = True, min_seconds: float = 2.0,
        warmup: int = 0,
    ) -> None:  # fmt: skip
        self.name, self.what, self.total, self.unit = name, what, int(total), unit
        self.enabled = bool(verbose) and self.total > 0
        self.min_seconds = min_seconds
        self.warmup = warmup if warmup < self.total else 0  # something must be left to time
        self.done = 0
        self.start = self.clock = time.perf_counter()

    def tick(self, n: int = 1) -> None:
        if not self.enabled:
            return
        self.done += n
        now = time.perf_counter()
        if self.done <= self.warmup:
            self.clock = now  # the timed units start after the warm-up
            return
        timed = self.done - self.warmup
        if now - self.clock >= self.min_seconds or self.done >= self.total:
            rate = timed / max(now - self.clock, 1e-9)
            total = now - self.start + (self.total - self.done) / rate
            self.say(f"about {duration(total)} ({rate:.3g} {self.unit}/s over {timed} {self.unit})")

    def say(self, estimate: str) -> None:
        """Print the line with this estimate now (once)."""
        if self.enabled:
            self.enabled = False
            print(f"[sb3-pref] {self.name}: {self.what}, {estimate}", flush=True)


@functools.cache
def cpuinfo_field(name: str) -> str:
    """The first value of ``name`` in /proc/cpuinfo (``"model name"``, ``"flags"``, ``"vendor_id"``); "" where
    there is none, or no such file."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.split(":", 1)[0].strip() == name:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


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


def check_folder_target(path: str | os.PathLike, field: str | None = None) -> Path:
    """``path`` is a folder, or can become one: no file stands at it or at one of its parents. Writes nothing."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                what = "is a file, not a folder" if p == path else f"cannot become a folder: {p} is a file"
                raise DataError(what, path, field)
            break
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


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 hex digest of the file at ``path``, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DataError(f"cannot convert to a numeric array ({exc})", path, field) from exc
    if arr.dtype.kind == "c":  # a cast to float would drop the imaginary part without a word
        raise DataError(f"holds complex numbers (dtype {arr.dtype}); store real numbers", path, field)
    if dtype is not None and arr.dtype.kind in "SUV":  # a cast would parse b"1.5" as a number, or fail
        raise DataError(f"holds text or raw bytes (dtype {arr.dtype}), not numbers", path, field)
    if dtype is not None:
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # an overflowing cast becomes inf, refused below
                arr = arr.astype(dtype, copy=False)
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


# What a restricted load may build with the callables above, beyond the bytes the file itself holds: at most
# PICKLE_ALLOC_RATIO x the file's size, and never less than PICKLE_ALLOC_FLOOR bytes. ``list(range(3 * 10**7))`` is 62
# bytes of pickle and 1.9 GB of memory; each call is sized before it runs. SB3_PREF_PICKLE_MAX_BYTES sets the budget
# in bytes (``unlimited``: no budget); trust=True (--trust-pickle) loads with plain pickle, unbounded.
PICKLE_ALLOC_RATIO = 16
PICKLE_ALLOC_FLOOR = 64 << 20
PICKLE_BUDGET_ENV = "SB3_PREF_PICKLE_MAX_BYTES"
_ITEM_BYTES = 64  # a container slot and the object in it (a new int, a numpy scalar, a hash entry)


class _OverBudget(pickle.UnpicklingError):
    pass


def _n_items(value: object) -> int:
    try:
        return len(value)  # type: ignore[arg-type]
    except (TypeError, OverflowError):  # a range longer than sys.maxsize
        return 1 << 62 if isinstance(value, range) else 0


def _array_bytes(shape: object, dtype: object) -> int:
    dims = (shape,) if isinstance(shape, int) else tuple(shape)  # type: ignore[arg-type]
    n = 1
    for d in dims:
        n *= max(int(d), 0)
    return n * np.dtype(dtype).itemsize  # type: ignore[arg-type]


def _call_bytes(name: str, args: tuple, kwargs: dict) -> int:
    """What calling the allowed global ``name`` with these arguments allocates (an upper estimate)."""
    first = args[0] if args else None
    if name in ("bytes", "bytearray"):
        if isinstance(first, int) and not isinstance(first, bool):
            return first
        return _n_items(first) * (4 if isinstance(first, str) else 1)
    if name in ("list", "tuple", "set", "frozenset", "dict", "OrderedDict", "str", "encode"):
        return (_n_items(first) + len(kwargs)) * _ITEM_BYTES
    if name == "_reconstruct" and len(args) >= 3:
        return _array_bytes(args[1], args[2])
    if name == "ndarray" and args and kwargs.get("buffer", args[2] if len(args) > 2 else None) is None:
        return _array_bytes(first, kwargs.get("dtype", args[1] if len(args) > 1 else float))
    if name == "_reconstructor" and len(args) >= 3:
        base = getattr(args[1], "__name__", "")
        return _call_bytes(base, (args[2],), {}) if args[2] is not None else 0
    return 0


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, fh: object, budget: int | None = None) -> None:
        super().__init__(fh)  # type: ignore[arg-type]
        self.budget, self.used = budget, 0
        self._wrapped: dict[object, object] = {}  # guard -> the real class, for calls that take the class

    def find_class(self, module: str, name: str) -> object:
        if (module, name) in _SAFE_GLOBALS or (module == "numpy.dtypes" and name.endswith("DType")):
            real = super().find_class(module, name)
            if self.budget is None or name not in _SIZED:
                return real
            return self._guard(f"{module}.{name}", name, real)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

    def _guard(self, qualname: str, name: str, real: object) -> object:
        def guarded(*args: object, **kwargs: object) -> object:
            args = tuple(self._wrapped.get(a, a) if isinstance(a, FunctionType) else a for a in args)  # the class
            self.used += _call_bytes(name, args, kwargs)
            if self.used > self.budget:  # type: ignore[operator]
                raise _OverBudget(f"{qualname} would take {self.used} bytes")
            return real(*args, **kwargs)  # type: ignore[operator]

        self._wrapped[guarded] = real
        return guarded


_SIZED = {"bytes", "bytearray", "list", "tuple", "set", "frozenset", "dict", "OrderedDict", "str", "encode",
          "_reconstruct", "ndarray", "_reconstructor"}


def pickle_budget(file_size: int) -> int | None:
    """Bytes a restricted load of a ``file_size``-byte pickle may build (None: no limit); see PICKLE_ALLOC_RATIO."""
    env = os.environ.get(PICKLE_BUDGET_ENV, "").strip()
    if env.lower() in ("unlimited", "none", "inf"):
        return None
    if env:
        try:
            return int(env)
        except ValueError:
            raise DataError(f"must be a number of bytes or 'unlimited', got {shorten(env, 40)!r}",
                            field=PICKLE_BUDGET_ENV) from None
    return max(PICKLE_ALLOC_RATIO * file_size, PICKLE_ALLOC_FLOOR)


def read_pickle(path: str | os.PathLike, trust: bool = False) -> object:
    """Unpickle ``path``. Unless ``trust``, through a restricted unpickler that builds only numpy arrays, numpy
    scalars and builtin containers: a pickle that names any other class or function (which is how a pickle runs
    code) fails with a ``DataError`` naming it. ``trust=True`` (``--trust-pickle``) loads anything: only for files
    you made or trust."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", path)
    if path.is_dir():
        raise DataError("is a folder, not a pickle file", path)
    budget = None if trust else pickle_budget(path.stat().st_size)
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh) if trust else _RestrictedUnpickler(fh, budget).load()
    except _OverBudget as exc:
        rule = (f"as {PICKLE_BUDGET_ENV} sets" if os.environ.get(PICKLE_BUDGET_ENV, "").strip()
                else f"{PICKLE_ALLOC_RATIO} x its size, at least {PICKLE_ALLOC_FLOOR >> 20} MiB")
        raise DataError(
            f"the pickle would build more than {budget} bytes ({exc}) from a {path.stat().st_size}-byte file, over "
            f"what an untrusted pickle may allocate ({rule}); set {PICKLE_BUDGET_ENV} (bytes, or 'unlimited') to raise "
            "the limit, or pass trust_pickle=True "
            "(--trust-pickle) if you trust this file",
            path,
        ) from None
    except pickle.UnpicklingError as exc:
        if str(exc).startswith("refusing to load "):
            raise DataError(
                f"the pickle holds {str(exc)[len('refusing to load '):]}, which an untrusted pickle may not "
                "(only numpy arrays and builtin containers load by default); if you trust this file, pass "
                "trust_pickle=True (--trust-pickle on the command line)",
                path,
            ) from exc
        raise DataError(f"not a readable pickle file (UnpicklingError: {one_line(exc, 200)})", path) from exc
    except Exception as exc:  # RecursionError and MemoryError included: a hostile file must not end in a traceback
        raise DataError(f"not a readable pickle file ({type(exc).__name__}: {one_line(exc, 200)})", path) from exc


# ---------------------------------------------------------------------- closing renderers before teardown
_TO_CLOSE: weakref.WeakSet[Any] = weakref.WeakSet()  # objects that rendered and are not closed yet
_EXIT_HOOK: list[bool] = []


def _close_pending() -> None:
    for obj in list(_TO_CLOSE):
        try:
            obj.close()
        except Exception:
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

