"""``LabelStore``: the append-only, fsync'd event log behind a labeling session.

The log (``<out>.events.jsonl``) is the source of truth. Each line is one JSON event:

- ``session``: written when a session starts (dataset fingerprint, segment length, budget, selection);
- ``plan``: pairs appended to the queue, ``[[episode_1, start_1, episode_2, start_2], ...]``; a pair's id is
  its position in the concatenated plan, so ids survive restarts;
- ``answer`` (``pair_id``, ``label``, ``mu``, ``seconds``), ``skip`` (``pair_id``) and ``undo`` (``pair_id``,
  ``undoes``): undo is recorded as its own event, never by deleting lines.

``--out`` (CSV or Parquet) is regenerated atomically from the log after every event through
``PreferenceDataset.save``, so a killed process loses nothing that was acknowledged.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError, shorten

LOG_VERSION = 1
LOG_SUFFIX = ".events.jsonl"
# label -> mu = P(second (right) segment preferred)
LABELS = {"left": 0.0, "right": 1.0, "equal": 0.5}
EVENTS = ("session", "plan", "answer", "skip", "undo")
MAX_LINE_BYTES = 1 << 24


def log_path_for(out: str | os.PathLike) -> Path:
    """The event log that sits next to ``out``: ``labels.csv`` -> ``labels.csv.events.jsonl``."""
    out = Path(out)
    return out.with_name(out.name + LOG_SUFFIX)


def dataset_fingerprint(dataset: OfflineDataset) -> dict[str, Any]:
    """The dataset's identity: sizes and ``OfflineDataset.fingerprint()`` (every row of every array, rewards
    included), the same one label files record."""
    return {
        "transitions": len(dataset),
        "episodes": dataset.n_episodes,
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "sha256": dataset.fingerprint(),
    }


def _legacy_fingerprint(dataset: OfflineDataset) -> dict[str, Any]:
    """The fingerprint of logs written before the full one (a strided sample, no rewards): read, never written."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(dataset.episode_starts, dtype=np.int64).tobytes())
    step = max(1, len(dataset) // 4096)
    h.update(np.ascontiguousarray(dataset.observations[::step], dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(dataset.actions[::step], dtype=np.float32).tobytes())
    return {
        "transitions": len(dataset),
        "episodes": dataset.n_episodes,
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "sha1": h.hexdigest(),
    }


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # not supported (e.g. Windows)
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class LabelStore:
    """Replays and appends the event log of one labels file.

    :param out: the labels file (``.csv`` or ``.parquet``) regenerated from the log after every event
    :param dataset: the dataset the pairs point into (checked against the log's fingerprint)
    :param segment_length: length of both segments of every pair
    :param force: start a new log even if ``out`` exists without one (the old ``out`` is replaced)
    :param read_only: only read the log (no lock, no writes): to inspect a session, even a running one

    A writable store holds an exclusive lock on the log until ``close()`` (or the process ends), so two sessions
    cannot write the same labels file.
    """

    def __init__(
        self,
        out: str | os.PathLike,
        dataset: OfflineDataset,
        segment_length: int = 25,
        force: bool = False,
        read_only: bool = False,
    ) -> None:
        self.out = Path(out)
        if self.out.suffix not in (".csv", ".parquet"):
            raise DataError(f"unknown labels file type {self.out.suffix!r}; use .csv or .parquet", self.out)
        self.log_path = log_path_for(self.out)
        self.dataset = dataset
        self.segment_length = int(segment_length)
        self.fingerprint = dataset_fingerprint(dataset)
        self.plan_ = np.zeros((0, 4), dtype=np.int64)
        self.answers_: dict[int, dict[str, Any]] = {}  # pair_id -> answer event, in answer order
        self.skipped_: set[int] = set()
        self.actions_: list[tuple[str, int]] = []  # active (kind, pair_id), most recent last: what undo pops
        self.sessions_: list[dict[str, Any]] = []
        self.n_events_ = 0
        self.read_only = read_only
        self.export_error_: str | None = None  # the last failed re-export of ``out`` (the log still has the event)
        self._fh: Any = None
        self._closed = False
        self._broken: str | None = None  # set when a failed write could not be undone on disk
        for path, flag in ((self.out, "--out"), (self.log_path, "label log")):
            if path.is_symlink():  # writes would land in whatever file the link points to
                raise DataError(f"is a symbolic link; give the file itself (the {flag} is rewritten in place)", path)
        if read_only:
            if not self.log_path.exists():
                raise DataError("label log not found", self.log_path)
            self._replay(repair=False)
            return
        if not self.log_path.exists() and self.out.exists() and not force:
            raise FileExistsError(
                f"{self.out} already exists but has no label log {self.log_path.name}; "
                "pass force=True (--force) to start over, or choose another --out"
            )
        if not self.log_path.exists():
            return  # a new log is created by the first append, so a session that fails to start leaves no file
        try:  # held open, with the lock, until close()
            fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0))
        except OSError as exc:
            raise DataError(f"cannot open the label log ({exc.strerror or exc})", self.log_path) from None
        self._fh = open(fd, "ab", buffering=0)
        self._lock()
        try:
            self._replay(repair=True)
        except BaseException:
            self.close()
            raise

    def _create(self) -> None:
        """Create the log (first append of a new session): exclusively, so two new sessions cannot both own it."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError as exc:
            raise DataError("another labeling session is writing this log; stop it first", self.log_path) from exc
        self._fh = open(fd, "ab", buffering=0)
        self._lock()
        _fsync_dir(self.log_path.parent)

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # Windows: no advisory lock
            return
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            self._fh.close()
            self._fh = None
            raise DataError("another labeling session is writing this log; stop it first", self.log_path) from exc

    def close(self) -> None:
        """Release the log (and its lock)."""
        self._closed = True
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ reading
    def _replay(self, repair: bool) -> None:
        """Replay every complete line (each is validated); only then, in a log that validates, drop a torn last
        line: by writing the log without it to a new file and renaming that over the log."""
        with open(self.log_path, "rb") as fh:
            raw = fh.read()
        lines = raw.split(b"\n")
        for number, line in enumerate(lines[:-1], start=1):
            if not line.strip():
                continue
            if len(line) > MAX_LINE_BYTES:
                raise DataError(f"line {number} is over {MAX_LINE_BYTES} bytes", self.log_path)
            try:
                event = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DataError(f"line {number} is not valid JSON ({exc.msg})", self.log_path) from None
            except ValueError:  # not UTF-8
                raise DataError(f"line {number} is not UTF-8 text", self.log_path) from None
            except RecursionError:
                raise DataError(f"line {number} is nested too deeply", self.log_path) from None
            try:
                self._apply(event, check_header=True)
            except DataError as exc:
                message = str(exc).removeprefix(f"field '{exc.field}': ") if exc.field else str(exc)
                raise DataError(f"line {number}: {message}", self.log_path, exc.field) from None
        torn = lines[-1] != b""  # the last write never finished (no newline): it was never acknowledged
        if torn:
            warnings.warn(f"{self.log_path}: dropping an unfinished last line ({len(lines[-1])} bytes)")
        if torn and repair:
            self._rewrite(raw[: len(raw) - len(lines[-1])])

    def _rewrite(self, data: bytes) -> None:
        """Replace the log by ``data``: a new file, fsync'd and locked, renamed over the log; then append to it."""
        tmp = self.log_path.with_name(f".{self.log_path.name}.{os.getpid()}.{time.monotonic_ns()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        new = open(fd, "ab", buffering=0)
        try:
            os.fchmod(fd, os.fstat(self._fh.fileno()).st_mode & 0o7777)
            new.write(data)
            os.fsync(fd)
            old, self._fh = self._fh, new
            self._lock()  # the new file is locked before it takes the log's name
            os.replace(tmp, self.log_path)
        except BaseException:
            new.close()
            tmp.unlink(missing_ok=True)
            raise
        old.close()
        _fsync_dir(self.log_path.parent)

    def _check_pair_id(self, pair_id: Any) -> int:
        if isinstance(pair_id, bool) or not isinstance(pair_id, int) or not 0 <= pair_id < len(self.plan_):
            raise DataError(f"pair id {pair_id!r} is not in the plan [0, {len(self.plan_)})", field="pair_id")
        return int(pair_id)

    def _apply(self, event: Any, check_header: bool = False) -> None:
        """Update the state with one event (already validated by the writer; re-checked when replaying)."""
        if not isinstance(event, dict) or event.get("event") not in EVENTS:
            raise DataError(f"expected an object with 'event' in {EVENTS}, got {str(event)[:80]!r}", field="event")
        kind = event["event"]
        if kind == "session":
            if check_header:
                self._check_session(event)
            self.sessions_.append(event)
        elif kind == "plan":
            self.plan_ = np.concatenate([self.plan_, self._check_plan(event)], axis=0)
        elif kind == "answer":
            pid = self._check_pair_id(event.get("pair_id"))
            label = event.get("label")
            if not isinstance(label, str) or label not in LABELS:
                raise DataError(f"label {shorten(label, 20)!r} is not one of {sorted(LABELS)}", field="label")
            if event.get("mu") != LABELS[label]:
                raise DataError(f"mu {shorten(repr(event.get('mu')), 20)} does not match label {label!r}", field="mu")
            seconds = event.get("seconds")
            if seconds is not None and (isinstance(seconds, bool) or not isinstance(seconds, (int, float))
                                        or not math.isfinite(seconds) or seconds < 0):
                raise DataError(f"seconds must be a finite number >= 0 or null, got {seconds!r}", field="seconds")
            if pid in self.answers_ or pid in self.skipped_:
                raise DataError(f"pair {pid} is already answered", field="pair_id")
            self.answers_[pid] = event
            self.actions_.append(("answer", pid))
        elif kind == "skip":
            pid = self._check_pair_id(event.get("pair_id"))
            if pid in self.answers_ or pid in self.skipped_:
                raise DataError(f"pair {pid} is already answered", field="pair_id")
            self.skipped_.add(pid)
            self.actions_.append(("skip", pid))
        elif kind == "undo":
            pid = self._check_pair_id(event.get("pair_id"))
            if not self.actions_ or self.actions_[-1] != (event.get("undoes"), pid):
                raise DataError(f"undo of pair {pid} does not match the last action", field="pair_id")
            undone, _ = self.actions_.pop()
            if undone == "answer":
                del self.answers_[pid]
            else:
                self.skipped_.discard(pid)
        self.n_events_ += 1

    def _check_plan(self, event: dict[str, Any]) -> np.ndarray:
        """The ``(M, 4)`` pairs of a plan event: integers naming segments that lie inside the dataset's episodes."""
        wanted = f"plan must be rows of 4 integers starting at id {len(self.plan_)}"
        rows = event.get("pairs")
        first = event.get("first_id")
        if (not isinstance(rows, list) or isinstance(first, bool) or first != len(self.plan_)
                or not all(isinstance(r, list) and len(r) == 4 for r in rows)
                or not all(isinstance(x, int) and not isinstance(x, bool) for r in rows for x in r)):
            raise DataError(wanted, field="pairs")
        lengths = [int(n) for n in self.dataset.episode_lengths]
        for i, (e1, s1, e2, s2) in enumerate(rows):
            for e, s in ((e1, s1), (e2, s2)):
                if not (0 <= e < len(lengths) and 0 <= s <= lengths[e] - self.segment_length):
                    raise DataError(f"pair {first + i}: segment ({shorten(e, 20)}, {shorten(s, 20)}) is not a "
                                    f"{self.segment_length}-step segment of this dataset", field="pairs")
        return np.asarray(rows, dtype=np.int64).reshape(-1, 4)

    def _check_session(self, event: dict[str, Any]) -> None:
        version = event.get("version")
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= LOG_VERSION:
            raise DataError(f"log version {shorten(repr(version), 20)} is not one this sb3-pref reads "
                            f"(1 to {LOG_VERSION})", field="version")
        fp = event.get("dataset")
        mine = self.fingerprint if not (isinstance(fp, dict) and "sha1" in fp) else _legacy_fingerprint(self.dataset)
        if fp != mine:
            raise DataError(
                f"the log was written for another dataset ({fp}); this one is {self.fingerprint}", field="dataset"
            )
        if event.get("segment_length") != self.segment_length:
            raise DataError(
                f"the log uses segments of {event.get('segment_length')} steps, not {self.segment_length}",
                field="segment_length",
            )

    # ------------------------------------------------------------------ writing
    def append(self, event: dict[str, Any]) -> dict[str, Any]:
        """Validate ``event`` against the state, write it with fsync, apply it, and re-export ``out``."""
        event = dict(event)
        event.setdefault("t", round(time.time(), 3))
        if self.read_only or self._closed:
            raise DataError("this store is read-only or closed", self.log_path)
        if self._broken is not None:
            raise DataError(f"a failed write could not be undone ({self._broken}); restart to resume from the log",
                            self.log_path)
        # _apply validates: it raises before anything is written; if the write fails, the state and the file are
        # rolled back, so the same event can be appended again.
        snapshot = (self.plan_, dict(self.answers_), set(self.skipped_), list(self.actions_), len(self.sessions_))
        n_events = self.n_events_
        self._apply(event)
        try:
            try:
                line = (json.dumps(event, separators=(",", ":"), allow_nan=False) + "\n").encode()
            except (TypeError, ValueError) as exc:
                raise DataError(f"event is not JSON data ({exc})", field="event") from exc
            if len(line) > MAX_LINE_BYTES:
                raise DataError(f"event of {len(line)} bytes is too large", field="event")
            if self._fh is None:
                self._create()
            fd = self._fh.fileno()
            size = os.fstat(fd).st_size
        except BaseException:
            self._rollback(snapshot, n_events)
            raise
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        except BaseException as exc:
            self._rollback(snapshot, n_events)
            try:
                os.ftruncate(fd, size)  # drop whatever part of the line got in
            except OSError as undo_exc:
                self._broken = f"{type(exc).__name__}: {exc}; then {type(undo_exc).__name__}: {undo_exc}"
                raise exc from None
            try:
                os.fsync(fd)
            except OSError:
                pass  # the next successful fsync of this file makes the truncation durable along with its own line
            raise
        if event["event"] in ("session", "answer", "undo"):
            try:
                self.export()
                self.export_error_ = None
            except Exception as exc:  # the event is on disk (the log is the record); out is rebuilt at the next one
                self.export_error_ = f"could not write {self.out} ({type(exc).__name__}: {exc}); the log has every answer"
                warnings.warn(self.export_error_)
        return event

    def _rollback(self, snapshot: tuple[Any, ...], n_events: int) -> None:
        self.plan_, self.answers_, self.skipped_, self.actions_, n_sessions = snapshot
        self.n_events_ = n_events
        del self.sessions_[n_sessions:]

    def start_session(self, **info: Any) -> dict[str, Any]:
        """Record that a (new or resumed) session starts, with the dataset fingerprint."""
        header = {"event": "session", "version": LOG_VERSION, "dataset": self.fingerprint}
        return self.append({**header, "segment_length": self.segment_length, **info})

    def add_plan(self, pairs: np.ndarray) -> np.ndarray:
        """Append pairs ``(M, 4)`` to the queue; returns their new ids."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 4)
        first = len(self.plan_)
        self.append({"event": "plan", "first_id": first, "pairs": pairs.tolist()})
        return np.arange(first, first + len(pairs))

    def answer(self, pair_id: int, label: str, seconds: float | None = None) -> dict[str, Any]:
        if label not in LABELS:
            raise DataError(f"label {label!r} is not one of {sorted(LABELS)}", field="label")
        return self.append({"event": "answer", "pair_id": pair_id, "label": label, "mu": LABELS[label], "seconds": seconds})

    def skip(self, pair_id: int) -> dict[str, Any]:
        return self.append({"event": "skip", "pair_id": pair_id})

    def undo(self) -> dict[str, Any] | None:
        """Undo the last answer or skip (recorded as an ``undo`` event); ``None`` if there is nothing to undo."""
        if not self.actions_:
            return None
        kind, pid = self.actions_[-1]
        return self.append({"event": "undo", "pair_id": pid, "undoes": kind})

    # ------------------------------------------------------------------ views
    @property
    def n_answered(self) -> int:
        return len(self.answers_)

    def pending(self) -> np.ndarray:
        """Ids of planned pairs neither answered nor skipped, in plan order (an undone pair comes back first)."""
        done = np.zeros(len(self.plan_), dtype=bool)
        done[list(self.answers_)] = True
        done[list(self.skipped_)] = True
        return np.flatnonzero(~done)

    def answer_seconds(self) -> np.ndarray:
        vals = [a.get("seconds") for a in self.answers_.values()]
        return np.asarray([v for v in vals if isinstance(v, (int, float))], dtype=np.float64)

    def preferences(self) -> PreferenceDataset:
        """The active answers (in answer order) as a ``PreferenceDataset`` bound to the dataset, source ``human``."""
        ids = np.fromiter(self.answers_, dtype=np.int64, count=len(self.answers_))
        pairs = self.plan_[ids] if len(ids) else np.zeros((0, 4), dtype=np.int64)
        mu = np.asarray([self.answers_[int(i)]["mu"] for i in ids], dtype=np.float32)
        return PreferenceDataset(
            episode_1=pairs[:, 0],
            start_1=pairs[:, 1],
            episode_2=pairs[:, 2],
            start_2=pairs[:, 3],
            mu=mu,
            length_1=self.segment_length,
            source="human",
            dataset=self.dataset,
            metadata={"label_log": os.fspath(self.log_path)},
        )

    def export(self, path: str | os.PathLike | None = None) -> Path:
        """Write the answers to ``path`` (default ``out``; CSV or Parquet by suffix), atomically."""
        return self.preferences().save(self.out if path is None else path)
