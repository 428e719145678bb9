"""The labeling page without a browser: the event log, pair selection, the HTTP API (token, validation,
resume), the notebook API and the renderers."""

from __future__ import annotations

import http.client
import json
import urllib.parse
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sb3_pref.data import OfflineDataset, PreferenceDataset
from sb3_pref.label import (
    LabelServer,
    LabelSession,
    LabelStore,
    label_with_callback,
    log_path_for,
    make_renderer,
    pair_disagreement,
    render_pair,
    select_pairs,
)
from sb3_pref.label.render import metaworld_env_name
from sb3_pref.utils import DataError

from conftest import http_request, random_walk_dataset

EP_LEN = 60


@pytest.fixture(scope="module")
def ds() -> OfflineDataset:
    return random_walk_dataset(length=EP_LEN)


def _state_of_disk(out: Path) -> tuple[bytes, bytes]:
    return log_path_for(out).read_bytes(), out.read_bytes()


# ---------------------------------------------------------------------- the event log
def test_store_log_replays_and_undo_is_recorded(ds, tmp_path):
    out = tmp_path / "labels.csv"
    store = LabelStore(out, ds)
    store.start_session(n=3)
    store.add_plan(np.array([[0, 0, 1, 5], [2, 3, 4, 10], [5, 1, 6, 2]]))
    store.answer(0, "left", 1.0)
    store.answer(1, "right", 2.0)
    store.undo()
    store.skip(1)
    store.undo()
    store.answer(1, "equal", 3.0)
    store.skip(2)
    store.close()
    lines = [json.loads(x) for x in log_path_for(out).read_text().splitlines()]
    assert [e["event"] for e in lines] == ["session", "plan", "answer", "answer", "undo", "skip", "undo", "answer", "skip"]
    again = LabelStore(out, ds)
    assert list(again.answers_) == [0, 1] and again.skipped_ == {2}
    assert [a["label"] for a in again.answers_.values()] == ["left", "equal"]
    prefs = PreferenceDataset.load(out, ds)
    np.testing.assert_array_equal(prefs.mu, [0.0, 0.5])
    np.testing.assert_array_equal(prefs.episode_2, [1, 4])
    assert set(prefs.source) == {"human"} and prefs.segment_length == 25


def test_store_drops_a_torn_last_line_but_rejects_a_corrupt_one(ds, tmp_path):
    out = tmp_path / "labels.csv"
    store = LabelStore(out, ds)
    store.start_session(n=2)
    store.add_plan(np.array([[0, 0, 1, 5], [2, 3, 4, 10]]))
    store.answer(0, "right")
    store.close()
    log = log_path_for(out)
    good = log.read_bytes()
    log.write_bytes(good + b'{"event":"answer","pair_id":1,"lab')  # killed mid-write: never acknowledged
    with pytest.warns(UserWarning, match="dropping an unfinished last line"):
        again = LabelStore(out, ds)
    assert list(again.answers_) == [0] and log.read_bytes() == good
    again.close()
    lines = good.split(b"\n")
    lines[1] = b"{not json"
    log.write_bytes(b"\n".join(lines))
    with pytest.raises(DataError, match=r"line 2 is not valid JSON"):
        LabelStore(out, ds)


def test_store_refuses_another_dataset_and_unlogged_out(ds, tmp_path):
    out = tmp_path / "labels.csv"
    with LabelStore(out, ds) as store:
        store.start_session(n=1)
    with pytest.raises(DataError, match="the log was written for another dataset"):
        LabelStore(out, random_walk_dataset(length=EP_LEN, seed=1))
    with pytest.raises(DataError, match="segments of 25 steps, not 10"):
        LabelStore(out, ds, segment_length=10)
    user = tmp_path / "mine.csv"
    user.write_text("precious\n")
    with pytest.raises(FileExistsError, match="has no label log"):
        LabelStore(user, ds)
    assert user.read_text() == "precious\n"
    with pytest.raises(DataError, match=r"unknown labels file type '\.txt'"):
        LabelStore(tmp_path / "x.txt", ds)


def test_store_rejects_invalid_events_without_writing(ds, tmp_path):
    out = tmp_path / "labels.csv"
    store = LabelStore(out, ds)
    store.start_session(n=1)
    store.add_plan(np.array([[0, 0, 1, 5]]))
    log = log_path_for(out)

    def refused(call, match):
        before, lines, events = log.read_bytes(), log.read_bytes().count(b"\n"), store.n_events_
        with pytest.raises(DataError, match=match):
            call()
        assert log.read_bytes() == before and log.read_bytes().count(b"\n") == lines and store.n_events_ == events

    refused(lambda: store.answer(7, "left"), "not in the plan")
    refused(lambda: store.answer(0, "up"), "label 'up' is not one of")
    refused(lambda: store.skip(-1), "not in the plan")
    for bad in (float("nan"), float("inf"), -1.0, "1"):
        refused(lambda bad=bad: store.answer(0, "left", bad), r"field 'seconds': seconds must be a finite number >= 0")
    refused(lambda: store.append({"event": "skip", "pair_id": 0, "x": object()}), "event is not JSON data")
    refused(lambda: store.append({"event": "plan", "first_id": 5, "pairs": [[0, 0, 1, 5]]}), "starting at id 1")
    refused(lambda: store.append({"event": "undo", "pair_id": 0, "undoes": "answer"}), "does not match the last action")
    size = len(log.read_bytes())
    store.answer(0, "left")
    after = log.read_bytes()
    assert after.count(b"\n") == 3 and json.loads(after[size:])["event"] == "answer"  # exactly one line was added
    refused(lambda: store.answer(0, "right"), "pair 0 is already answered")
    refused(lambda: store.skip(0), "pair 0 is already answered")
    assert store.n_answered == 1
    store.close()
    again = LabelStore(out, ds)
    assert list(again.answers_) == [0] and again.n_events_ == 3
    again.close()


