"""Helpers shared by the reward models: input checks, pair gathering, seeding, devices, the file format."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError, atomic_path, check_array, shorten

FILE_FORMAT_VERSION = 1


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else is passed to ``torch.device``."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu', 'cuda', 'auto' or a torch.device, got {device!r}") from exc


def loaded_device(saved: str, override: str | None) -> str:
    """The device setting for a loaded model: ``override`` if given, else the saved one, falling back to the CPU
    (with a warning) when the saved device is CUDA and this machine has none."""
    if override is not None:
        return override
    if isinstance(saved, str) and saved.startswith("cuda") and not torch.cuda.is_available():
        import warnings

        msg = f"the model was saved with device={saved!r}, but CUDA is not available; loading on the CPU"
        warnings.warn(msg, UserWarning, stacklevel=3)
        return "cpu"
    return saved


def torch_seed(random_state: int | np.random.Generator | None) -> int:
    """A 63-bit torch seed derived from ``random_state`` (fresh entropy when ``None``)."""
    return int(np.random.default_rng(random_state).integers(0, 2**63 - 1))


def bound_dataset(preferences: PreferenceDataset, owner: str, arg: str = "preferences") -> OfflineDataset:
    """The ``OfflineDataset`` that ``preferences`` is bound to; a clear error if there is none."""
    if not isinstance(preferences, PreferenceDataset):
        raise TypeError(f"{owner}: {arg} must be a PreferenceDataset, got {type(preferences).__name__}")
    dataset = preferences.require_dataset(owner=owner, arg=arg)
    if len(preferences) == 0:
        raise DataError(f"{owner}: {arg} hold no pairs", field="mu")
    return dataset


def pair_rows(preferences: PreferenceDataset) -> np.ndarray:
    """Global row indices of both segments of every pair, shape (M, 2, L)."""
    idx1, idx2 = preferences.indices()
    return np.stack([idx1, idx2], axis=1)


def check_inputs(
    observations: Any, actions: Any, obs_dim: int | None, act_dim: int | None, owner: str
) -> tuple[np.ndarray, np.ndarray]:
    """2-D, finite float32 arrays of matching length whose widths match the fitted model."""
    obs = check_array(observations, "observations", ndim=2, dtype=np.float32)
    act = check_array(actions, "actions", ndim=2, length=obs.shape[0], dtype=np.float32)
    if obs_dim is not None and obs.shape[1] != obs_dim:
        raise ValueError(
            f"{owner}: observations have {obs.shape[1]} features, but the model was fitted with obs_dim={obs_dim}"
        )
    if act_dim is not None and act.shape[1] != act_dim:
        raise ValueError(f"{owner}: actions have {act.shape[1]} features, but the model was fitted with act_dim={act_dim}")
    return obs, act


def check_dataset_dims(dataset: OfflineDataset, obs_dim: int, act_dim: int, owner: str) -> None:
    if dataset.obs_dim != obs_dim or dataset.act_dim != act_dim:
        raise ValueError(
            f"{owner}: dataset has obs_dim={dataset.obs_dim}, act_dim={dataset.act_dim}, "
            f"but the model was fitted with obs_dim={obs_dim}, act_dim={act_dim}"
        )


def check_labels(mu: np.ndarray, owner: str) -> None:
    if np.all(mu == 0.5):
        import warnings

        warnings.warn(
            f"{owner}: all {len(mu)} preference labels are ties (mu = 0.5); the model can only learn that "
            "segments have equal returns, and accuracy (over non-tie pairs) is undefined (NaN)",
            UserWarning,
            stacklevel=3,
        )


def check_max_steps(max_steps: int | None) -> None:
    if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")


def capped_epochs(n_epochs: int, max_steps: int | None, n_pairs: int, batch_size: int) -> int:
    """``n_epochs``, or fewer whole epochs when ``max_steps`` gradient steps (``ceil(n_pairs / batch_size)`` per
    epoch) are reached sooner: the same update budget for a model on 500 pairs and on ~10k augmented ones."""
    if max_steps is None:
        return int(n_epochs)
    per_epoch = -(-n_pairs // batch_size)
    return int(min(n_epochs, -(-max_steps // per_epoch)))


def epoch_bar(n_epochs: int, desc: str, verbose: int) -> Any:
    """A tqdm bar over ``range(n_epochs)``, shown when ``verbose >= 1`` (a line every 15 s when stderr is not a
    terminal, so logs stay readable)."""
    import sys

    from tqdm.auto import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(range(n_epochs), desc=desc, unit="epoch", disable=verbose < 1, mininterval=0.5 if tty else 15.0,
                dynamic_ncols=tty)  # fmt: skip


def n_ordered(ret_1: torch.Tensor, ret_2: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """How many pairs with a hard label (``mu != 0.5``) the predicted segment returns order as the label does,
    summed over the last axis (pairs); the running accuracy of the progress bars."""
    return (((ret_2 > ret_1) == (mu > 0.5)) & (mu != 0.5)).sum(-1)


def epoch_postfix(loss: float, n_correct: float, mu: torch.Tensor, val_loss: float | None = None) -> dict[str, str]:
    """The progress bar's postfix: the epoch's loss, its accuracy over the hard labels of ``mu``, the validation loss."""
    postfix = {"loss": f"{loss:.4f}"}
    n_hard = int((mu != 0.5).sum())
    if n_hard:
        postfix["acc"] = f"{n_correct / n_hard:.3f}"
    if val_loss is not None:
        postfix["val_loss"] = f"{val_loss:.4f}"
    return postfix


def save_checkpoint(obj: dict[str, Any], path: str | os.PathLike, force: bool) -> Path:
    """``torch.save`` through a temporary file renamed into place. Saved to memory first: ``torch.save`` to a path
    names the archive inside the file after it, and the temporary name would make the bytes differ run to run."""
    import io

    path = Path(path)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    with atomic_path(path, force=force) as tmp:
        tmp.write_bytes(buffer.getvalue())
    return path


def load_checkpoint(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read a file written by ``save_checkpoint`` for a model class named ``kind``."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DataError(f"not a readable torch checkpoint ({exc})", path) from exc
    if not isinstance(obj, dict) or obj.get("format") != kind:
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise DataError(f"not a {kind} file (format {found!r})", path, "format")
    version = obj.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise DataError(f"must be an integer, got {shorten(repr(version), 40)}", path, "version")
    if version > FILE_FORMAT_VERSION:
        newer = f"file version {obj['version']} > {FILE_FORMAT_VERSION}"
        raise DataError(f"written by a newer sb3-pref ({newer})", path, "version")
    return obj


def accuracy(mu: np.ndarray, p_second: np.ndarray) -> np.ndarray:
    """Pairwise accuracy over the non-tie pairs (mu != 0.5); ``p_second`` may carry leading member axes.

    A pair counts as correct when the model's P(second preferred) lies on the same side of 0.5 as ``mu``
    (a prediction of exactly 0.5 is wrong). NaN when every pair is a tie.
    """
    mu = np.asarray(mu)
    keep = mu != 0.5
    if not np.any(keep):
        return np.full(np.shape(p_second)[:-1], np.nan)
    want = mu[keep] > 0.5
    got_second = p_second[..., keep] > 0.5
    got_first = p_second[..., keep] < 0.5
    return np.where(want, got_second, got_first).mean(axis=-1)
