"""The dataset importers as functions: ``load_lire(path)`` is ``OfflineDataset.from_lire(path)``, and so on.

The parsing lives in ``sb3_pref.data.dataset_readers`` (arguments, conventions, errors), below
``OfflineDataset``; this module sits above it (docs/architecture.md, "Import direction").
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

from sb3_pref.data.dataset import OfflineDataset

__all__ = ["load_d4rl", "load_lire", "load_minari", "load_replay_buffer"]


def load_lire(path: str | os.PathLike | Sequence[str | os.PathLike], **kwargs: Any) -> OfflineDataset:
    """LiRE replay-buffer pickle(s); ``kwargs`` as ``dataset_readers.read_lire``."""
    return OfflineDataset.from_lire(path, **kwargs)


def load_d4rl(source: str | os.PathLike | Mapping[str, Any], **metadata: Any) -> OfflineDataset:
    """D4RL-style dict or HDF5 / ``.pkl`` / ``.npz`` file; see ``dataset_readers.read_d4rl``."""
    return OfflineDataset.from_d4rl(source, **metadata)


def load_minari(path: str | os.PathLike, **metadata: Any) -> OfflineDataset:
    """A Minari dataset from a local folder; see ``dataset_readers.read_minari``."""
    return OfflineDataset.from_minari(path, **metadata)


def load_replay_buffer(buffer: Any, **metadata: Any) -> OfflineDataset:
    """An SB3 ``ReplayBuffer``; see ``dataset_readers.read_replay_buffer``."""
    return OfflineDataset.from_replay_buffer(buffer, **metadata)
