"""``LabelSession``: the labeling logic shared by the web page and ``label_with_callback``.

It owns the ``LabelStore`` (what is answered), the queue of planned pairs (what to ask next) and a
``RenderQueue`` (one worker thread rendering the next pairs' segments ahead of the person).
"""

from __future__ import annotations

import os
import threading
import time
import warnings
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.label.render import MetaWorldRenderer, PhysicsRenderer, TrajectoryRenderer, make_renderer, sprite_jpeg
from sb3_pref.label.select import SELECT_METHODS, count_pairs, select_pairs
from sb3_pref.label.store import LABELS, LabelStore
from sb3_pref.utils import DataError

Renderer = TrajectoryRenderer | MetaWorldRenderer | PhysicsRenderer
SegmentKey = tuple[int, int, int]  # (episode, start, length)
MAX_BUDGET = 100_000  # answers per session: ~80 hours at 3 s a label; keeps the plan (one log line) small
MAX_PREFETCH = 16
FRAME_SIZES = (16, 1024)
MAX_SPRITE_WIDTH = 65_500  # a segment's frames side by side in one JPEG: JPEG's size limit


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def validate_options(
    dataset: OfflineDataset,
    n: int = 50,
    segment_length: int = 25,
    split: str = "train",
    prefetch: int = 3,
    frame_size: int = 160,
    flags: bool = False,
) -> None:
    """Check a session's options against ``dataset`` before anything is written; raises ``DataError``.

    With ``flags=True`` the errors name the ``sb3-pref label`` flags (``--n``) rather than the arguments (``n``).
    """

    def field(name: str) -> str:
        return "--" + name.replace("_", "-") if flags else name

    if not _is_int(segment_length) or segment_length < 1:
        raise DataError(f"must be a positive number of steps, got {segment_length!r}", field=field("segment_length"))
    if not _is_int(n) or n < 1:
        raise DataError(f"the labeling budget must be positive, got {n!r}", field=field("n"))
    if n > MAX_BUDGET:
        raise DataError(f"the labeling budget must be at most {MAX_BUDGET}, got {n}", field=field("n"))
    if not _is_int(prefetch) or prefetch > MAX_PREFETCH or (flags and prefetch < 0):
        raise DataError(f"must be in [{0 if flags else -1}, {MAX_PREFETCH}], got {prefetch!r}", field=field("prefetch"))
    lo, hi = FRAME_SIZES
    if not _is_int(frame_size) or not lo <= frame_size <= hi:
        raise DataError(f"must be in [{lo}, {hi}], got {frame_size!r}", field=field("frame_size"))
    eps = dataset.split_episodes(split)
    longest = int(dataset.episode_lengths[eps].max()) if eps.size else 0
    if segment_length > longest:
        raise DataError(
            f"no episode in split {split!r} is at least {segment_length} steps long (the longest has {longest})",
            field=field("segment_length"),
        )
    if frame_size * segment_length > MAX_SPRITE_WIDTH:
        raise DataError(
            f"{segment_length} frames of {frame_size} px make a {frame_size * segment_length} px wide image, over "
            f"the {MAX_SPRITE_WIDTH} px JPEG limit; use a smaller --frame-size", field=field("frame_size"),
        )
    available = count_pairs(dataset, segment_length, split)
    if n > available:
        raise DataError(
            f"the {split!r} split has only {available} distinct pairs of {segment_length}-step segments, "
            f"fewer than the budget {n}", field=field("n"),
        )


class RenderQueue:
    """Renders segments to JPEG sprite sheets on one worker thread (MuJoCo contexts are not shared across threads),
    keeping the most recent ``cache_size`` results."""

    def __init__(self, renderer: Renderer, cache_size: int = 48) -> None:
        self.renderer = renderer
        self.cache_size = int(cache_size)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sb3-pref-render")
        self._jobs: OrderedDict[SegmentKey, Future[bytes]] = OrderedDict()
        self._lock = threading.Lock()
        self.render_seconds_: list[float] = []

    def _render(self, key: SegmentKey) -> bytes:
        t0 = time.perf_counter()
        data = sprite_jpeg(self.renderer.render(*key))
        self.render_seconds_.append(time.perf_counter() - t0)
        return data

    def submit(self, key: SegmentKey) -> Future[bytes]:
        """Start rendering ``key`` (no-op if queued or done); returns its future."""
        with self._lock:
            job = self._jobs.get(key)
            if job is None or (job.done() and job.exception() is not None):
                job = self._pool.submit(self._render, key)
                self._jobs[key] = job
            self._jobs.move_to_end(key)
            while len(self._jobs) > self.cache_size:
                old_key, old = next(iter(self._jobs.items()))
                if not old.done():
                    break
                del self._jobs[old_key]
            return job

    def ready(self, key: SegmentKey) -> bool:
        with self._lock:
            job = self._jobs.get(key)
        return job is not None and job.done() and job.exception() is None

    def get(self, key: SegmentKey, timeout: float | None = 120.0) -> bytes:
        return self.submit(key).result(timeout=timeout)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)  # let a render in progress finish before closing GL
        close = getattr(self.renderer, "close", None)
        if close is not None:
            close()