def test_a_new_store_creates_no_file_until_the_first_event(ds, tmp_path):
    out = tmp_path / "sub" / "labels.csv"
    store = LabelStore(out, ds)
    assert not out.parent.exists()  # nothing is created by opening: a session that fails to start leaves no trace
    store.close()
    with pytest.raises(DataError, match="read-only or closed"):
        store.start_session(n=1)
    assert not out.parent.exists()
    store = LabelStore(out, ds)
    store.start_session(n=1)
    assert log_path_for(out).exists() and out.exists()
    with pytest.raises(DataError, match="another labeling session is writing this log"):
        LabelStore(out, ds)
    store.close()


def test_one_session_per_labels_file(ds, tmp_path):
    out = tmp_path / "labels.csv"
    first = LabelSession(ds, out, n=2, renderer="plot", prefetch=-1)
    with pytest.raises(DataError, match="another labeling session is writing this log"):
        LabelSession(ds, out, n=2, renderer="plot", prefetch=-1)
    peek = LabelStore(out, ds, read_only=True)  # reading a running session is fine
    assert len(peek.plan_) == 2
    with pytest.raises(DataError, match="read-only"):
        peek.skip(0)
    first.close()
    LabelSession(ds, out, n=2, renderer="plot", prefetch=-1).close()


# ---------------------------------------------------------------------- selection
def test_random_pairs_are_distinct_deterministic_and_from_train(ds):
    a = select_pairs(ds, 200, "random", seed=3)
    b = select_pairs(ds, 200, "random", seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, select_pairs(ds, 200, "random", seed=4))
    keys = {tuple(sorted([tuple(r[:2]), tuple(r[2:])])) for r in a.tolist()}
    assert len(keys) == 200
    assert set(np.concatenate([a[:, 0], a[:, 2]]).tolist()) <= set(ds.split_episodes("train").tolist())
    assert np.all(a[:, [1, 3]] + 25 <= EP_LEN)
    more = select_pairs(ds, 50, "random", seed=3, exclude=a)
    more_keys = {tuple(sorted([tuple(r[:2]), tuple(r[2:])])) for r in more.tolist()}
    assert not keys & more_keys
    with pytest.raises(DataError, match="unknown selection 'best'"):
        select_pairs(ds, 5, "best")
    with pytest.raises(DataError, match="needs a score ensemble"):
        select_pairs(ds, 5, "disagreement")


def test_disagreement_picks_the_pairs_the_ensemble_is_least_sure_about(ds, tmp_path):
    from sb3_pref.reward.ensemble import RewardEnsemble

    teacher_pairs = select_pairs(ds, 40, "random", seed=1)
    r1 = ds.segment_returns(teacher_pairs[:, 0], teacher_pairs[:, 1], 25)
    r2 = ds.segment_returns(teacher_pairs[:, 2], teacher_pairs[:, 3], 25)
    prefs = PreferenceDataset(*teacher_pairs.T, mu=(r2 > r1).astype(np.float32), dataset=ds)
    ens = RewardEnsemble("exp", n_members=4, hidden_sizes=(16, 16), n_epochs=5, random_state=0).fit(prefs)
    ens.save(tmp_path / "ens.pt")
    ens = RewardEnsemble.load(tmp_path / "ens.pt")
    chosen = select_pairs(ds, 20, "disagreement", seed=0, score_model=ens, n_candidates=400)
    baseline = select_pairs(ds, 400, "random", seed=0)  # the same candidates: the same seed draws them
    d_chosen = pair_disagreement(ds, chosen, ens)
    d_all = pair_disagreement(ds, baseline, ens)
    assert np.all(np.diff(d_chosen) <= 1e-12)  # most uncertain first
    np.testing.assert_allclose(d_chosen, np.sort(d_all)[::-1][:20], rtol=1e-6)
    assert d_chosen.mean() > 1.5 * d_all.mean()


# ---------------------------------------------------------------------- HTTP
class Client:
    def __init__(self, server: LabelServer) -> None:
        self.server = server

    def request(self, method, path, body=None, token=True, headers=None, raw_body=None, query=None):
        token = self.server.token if token is True else token
        status, payload, _ = http_request(self.server.port, method, path, token, body, raw_body, headers, query=query)
        return status, payload


