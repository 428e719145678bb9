"""The label-file importers as functions: ``load_lire_txt(path, dataset)`` is
``PreferenceDataset.from_lire_txt(path, dataset)``, and so on.

The parsing lives in ``sb3_pref.data.label_readers`` (formats, label conventions, errors), below
``PreferenceDataset``; this module sits above it (docs/architecture.md, "Import direction").
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset

__all__ = ["load_lire_rlt", "load_lire_txt", "load_pt", "load_uni_rlhf"]


def load_lire_txt(path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
    """LiRE human-feedback text; ``kwargs`` as ``label_readers.read_lire_txt``."""
    return PreferenceDataset.from_lire_txt(path, dataset, **kwargs)


def load_lire_rlt(
    path: str | os.PathLike | Sequence[str | os.PathLike], dataset: OfflineDataset, **kwargs: Any
) -> PreferenceDataset:
    """LiRE ranked-list file(s); ``kwargs`` as ``label_readers.read_lire_rlt``."""
    return PreferenceDataset.from_lire_rlt(path, dataset, **kwargs)


def load_uni_rlhf(path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
    """Uni-RLHF / Clean-Offline-RLHF labels; ``kwargs`` as ``label_readers.read_uni_rlhf``."""
    return PreferenceDataset.from_uni_rlhf(path, dataset, **kwargs)


def load_pt(path: str | os.PathLike, dataset: OfflineDataset, **kwargs: Any) -> PreferenceDataset:
    """Preference Transformer labels; ``kwargs`` as ``label_readers.read_pt``."""
    return PreferenceDataset.from_pt(path, dataset, **kwargs)