class LabelSession:
    """A resumable labeling session over ``dataset``, writing to ``out`` (see ``LabelStore``).

    :param n: the labeling budget (answers, not counting skips)
    :param select: ``random`` or ``disagreement`` (needs ``score_model`` with ``predict_members``)
    :param prefetch: how many upcoming pairs to render ahead (negative: render nothing in the background)
    :param renderer: ``auto``, ``plot``, ``mujoco`` or a renderer object
    :param render_options: passed to the MuJoCo renderer (``camera``, ``quality``; ``max_drift`` for MetaWorld)
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        out: str | os.PathLike,
        n: int = 50,
        select: str = "random",
        seed: int = 0,
        segment_length: int = 25,
        score_model: Any = None,
        renderer: Renderer | str = "auto",
        prefetch: int = 3,
        split: str = "train",
        force: bool = False,
        frame_size: int = 160,
        dataset_path: str | os.PathLike | None = None,
        render_options: dict[str, Any] | None = None,
    ) -> None:
        if select not in SELECT_METHODS:
            raise DataError(f"unknown selection {select!r}; expected one of {SELECT_METHODS}", field="select")
        validate_options(dataset, n, segment_length, split, prefetch,
                         frame_size if isinstance(renderer, str) else FRAME_SIZES[0])
        if select == "disagreement" and score_model is None:
            raise DataError("--select disagreement needs a score ensemble (--score-model PATH)", field="score_model")
        self.dataset = dataset
        self.n = int(n)
        self.select = select
        self.seed = int(seed)
        self.segment_length = int(segment_length)
        self.score_model = score_model
        self.prefetch = int(prefetch)
        self.split = split
        self._lock = threading.RLock()
        self.store = LabelStore(out, dataset, segment_length, force=force)
        try:
            self._start(renderer, frame_size, dataset_path, render_options)
        except BaseException:
            self.store.close()
            raise

    def _start(
        self, renderer: Renderer | str, frame_size: int, dataset_path: str | os.PathLike | None,
        render_options: dict[str, Any] | None,
    ) -> None:
        """Everything that can fail (the first plan, the renderer) happens before the first line is written."""
        resumed = len(self.store.plan_) > 0
        self.exhausted_: str | None = None
        pairs = self._pairs_to_plan()
        if isinstance(renderer, str):
            self.renderer = make_renderer(self.dataset, renderer, frame_size, frame_size, **(render_options or {}))
        else:
            self.renderer = renderer
        try:
            self.store.start_session(
                n=self.n, select=self.select, seed=self.seed, split=self.split, resumed=resumed,
                dataset_path=None if dataset_path is None else os.fspath(dataset_path),
            )
            if pairs is not None:
                self.store.add_plan(pairs)
        except BaseException:
            close = getattr(self.renderer, "close", None) if isinstance(renderer, str) else None
            if close is not None:
                close()
            raise
        self.resumed_answers_ = self.store.n_answered
        self.render_queue = RenderQueue(self.renderer)
        self._shown_at: dict[int, float] = {}
        self.warm()

    # ------------------------------------------------------------------ queue
    def _pairs_to_plan(self) -> Any:
        """The pairs to add so that the budget can be met even after skips (``None``: enough are planned).
        New batches never repeat a planned pair."""
        need = self.n - self.store.n_answered
        pending = len(self.store.pending())
        if need <= 0 or pending >= need:
            return None
        available = count_pairs(self.dataset, self.segment_length, self.split) - len(self.store.plan_)
        batch = min(max(need - pending, min(self.n, 50)), available)  # planned pairs are distinct: what is left
        if batch < need - pending:
            self.exhausted_ = f"every distinct pair of {self.segment_length}-step segments in {self.split!r} is planned"
        if batch <= 0:
            return None
        return select_pairs(
            self.dataset, batch, self.select, self.segment_length, self.split,
            seed=self.seed + len(self.store.plan_), score_model=self.score_model, exclude=self.store.plan_,
        )

    def _ensure_plan(self) -> None:
        """Plan more pairs after an answer or skip. That answer is already on disk, so running out of distinct
        pairs (after many skips) does not fail it: the session ends early instead (``exhausted_``)."""
        try:
            pairs = self._pairs_to_plan()
        except DataError as exc:
            self.exhausted_ = str(exc)
            return
        if pairs is not None:
            try:
                self.store.add_plan(pairs)
            except OSError as exc:  # rolled back in memory and on disk; the next answer or skip plans again
                warnings.warn(f"could not add pairs to the plan ({exc}); will retry")

    def _keys(self, pair_id: int) -> tuple[SegmentKey, SegmentKey]:
        e1, s1, e2, s2 = (int(x) for x in self.store.plan_[pair_id])
        return (e1, s1, self.segment_length), (e2, s2, self.segment_length)

    @property
    def done(self) -> bool:
        """The budget is answered (or every distinct pair of the split has been asked)."""
        if self.store.n_answered >= self.n:
            return True
        return self.exhausted_ is not None and len(self.store.pending()) == 0

    def upcoming(self, k: int | None = None) -> list[int]:
        """Ids of the next pairs to ask, current first (empty when the budget is spent)."""
        if self.done:
            return []
        ids = self.store.pending()
        return [int(i) for i in ids[: max(self.prefetch, 0) + 1 if k is None else k]]

    def current(self) -> int | None:
        nxt = self.upcoming(1)
        return nxt[0] if nxt else None

    def warm(self) -> None:
        """Queue rendering of the current pair, then the next ``prefetch`` ones."""
        if self.prefetch < 0:
            return
        for pid in self.upcoming():
            for key in self._keys(pid):
                self.render_queue.submit(key)

    def segment_image(self, pair_id: int, side: int, timeout: float | None = 120.0) -> bytes:
        """The JPEG sprite (frames side by side) of one side (0 left/first, 1 right/second) of a planned pair."""
        with self._lock:
            if not 0 <= pair_id < len(self.store.plan_):
                raise KeyError(f"pair id {pair_id} is not in the plan [0, {len(self.store.plan_)})")
            key = self._keys(pair_id)[side]
        return self.render_queue.get(key, timeout)

    def mark_shown(self, pair_id: int) -> None:
        self._shown_at.setdefault(pair_id, time.monotonic())

    # ------------------------------------------------------------------ actions
    def _check_current(self, pair_id: int) -> None:
        cur = self.current()
        if cur is None:
            raise StaleRequest("the labeling budget is spent; nothing is being asked")
        if pair_id != cur:
            raise StaleRequest(f"pair {pair_id} is not the pair being asked (that is pair {cur})")

    def answer(self, pair_id: int, label: str, seconds: float | None = None) -> dict[str, Any]:
        """Record ``label`` (``left``, ``right`` or ``equal``) for the current pair; written before this returns."""
        if label not in LABELS:
            raise DataError(f"label {label!r} is not one of {sorted(LABELS)}", field="label")
        with self._lock:
            self._check_current(pair_id)
            if seconds is None and pair_id in self._shown_at:
                seconds = time.monotonic() - self._shown_at[pair_id]
            event = self.store.answer(pair_id, label, None if seconds is None else round(float(seconds), 3))
            self._ensure_plan()
        self.warm()
        return event

    def skip(self, pair_id: int) -> dict[str, Any]:
        with self._lock:
            self._check_current(pair_id)
            event = self.store.skip(pair_id)
            self._ensure_plan()
        self.warm()
        return event

    def undo(self, pair_id: int | None = None) -> dict[str, Any]:
        """Undo the last answer or skip (if given, ``pair_id`` must be its pair); that pair is asked again next."""
        with self._lock:
            last = self.store.actions_[-1] if self.store.actions_ else None
            if last is None:
                raise StaleRequest("there is nothing to undo")
            if pair_id is not None and last[1] != pair_id:
                raise StaleRequest(f"the last action was on pair {last[1]}, not pair {pair_id}")
            event = self.store.undo()
            assert event is not None
        self.warm()
        return event

    # ------------------------------------------------------------------ views
    def state(self) -> dict[str, Any]:
        """What the page shows: progress, the current pair, the next pairs to preload, time per label."""
        with self._lock:
            ids = self.upcoming()
            secs = self.store.answer_seconds()
            last = self.store.actions_[-1] if self.store.actions_ else None
            pairs = []
            for pid in ids:
                k1, k2 = self._keys(pid)
                pairs.append({
                    "id": pid,
                    "left": {"episode": k1[0], "start": k1[1]},
                    "right": {"episode": k2[0], "start": k2[1]},
                    "ready": self.render_queue.ready(k1) and self.render_queue.ready(k2),
                })
            last_answer = next(reversed(self.store.answers_.values()), None) if self.store.answers_ else None
            return {
                "n": self.n,
                "answered": self.store.n_answered,
                "skipped": len(self.store.skipped_),
                "done": self.done,
                "pair": pairs[0] if pairs else None,
                "next": pairs[1:],
                "segment_length": self.segment_length,
                "frame_size": [int(self.renderer.width), int(self.renderer.height)],
                "can_undo": last is not None,
                "undo_hint": None if last is None else {"kind": last[0], "pair_id": last[1]},
                "last_seconds": None if last_answer is None else last_answer.get("seconds"),
                "mean_seconds": float(secs.mean()) if secs.size else None,
                "renderer": self.renderer.name,
                "note": "; ".join(x for x in (
                    getattr(self.renderer, "note", ""), self.store.export_error_,
                    None if self.exhausted_ is None else f"no more pairs to ask ({self.exhausted_})",
                ) if x),
                "out": os.fspath(self.store.out),
            }

    def preferences(self) -> PreferenceDataset:
        return self.store.preferences()

    @property
    def out(self) -> Path:
        return self.store.out

    def close(self) -> None:
        """Stop rendering and release the labels file (everything is already on disk)."""
        self.render_queue.close()
        self.store.close()


class StaleRequest(Exception):
    """An action names a pair that is not the one being asked (e.g. a second tab, a double key press)."""