@pytest.fixture()
def served(ds, tmp_path):
    out = tmp_path / "labels.csv"
    session = LabelSession(ds, out, n=4, seed=0, renderer="plot", prefetch=1)
    server = LabelServer(session).start()
    yield Client(server), out
    server.close()


def test_server_binds_to_loopback_and_needs_the_token(served):
    client, out = served
    assert client.server.host == "127.0.0.1" and client.server.url.startswith("http://127.0.0.1:")
    assert "token=" + client.server.token in client.server.url and len(client.server.token) >= 32
    before = _state_of_disk(out)
    for method, path, body in [
        ("GET", "/", None),
        ("GET", "/api/state", None),
        ("GET", "/api/segment", None),
        ("POST", "/api/answer", {"pair_id": 0, "label": "left"}),
        ("POST", "/api/skip", {"pair_id": 0}),
        ("POST", "/api/undo", {"pair_id": 0}),
    ]:
        for token in (False, "wrong-" + client.server.token):
            status, reply = client.request(method, path, body, token=token)
            assert status == 403 and "session token" in reply["error"], (method, path, token)
    assert _state_of_disk(out) == before
    status, page = client.request("GET", "/")
    assert status == 200 and b"Which segment is better?" in page


def test_malformed_requests_get_4xx_and_change_nothing(served):
    client, out = served
    status, state = client.request("GET", "/api/state")
    pid = state["pair"]["id"]
    before = _state_of_disk(out)
    cases = [
        ("POST", "/api/answer", {"pair_id": pid, "label": "up"}, {}, 400, "label must be one of"),
        ("POST", "/api/answer", {"pair_id": str(pid), "label": "left"}, {}, 400, "non-negative integer"),
        ("POST", "/api/answer", {"pair_id": -1, "label": "left"}, {}, 400, "non-negative integer"),
        ("POST", "/api/answer", {"pair_id": True, "label": "left"}, {}, 400, "non-negative integer"),
        ("POST", "/api/answer", {"pair_id": 0.5, "label": "left"}, {}, 400, "non-negative integer"),
        ("POST", "/api/answer", {"pair_id": 10**12, "label": "left"}, {}, 400, "non-negative integer"),
        ("POST", "/api/answer", {"pair_id": pid + 1, "label": "left"}, {}, 409, "is not the pair being asked"),
        ("POST", "/api/answer", {"pair_id": 999, "label": "left"}, {}, 409, "is not the pair being asked"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left", "seconds": -1}, {}, 400, "seconds must be"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left", "seconds": "1"}, {}, 400, "seconds must be"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left", "extra": 1}, {}, 400, r"unknown \['extra'\]"),
        ("POST", "/api/answer", {"pair_id": pid}, {}, 400, r"missing \['label'\]"),
        ("POST", "/api/answer", [pid, "left"], {}, 400, "must be a JSON object"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left"}, {"Content-Type": "text/plain"}, 415, "application/json"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left", "seconds": 1.0, "pad": "x" * 2000}, {}, 413, "limit"),
        ("POST", "/api/answer", {"pair_id": pid, "label": "left"}, {"Host": "evil.example:80"}, 421, "is not this server"),
        ("POST", "/api/skip", {"pair_id": pid + 1}, {}, 409, "is not the pair being asked"),
        ("POST", "/api/undo", {"pair_id": pid}, {}, 409, "nothing to undo"),
        ("GET", "/api/answer", None, {}, 405, "takes POST"),
        ("POST", "/api/state", {}, {}, 405, "takes GET"),
        ("PUT", "/api/answer", {"pair_id": pid, "label": "left"}, {}, 405, "not allowed"),
        ("GET", "/etc/passwd", None, {}, 404, "no such page"),
    ]
    for method, path, body, headers, expected, message in cases:
        status, reply = client.request(method, path, body, headers=headers)
        assert status == expected, (method, path, body, status, reply)
        assert isinstance(reply, dict) and __import__("re").search(message, reply["error"]), (reply, message)
    raw_cases = [
        ("POST", "/api/answer", b"{not json", {}, 400),
        ("POST", "/api/answer", b"\xff\xfe", {}, 400),
        ("POST", "/api/answer", b'{"pair_id": NaN, "label": "left"}', {}, 400),
    ]
    for method, path, raw, headers, expected in raw_cases:
        status, _ = client.request(method, path, raw_body=raw, headers=headers)
        assert status == expected, (raw, status)
    for query, expected in [
        ({"pair": "abc", "side": "0"}, 400),
        ({"pair": str(pid), "side": "2"}, 400),
        ({"pair": str(pid)}, 400),
        ({"pair": "5000", "side": "0"}, 404),
        ({"pair": str(pid), "side": "0", "x": "1"}, 400),
    ]:
        status, _ = client.request("GET", "/api/segment", query=query)
        assert status == expected, (query, status)
    conn = http.client.HTTPConnection("127.0.0.1", client.server.port, timeout=10)
    conn.putrequest("POST", f"/api/answer?token={client.server.token}")
    conn.putheader("Content-Type", "application/json")
    conn.endheaders()  # no Content-Length
    assert conn.getresponse().status == 411
    conn.close()
    status, _ = client.request("GET", "/api/state", query={"token": "x"}, token=False)  # token given twice is refused too
    assert status == 403
    assert _state_of_disk(out) == before
    assert client.request("GET", "/api/state")[1]["answered"] == 0
    assert client.server.errors == []


