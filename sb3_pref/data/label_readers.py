"""Readers for foreign preference-label files; each returns the columns of a ``PreferenceDataset`` on ``dataset``.

``PreferenceDataset.from_lire_txt``, ``from_lire_rlt``, ``from_uni_rlhf`` and ``from_pt`` build the preferences
from them (``sb3_pref.data.label_formats`` has the same entry points as functions); this module knows nothing
of that class.

All of these formats address a segment by its flat START row in the dataset the labels were made on;
``dataset.locate`` turns that into (episode, start). A segment must fit inside one episode. Our ``mu``
is P(second segment preferred): 0 first better, 0.5 tie, 1 second better.

- LiRE text (``read_lire_txt``): lines ``idx1 idx2 label``; label 1 -> mu 0, 2 -> 0.5, 3 -> 1.
- LiRE ranked list (``read_lire_rlt``): lines ``g [start, start, ...]``, worst group first; all pairs
  across groups (better one second, mu 1) and ties within a group (mu 0.5).
- Uni-RLHF / Clean-Offline-RLHF (``read_uni_rlhf``): ``indices_1``, ``indices_2``, ``human_label``;
  0 -> mu 0, 1 -> mu 1, -1 -> 0.5.
- Preference Transformer (``read_pt``): ``indices``, ``indices_2``, ``label_human``; 0 -> mu 0, 1 -> mu 1,
  -1 (or 0.5) -> 0.5.

Sources for the conventions (see docs/formats.md): ``collect_human_feedback`` of a LiRE-derived codebase
(label 1 puts the first segment in the better group; ranked lists are read line by line, index 0 the worst);
Clean-Offline-RLHF ``rlhf/train_reward_model.py::load_queries_with_indices`` (``human_label == 0`` sets the
one-hot column 0, ``== 1`` column 1, ``-1`` gives [0.5, 0.5]) with ``rlhf/reward_model.py`` (softmax over
[R1, R2], so column 1 = P(second preferred)); Preference Transformer ``JaxPref/reward_transform.py``
(the same mapping, same column order).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.utils import DataError, check_array, read_pickle

__all__ = ["read_lire_rlt", "read_lire_txt", "read_pt", "read_uni_rlhf"]

# The keyword arguments of ``PreferenceDataset`` except ``dataset``: episode_1, start_1, episode_2, start_2, mu,
# length_1, source, metadata.
Columns = dict[str, Any]


# ---------------------------------------------------------------------- shared
def _locate_segments(
    flat: np.ndarray,
    dataset: OfflineDataset,
    length: int,
    path: str | os.PathLike,
    field: str,
    where: np.ndarray | None = None,
    unit: str = "entry",
) -> tuple[np.ndarray, np.ndarray]:
    """(episode, start) of each flat start row, checking the whole segment lies in one episode."""
    where = np.arange(flat.shape[0]) if where is None else where
    bad = (flat < 0) | (flat >= len(dataset))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise DataError(f"{unit} {int(where[i])}: start row {int(flat[i])} is out of range [0, {len(dataset)})", path, field)
    ep, st = dataset.locate(flat)
    bad = st + length > dataset.episode_lengths[ep]
    if np.any(bad):
        i = int(np.argmax(bad))
        raise DataError(
            f"{unit} {int(where[i])}: a {length}-step segment from row {int(flat[i])} runs past the end of episode "
            f"{int(ep[i])} (rows {int(dataset.episode_starts[ep[i]])}..{int(dataset.episode_starts[ep[i] + 1]) - 1})",
            path,
            field,
        )
    return ep, st


def _check_length(segment_length: int, path: str | os.PathLike) -> int:
    if int(segment_length) != segment_length or segment_length <= 0:
        raise DataError(f"must be a positive integer, got {segment_length!r}", path, "segment_length")
    return int(segment_length)


def _make(
    flat1: np.ndarray,
    flat2: np.ndarray,
    mu: np.ndarray,
    dataset: OfflineDataset,
    length: int,
    path: str | os.PathLike,
    fields: tuple[str, str],
    source: str,
    where: np.ndarray | None = None,
    unit: str = "entry",
) -> Columns:
    if flat1.size == 0:
        raise DataError("holds no labeled pairs", path)
    ep1, st1 = _locate_segments(flat1, dataset, length, path, fields[0], where, unit)
    ep2, st2 = _locate_segments(flat2, dataset, length, path, fields[1], where, unit)
    return {
        "episode_1": ep1,
        "start_1": st1,
        "episode_2": ep2,
        "start_2": st2,
        "mu": mu.astype(np.float32),
        "length_1": length,
        "source": source,
        "metadata": {"source": source, "path": os.fspath(path)},
    }


def _int_column(value: Any, path: str | os.PathLike, field: str) -> np.ndarray:
    """A 1-d column of whole numbers (integer or integral float)."""
    arr = check_array(value, field, path=path)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DataError(f"expected a 1-d array of start rows, got shape {arr.shape}", path, field)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise DataError(f"must hold integer row indices, got dtype {arr.dtype}", path, field)
    if not np.issubdtype(arr.dtype, np.integer):
        frac = np.mod(arr, 1) != 0
        if np.any(frac):
            i = int(np.argmax(frac))
            raise DataError(f"entry {i}: {arr[i].item()!r} is not a whole row index", path, field)
    return arr.astype(np.int64)


def _read_text(path: Path) -> list[str]:
    if not path.exists():
        raise DataError("file not found", path)
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot be read as text ({exc})", path) from exc


def _human_labels(value: Any, path: str | os.PathLike, field: str, tie_values: tuple[float, ...]) -> np.ndarray:
    """mu from 0 (first better) / 1 (second better) / a tie code; an (N, 2) one-hot or soft label gives column 1."""
    arr = check_array(value, field, path=path)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise DataError(f"must be numeric, got dtype {arr.dtype}", path, field)
    if arr.ndim == 2 and arr.shape[1] == 2:
        arr = arr.astype(np.float64)
        bad = (arr.min(axis=1) < 0) | (np.abs(arr.sum(axis=1) - 1.0) > 1e-6)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise DataError(f"entry {i}: {arr[i].tolist()} is not a probability pair [P(first), P(second)]", path, field)
        return arr[:, 1]
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DataError(f"expected a 1-d array of labels (or (N, 2) one-hot), got shape {arr.shape}", path, field)
    arr = arr.astype(np.float64)
    mu = np.full(arr.shape, np.nan)
    mu[arr == 0] = 0.0
    mu[arr == 1] = 1.0
    mu[np.isin(arr, tie_values)] = 0.5
    bad = np.isnan(mu)
    if np.any(bad):
        i = int(np.argmax(bad))
        allowed = ", ".join(str(v) for v in (0, 1, *tie_values))
        raise DataError(f"entry {i}: label {arr[i].item()!r} is not one of {allowed}", path, field)
    return mu


def _last_n(n_queries: int | None, columns: dict[str, np.ndarray], path: Path, label_field: str) -> dict[str, np.ndarray]:
    """Check equal lengths; keep the last ``n_queries`` rows (PT / Uni-RLHF read ``len - num_query ... len``)."""
    lengths = {k: v.shape[0] for k, v in columns.items()}
    if len(set(lengths.values())) != 1:
        raise DataError(f"columns have different lengths {lengths}", path, label_field)
    n = next(iter(lengths.values()))
    if n_queries is None:
        return columns
    if not 0 < int(n_queries) <= n:
        raise DataError(f"n_queries={n_queries} but the file holds {n} labels", path, "n_queries")
    return {k: v[n - int(n_queries) :] for k, v in columns.items()}


def _three_files(
    path: Path, wanted: dict[str, tuple[str, ...]], exclude: dict[str, tuple[str, ...]], trust_pickle: bool = False
) -> dict[str, Any]:
    """Load one pickle per role from a folder, each found by file-name prefix."""
    names = sorted(p.name for p in path.iterdir() if p.is_file())
    out: dict[str, Any] = {}
    for role, prefixes in wanted.items():
        hits = [n for n in names if n.startswith(prefixes) and not n.startswith(exclude.get(role, ("\0",)))]
        if not hits:
            raise DataError(f"no file starting with {' or '.join(prefixes)!r}; found {names}", path, role)
        if len(hits) > 1:
            raise DataError(f"several files could hold '{role}': {hits}; keep one set per folder", path, role)
        out[role] = (read_pickle(path / hits[0], trust=trust_pickle), path / hits[0])
    return out


# ---------------------------------------------------------------------- LiRE
_LIRE_TXT_MU = {1: 0.0, 2: 0.5, 3: 1.0}


_INT_LIMIT = 2**62  # far beyond any dataset; keeps every index inside int64


def _int_token(token: str, where: str, path: Path, field: str, noun: str = "an integer") -> int:
    """One integer field of a text label file; a value outside int64 is an error, not an overflow."""
    try:
        value = int(token)
    except ValueError:
        raise DataError(f"{where}: {token!r} is not {noun}", path, field) from None
    if abs(value) >= _INT_LIMIT:
        raise DataError(f"{where}: {token} is out of range (far beyond any dataset's rows)", path, field)
    return value


def read_lire_txt(path: str | os.PathLike, dataset: OfflineDataset, segment_length: int = 25) -> Columns:
    """LiRE human-feedback text (e.g. ``_Independent.txt``): one ``idx1 idx2 label`` per line.

    ``idx1``/``idx2`` are flat segment-start rows of ``dataset``; ``label`` 1 = first preferred (mu 0),
    2 = tie (0.5), 3 = second preferred (1). Fields may be separated by spaces, tabs or commas; blank lines
    and ``#`` comments are skipped.
    """
    path = Path(path)
    length = _check_length(segment_length, path)
    rows: list[tuple[int, int, int, int]] = []
    for lineno, raw in enumerate(_read_text(path), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[\s,]+", line) if p]
        if len(parts) != 3:
            raise DataError(f"line {lineno}: expected 'idx1 idx2 label', got {raw.strip()!r}", path, "line")
        values = [
            _int_token(token, f"line {lineno}", path, name)
            for name, token in zip(("idx1", "idx2", "label"), parts, strict=True)
        ]
        if values[2] not in _LIRE_TXT_MU:
            raise DataError(
                f"line {lineno}: label {values[2]} is not 1 (first better), 2 (tie) or 3 (second better)", path, "label"
            )
        rows.append((lineno, *values))  # type: ignore[arg-type]
    if not rows:
        raise DataError("holds no labeled pairs", path)
    table = np.asarray(rows, dtype=np.int64)
    mu = np.vectorize(_LIRE_TXT_MU.__getitem__, otypes=[np.float64])(table[:, 3])
    return _make(table[:, 1], table[:, 2], mu, dataset, length, path, ("idx1", "idx2"), "lire_txt", table[:, 0], "line")


_RLT_LINE = re.compile(r"^\s*(?:(-?\d+)\s*[:,]?\s*)?\[(.*)\]\s*$")


def _parse_rlt(path: Path) -> list[tuple[int, list[int]]]:
    groups: list[tuple[int, list[int]]] = []  # (line number, starts) in rank order, worst first
    last_g: int | None = None
    for lineno, raw in enumerate(_read_text(path), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _RLT_LINE.match(line)
        if m is None:
            raise DataError(f"line {lineno}: expected 'g [start, start, ...]', got {raw.strip()!r}", path, "line")
        if m.group(1) is not None:
            g = int(m.group(1))
            if last_g is not None and g <= last_g:
                raise DataError(
                    f"line {lineno}: group index {g} after {last_g}; groups must be listed worst first with rising indices",
                    path,
                    "group",
                )
            last_g = g
        tokens = [t for t in re.split(r"[\s,]+", m.group(2)) if t]
        starts = [_int_token(t, f"line {lineno}", path, "start", "an integer start row") for t in tokens]
        if starts:
            groups.append((lineno, starts))
    return groups


def read_lire_rlt(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    dataset: OfflineDataset,
    segment_length: int = 25,
    include_ties: bool = True,
) -> Columns:
    """LiRE ranked-list file(s) (e.g. ``_RLT_0.txt``): one group per line, ``g [start, start, ...]``, worst group first.

    As LiRE turns its ranked list into pairs: every pair of segments from different groups, the better one
    second (mu 1), and with ``include_ties`` every pair within a group (mu 0.5). The group index ``g`` is
    optional (LiRE's reader uses line order); when present it must rise line by line. Several paths are
    several independent lists: pairs are made only within each list.
    """
    paths = [Path(path)] if isinstance(path, (str, os.PathLike)) else [Path(p) for p in path]
    if not paths:
        raise DataError("no ranked-list file given", field="path")
    length = _check_length(segment_length, paths[0])
    parts = []
    for p in paths:
        groups = _parse_rlt(p)
        flat = np.asarray([s for _, starts in groups for s in starts], dtype=np.int64)
        rank = np.concatenate([np.full(len(starts), r) for r, (_, starts) in enumerate(groups)]) if groups else flat
        lines = np.concatenate([np.full(len(starts), ln) for ln, starts in groups]) if groups else flat
        if flat.size < 2:
            raise DataError(f"holds {flat.size} segment(s); a ranked list needs at least two", p)
        i, j = np.triu_indices(flat.size, k=1)  # segments are in rank order, so rank[i] <= rank[j]
        keep = flat[i] != flat[j]
        if not include_ties:
            keep &= rank[i] != rank[j]
        i, j = i[keep], j[keep]
        mu = np.where(rank[j] > rank[i], 1.0, 0.5)
        # Check every listed segment once (naming its line), then build the pairs.
        _locate_segments(flat, dataset, length, p, "start", lines, "line")
        parts.append(_make(flat[i], flat[j], mu, dataset, length, p, ("start", "start"), "lire_rlt"))
    out = dict(parts[0])
    for key in ("episode_1", "start_1", "episode_2", "start_2", "mu"):
        out[key] = np.concatenate([part[key] for part in parts])
    out["metadata"] = {"source": "lire_rlt", "path": [os.fspath(p) for p in paths] if len(paths) > 1 else os.fspath(paths[0])}
    return out


# ---------------------------------------------------------------------- Uni-RLHF / Clean-Offline-RLHF
def read_uni_rlhf(
    path: str | os.PathLike,
    dataset: OfflineDataset,
    segment_length: int = 25,
    n_queries: int | None = None,
    trust_pickle: bool = False,
) -> Columns:
    """Uni-RLHF / Clean-Offline-RLHF labels: ``indices_1``, ``indices_2`` (flat segment starts) and ``human_label``.

    ``path`` is a pickled dict with those keys, or a folder as Clean-Offline-RLHF writes it: three pickles
    named ``human_label*`` (or ``fake_label*``), ``indices_1*``, ``indices_2*``. ``human_label`` 0 = first
    preferred (mu 0), 1 = second preferred (mu 1), -1 = equal (0.5); an (N, 2) array (their scripted
    ``fake_label`` one-hots) gives mu = column 1. With ``n_queries`` only the last ``n_queries`` labels are
    used, as their loader does.
    """
    path = Path(path)
    length = _check_length(segment_length, path)
    if not path.exists():
        raise DataError("file not found", path)
    if path.is_dir():
        found = _three_files(
            path,
            {"indices_1": ("indices_1",), "indices_2": ("indices_2",), "human_label": ("human_label", "fake_label")},
            {},
            trust_pickle,
        )
        raw = {k: v[0] for k, v in found.items()}
        files = {k: v[1] for k, v in found.items()}
    else:
        data = read_pickle(path, trust=trust_pickle)
        if not isinstance(data, Mapping):
            raise DataError(f"expected a pickled dict with indices_1, indices_2, human_label; got {type(data).__name__}", path)
        label_key = next((k for k in ("human_label", "fake_label", "labels") if k in data), "human_label")
        for key in ("indices_1", "indices_2", label_key):
            if key not in data:
                raise DataError(f"missing; found keys {sorted(map(str, data.keys()))}", path, key)
        raw = {"indices_1": data["indices_1"], "indices_2": data["indices_2"], "human_label": data[label_key]}
        files = dict.fromkeys(raw, path)
    cols = {
        "indices_1": _int_column(raw["indices_1"], files["indices_1"], "indices_1"),
        "indices_2": _int_column(raw["indices_2"], files["indices_2"], "indices_2"),
        "human_label": _human_labels(raw["human_label"], files["human_label"], "human_label", (-1.0,)),
    }
    cols = _last_n(n_queries, cols, path, "human_label")
    return _make(
        cols["indices_1"],
        cols["indices_2"],
        cols["human_label"],
        dataset,
        length,
        path,
        ("indices_1", "indices_2"),
        "uni_rlhf",
    )


# ---------------------------------------------------------------------- Preference Transformer
def read_pt(
    path: str | os.PathLike,
    dataset: OfflineDataset,
    segment_length: int = 25,
    n_queries: int | None = None,
    trust_pickle: bool = False,
) -> Columns:
    """Preference Transformer labels: ``indices``, ``indices_2`` (flat segment starts), ``label_human``.

    ``path`` is a pickled dict with those keys, or a folder as PT ships them (``human_label/<env>/``): three
    pickles ``indices_num*``, ``indices_2_num*`` and ``label_human``. ``label_human`` 0 = first preferred
    (mu 0), 1 = second preferred (mu 1), -1 = equal (0.5; a 0.5 is read as a tie too). With ``n_queries``
    only the last ``n_queries`` labels are used, as PT's ``load_queries_with_indices`` does.
    """
    path = Path(path)
    length = _check_length(segment_length, path)
    if not path.exists():
        raise DataError("file not found", path)
    if path.is_dir():
        found = _three_files(
            path,
            {"indices": ("indices",), "indices_2": ("indices_2",), "label_human": ("label_human",)},
            {"indices": ("indices_2",)},
            trust_pickle,
        )
        raw = {k: v[0] for k, v in found.items()}
        files = {k: v[1] for k, v in found.items()}
    else:
        data = read_pickle(path, trust=trust_pickle)
        if not isinstance(data, Mapping):
            raise DataError(f"expected a pickled dict with indices, indices_2, label_human; got {type(data).__name__}", path)
        for key in ("indices", "indices_2", "label_human"):
            if key not in data:
                raise DataError(f"missing; found keys {sorted(map(str, data.keys()))}", path, key)
        raw = {k: data[k] for k in ("indices", "indices_2", "label_human")}
        files = dict.fromkeys(raw, path)
    cols = {
        "indices": _int_column(raw["indices"], files["indices"], "indices"),
        "indices_2": _int_column(raw["indices_2"], files["indices_2"], "indices_2"),
        "label_human": _human_labels(raw["label_human"], files["label_human"], "label_human", (-1.0, 0.5)),
    }
    cols = _last_n(n_queries, cols, path, "label_human")
    return _make(
        cols["indices"], cols["indices_2"], cols["label_human"], dataset, length, path, ("indices", "indices_2"), "pt"
    )
