"""Fixtures and helpers shared by the test files.

Fixtures:

- ``one_thread``: one torch thread for a test, the previous count restored afterwards; a whole file takes it
  with ``pytestmark = pytest.mark.usefixtures("one_thread")``.
- ``one_thread_module``: the same for a whole module (``usefixtures("one_thread_module")``), so that
  module-scoped fixtures that train models run on one thread too.
- ``random_data``: ``random_transitions`` as a fixture, ``random_data(n, obs_dim=6, act_dim=3)``.

Helpers (plain functions, ``from conftest import ...``; module-scoped fixtures can call them too):

- ``random_transitions(n, obs_dim=39, act_dim=4, seed=0)``: a D4RL-style dict of random transitions.
- ``linear_reward_dataset(n_episodes=20, length=50, obs_dim=6, act_dim=2, seed=0)``: random episodes whose
  reward is a linear function of the observation (test_pt, test_reward).
- ``return_prefs(ds, n, segment_length, split="train", seed=0, tie=0.0)``: random pairs labelled by their
  ground-truth segment returns, a tie where the returns differ by less than ``tie`` (test_pt, test_reward).
- ``mixed_quality_dataset(n_episodes=120, T=60, seed=0)``: episodes of mixed quality, feature 0 carries the
  reward (test_augment, test_augment_cache).
- ``random_walk_dataset(n_episodes=12, length=60, obs_dim=3, step=0.2, seed=0)``: random walks rewarded by
  -|x| (test_labeling, test_label_browser).
- ``reversed_labels(prefs)`` and ``without_dataset(prefs)``: the same pairs with mu -> 1 - mu, or not bound to
  a dataset (test_ipl, test_dppo, test_pt, test_reward).
- ``mujoco_render_problem()``: why MuJoCo cannot render offscreen here, or None (test_enjoy, test_gym_conventions).
- ``http_request(port, method, path, token=None, ...)``: one request to the labeling server, ``(status, payload,
  headers)`` (test_labeling, test_label_server); ``LabelProcess(*args)``: ``sb3-pref label`` in a subprocess
  (test_label_server, test_label_browser).
"""

from __future__ import annotations

import functools
import http.client
import json
import os
import signal
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from sb3_pref.data import OfflineDataset, PreferenceDataset


# ---------------------------------------------------------------------- torch threads
def _one_torch_thread() -> Iterator[None]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def one_thread():
    """One torch thread for the test: the test machines are shared, and at test sizes one thread is faster than
    two contended ones."""
    yield from _one_torch_thread()


@pytest.fixture(scope="module")
def one_thread_module():
    """``one_thread`` for a whole module, module-scoped fixtures included."""
    yield from _one_torch_thread()


# ---------------------------------------------------------------------- transitions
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


# ---------------------------------------------------------------------- offline datasets
def linear_reward_dataset(
    n_episodes: int = 20, length: int = 50, obs_dim: int = 6, act_dim: int = 2, seed: int = 0
) -> OfflineDataset:
    """Random episodes (no terminals or timeouts) whose reward is ``obs @ w`` for one random ``w``."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=obs_dim)
    episodes = []
    for _ in range(n_episodes):
        obs = rng.normal(size=(length, obs_dim)).astype(np.float32)
        act = rng.uniform(-1, 1, size=(length, act_dim)).astype(np.float32)
        episodes.append(
            dict(observations=obs, actions=act, rewards=obs @ w, next_observations=obs,
                 terminals=np.zeros(length), timeouts=np.zeros(length))
        )  # fmt: skip
    return OfflineDataset.from_episodes(episodes)


def mixed_quality_dataset(n_episodes: int = 120, T: int = 60, seed: int = 0) -> OfflineDataset:
    """Episodes of ``T`` steps and mixed quality: feature 0 carries the GT reward (episode level plus a random
    walk), feature 1 has a scale that differs between episodes."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n_episodes):
        obs = rng.normal(size=(T, 4)).astype(np.float32)
        obs[:, 0] = rng.uniform(-1, 1) + np.cumsum(rng.normal(0, 0.1, size=T))
        obs[:, 1] *= rng.uniform(0.1, 3.0)  # episodes where the score model is unsure (and often wrong)
        rew = 2.0 * (obs[:, 0] + 1.0)
        eps.append(dict(observations=obs, actions=rng.normal(size=(T, 2)), rewards=rew, next_observations=obs,
                        terminals=np.zeros(T), timeouts=np.zeros(T)))  # fmt: skip
    return OfflineDataset.from_episodes(eps, metadata={"env": "synthetic"})