def test_answers_are_on_disk_before_the_reply_and_a_restart_resumes(ds, tmp_path, monkeypatch):
    import os

    from sb3_pref.label import server as server_module

    out = tmp_path / "labels.csv"
    session = LabelSession(ds, out, n=4, seed=5, renderer="plot", prefetch=1)
    server = LabelServer(session).start()
    client = Client(server)
    order: list[tuple] = []
    real_fsync, real_send = os.fsync, server_module._Handler.send_response

    def spy_fsync(fd):
        real_fsync(fd)
        if session.store._fh is not None and fd == session.store._fh.fileno():
            last = log_path_for(out).read_bytes().splitlines()[-1]
            order.append(("fsync", json.loads(last)["event"]))

    def spy_send(handler, code, message=None):
        order.append(("reply", urllib.parse.urlsplit(handler.path).path, int(code)))
        real_send(handler, code, message)

    monkeypatch.setattr(os, "fsync", spy_fsync)
    monkeypatch.setattr(server_module._Handler, "send_response", spy_send)
    asked = []
    for label in ("left", "right", "equal"):
        state = client.request("GET", "/api/state")[1]
        pid = state["pair"]["id"]
        status, img = client.request("GET", "/api/segment", query={"pair": pid, "side": 1})
        assert status == 200 and Image.open(__import__("io").BytesIO(img)).size == (160 * 25, 160)
        order.clear()
        status, state = client.request("POST", "/api/answer", {"pair_id": pid, "label": label, "seconds": 1.25})
        assert status == 200 and state["answered"] == len(asked) + 1
        # the answer line was fsync'd on the log before the reply was sent
        assert order.index(("fsync", "answer")) < order.index(("reply", "/api/answer", 200)), order
        asked.append(pid)
        assert len(PreferenceDataset.load(out, ds)) == len(asked)
    order.clear()
    status, state = client.request("POST", "/api/undo", {"pair_id": asked[-1]})
    assert status == 200 and state["answered"] == 2 and state["pair"]["id"] == asked[-1]
    assert order.index(("fsync", "undo")) < order.index(("reply", "/api/undo", 200)), order
    order.clear()
    status, state = client.request("POST", "/api/skip", {"pair_id": asked[-1]})
    assert status == 200 and state["skipped"] == 1 and state["mean_seconds"] == pytest.approx(1.25)
    assert order.index(("fsync", "skip")) < order.index(("reply", "/api/skip", 200)), order
    monkeypatch.undo()
    server.close()  # a hard stop writes nothing more: everything is already on disk

    session = LabelSession(ds, out, n=4, seed=5, renderer="plot", prefetch=1)
    server = LabelServer(session).start()
    client = Client(server)
    state = client.request("GET", "/api/state")[1]
    assert state["answered"] == 2 and session.resumed_answers_ == 2
    seen = set(asked)
    while not state["done"]:
        pid = state["pair"]["id"]
        assert pid not in seen
        seen.add(pid)
        state = client.request("POST", "/api/answer", {"pair_id": pid, "label": "right"})[1]
    assert state["pair"] is None and state["answered"] == 4
    assert client.request("POST", "/api/answer", {"pair_id": pid + 1, "label": "left"})[0] == 409
    server.close()
    prefs = PreferenceDataset.load(out, ds)
    np.testing.assert_array_equal(prefs.mu, [0.0, 1.0, 1.0, 1.0])
    plan = LabelStore(out, ds, read_only=True).plan_
    pairs = np.stack([prefs.episode_1, prefs.start_1, prefs.episode_2, prefs.start_2], 1)
    np.testing.assert_array_equal(pairs[:2], plan[asked[:2]])
    events = [json.loads(x)["event"] for x in log_path_for(out).read_text().splitlines()]
    assert events.count("undo") == 1 and events.count("session") == 2 and events.count("answer") == 5


