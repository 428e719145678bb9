"""Readers for foreign offline-dataset formats, one module per format: ``lire`` (LiRE pickles), ``d4rl`` (D4RL
dicts/HDF5), ``minari`` (Minari, and ``write_minari``, the one writer: ``OfflineDataset.to_minari``),
``replay_buffer`` (SB3 replay buffers); ``_common`` holds what they share.

Each ``read_*`` parses its input into the arrays of an ``OfflineDataset`` (``DatasetArrays``) and knows nothing
of the class: ``OfflineDataset.from_lire``, ``from_d4rl``, ``from_minari`` and ``from_replay_buffer`` call them
and build the dataset (``sb3_pref.data.importers`` has the same entry points as functions). The ``metadata``
records ``source`` (the format) and ``source_path`` (the file, or ``None`` for in-memory input), plus any extra
keyword arguments given (``env_name=``, ``suite=`` ...). Bad input raises one ``DataError`` naming the file and
the field.

Conventions shared by all readers (see docs/formats.md):

- ``terminals`` marks true environment ends (no bootstrapping); ``timeouts`` marks every other
  episode end (time limit, end of a buffer or of the file). So every episode's last step is either
  a terminal or a timeout, and ``OfflineDataset.from_d4rl(ds.get_dataset())`` rebuilds the same episodes.
- Where a format does not store the next observation of an episode's last step, the observation
  itself is used (the step is an episode end, so it is never bootstrapped through by a terminal-aware
  learner; with a timeout a learner that bootstraps would see a zero-motion transition).
"""

from sb3_pref.data.dataset_readers._common import DatasetArrays
from sb3_pref.data.dataset_readers.d4rl import read_d4rl
from sb3_pref.data.dataset_readers.lire import read_lire
from sb3_pref.data.dataset_readers.minari import (
    MINARI_METADATA_KEY,
    MINARI_PREFIX,
    MINARI_SUCCESS_INFO,
    minari_root,
    read_minari,
    write_minari,
)
from sb3_pref.data.dataset_readers.replay_buffer import read_replay_buffer

__all__ = [
    "MINARI_METADATA_KEY", "MINARI_PREFIX", "MINARI_SUCCESS_INFO", "DatasetArrays", "minari_root", "read_d4rl",
    "read_lire", "read_minari", "read_replay_buffer", "write_minari",
]  # fmt: skip
