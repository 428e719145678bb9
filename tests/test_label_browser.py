"""The labeling page driven as a person would: headless Chromium (Debian's, through Playwright) presses keys,
undoes, survives a killed server, and the labels file on disk is checked. Install with .ci/browser-deps.sh.

Set ``SB3_PREF_SCREENSHOTS=DIR`` to keep the screenshots for a look.
"""

from __future__ import annotations

import ctypes.util
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sb3_pref.data import OfflineDataset, PreferenceDataset
from sb3_pref.label import log_path_for

from conftest import LabelProcess, random_walk_dataset

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run",
]

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(sync_playwright is None, reason="needs the playwright package (run .ci/browser-deps.sh)"),
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"needs Debian's chromium at {CHROMIUM} (.ci/browser-deps.sh)"),
]


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def _keep(path: Path) -> None:
    keep = os.environ.get("SB3_PREF_SCREENSHOTS")
    if keep:
        os.makedirs(keep, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)


def _wait_ready(page, not_id: str | None = None) -> str:
    """Wait until a pair's two sprites are loaded (body[data-ready] = its id), other than ``not_id``."""
    # Selectors, not wait_for_function: the page's Content-Security-Policy (rightly) forbids string evaluation.
    sel = 'body[data-ready]:not([data-ready=""])' + (f':not([data-ready="{not_id}"])' if not_id else "")
    page.wait_for_selector(sel, state="attached", timeout=30000)
    return page.evaluate("document.body.dataset.ready")


def _freeze(page) -> None:
    """Stop the page's clock (installed with ``page.clock.install(time=0)`` before ``goto``): from here the
    animation moves only when ``_show_frame`` steps it, so a slow screenshot on a loaded machine sees the frame it
    asked for (the pause jumps both Date.now() and performance.now(), which time=0 keeps equal, ahead 1 s)."""
    page.clock.pause_at(page.evaluate("Date.now()") + 1000)


def _show_frame(page, k: int, max_steps: int = 200) -> None:
    """Step the frozen clock 100 ms (one frame at the page's 10 fps) at a time until the panes show frame ``k``."""
    for _ in range(max_steps):
        page.clock.run_for(100)
        if int(page.evaluate("Number(document.body.dataset.frame || -1)")) == k:
            return
    raise AssertionError(f"the animation never showed frame {k}")