@pytest.mark.parametrize("failure", ["fsync", "short write"])
def test_a_failed_write_is_a_5xx_that_changes_nothing_and_can_be_retried(ds, tmp_path, monkeypatch, failure):
    import errno
    import hashlib
    import os

    out = tmp_path / "labels.csv"
    session = LabelSession(ds, out, n=3, seed=1, renderer="plot", prefetch=0)
    server = LabelServer(session).start()
    client = Client(server)
    try:
        state = client.request("GET", "/api/state")[1]
        pid = state["pair"]["id"]
        log_fd = session.store._fh.fileno()
        files = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (out, log_path_for(out))}
        real_fsync, real_write = os.fsync, os.write
        if failure == "fsync":
            def broken(fd):
                if fd == log_fd:
                    raise OSError(errno.EIO, "Input/output error")
                real_fsync(fd)

            monkeypatch.setattr(os, "fsync", broken)
            expected, error = "OSError: [Errno 5] Input/output error", "OSError(5, 'Input/output error')"
        else:
            def broken(fd, data):
                if fd == log_fd:  # half the line reaches the file, then the disk is full
                    real_write(fd, bytes(data)[: len(data) // 2])
                    raise OSError(errno.ENOSPC, "No space left on device")
                return real_write(fd, data)

            monkeypatch.setattr(os, "write", broken)
            expected, error = "OSError: [Errno 28] No space left on device", "OSError(28, 'No space left on device')"
        status, reply = client.request("POST", "/api/answer", {"pair_id": pid, "label": "right", "seconds": 2.0})
        assert status == 500 and reply == {"error": expected}
        assert server.errors == [error]
        monkeypatch.undo()
        assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in files} == files  # no byte changed
        state = client.request("GET", "/api/state")[1]
        assert state["answered"] == 0 and state["pair"]["id"] == pid and not state["can_undo"]  # memory rolled back
        status, state = client.request("POST", "/api/answer", {"pair_id": pid, "label": "right", "seconds": 2.0})
        assert status == 200 and state["answered"] == 1  # the same answer, given again
    finally:
        server.close()
    lines = [json.loads(x) for x in log_path_for(out).read_text().splitlines()]
    assert [e["pair_id"] for e in lines if e["event"] == "answer"] == [pid]
    again = LabelStore(out, ds)
    assert list(again.answers_) == [pid] and again.answers_[pid]["label"] == "right"
    again.close()
    assert len(PreferenceDataset.load(out, ds)) == 1


def test_parquet_export_round_trips(ds, tmp_path):
    out = tmp_path / "labels.parquet"
    session = LabelSession(ds, out, n=2, renderer="plot", prefetch=-1)
    for label in ("equal", "left"):
        session.answer(session.current(), label)
    session.close()
    prefs = PreferenceDataset.load(out, ds)
    np.testing.assert_array_equal(prefs.mu, [0.5, 0.0])
    assert session.preferences().to_frame().equals(prefs.to_frame())


# ---------------------------------------------------------------------- notebook API
def test_label_with_callback_matches_the_teacher_and_resumes(ds, tmp_path):
    out = tmp_path / "cb.csv"
    calls = []

    def oracle(pair):
        calls.append(pair.pair_id)
        assert pair.observations_1.shape == (25, 3) and pair.actions_2.shape == (25, 2)
        if len(calls) == 2:
            return "skip"
        if len(calls) == 4:
            return "undo"  # undoes the third call's answer, which is then asked again
        if len(calls) == 7:
            return None  # stop early
        r1 = -np.abs(pair.observations_1[:, 0]).sum()
        r2 = -np.abs(pair.observations_2[:, 0]).sum()
        return 1.0 if r2 > r1 else 0.0

    prefs = label_with_callback(ds, oracle, out, n=6, seed=2, renderer="plot")
    assert calls[4] == calls[2]  # the undone pair comes back
    assert len(prefs) == 3
    r1 = ds.segment_returns(prefs.episode_1, prefs.start_1, 25)
    r2 = ds.segment_returns(prefs.episode_2, prefs.start_2, 25)
    np.testing.assert_array_equal(prefs.mu, (r2 > r1).astype(np.float32))
    log = LabelStore(out, ds, read_only=True)
    done_before = set(log.answers_) | log.skipped_
    later = []
    prefs = label_with_callback(ds, lambda p: later.append(p.pair_id) or "left", out, n=6, seed=2)
    assert len(prefs) == 6 and len(later) == 3 and not set(later) & done_before
    with pytest.raises(DataError, match="callback returned 'maybe'"):
        label_with_callback(ds, lambda p: "maybe", tmp_path / "bad.csv", n=1)


def test_render_pair_gif_shows_both_segments(ds, tmp_path):
    path = render_pair(ds, (0, 0, 1, 10), tmp_path / "pair.gif", width=96, height=96)
    gif = Image.open(path)
    assert gif.n_frames == 25 and gif.size == (96 * 2 + 6, 96)
    gif.seek(24)
    frame = np.asarray(gif.convert("RGB")).astype(int)
    left, right = frame[:, :96], frame[:, -96:]
    for pane in (left, right):
        red = (pane[..., 0] > 180) & (pane[..., 1] < 110) & (pane[..., 2] < 90)  # the current-position marker
        blue = (pane[..., 2] > 150) & (pane[..., 0] < 100)  # the trail so far
        assert red.sum() > 10 and blue.sum() > 10
    assert not np.array_equal(left, right)
    with pytest.raises(DataError, match=r"unknown video type '\.avi'"):
        render_pair(ds, (0, 0, 1, 10), tmp_path / "pair.avi")
    with pytest.raises(DataError, match="does not fit"):
        render_pair(ds, (0, 50, 1, 10), tmp_path / "late.gif")


def test_renderer_choice(ds):
    assert make_renderer(ds).name == "plot"
    with pytest.raises(DataError, match="no MuJoCo scene renderer for env 'random-walk'"):
        make_renderer(ds, "mujoco")
    assert metaworld_env_name("box-close") == "box-close-v3"
    assert metaworld_env_name("metaworld/Box-Close-v2") == "box-close-v3"
    assert metaworld_env_name("sweep") == "sweep-v3" and metaworld_env_name("sweep", suite="gym") is None
    assert metaworld_env_name("walker-walk") is None and metaworld_env_name("point") is None


def _osmesa_available() -> bool:
    import ctypes.util

    return ctypes.util.find_library("OSMesa") is not None


@pytest.mark.skipif(not _osmesa_available(), reason="MuJoCo offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
def test_metaworld_scene_is_replayed_exactly_and_upright(tmp_path):
    import gymnasium as gym
    import metaworld  # noqa: F401
    from metaworld.policies import ENV_POLICY_MAP

    name = "button-press-topdown-v3"
    env = gym.make("Meta-World/MT1", env_name=name, seed=7)
    policy = ENV_POLICY_MAP[name]()
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(2):
        obs, _ = env.reset()
        rec = {k: [] for k in ("observations", "actions", "rewards", "next_observations")}
        for _ in range(40):
            act = np.clip(policy.get_action(obs) + rng.normal(0, 0.3, 4), -1, 1)
            nxt, rew, *_ = env.step(act)
            for k, v in zip(rec, (obs, act, rew, nxt), strict=True):
                rec[k].append(v)
            obs = nxt
        episodes.append({k: np.asarray(v) for k, v in rec.items()} | {"terminals": np.zeros(40), "timeouts": np.zeros(40)})
    ds = OfflineDataset.from_episodes(episodes, {"env": "button-press-topdown"})
    renderer = make_renderer(ds, "mujoco", 96, 96)
    frames = renderer.render(1, 30, 5)
    assert frames.shape == (5, 96, 96, 3) and renderer.drift_[(1, 30)] < 1e-4  # the recorded states, reproduced
    assert renderer.upside_down_  # MetaWorld's corner camera is rolled 180 degrees ...
    img = frames[-1].astype(int)
    red = (img[..., 0] > 100) & (img[..., 0] > 2 * img[..., 1]) & (img[..., 0] > 2 * img[..., 2])  # the Sawyer arm
    ys, xs = np.nonzero(red)
    assert red.sum() > 200
    # ... so after the fix the arm hangs from the top and its base is on the right (the camera sits front-left
    # of the robot); a vertical flip alone would mirror it to the left.
    assert ys.mean() < 0.5 * 96 and xs.mean() > 0.5 * 96
    renderer.close()
    env.close()


def test_render_pair_mp4(ds, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg")
    import imageio.v2 as imageio

    path = render_pair(ds, (0, 0, 1, 10), tmp_path / "pair.mp4", width=96, height=96)
    reader = imageio.get_reader(path)
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 25 and frames[0].shape == (96, 2 * 96 + 6, 3)
    assert frames[0][:, :96].std() > 5 and frames[0][:, -96:].std() > 5


def test_segments_render_ahead_of_the_person(ds, tmp_path):
    session = LabelSession(ds, tmp_path / "ahead.csv", n=6, renderer="plot", prefetch=3)
    try:
        upcoming = session.upcoming()
        assert len(upcoming) == 4
        queued = dict(session.render_queue._jobs)  # nobody asked for these images: the session queued them itself
        for pid in upcoming:
            for key in session._keys(pid):
                assert key in queued
                queued[key].result(timeout=30)
        state = session.state()
        assert state["pair"]["ready"] and all(p["ready"] for p in state["next"])
        session.answer(state["pair"]["id"], "left")
        assert session.state()["pair"]["ready"]  # the next pair is there the moment the answer is in
    finally:
        session.close()


def test_callback_can_look_at_frames(ds, tmp_path):
    shapes = []

    def look(pair):
        left, right = pair.frames()
        shapes.append((left.shape, right.shape))
        return "equal"

    prefs = label_with_callback(ds, look, tmp_path / "f.csv", n=2, render=True, renderer="plot")
    assert shapes == [((25, 160, 160, 3), (25, 160, 160, 3))] * 2 and np.all(prefs.mu == 0.5)


def test_cli_errors_are_clear(ds, tmp_path, capsys):
    from sb3_pref.commands.main import main

    path = ds.save(tmp_path / "d.npz")
    base = ["label", "--dataset", str(path), "--no-browser"]
    code = main([*base, "--out", str(tmp_path / "l.csv"), "--select", "disagreement"])
    assert code == 2 and "--select disagreement needs --score-model PATH" in capsys.readouterr().err
    (tmp_path / "taken.csv").write_text("mine\n")
    code = main(["label", "--dataset", str(path), "--out", str(tmp_path / "taken.csv"), "--no-browser"])
    assert code == 2 and "has no label log" in capsys.readouterr().err
    code = main(["label", "--dataset", str(tmp_path / "none.npz"), "--out", str(tmp_path / "l.csv"), "--no-browser"])
    assert code == 2 and "file not found" in capsys.readouterr().err
    assert not (tmp_path / "l.csv").exists()


def test_the_labels_file_is_accepted_as_zoo_feedback(ds, tmp_path):
    from sb3_pref.pipeline import detect_feedback_format, load_feedback

    for name in ("zoo.csv", "zoo.parquet"):
        out = tmp_path / name
        prefs = label_with_callback(ds, lambda p: "right", out, n=3, seed=4)
        assert detect_feedback_format(out) == "native"
        loaded = load_feedback(out, ds, segment_length=25)
        assert len(loaded) == 3 and loaded.dataset is ds and np.all(loaded.mu == 1.0)
        np.testing.assert_array_equal(loaded.start_2, prefs.start_2)


@pytest.mark.skipif(not _osmesa_available(), reason="MuJoCo offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
def test_metaworld_replay_with_a_fresh_goal_each_reset():
    """As collected by sb3_pref.data.collect (and PEBBLE): the goal is redrawn at every reset, so gymnasium's double
    reset_model leaves a hidden first draw in box-close's model; the renderer fits it too."""
    from sb3_pref.envs.make import make_env

    env = make_env("box-close", seed=0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)  # with this seed the first draw matters: fitting the task vector alone leaves 1.3e-3
    rec = {k: [] for k in ("observations", "actions", "rewards", "next_observations")}
    for _ in range(110):
        act = rng.uniform(-1, 1, 4).astype(np.float32)
        nxt, rew, *_ = env.step(act)
        for k, v in zip(rec, (obs, act, rew, nxt), strict=True):
            rec[k].append(v)
        obs = nxt
    env.close()
    episode = {k: np.asarray(v) for k, v in rec.items()} | {"terminals": np.zeros(110), "timeouts": np.zeros(110)}
    ds = OfflineDataset.from_episodes([episode], {"env": "box-close", "suite": "metaworld"})
    renderer = make_renderer(ds, "mujoco", 32, 32)
    renderer.render(0, 100, 5)
    assert renderer.fit_error_ < 5e-4 and renderer.drift_[(0, 100)] < 1e-3, (renderer.fit_error_, renderer.drift_)
    renderer.close()


# ---------------------------------------------------------------------- recorded physics states (DMControl, gym MuJoCo)
DMC_TASK, DMC_STEPS, DMC_SEED = "walker-walk", 30, 3


def _needs_dm_control() -> None:
    pytest.importorskip("dm_control", reason="DMControl datasets need dm_control")
    pytest.importorskip("shimmy", reason="DMControl envs come through shimmy")


@pytest.fixture(scope="module")
def dmc_ds(tmp_path_factory) -> OfflineDataset:
    """Two 30-step random-action walker-walk episodes, collected as a user would (with their physics states)."""
    _needs_dm_control()
    import sb3_pref

    out = tmp_path_factory.mktemp("dmc") / "walker.npz"
    return sb3_pref.collect_dataset(DMC_TASK, source="policy", policy="random", n_episodes=2, seed=DMC_SEED,
                                    env_kwargs={"max_episode_steps": DMC_STEPS}, out=out, progress=False, verbose=False)


def test_dmc_collection_records_physics_states_that_a_fresh_replay_reproduces(dmc_ds, tmp_path):
    from sb3_pref.envs.physics import physics_access
    from sb3_pref.envs.make import make_env

    ds = dmc_ds
    meta = ds.metadata["physics_state"]
    assert meta["kind"] == "dm_control" and meta["layout"][:2] == [["qpos", 9], ["qvel", 9]] and meta["dim"] == 18
    assert ds.physics_states.shape == (2 * DMC_STEPS, 18) and ds.physics_states.dtype == np.float64
    again = OfflineDataset.load(ds.save(tmp_path / "again.npz"))
    np.testing.assert_array_equal(again.physics_states, ds.physics_states)
    np.testing.assert_array_equal(ds.subset(np.array([1])).physics_states, ds.physics_states[DMC_STEPS:])
    # a fresh env with the collection's seed, stepped with the recorded actions, passes through the stored states
    env = make_env(DMC_TASK, seed=DMC_SEED, max_episode_steps=DMC_STEPS)
    access = physics_access(env, "dmc")
    for ep in range(2):
        obs, _ = env.reset()
        first = int(ds.episode_starts[ep])
        for t in range(DMC_STEPS):
            np.testing.assert_array_equal(access.get_state(), ds.physics_states[first + t])
            np.testing.assert_allclose(obs, ds.observations[first + t], atol=1e-6)
            obs, *_ = env.step(ds.actions[first + t])
    env.close()


def test_a_dataset_without_physics_states_saves_and_loads_as_before(ds, tmp_path):
    import zipfile

    path = ds.save(tmp_path / "plain.npz")
    with zipfile.ZipFile(path) as zf:
        assert "physics_states.npy" not in zf.namelist()
    loaded = OfflineDataset.load(path)
    assert loaded.physics_states is None
    assert loaded.save(tmp_path / "plain2.npz").read_bytes() == path.read_bytes()
    with pytest.raises(DataError, match="physics_states"):
        OfflineDataset(**{k: getattr(ds, k) for k in ("observations", "actions", "rewards", "next_observations",
                                                      "terminals", "timeouts", "successes", "episode_starts")},
                       physics_states=np.zeros((3, 2)))


@pytest.mark.skipif(not _osmesa_available(), reason="MuJoCo offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
def test_dmc_segments_render_from_the_recorded_states(dmc_ds):
    from sb3_pref.envs.physics import physics_access
    from sb3_pref.envs.make import make_env
    from sb3_pref.label.render import PhysicsRenderer

    renderer = make_renderer(dmc_ds, "auto", 64, 64, camera="corner", quality="fast")  # corner: the CLI's default
    try:
        assert isinstance(renderer, PhysicsRenderer) and renderer.note == "" and renderer.camera_ == 0
        frames = renderer.render(1, 0, DMC_STEPS)
        assert frames.shape == (DMC_STEPS, 64, 64, 3) and frames.std() > 20
        change = np.abs(frames[1:].astype(int) - frames[:-1].astype(int)).mean(axis=(1, 2, 3))
        assert np.all(change > 0) and np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 2  # it moves
        # a fresh replay (new env, the recorded actions) renders the same frames
        env = make_env(DMC_TASK, seed=DMC_SEED, max_episode_steps=DMC_STEPS)
        access = physics_access(env, "dmc")
        env.reset()
        for t in range(DMC_STEPS):
            env.step(dmc_ds.actions[t])  # episode 0
        env.reset()
        first = int(dmc_ds.episode_starts[1])
        for t in range(DMC_STEPS):
            np.testing.assert_array_equal(renderer.render_state(access.get_state()), frames[t])
            env.step(dmc_ds.actions[first + t])
        # dm_control's own renderer (camera 0, MuJoCo's full quality) shows the same scene
        full = PhysicsRenderer(dmc_ds, DMC_TASK, 64, 64, quality="full")
        own = access.physics.render(64, 64, camera_id=0)
        mine = full.render_state(access.get_state())
        assert np.abs(own.astype(int) - mine.astype(int)).mean() < 1  # measured: identical pixels
        full.close()
        env.close()
    finally:
        renderer.close()


@pytest.mark.skipif(not _osmesa_available(), reason="MuJoCo offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
def test_physics_renderer_choice_and_fallbacks(dmc_ds, monkeypatch):
    import mujoco

    from sb3_pref.label.render import PhysicsRenderer

    stripped = dmc_ds.subset(np.arange(2))
    stripped.physics_states = None  # as collected before the states were recorded: the plot, no note
    assert make_renderer(stripped).name == "plot" and make_renderer(stripped).note == ""
    with pytest.raises(DataError, match="no MuJoCo scene renderer for env 'walker-walk'"):
        make_renderer(stripped, "mujoco")
    with pytest.raises(DataError, match="unknown camera 'nope'"):
        make_renderer(dmc_ds, "mujoco", 32, 32, camera="nope")
    r = make_renderer(dmc_ds, "mujoco", 32, 32, camera="back")
    assert isinstance(r, PhysicsRenderer) and r.camera_ == 1
    r.close()
    wrong = dmc_ds.subset(np.arange(2))
    wrong.physics_states = wrong.physics_states[:, :10]  # states of another model
    fallback = make_renderer(wrong)
    assert fallback.name == "plot" and "do not fit this env" in fallback.note

    def no_gl(*args, **kwargs):
        raise RuntimeError("no GL here")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    fallback = make_renderer(dmc_ds)
    assert fallback.name == "plot" and fallback.note.startswith("MuJoCo rendering unavailable (RuntimeError: no GL here)")
    with pytest.raises(DataError, match="MuJoCo offscreen rendering failed"):
        make_renderer(dmc_ds, "mujoco")


@pytest.mark.skipif(not _osmesa_available(), reason="MuJoCo offscreen rendering needs libosmesa6 (apt-get install libosmesa6)")
def test_gym_mujoco_collection_and_replay(tmp_path):
    import gymnasium as gym

    import sb3_pref
    from sb3_pref.label.render import PhysicsRenderer
    from sb3_pref.label.replay_check import physics_replay_drift

    try:
        gym.make("Hopper-v5").close()
    except Exception as exc:  # pragma: no cover - depends on the machine
        pytest.skip(f"gymnasium's MuJoCo envs do not load here ({exc})")
    ds = sb3_pref.collect_dataset("Hopper-v5", source="policy", policy="random", n_episodes=1, seed=0,
                                  env_kwargs={"max_episode_steps": 20}, out=tmp_path / "hopper.npz", progress=False,
                                  verbose=False)
    assert ds.metadata["physics_state"] == {"kind": "mujoco", "layout": [["qpos", 6], ["qvel", 6], ["act", 0]], "dim": 12}
    np.testing.assert_allclose(ds.physics_states[:, 1:6], ds.observations[:, :5], atol=1e-6)  # Hopper's obs: qpos[1:], qvel
    assert physics_replay_drift(ds, 0) < 1e-8
    renderer = make_renderer(ds, "auto", 48, 48)
    assert isinstance(renderer, PhysicsRenderer)
    frames = renderer.render(0, 0, int(ds.episode_lengths[0]))
    assert frames.std() > 10 and np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5
    renderer.close()