def random_walk_dataset(
    n_episodes: int = 12, length: int = 60, obs_dim: int = 3, step: float = 0.2, seed: int = 0
) -> OfflineDataset:
    """Random walks (steps of standard deviation ``step``); the reward is -|x|, so the ground truth prefers
    segments near x = 0."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        obs = np.cumsum(rng.normal(0, step, (length, obs_dim)), axis=0).astype(np.float32)
        episodes.append(
            {
                "observations": obs,
                "actions": rng.normal(size=(length, 2)),
                "rewards": -np.abs(obs[:, 0]),
                "next_observations": obs,
                "terminals": np.zeros(length, bool),
                "timeouts": np.zeros(length, bool),
            }
        )
    return OfflineDataset.from_episodes(episodes, {"env": "random-walk"})


# ---------------------------------------------------------------------- preferences
def return_prefs(
    ds: OfflineDataset, n: int, segment_length: int, split: str = "train", seed: int = 0, tie: float = 0.0
) -> PreferenceDataset:
    """``n`` random pairs of ``split`` labelled by their ground-truth segment returns; a tie (0.5) when the
    returns differ by less than ``tie`` (never, by default)."""
    rng = np.random.default_rng(seed)
    e1, s1 = ds.sample_segments(n, segment_length, split, rng)
    e2, s2 = ds.sample_segments(n, segment_length, split, rng)
    d = ds.segment_returns(e2, s2, segment_length) - ds.segment_returns(e1, s1, segment_length)
    mu = np.where(np.abs(d) < tie, 0.5, (d > 0).astype(np.float32))
    return PreferenceDataset(e1, s1, e2, s2, mu, length_1=segment_length, dataset=ds)


def reversed_labels(prefs: PreferenceDataset) -> PreferenceDataset:
    """The same pairs, bound to the same dataset, with every label reversed (mu -> 1 - mu)."""
    return PreferenceDataset(
        prefs.episode_1, prefs.start_1, prefs.episode_2, prefs.start_2, 1.0 - prefs.mu, prefs.length_1, dataset=prefs.dataset
    )


def without_dataset(prefs: PreferenceDataset) -> PreferenceDataset:
    """The same pairs and labels, bound to no dataset."""
    return PreferenceDataset(prefs.episode_1, prefs.start_1, prefs.episode_2, prefs.start_2, prefs.mu, prefs.length_1)


# ---------------------------------------------------------------------- rendering
RENDER_PROBE = (
    "import mujoco\n"
    "model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"0.1\"/></worldbody></mujoco>')\n"
    "renderer = mujoco.Renderer(model, 16, 16)\n"
    "renderer.update_scene(mujoco.MjData(model))\n"
    "assert renderer.render().shape == (16, 16, 3)\n"
)


@functools.cache
def mujoco_render_problem() -> str | None:
    """Why MuJoCo cannot render offscreen here (MUJOCO_GL as set), or None if it can. Probed in a subprocess: a
    missing GL backend can abort the process instead of raising."""
    backend = os.environ.get("MUJOCO_GL", "")
    if backend == "osmesa":
        import ctypes.util

        if ctypes.util.find_library("OSMesa") is None:
            return "MUJOCO_GL=osmesa but libOSMesa is missing (apt-get install -y libosmesa6)"
    loaded = sys.modules.get("mujoco")
    if loaded is not None and backend and loaded.GLContext.__module__ != f"mujoco.{backend}":
        return f"mujoco was imported with the {loaded.GLContext.__module__} backend before MUJOCO_GL={backend} was set"
    try:
        probe = subprocess.run([sys.executable, "-c", RENDER_PROBE], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return f"MuJoCo offscreen rendering (MUJOCO_GL={backend!r}) did not answer within 120 s"
    if probe.returncode != 0:
        tail = (probe.stderr.split("Exception ignored")[0].strip().splitlines() or ["no output"])[-1]
        return f"MuJoCo cannot render offscreen here (MUJOCO_GL={backend!r}: {tail})"
    return None


# ---------------------------------------------------------------------- the labeling server over HTTP
def http_request(port, method, path, token=None, body=None, raw_body=None, headers=None, host="127.0.0.1", query=None):
    """One HTTP request to the labeling server: ``(status, payload (JSON decoded), headers (lower-case))``."""
    params = dict(query or {})
    if token:
        params["token"] = token
    url = path + ("?" + urllib.parse.urlencode(params) if params else "")
    conn = http.client.HTTPConnection(host, port, timeout=30)
    hdrs = {"Content-Type": "application/json"} if method == "POST" else {}
    hdrs.update(headers or {})
    data = raw_body if raw_body is not None else (None if body is None else json.dumps(body).encode())
    conn.request(method, url, body=data, headers=hdrs)
    resp = conn.getresponse()
    payload = resp.read()
    conn.close()
    if resp.getheader("Content-Type", "").startswith("application/json"):
        payload = json.loads(payload)
    return resp.status, payload, {k.lower(): v for k, v in resp.getheaders()}


class LabelProcess:
    """``sb3-pref label`` in a subprocess, as a person starts it: ``url`` (with the token), ``port``, ``token``.

    ``timeout``: seconds to wait for the URL line; ``threads``: OMP_NUM_THREADS of the process (None: inherited).
    """

    def __init__(self, *args: str, timeout: float = 60, threads: int | None = None) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if threads is not None:
            env["OMP_NUM_THREADS"] = str(threads)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sb3_pref.commands", "label", "--no-browser", *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        )  # fmt: skip
        self.lines: list[str] = []
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line.rstrip())
            if line.startswith("Labeling page: "):
                self.url = line.split(": ", 1)[1].strip()
                parts = urllib.parse.urlsplit(self.url)
                self.port, self.token = parts.port, urllib.parse.parse_qs(parts.query)["token"][0]
                return
        self.proc.kill()
        raise AssertionError("sb3-pref label did not print its URL:\n" + "\n".join(self.lines))

    def call(self, method: str, path: str, body: object = None) -> tuple[int, object]:
        status, payload, _ = http_request(self.port, method, path, self.token, body=body)
        return status, payload

    def kill(self) -> None:
        """A hard stop (SIGKILL): nothing gets a chance to flush or clean up."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
