"""Small helpers shared by every stage: atomic writes, input checks, cache paths."""

from __future__ import annotations

import contextlib
import os
import pickle
import tempfile
from collections.abc import Iterator
from pathlib import Path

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
    return Path(os.environ.get("SB3_PREF_DATA", Path.home() / ".cache" / "sb3_pref")).expanduser()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, force: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block succeeds.

    With ``force=False`` an existing ``path`` raises ``FileExistsError`` before anything is written.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} already exists; pass force=True (--force on the command line) to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp" + "".join(path.suffixes[-1:]), dir=path.parent)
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


def read_pickle(path: str | os.PathLike) -> object:
    """Unpickle ``path``; a missing or unreadable file raises ``DataError`` naming it."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", path)
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)
    except Exception as exc:
        raise DataError(f"not a readable pickle file ({type(exc).__name__}: {exc})", path) from exc
