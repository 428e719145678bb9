"""SB3 replay buffers (``OfflineDataset.from_replay_buffer``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_pref.data.dataset_readers._common import DatasetArrays, _starts_from_ends, _assemble, _metadata
from sb3_pref.utils import DataError, check_array


# ---------------------------------------------------------------------- SB3 replay buffer
def read_replay_buffer(buffer: Any, **metadata: Any) -> DatasetArrays:
    """An SB3 ``ReplayBuffer`` (any ``n_envs``; ``optimize_memory_usage`` either way).

    Rows are read in time order (from ``pos`` when the buffer is ``full``), each env's column on its own,
    envs one after another. An episode ends at ``dones``; ``timeouts`` (recorded when the buffer handles
    timeout termination) mark time-limit ends, and the other dones are ``terminals``. The rows after the
    last done of a column form a final, unfinished episode (ended by a timeout). With
    ``optimize_memory_usage`` SB3 keeps no next observation for a done step (the next slot holds the reset
    observation), so that step gets its own observation; and with a full buffer the oldest slot is dropped
    (it only holds a next observation), as SB3's own sampler does.
    """
    from stable_baselines3.common.buffers import ReplayBuffer

    if not isinstance(buffer, ReplayBuffer):
        raise DataError(f"expected a stable_baselines3 ReplayBuffer, got {type(buffer).__name__}", field="buffer")
    if isinstance(buffer.observations, dict):
        raise DataError("dict observations (DictReplayBuffer) are not supported", field="observations")
    size = buffer.buffer_size if buffer.full else buffer.pos
    optimize = bool(buffer.optimize_memory_usage)
    if optimize:
        # Slot ``pos`` of a full buffer holds only the next observation of the newest row.
        order = (np.arange(1, size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    else:
        order = (np.arange(size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    if order.size == 0:
        raise DataError("the replay buffer is empty", field="buffer")
    timeouts_all = getattr(buffer, "timeouts", None)
    handles_timeouts = bool(getattr(buffer, "handle_timeout_termination", False)) and timeouts_all is not None

    eps: list[dict[str, np.ndarray]] = []
    for env in range(buffer.n_envs):
        obs = buffer.observations[order, env].reshape(order.size, -1).astype(np.float32)
        dones = buffer.dones[order, env].astype(bool)
        tmo = timeouts_all[order, env].astype(bool) if handles_timeouts else np.zeros(order.size, dtype=bool)
        if optimize:
            nxt = buffer.observations[(order + 1) % buffer.buffer_size, env].reshape(order.size, -1).astype(np.float32)
            nxt[dones] = obs[dones]
        else:
            nxt = buffer.next_observations[order, env].reshape(order.size, -1).astype(np.float32)
        eps.append(
            {
                "observations": obs,
                "next_observations": nxt,
                "actions": buffer.actions[order, env].reshape(order.size, -1).astype(np.float32),
                "rewards": buffer.rewards[order, env].astype(np.float32),
                "terminals": dones & ~tmo,
                "timeouts": dones & tmo,
                "ends": dones,
            }
        )
    starts_parts, offset = [], 0
    for e in eps:
        s = _starts_from_ends(e["ends"])
        starts_parts.append(s[:-1] + offset)
        offset += len(e["ends"])
    starts = np.concatenate([*starts_parts, [offset]]).astype(np.int64)
    cat = {key: np.concatenate([e[key] for e in eps]) for key in eps[0]}
    for key in ("observations", "next_observations", "actions", "rewards"):
        check_array(cat[key], key, path="<ReplayBuffer>")
    meta = _metadata("sb3_replay_buffer", None, metadata)
    meta.update(n_envs=int(buffer.n_envs), optimize_memory_usage=optimize)
    return _assemble(
        cat["observations"],
        cat["actions"],
        cat["rewards"],
        cat["next_observations"],
        cat["terminals"],
        cat["timeouts"],
        None,
        starts,
        meta,
        "<ReplayBuffer>",
    )