def _pane(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _assert_shows_a_segment(pane: np.ndarray) -> None:
    assert pane.std() > 10, "the pane is blank"
    red = (pane[..., 0] > 180) & (pane[..., 1] < 110) & (pane[..., 2] < 90)  # current-position marker
    blue = (pane[..., 2] > 150) & (pane[..., 0] < 100)  # trail so far, once past the first frame
    assert red.sum() > 20 and blue.sum() > 20


def test_label_by_keys_undo_kill_resume_and_check_the_file(browser, tmp_path):
    ds = random_walk_dataset(n_episodes=10, obs_dim=2, step=0.3)
    ds_path = ds.save(tmp_path / "walks.npz")
    out = tmp_path / "labels.csv"
    args = ["--dataset", str(ds_path), "--out", str(out), "--n", "4", "--seed", "1", "--renderer", "plot"]
    server = LabelProcess(*args)
    assert server.url.startswith("http://127.0.0.1:") and "token=" in server.url
    page = browser.new_page(viewport={"width": 1000, "height": 800})
    # the animation is checked on a second view of the same pair, whose clock the test stops; the labels below are
    # timed on the first page's real clock
    view = browser.new_page(viewport={"width": 1000, "height": 800})
    view.clock.install(time=0)  # Date.now() and performance.now() from one origin
    try:
        page.goto(server.url)
        first = _wait_ready(page)
        view.goto(server.url)
        assert _wait_ready(view) == first
        _freeze(view)
        _show_frame(view, 17)
        shot = tmp_path / "label_page.png"
        view.screenshot(path=str(shot))
        _keep(shot)
        full = np.asarray(Image.open(shot).convert("RGB")).astype(int)
        assert full.shape[1] == 1000
        left, right = _pane(view.locator("#left").screenshot()), _pane(view.locator("#right").screenshot())
        _assert_shows_a_segment(left)
        _assert_shows_a_segment(right)
        assert not np.array_equal(left, right)
        # the panes animate from one clock: both change between two moments
        _show_frame(view, 3)
        left2, right2 = _pane(view.locator("#left").screenshot()), _pane(view.locator("#right").screenshot())
        assert not np.array_equal(left, left2) and not np.array_equal(right, right2)
        assert page.locator("#count").inner_text() == "0 / 4"

        answered = []
        current = first
        for key in ("ArrowLeft", "ArrowRight", "ArrowDown"):
            page.keyboard.press(key)
            answered.append(int(current))
            current = _wait_ready(page, current)
        assert page.locator("#count").inner_text() == "3 / 4"
        assert "mean" in page.locator("#timing").inner_text()
        page.keyboard.press("u")  # undo the third answer: that pair is asked again
        current = _wait_ready(page, current)
        assert int(current) == answered[-1]
        assert page.locator("#count").inner_text() == "2 / 4"
        prefs = PreferenceDataset.load(out, ds)
        np.testing.assert_array_equal(prefs.mu, [0.0, 1.0])
        events = [json.loads(x) for x in log_path_for(out).read_text().splitlines()]
        assert [e["event"] for e in events if e["event"] != "plan"] == ["session", "answer", "answer", "answer", "undo"]
        assert events[-1]["pair_id"] == answered[-1]
        assert all(0 < e["seconds"] < 60 for e in events if e["event"] == "answer")

        server.kill()
        old_url = server.url
        server = LabelProcess(*args)
        assert any("Resuming" in line and "2 of 4" in line for line in server.lines)
        assert server.url != old_url  # a new token each session
        page.goto(server.url)
        current = _wait_ready(page)
        assert int(current) == answered[-1]  # resumes at the undone pair, never re-asks an answered one
        assert page.locator("#count").inner_text() == "2 / 4"
        page.keyboard.press("=")  # equal
        current = _wait_ready(page, current)
        assert int(current) not in answered
        page.keyboard.press("ArrowRight")
        page.wait_for_selector('body[data-ready="done"]', state="attached", timeout=30000)
        assert "All 4 pairs are labeled" in page.locator("#done").inner_text()
        last = int(current)
        page.keyboard.press("u")  # undo works on the done page too: the last pair comes back
        assert int(_wait_ready(page, "done")) == last
        page.keyboard.press("ArrowRight")
        page.wait_for_selector('body[data-ready="done"]', state="attached", timeout=30000)
        old_token = old_url.split("token=", 1)[1]
        stale = server.url.split("?", 1)[0] + "api/state?token=" + old_token
        status = page.evaluate("async (u) => (await fetch(u)).status", stale)
        assert status == 403  # the killed session's token does not open the new one
    finally:
        view.close()
        page.close()
        server.stop()
    prefs = PreferenceDataset.load(out, ds)
    np.testing.assert_array_equal(prefs.mu, [0.0, 1.0, 0.5, 1.0])
    keys = {tuple(r) for r in np.stack([prefs.episode_1, prefs.start_1, prefs.episode_2, prefs.start_2], 1).tolist()}
    assert len(keys) == 4


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="MuJoCo offscreen rendering needs libosmesa6")
def test_metaworld_page_screenshot(browser, tmp_path):
    import gymnasium as gym
    import metaworld  # noqa: F401
    from metaworld.policies import ENV_POLICY_MAP

    name = "drawer-open-v3"
    env = gym.make("Meta-World/MT1", env_name=name, seed=1)
    policy = ENV_POLICY_MAP[name]()
    eps = []
    for _ in range(2):
        obs, _ = env.reset()
        rec = {k: [] for k in ("observations", "actions", "rewards", "next_observations")}
        for _ in range(30):
            act = policy.get_action(obs)
            nxt, rew, *_ = env.step(act)
            for k, v in zip(rec, (obs, act, rew, nxt), strict=True):
                rec[k].append(v)
            obs = nxt
        eps.append({k: np.asarray(v) for k, v in rec.items()} | {"terminals": np.zeros(30), "timeouts": np.zeros(30)})
    env.close()
    ds_path = OfflineDataset.from_episodes(eps, {"env": "drawer-open"}).save(tmp_path / "drawer.npz")
    server = LabelProcess("--dataset", str(ds_path), "--out", str(tmp_path / "mw.csv"), "--n", "1", "--split", "all",
                          "--segment-length", "6", "--frame-size", "120", "--renderer", "mujoco")
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    try:
        page.goto(server.url)
        _wait_ready(page)
        shot = tmp_path / "label_page_metaworld.png"
        page.screenshot(path=str(shot))
        _keep(shot)
        for side in ("#left", "#right"):
            pane = _pane(page.locator(side).screenshot())
            assert pane.std() > 20
            red = (pane[..., 0] > 100) & (pane[..., 0] > 2 * pane[..., 1]) & (pane[..., 0] > 2 * pane[..., 2])
            assert red.mean() > 0.03  # the Sawyer arm is in view
            ys, _ = np.nonzero(red)
            assert ys.mean() < 0.55 * pane.shape[0]  # upright: the arm reaches down from the top
        assert page.locator("#note").inner_text() == ""  # no fallback note
    finally:
        page.close()
        server.stop()


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="MuJoCo offscreen rendering needs libosmesa6")
def test_dmc_page_shows_the_scene_and_skips_by_key(browser, tmp_path):
    pytest.importorskip("dm_control", reason="DMControl datasets need dm_control")
    pytest.importorskip("shimmy", reason="DMControl envs come through shimmy")
    import sb3_pref
    from sb3_pref.label.render import PhysicsRenderer, make_renderer

    ds = sb3_pref.collect_dataset("walker-walk", source="policy", policy="random", n_episodes=2, seed=3,
                                  env_kwargs={"max_episode_steps": 20}, out=tmp_path / "walker.npz", progress=False,
                                  verbose=False)
    out = tmp_path / "dmc.csv"
    length, size = 6, 96
    server = LabelProcess("--dataset", str(tmp_path / "walker.npz"), "--out", str(out), "--n", "2", "--split", "all",
                          "--segment-length", str(length), "--frame-size", str(size))  # --renderer auto
    page = browser.new_page(viewport={"width": 1000, "height": 700})
    local = make_renderer(ds, "auto", size, size)
    page.clock.install(time=0)  # Date.now() and performance.now() from one origin
    try:
        assert isinstance(local, PhysicsRenderer)
        page.goto(server.url)
        first = _wait_ready(page)
        _freeze(page)
        token = server.url.split("token=", 1)[1]
        state = page.evaluate("async (u) => (await fetch(u)).json()", server.url.split("?", 1)[0] + "api/state?token=" + token)
        assert state["renderer"] == "mujoco" and state["note"] == ""
        assert page.locator("#note").inner_text() == ""
        _show_frame(page, length - 1)
        late = {side: _pane(page.locator("#" + side).screenshot()) for side in ("left", "right")}
        shot = tmp_path / "label_page_dmc.png"
        page.screenshot(path=str(shot))
        _keep(shot)
        _show_frame(page, 0)
        for side in ("left", "right"):
            pane = _pane(page.locator("#" + side).screenshot())[3:-3, 3:-3]  # inside the canvas' 3 px border
            assert pane.std() > 20
            plot_paper = (np.abs(pane - np.array([250, 250, 247])).sum(axis=2) < 12).mean()
            assert plot_paper < 0.2  # not the trajectory plot's blank paper
            assert not np.array_equal(pane, late[side][3:-3, 3:-3])  # it animates
            # the canvas shows one of the segment's own frames (JPEG-compressed, scaled up pixelated by the CSS)
            seg = state["pair"][side]
            frames = local.render(seg["episode"], seg["start"], length)
            up = [np.asarray(Image.fromarray(f).resize(pane.shape[1::-1], Image.NEAREST)).astype(int) for f in frames]
            err = [float(np.abs(pane - f).mean()) for f in up]
            other = local.render(0, 12, 1)[0]  # a frame of another segment, for scale
            far = float(np.abs(pane - np.asarray(Image.fromarray(other).resize(pane.shape[1::-1], Image.NEAREST))).mean())
            assert min(err) < 8 and min(err) < 0.4 * far, (err, far)  # measured: about 4.4 against 23
        page.clock.resume()
        page.keyboard.press("s")
        current = _wait_ready(page, first)
        assert current != first
        assert page.locator("#count").inner_text() == "0 / 2 (1 skipped)"  # a skip is not an answer
        events = [e for e in map(json.loads, log_path_for(out).read_text().splitlines()) if e["event"] != "plan"]
        assert [e["event"] for e in events] == ["session", "skip"] and events[-1]["pair_id"] == int(first)
        page.keyboard.press("ArrowLeft")
        _wait_ready(page, current)
        assert page.locator("#count").inner_text() == "1 / 2 (1 skipped)"
    finally:
        local.close()
        page.close()
        server.stop()
    prefs = PreferenceDataset.load(out, ds)
    assert len(prefs) == 1 and prefs.mu[0] == 0.0
