"""Fixtures shared by the test files (more of the per-file copies move here as files are touched)."""

from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture
def one_thread():
    """One torch thread for the test: the test machines are shared, and at test sizes one thread is faster than
    two contended ones."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def random_transitions(n: int, obs_dim: int = 39, act_dim: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    """A D4RL-style dict of ``n`` random transitions (MetaWorld widths by default)."""
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.uniform(0, 2, n).astype(np.float32),
        "next_observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "terminals": (rng.random(n) < 0.1).astype(np.float32),
    }


@pytest.fixture
def random_data():
    """``random_transitions`` as a fixture: ``random_data(n, obs_dim=6, act_dim=3)``."""
    return random_transitions
