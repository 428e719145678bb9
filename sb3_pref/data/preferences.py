"""``PreferenceDataset``: labeled segment pairs that reference an ``OfflineDataset``.

One row per pair: (episode_1, start_1, length_1, episode_2, start_2, length_2, mu, source), where
``mu`` = P(second segment preferred): 0 (first better), 0.5 (tie), 1 (second better), or any soft
value in between. The teacher, the importers, the augmenters, the reward trainer and the label
page all produce and consume this one type.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.label_readers import read_lire_rlt, read_lire_txt, read_pt, read_uni_rlhf
from sb3_pref.utils import DataError, atomic_path, check_array

COLUMNS = ("episode_1", "start_1", "length_1", "episode_2", "start_2", "length_2", "mu", "source")
_INT_COLUMNS = COLUMNS[:6]


# How a label file records the dataset it was made on.
CSV_HEADER = "# sb3-pref dataset="
FINGERPRINT_KEY = "sb3_pref_dataset"


@dataclass
class PreferenceDataset:
    """Columns of labeled pairs. ``dataset`` (optional) is the ``OfflineDataset`` the pairs point into."""

    episode_1: np.ndarray
    start_1: np.ndarray
    episode_2: np.ndarray
    start_2: np.ndarray
    mu: np.ndarray
    length_1: np.ndarray | int = 25
    length_2: np.ndarray | int | None = None
    source: np.ndarray | str = "teacher"
    dataset: OfflineDataset | None = field(default=None, repr=False, compare=False)
    metadata: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = int(np.asarray(self.episode_1).reshape(-1).shape[0])
        if self.length_2 is None:
            self.length_2 = self.length_1
        for name in _INT_COLUMNS:
            value = getattr(self, name)
            arr = np.full(n, value, dtype=np.int64) if np.ndim(value) == 0 else check_array(value, name, ndim=1, length=n)
            if arr.size and not np.issubdtype(arr.dtype, np.integer):
                if not np.all(np.equal(np.mod(arr, 1), 0)):
                    raise DataError("must hold whole numbers", field=name)
            setattr(self, name, arr.astype(np.int64))
        self.mu = check_array(self.mu, "mu", ndim=1, length=n).astype(np.float32)
        if n and (self.mu.min() < 0 or self.mu.max() > 1):
            bad = self.mu[(self.mu < 0) | (self.mu > 1)][0]
            raise DataError(f"label {float(bad)} is outside [0, 1] (mu = P(second preferred))", field="mu")
        if np.any(self.length_1 <= 0) or np.any(self.length_2 <= 0):
            raise DataError("segment lengths must be positive", field="length_1")
        self.source = (
            np.full(n, self.source, dtype=object) if np.ndim(self.source) == 0 else np.asarray(self.source, dtype=object)
        )
        if self.source.shape != (n,):
            raise DataError(f"expected {n} entries, got shape {self.source.shape}", field="source")
        if self.dataset is not None:
            self.validate(self.dataset)

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return int(self.mu.shape[0])

    @property
    def segment_length(self) -> int:
        """The common segment length; raises if pairs mix lengths."""
        lengths = np.unique(np.concatenate([self.length_1, self.length_2]))
        if lengths.size != 1:
            raise DataError(
                f"pairs mix segment lengths {lengths.tolist()}; reward training needs one length", field="length_1"
            )
        return int(lengths[0])

    def validate(self, dataset: OfflineDataset, path: str | os.PathLike | None = None) -> None:
        """Check that every segment lies inside ``dataset``; raise naming the first bad pair."""
        for side in (1, 2):
            ep = getattr(self, f"episode_{side}")
            st = getattr(self, f"start_{side}")
            ln = getattr(self, f"length_{side}")
            if not len(ep):
                continue
            bad_ep = (ep < 0) | (ep >= dataset.n_episodes)
            if np.any(bad_ep):
                i = int(np.argmax(bad_ep))
                raise DataError(
                    f"pair {i}: episode {int(ep[i])} is out of range [0, {dataset.n_episodes})", path, f"episode_{side}"
                )
            bad = (st < 0) | (st + ln > dataset.episode_lengths[ep])
            if np.any(bad):
                i = int(np.argmax(bad))
                raise DataError(
                    f"pair {i}: segment (start {int(st[i])}, length {int(ln[i])}) does not fit in episode {int(ep[i])} "
                    f"of {int(dataset.episode_lengths[ep[i]])} steps",
                    path,
                    f"start_{side}",
                )

    def bind(self, dataset: OfflineDataset) -> PreferenceDataset:
        """Attach (and check against) the dataset the pairs point into."""
        self.validate(dataset)
        self.dataset = dataset
        return self

    def require_dataset(
        self, dataset: OfflineDataset | None = None, owner: str | None = None, arg: str = "preferences"
    ) -> OfflineDataset:
        """The dataset the pairs point into: ``dataset`` if given, else the bound one. The one check of "are these
        pairs bound to a dataset" that every stage uses; the error names ``owner`` and the argument."""
        ds = dataset if dataset is not None else self.dataset
        if ds is None:
            where = f"{owner}: " if owner else ""
            raise DataError(
                f"{where}{arg} are not bound to an OfflineDataset; call {arg}.bind(dataset) or pass dataset=", field="dataset"
            )
        return ds

    def indices(self, dataset: OfflineDataset | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Global row indices (M, L) of both sides of every pair."""
        ds = self.require_dataset(dataset)
        length = self.segment_length
        return (
            ds.segment_indices(self.episode_1, self.start_1, length),
            ds.segment_indices(self.episode_2, self.start_2, length),
        )

    def segment_keys(self) -> np.ndarray:
        """(episode, start) of every segment used, shape (2M, 2)."""
        return np.concatenate(
            [np.stack([self.episode_1, self.start_1], 1), np.stack([self.episode_2, self.start_2], 1)], axis=0
        )

    def to_frame(self) -> pd.DataFrame:
        return pd.DataFrame({c: getattr(self, c) for c in COLUMNS})

    @classmethod
    def from_frame(
        cls, frame: pd.DataFrame, dataset: OfflineDataset | None = None, path: str | os.PathLike | None = None
    ) -> PreferenceDataset:
        required = [c for c in COLUMNS if c not in ("length_2", "source")]
        missing = [c for c in required if c not in frame.columns]
        if missing:
            raise DataError(f"missing columns {missing}; found {list(frame.columns)}", path, missing[0])
        cols: dict[str, Any] = {}
        for c in COLUMNS:
            if c not in frame.columns:
                continue
            if c == "source":
                cols[c] = frame[c].fillna("").astype(str).to_numpy(dtype=object)
                continue
            values = pd.to_numeric(frame[c], errors="coerce").to_numpy(dtype=np.float64)
            if np.any(~np.isfinite(values)):
                row = int(np.argmax(~np.isfinite(values)))
                raise DataError(f"row {row}: {frame[c].iloc[row]!r} is not a finite number", path, c)
            cols[c] = values
        try:
            prefs = cls(**cols, metadata={"path": None if path is None else os.fspath(path)})
        except DataError as exc:
            raise DataError(str(exc), path) from exc
        if dataset is not None:
            prefs.validate(dataset, path)
            prefs.dataset = dataset
        return prefs

    def concat(self, other: PreferenceDataset) -> PreferenceDataset:
        """Rows of ``self`` followed by rows of ``other`` (same dataset)."""
        out = PreferenceDataset(
            **{c: np.concatenate([getattr(self, c), getattr(other, c)]) for c in COLUMNS},
            dataset=self.dataset if self.dataset is not None else other.dataset,
            metadata=dict(self.metadata),
        )
        return out

    def subset(self, index: np.ndarray) -> PreferenceDataset:
        """The rows at ``index`` (a boolean mask or integer positions)."""
        index = np.asarray(index)
        return PreferenceDataset(
            **{c: getattr(self, c)[index] for c in COLUMNS}, dataset=self.dataset, metadata=dict(self.metadata)
        )

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, force: bool = True) -> Path:
        """Write CSV (``.csv``) or Parquet (``.parquet``, needs pyarrow), one human-readable row per pair, atomically.

        Pairs bound to a dataset record its fingerprint (``OfflineDataset.fingerprint``): a first CSV line
        ``# sb3-pref dataset=<fingerprint>``, or the Parquet file's metadata; ``load`` checks it.
        """
        path = Path(path)
        frame = self.to_frame()
        fp = None if self.dataset is None else self.dataset.fingerprint()
        with atomic_path(path, force=force) as tmp:
            if path.suffix == ".parquet":
                _require_pyarrow(path)
                if fp is not None:
                    frame.attrs[FINGERPRINT_KEY] = fp
                frame.to_parquet(tmp, index=False)
            elif path.suffix in (".csv", ".txt", ""):
                with open(tmp, "w", newline="") as fh:
                    if fp is not None:
                        fh.write(f"{CSV_HEADER}{fp}\n")
                    frame.to_csv(fh, index=False)
            else:
                raise DataError(f"unknown preference file type {path.suffix!r}; use .csv or .parquet", path)
        return path

    @classmethod
    def load(
        cls, path: str | os.PathLike, dataset: OfflineDataset | None = None, allow_mismatch: bool = False
    ) -> PreferenceDataset:
        """Read a file written by ``save`` (CSV or Parquet); with ``dataset``, check every index against it, and that
        the file was written for this dataset (its recorded fingerprint) unless ``allow_mismatch``."""
        path = Path(path)
        if not path.exists():
            raise DataError("file not found", path)
        recorded = None
        try:
            if path.suffix == ".parquet":
                _require_pyarrow(path)
                frame = pd.read_parquet(path)
                recorded = frame.attrs.get(FINGERPRINT_KEY)
            else:
                with open(path, newline="") as fh:
                    first = fh.readline()
                    if first.startswith(CSV_HEADER):
                        recorded = first[len(CSV_HEADER) :].strip()
                    else:
                        fh.seek(0)
                    frame = pd.read_csv(fh)
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"cannot be parsed ({exc})", path) from exc
        if dataset is not None and recorded and not allow_mismatch and recorded != dataset.fingerprint():
            raise DataError(
                f"these labels were made on another dataset (fingerprint {recorded}; this one is "
                f"{dataset.fingerprint()}); pass allow_mismatch=True (--allow-mismatch) to use them anyway",
                path,
                "dataset",
            )
        prefs = cls.from_frame(frame, dataset, path)
        prefs.metadata["dataset_fingerprint"] = recorded
        return prefs

    # Foreign label formats: sb3_pref.data.label_readers parses them into columns (arguments there, docs/formats.md).
    @classmethod
    def from_lire_txt(cls, path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
        """LiRE human-feedback text file: ``idx1 idx2 label`` (1 first better, 2 tie, 3 second better)."""
        return cls(**read_lire_txt(path, dataset, **kwargs), dataset=dataset)

    @classmethod
    def from_lire_rlt(
        cls, path: str | os.PathLike | Sequence[str | os.PathLike], dataset: OfflineDataset, **kwargs: Any
    ) -> PreferenceDataset:
        """LiRE ranked-list file: lines ``g [start, ...]``, a lower group index is worse."""
        return cls(**read_lire_rlt(path, dataset, **kwargs), dataset=dataset)

    @classmethod
    def from_uni_rlhf(cls, path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
        """Uni-RLHF / Clean-Offline-RLHF pickle: ``indices_1``, ``indices_2``, ``human_label`` (-1 equal)."""
        return cls(**read_uni_rlhf(path, dataset, **kwargs), dataset=dataset)

    @classmethod
    def from_pt(cls, path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
        """Preference Transformer label file: ``indices``, ``indices_2``, ``label_human``."""
        return cls(**read_pt(path, dataset, **kwargs), dataset=dataset)


def _require_pyarrow(path: Path) -> None:
    try:
        import pyarrow  # noqa: F401
    except ImportError as exc:
        raise DataError("Parquet needs pyarrow: pip install 'sb3-pref[parquet]'", path) from exc
