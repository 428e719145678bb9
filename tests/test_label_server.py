"""``sb3-pref label`` hardening (issue #13): every input is validated before a file is written, a refused answer
changes no file, IPv4/IPv6/wildcard hosts, bounded threads and timeouts, security headers, and a real SIGKILL."""

from __future__ import annotations

import hashlib
import http.client
import json
import math
import os
import re
import signal
import socket
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from sb3_pref.commands import label as label_cli
from sb3_pref.data import PreferenceDataset
from sb3_pref.label import LabelServer, LabelSession, LabelStore, log_path_for
from sb3_pref.utils import DataError

from conftest import LabelProcess, http_request as request, random_walk_dataset


# ---------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def point(tmp_path_factory):
    """A point-reach dataset on disk, as a person would pass it to ``--dataset``."""
    from sb3_pref.envs.point import make_point_dataset
    from sb3_pref.pipeline import load_dataset

    path = make_point_dataset(n_episodes=200, seed=0).save(tmp_path_factory.mktemp("data") / "point.npz")
    return path, load_dataset("", path)


def checksums(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (an absent folder: no files)."""
    if not folder.exists():
        return {}
    return {os.fspath(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def events(out: Path) -> list[dict]:
    return [json.loads(x) for x in log_path_for(out).read_text().splitlines()]




@pytest.fixture()
def busy_port():
    """A port that another socket is listening on."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    yield sock.getsockname()[1]
    sock.close()


@pytest.fixture()
def no_serving(monkeypatch):
    """``sb3-pref label`` in this process returns as soon as the page is up (or runs ``hook(session)`` first)."""
    calls = []

    def serve(server, session, args):
        calls.append(server.url)
        for hook in hooks:
            hook(session)

    hooks: list = []
    monkeypatch.setattr(label_cli, "_serve_until_stopped", serve)
    serve.calls, serve.hooks = calls, hooks
    return serve


def label_main(argv):
    from sb3_pref.commands.main import main

    return main(["label", "--no-browser", *argv])


def _n_full_test_episodes(ds) -> int:
    eps = ds.split_episodes("test")
    return int((ds.episode_lengths[eps] >= 50).sum())


# ---------------------------------------------------------------------- validate, then write
# (extra argv, the exact message after "sb3-pref label: error: "); "{busy}" is a port in use, "{pairs}" the count
BAD_STARTS = [
    (["--segment-length", "0"], "field '--segment-length': must be a positive number of steps, got 0"),
    (["--segment-length", "-3"], "field '--segment-length': must be a positive number of steps, got -3"),
    (["--segment-length", "1000"],
     "field '--segment-length': no episode in split 'train' is at least 1000 steps long (the longest has 50)"),
    (["--n", "0"], "field '--n': the labeling budget must be positive, got 0"),
    (["--n", "100000000"], "field '--n': the labeling budget must be at most 100000, got 100000000"),
    (["--n", "{pairs+1}", "--split", "test", "--segment-length", "50"],
     "field '--n': the 'test' split has only {pairs} distinct pairs of 50-step segments, fewer than the budget "
     "{pairs+1}"),
    (["--port", "99999"], "field '--port': must be in [0, 65535], got 99999"),
    (["--port", "-1"], "field '--port': must be in [0, 65535], got -1"),
    (["--port", "{busy}"],
     "field '--port': port {busy} is in use on 127.0.0.1 (Address already in use); choose another --port, or 0 for "
     "any free port"),
    (["--renderer", "mujoco"],
     "field '--renderer': mujoco renders MetaWorld tasks and datasets with recorded physics states (DMControl, "
     "gymnasium MuJoCo collected by sb3_pref.collect_dataset), and this dataset's env is 'sb3_pref/PointReach-v0' "
     "without them; use --renderer plot (or auto), or name the task with --env"),
    (["--frame-size", "0"], "field '--frame-size': must be in [16, 1024], got 0"),
    (["--frame-size", "100000"], "field '--frame-size': must be in [16, 1024], got 100000"),
    (["--prefetch", "-1"], "field '--prefetch': must be in [0, 16], got -1"),
    (["--prefetch", "1000000"], "field '--prefetch': must be in [0, 16], got 1000000"),
    (["--host", ""], "field '--host': must be an IP address or a host name, got ''"),
    (["--host", "999.1.2.3.4.invalid"], None),  # the resolver's words vary: checked by prefix below
    (["--max-threads", "0"], "field '--max-threads': must be in [1, 1024], got 0"),
    (["--timeout", "0"], "field '--timeout': must be a number of seconds in (0, 3600], got 0.0"),
    (["--timeout", "nan"], "field '--timeout': must be a number of seconds in (0, 3600], got nan"),
    (["--select", "disagreement"], "field '--score-model': --select disagreement needs --score-model PATH or "
                                   "--score-labels FILE"),
    (["--score-model", "a.pt", "--score-labels", "b.csv"], "field '--score-labels': give --score-model or "
                                                           "--score-labels, not both"),
]


def _fill(text, point_ds, busy):
    pairs = math.comb(_n_full_test_episodes(point_ds), 2)
    return text.replace("{busy}", str(busy)).replace("{pairs+1}", str(pairs + 1)).replace("{pairs}", str(pairs))


@pytest.mark.parametrize("resume", [False, True], ids=["new", "resume"])
@pytest.mark.parametrize("extra,message", BAD_STARTS, ids=[" ".join(a) or "empty" for a, _ in BAD_STARTS])
def test_a_bad_start_is_refused_before_any_file_is_written(point, tmp_path, capsys, busy_port, no_serving, extra,
                                                           message, resume):
    path, ds = point
    folder = tmp_path / "out"
    out = folder / "labels.csv"
    base = ["--dataset", str(path), "--out", str(out), "--n", "3"]
    if resume:  # an earlier session with two answers: its files must not change by a byte
        no_serving.hooks.append(lambda s: [s.answer(s.current(), "left") for _ in range(2)])
        assert label_main(base) == 0
        no_serving.hooks.clear()
        capsys.readouterr()
    before = checksums(folder)
    assert bool(before) == resume
    argv = [*base, *(_fill(a, ds, busy_port) for a in extra)]
    assert label_main(argv) == 2
    err = capsys.readouterr().err
    if message is None:
        assert err.startswith("sb3-pref label: error: field '--host': cannot resolve '999.1.2.3.4.invalid' (")
    else:
        assert err == f"sb3-pref label: error: {_fill(message, ds, busy_port)}\n"
    assert "Traceback" not in err and err.count("\n") == 1
    assert checksums(folder) == before
    # the corrected command is accepted, and writes one session header
    n_sessions = 2 if resume else 1
    assert label_main(base) == 0, capsys.readouterr().err
    log = events(out)
    assert [e["resumed"] for e in log if e["event"] == "session"] == [False, True][:n_sessions]
    assert sum(e["event"] == "answer" for e in log) == (2 if resume else 0)


def test_a_log_of_another_segment_length_is_refused_unchanged(point, tmp_path, capsys, no_serving):
    path, _ = point
    out = tmp_path / "labels.csv"
    assert label_main(["--dataset", str(path), "--out", str(out), "--n", "2"]) == 0
    before = checksums(tmp_path)
    assert label_main(["--dataset", str(path), "--out", str(out), "--n", "2", "--segment-length", "10"]) == 2
    assert capsys.readouterr().err == (
        f"sb3-pref label: error: {log_path_for(out)}: field 'segment_length': line 1: the log uses segments of 25 "
        "steps, not 10\n"
    )
    assert checksums(tmp_path) == before


def test_force_after_a_failed_start_keeps_the_old_file_until_the_start_succeeds(point, tmp_path, capsys, no_serving):
    path, _ = point
    out = tmp_path / "labels.csv"
    out.write_text("mine\n")
    assert label_main(["--dataset", str(path), "--out", str(out), "--force", "--port", "70000"]) == 2
    assert out.read_text() == "mine\n" and not log_path_for(out).exists()
    assert label_main(["--dataset", str(path), "--out", str(out), "--force", "--renderer", "mujoco"]) == 2
    assert out.read_text() == "mine\n" and not log_path_for(out).exists()
    assert label_main(["--dataset", str(path), "--out", str(out), "--force"]) == 0
    assert [e["event"] for e in events(out)] == ["session", "plan"] and out.read_text() != "mine\n"


def test_budget_and_sizes_are_checked_against_the_dataset():
    from sb3_pref.label.select import count_pairs, count_segments
    from sb3_pref.label.session import validate_options

    ds = random_walk_dataset(n_episodes=10, length=100)
    starts = count_segments(ds, 25, "train")
    assert starts == len(ds.valid_starts(25, "train")[0]) == 8 * 76
    assert count_pairs(ds, 25, "train") == starts * (starts - 1) // 2
    with pytest.raises(DataError, match=re.escape(
            "field 'frame_size': 100 frames of 1024 px make a 102400 px wide image, over the 65500 px JPEG limit")):
        validate_options(ds, n=5, segment_length=100, frame_size=1024)
    small = random_walk_dataset(n_episodes=5, length=27)  # 4 train episodes x 3 windows of 25 steps: 66 pairs
    assert count_pairs(small, 25) == 66
    with pytest.raises(DataError, match=re.escape("field 'n': the 'train' split has only 66 distinct pairs")):
        validate_options(small, n=67)


def test_every_pair_of_a_small_split_can_be_planned(tmp_path):
    from sb3_pref.label import select_pairs

    small = random_walk_dataset(n_episodes=5, length=27)
    pairs = select_pairs(small, 66, seed=0)  # random draws alone rarely find all 66: the rest are listed
    keys = {tuple(sorted([tuple(r[:2]), tuple(r[2:])])) for r in pairs.tolist()}
    assert len(keys) == 66
    session = LabelSession(small, tmp_path / "all.csv", n=66, renderer="plot", prefetch=-1)
    try:
        for _ in range(5):
            session.skip(session.current())  # skipping leaves fewer pairs than the budget: the session ends early
        while not session.done:
            session.answer(session.current(), "left")
        assert session.store.n_answered == 61 and session.exhausted_ and "no more pairs" in session.state()["note"]
    finally:
        session.close()


# ---------------------------------------------------------------------- a refused answer changes no file
@pytest.fixture()
def served(point, tmp_path):
    _, ds = point
    out = tmp_path / "labels.csv"
    session = LabelSession(ds, out, n=3, seed=0, renderer="plot", prefetch=0)
    server = LabelServer(session).start()
    yield server, out
    server.close()


LIMITS = "seconds must be a finite number in [0, 86400], got "
BAD_ANSWERS = [  # (raw JSON body with PID for the pair id, exact error)
    ('{"pair_id": PID, "label": "left", "seconds": NaN}', LIMITS + "'nan'"),
    ('{"pair_id": PID, "label": "left", "seconds": Infinity}', LIMITS + "'inf'"),
    ('{"pair_id": PID, "label": "left", "seconds": -Infinity}', LIMITS + "'-inf'"),
    ('{"pair_id": PID, "label": "left", "seconds": 1e400}', LIMITS + "'inf'"),
    ('{"pair_id": PID, "label": "left", "seconds": -0.5}', LIMITS + "'-0.5'"),
    ('{"pair_id": PID, "label": "left", "seconds": 86401}', LIMITS + "'86401'"),
    ('{"pair_id": PID, "label": "left", "seconds": true}', LIMITS + "'True'"),
    ('{"pair_id": PID, "label": "left", "seconds": "3"}', LIMITS + "'3'"),
    ('{"pair_id": PID, "label": "left", "seconds": [1]}', LIMITS + "'[1]'"),
    ('{"pair_id": PID, "label": "LEFT"}', "label must be one of ['equal', 'left', 'right'], got 'LEFT'"),
    ('{"pair_id": PID, "label": ""}', "label must be one of ['equal', 'left', 'right'], got ''"),
    ('{"pair_id": PID, "label": 0}', "label must be one of ['equal', 'left', 'right'], got '0'"),
    ('{"pair_id": PID, "label": 0.5}', "label must be one of ['equal', 'left', 'right'], got '0.5'"),
    ('{"pair_id": PID, "label": 2}', "label must be one of ['equal', 'left', 'right'], got '2'"),
    ('{"pair_id": PID, "label": null}', "label must be one of ['equal', 'left', 'right'], got 'None'"),
    ('{"pair_id": PID, "label": NaN}', "label must be one of ['equal', 'left', 'right'], got 'nan'"),
    ('{"pair_id": PID, "label": ["left"]}', "label must be one of ['equal', 'left', 'right'], got \"['left']\""),
    ('{"pair_id": NaN, "label": "left"}', "pair_id must be a non-negative integer, got 'nan'"),
    ('{"pair_id": Infinity, "label": "left"}', "pair_id must be a non-negative integer, got 'inf'"),
]


def test_refused_answers_change_no_file_and_no_state(served):
    server, out = served
    assert _wait_for(lambda: request(server.port, "GET", "/api/state", server.token)[1]["pair"]["ready"], 60)
    status, state, _ = request(server.port, "GET", "/api/state", server.token)
    pid = state["pair"]["id"]
    before = checksums(out.parent)
    for raw, message in BAD_ANSWERS:
        body = raw.replace("PID", str(pid)).encode()
        status, reply, _ = request(server.port, "POST", "/api/answer", server.token, raw_body=body)
        assert (status, reply) == (400, {"error": message}), raw
    assert checksums(out.parent) == before
    assert request(server.port, "GET", "/api/state", server.token)[1] == state
    assert server.errors == []
    status, state, _ = request(server.port, "POST", "/api/answer", server.token,
                               body={"pair_id": pid, "label": "left", "seconds": 0.75})
    assert status == 200 and state["answered"] == 1 and events(out)[-1]["seconds"] == 0.75


# ---------------------------------------------------------------------- hosts
def test_wildcard_host_listens_everywhere_and_warns(point, tmp_path, capsys, no_serving):
    path, ds = point
    pages = []
    no_serving.hooks.append(lambda s: pages.append(request(*_port_token(no_serving.calls[-1]), host="127.0.0.1")))
    assert label_main(["--dataset", str(path), "--out", str(tmp_path / "l.csv"), "--host", "0.0.0.0"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "warning: listening on every IPv4 address: other machines can reach the page (the token " \
                      "still guards it)\n"
    assert re.search(r"^Labeling page: http://127\.0\.0\.1:\d+/\?token=", cap.out, re.M)
    assert pages[0][0] == 200

    session = LabelSession(ds, tmp_path / "w.csv", n=2, renderer="plot", prefetch=-1)
    with LabelServer(session, "0.0.0.0") as server:
        assert server.wildcard and server.address == "0.0.0.0" and server.url.startswith("http://127.0.0.1:")
        ip = _a_non_loopback_ipv4()
        for host in ["127.0.0.1", "localhost", socket.gethostname()] + ([ip] if ip else []):
            assert request(server.port, "GET", "/api/state", server.token, host=host)[0] == 200, host
        for fake in ("evil.example", "10.9.8.7:1", "localhost.evil.example"):
            status, reply, _ = request(server.port, "GET", "/api/state", server.token, headers={"Host": fake})
            assert status == 421 and reply["error"] == f"Host {fake!r} is not this server"
        status, _, _ = request(server.port, "GET", "/api/state", server.token,
                               headers={"Host": f"10.9.8.7:{server.port}"})
        assert status == 200  # an IP literal cannot be a DNS-rebinding name


def _port_token(url):
    parts = urllib.parse.urlsplit(url)
    return parts.port, "GET", "/api/state", urllib.parse.parse_qs(parts.query)["token"][0]


def _a_non_loopback_ipv4():
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            ip = s.getsockname()[0]
    except OSError:
        return None
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


def _ipv6_loopback_works():
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


def test_ipv6_loopback_works_or_fails_with_one_message(point, tmp_path, capsys, no_serving):
    path, ds = point
    session = LabelSession(ds, tmp_path / "v6.csv", n=2, renderer="plot", prefetch=-1)
    if not _ipv6_loopback_works():
        with pytest.raises(DataError, match=re.escape("field '--host': cannot listen on [::1]:0 (")):
            LabelServer(session, "::1")
        session.close()
        assert label_main(["--dataset", str(path), "--out", str(tmp_path / "c.csv"), "--host", "::1"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("sb3-pref label: error: field '--host': cannot listen on [::1]:0 (") and err.count("\n") == 1
        assert not (tmp_path / "c.csv").exists()
        return
    for host in ("::1", "[::1]"):
        server = LabelServer(session, host).start()
        try:
            assert server.url == f"http://[::1]:{server.port}/?token={server.token}"
            status, state, _ = request(server.port, "GET", "/api/state", server.token, host="::1")
            assert status == 200 and state["n"] == 2
            status, _, _ = request(server.port, "GET", "/api/state", server.token, host="::1",
                                       headers={"Host": "evil.example"})
            assert status == 421
        finally:
            server.close(close_session=False)
    session.close()
    assert label_main(["--dataset", str(path), "--out", str(tmp_path / "c.csv"), "--host", "::1"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and re.search(r"^Labeling page: http://\[::1\]:\d+/\?token=", cap.out, re.M)


# ---------------------------------------------------------------------- threads and timeouts
def _read_all(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (it does after every refusal)."""
    sock.settimeout(10)
    data = b""
    while chunk := sock.recv(4096):
        data += chunk
    return data


def _wait_for(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_worker_threads_are_capped_and_idle_connections_time_out(point, tmp_path):
    _, ds = point
    session = LabelSession(ds, tmp_path / "cap.csv", n=2, renderer="plot", prefetch=-1)
    server = LabelServer(session, max_threads=3, timeout=1.0).start()
    try:
        assert server.max_threads == 3 and server.timeout == 1.0
        idle = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(3)]  # send nothing: hold a thread
        assert _wait_for(lambda: server.threads["active"] == 3)
        status, reply, headers = request(server.port, "GET", "/api/state", server.token)
        assert status == 503 and reply == {"error": "the server is busy (3 connections open); try again"}
        assert headers["retry-after"] == "1" and headers["x-content-type-options"] == "nosniff"
        assert server.threads["active"] == 3 and server.threads["refused"] >= 1
        # the idle connections are closed by the server after the timeout: recv sees the end of the stream
        t0 = time.monotonic()
        for s in idle:
            s.settimeout(10)
            assert s.recv(1024) == b""
            s.close()
        assert time.monotonic() - t0 < 5
        assert _wait_for(lambda: server.threads["active"] == 0)
        assert request(server.port, "GET", "/api/state", server.token)[0] == 200
        # a burst of 12 clients at once: never more than 3 handler threads, and every client gets an answer
        statuses = []

        def client():
            try:
                statuses.append(request(server.port, "GET", "/api/state", server.token)[0])
            except (ConnectionError, http.client.HTTPException):
                statuses.append("reset")

        burst = [threading.Thread(target=client) for _ in range(12)]
        for t in burst:
            t.start()
        for t in burst:
            t.join(30)
        assert server.threads["peak"] <= 3 and len(statuses) == 12
        assert set(statuses) <= {200, 503} and 200 in statuses  # a refused client reads its 503, no reset
        # a request whose body never arrives gets a 408 after the timeout, and changes nothing
        before = checksums(tmp_path)
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            s.sendall((f"POST /api/answer?token={server.token} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                       "Content-Type: application/json\r\nContent-Length: 40\r\n\r\n{\"pair_id\"").encode())
            reply = _read_all(s)
        assert reply.startswith(b"HTTP/1.1 408 ") and b"did not arrive within 1 s" in reply
        assert checksums(tmp_path) == before
    finally:
        server.close()
    assert server.threads["peak"] <= 3


# ---------------------------------------------------------------------- security headers
def test_security_headers_on_every_response(served):
    server, _ = served
    state = request(server.port, "GET", "/api/state", server.token)[1]
    responses = {
        "page": request(server.port, "GET", "/", server.token),
        "state": request(server.port, "GET", "/api/state", server.token),
        "segment": request(server.port, "GET", "/api/segment", server.token,
                           query={"pair": state["pair"]["id"], "side": 0}),
        "refused": request(server.port, "POST", "/api/answer", server.token, body={"pair_id": 0, "label": "up"}),
        "no token": request(server.port, "GET", "/api/state"),
    }
    for name, (_, _, headers) in responses.items():
        csp = headers["content-security-policy"]
        for directive in ("default-src 'none'", "frame-ancestors 'none'", "base-uri 'none'", "form-action 'none'",
                          "connect-src 'self'", "img-src 'self'"):
            assert directive in csp, (name, directive)
        assert headers["x-content-type-options"] == "nosniff", name
        assert headers["x-frame-options"] == "DENY", name
        assert headers["referrer-policy"] == "no-referrer", name
        assert headers["cross-origin-opener-policy"] == "same-origin", name
        assert headers["cross-origin-resource-policy"] == "same-origin", name
    for name in ("page", "state", "refused", "no token"):
        assert responses[name][2]["cache-control"] == "no-store", name
    assert responses["segment"][2]["cache-control"] == "private, max-age=3600"
    assert responses["page"][2]["content-type"] == "text/html; charset=utf-8"
    assert responses["state"][2]["content-type"] == "application/json; charset=utf-8"
    # http.server's own refusals (here: too many headers) carry the same headers, as JSON
    with socket.create_connection(("127.0.0.1", server.port)) as s:
        s.sendall(b"GET / HTTP/1.1\r\n" + b"X-A: b\r\n" * 101 + b"\r\n")
        reply = _read_all(s).decode()
    assert reply.startswith("HTTP/1.1 431 ") and "X-Content-Type-Options: nosniff" in reply
    assert "frame-ancestors 'none'" in reply and reply.endswith('{"error": "Too many headers"}')


# ---------------------------------------------------------------------- a real SIGKILL
def test_sigkill_then_restart_resumes_with_no_duplicates(point, tmp_path):
    path, ds = point
    out = tmp_path / "labels.csv"
    args = ["--dataset", str(path), "--out", str(out), "--n", "6", "--seed", "3", "--renderer", "plot",
            "--prefetch", "0"]
    proc = LabelProcess(*args, timeout=120, threads=1)
    answered = {}
    try:
        for label in ("left", "right", "equal"):
            pid = proc.call("GET", "/api/state")[1]["pair"]["id"]
            status, state = proc.call("POST", "/api/answer", {"pair_id": pid, "label": label, "seconds": 1.0})
            assert status == 200 and state["answered"] == len(answered) + 1
            answered[pid] = label
        proc.kill()  # SIGKILL: no handler runs, nothing is flushed
        assert proc.proc.returncode == -signal.SIGKILL
    finally:
        proc.stop()
    plan_before = LabelStore(out, ds, read_only=True).plan_.copy()

    proc = LabelProcess(*args, timeout=120, threads=1)
    try:
        assert f"Resuming {out}: 3 of 6 pairs already answered." in proc.lines
        status, state = proc.call("GET", "/api/state")
        assert status == 200 and state["answered"] == 3 and state["pair"]["id"] not in answered
        while not state["done"]:
            pid = state["pair"]["id"]
            assert pid not in answered
            status, state = proc.call("POST", "/api/answer", {"pair_id": pid, "label": "right"})
            assert status == 200
            answered[pid] = "right"
    finally:
        proc.stop()
    store = LabelStore(out, ds, read_only=True)
    assert list(store.answers_) == list(answered) and {k: v["label"] for k, v in store.answers_.items()} == answered
    np.testing.assert_array_equal(store.plan_[: len(plan_before)], plan_before)  # the queue survived as it was
    log = events(out)
    assert [e["event"] for e in log].count("answer") == 6 and [e["event"] for e in log].count("session") == 2
    prefs = PreferenceDataset.load(out, ds)
    keys = {tuple(r) for r in np.stack([prefs.episode_1, prefs.start_1, prefs.episode_2, prefs.start_2], 1).tolist()}
    assert len(prefs) == 6 and len(keys) == 6
    np.testing.assert_array_equal(prefs.mu, [{"left": 0.0, "right": 1.0, "equal": 0.5}[v] for v in answered.values()])


# ---------------------------------------------------------------------- a hostile label log (issue #33)
def _a_log(point, tmp_path, capsys):
    """A finished start (session + plan) in ``tmp_path/out``: (argv, out, the log's lines)."""
    path, _ = point
    out = tmp_path / "out" / "labels.csv"
    argv = ["--dataset", str(path), "--out", str(out), "--n", "3"]
    assert label_main(argv) == 0
    capsys.readouterr()
    return argv, out, log_path_for(out).read_bytes().splitlines(keepends=True)


def _edit(line: bytes, **changes) -> bytes:
    return json.dumps({**json.loads(line), **changes}).encode() + b"\n"


BAD_LOGS = [  # (the log from the good lines [session, plan], the message after "<log>: ")
    (lambda s, p: b"not json\n" + p + b'{"event": "ans', "line 1 is not valid JSON (Expecting value)"),
    (lambda s, p: _edit(s, version="1") + p, "field 'version': line 1: log version '1' is not one this sb3-pref reads "
                                             "(1 to 1)"),
    (lambda s, p: _edit(s, version=2) + p, "field 'version': line 1: log version 2 is not one this sb3-pref reads "
                                           "(1 to 1)"),
    (lambda s, p: s + _edit(p, pairs="abc"), "field 'pairs': line 2: plan must be rows of 4 integers starting at id 0"),
    (lambda s, p: s + _edit(p, pairs=[[10**30, 0, 1, 0]]),
     "field 'pairs': line 2: pair 0: segment (10000000000000000000... (11 more characters), 0) is not a 25-step "
     "segment of this dataset"),
    (lambda s, p: s + _edit(p, pairs=[[0, 40, 1, 0]]),
     "field 'pairs': line 2: pair 0: segment (0, 40) is not a 25-step segment of this dataset"),
    (lambda s, p: s + p + b"[" * 100_000 + b"]" * 100_000 + b"\n", "line 3 is nested too deeply"),
    (lambda s, p: s + p + json.dumps({"event": "answer", "pair_id": 0, "label": "left", "mu": 1.0}).encode() + b"\n",
     "field 'mu': line 3: mu 1.0 does not match label 'left'"),
    (lambda s, p: s + p + b'{"event": "skip", "pair_id": 0, "note": "caf\xe9"}\n', "line 3 is not UTF-8 text"),
]


@pytest.mark.parametrize("make,message", BAD_LOGS, ids=[m[:30] for _, m in BAD_LOGS])
def test_a_bad_log_is_refused_in_one_line_and_left_unchanged(point, tmp_path, capsys, no_serving, make, message):
    """Every line is validated before anything is written, a torn last line included: the log keeps every byte."""
    argv, out, (session, plan) = _a_log(point, tmp_path, capsys)
    log_path_for(out).write_bytes(make(session, plan))
    before = checksums(tmp_path)
    assert label_main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"sb3-pref label: error: {log_path_for(out)}: {message}\n"
    assert checksums(tmp_path) == before


def test_a_torn_last_line_of_a_good_log_is_dropped_by_a_rename(point, tmp_path, capsys, no_serving):
    argv, out, lines = _a_log(point, tmp_path, capsys)
    log = log_path_for(out)
    log.write_bytes(b"".join(lines) + b'{"event": "answer", "pair')
    inode = log.stat().st_ino
    with pytest.warns(UserWarning, match="dropping an unfinished last line"):
        assert label_main(argv) == 0
    data = log.read_bytes()
    assert data.startswith(b"".join(lines)) and b'"pair\n' not in data and b"pair{" not in data
    assert [e["event"] for e in events(out)] == ["session", "plan", "session"]
    assert log.stat().st_ino != inode  # a new file took the log's name; the old one was never cut
    assert sorted(p.name for p in log.parent.iterdir()) == ["labels.csv", log.name]  # no temp file left


@pytest.mark.parametrize("which", ["log", "out"])
def test_a_symlinked_log_or_out_is_refused(point, tmp_path, capsys, no_serving, which):
    argv, out, _ = _a_log(point, tmp_path, capsys)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    link = log_path_for(out) if which == "log" else out
    target = elsewhere / link.name
    target.write_bytes(link.read_bytes() + (b'{"torn' if which == "log" else b""))
    link.unlink()
    link.symlink_to(target)
    before = checksums(tmp_path)
    assert label_main(argv) == 2
    flag = "label log" if which == "log" else "--out"
    assert capsys.readouterr().err == (
        f"sb3-pref label: error: {link}: is a symbolic link; give the file itself (the {flag} is rewritten in place)\n")
    assert checksums(tmp_path) == before and link.is_symlink()


# ---------------------------------------------------------------------- slow clients, strict headers (issue #33)
def test_trickling_clients_are_cut_at_the_request_deadline(point, tmp_path):
    """Clients that send a byte every 0.2 s hold a slot only until the request deadline (not per recv): they get
    a 408, and a real request made after it is served."""
    _, ds = point
    session = LabelSession(ds, tmp_path / "slow.csv", n=2, renderer="plot", prefetch=-1)
    server = LabelServer(session, max_threads=2, timeout=1.0).start()
    replies: list[bytes] = []

    def trickle():
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            try:
                for byte in f"GET /api/state?token={server.token} HTTP/1.1\r\n".encode():
                    s.sendall(bytes([byte]))
                    time.sleep(0.2)
            except OSError:  # the server closed the connection at the deadline
                pass
            replies.append(_read_all(s))

    try:
        clients = [threading.Thread(target=trickle) for _ in range(2)]
        for t in clients:
            t.start()
        assert _wait_for(lambda: server.threads["active"] == 2)
        t0 = time.monotonic()
        for t in clients:
            t.join(15)
        assert time.monotonic() - t0 < 5  # cut at about 1 s, not after the 10 s the whole request line takes
        assert len(replies) == 2 and all(r.startswith(b"HTTP/1.1 408 ") for r in replies), replies
        assert all(b"the request did not arrive within 1 s" in r for r in replies)
        assert _wait_for(lambda: server.threads["active"] == 0)
        assert request(server.port, "GET", "/api/state", server.token)[0] == 200
    finally:
        server.close()


BAD_HEADERS = [  # (extra header lines, status, message)
    ("Content-Length: \u00b2\r\n", 400, "Content-Length must be a number of bytes, got '\u00b2'"),
    ("Content-Length: -5\r\n", 400, "Content-Length must be a number of bytes, got '-5'"),
    ("Content-Length: 1_0\r\n", 400, "Content-Length must be a number of bytes, got '1_0'"),
    ("Content-Length: 2\r\nContent-Length: 40\r\n", 400, "Content-Length is given more than once"),
    ("", 411, "Content-Length is required"),
]


@pytest.mark.parametrize("extra,status,message", BAD_HEADERS, ids=[m for _, _, m in BAD_HEADERS])
def test_content_length_is_parsed_strictly(served, extra, status, message):
    server, out = served
    before = checksums(out.parent)
    body = '{"pair_id": 0, "label": "left"}'
    with socket.create_connection(("127.0.0.1", server.port)) as s:
        s.sendall((f"POST /api/answer?token={server.token} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
                   f"Content-Type: application/json\r\n{extra}\r\n{body}").encode("latin-1"))  # as http.server reads it
        reply = _read_all(s)
    head, _, payload = reply.partition(b"\r\n\r\n")
    assert head.startswith(f"HTTP/1.1 {status} ".encode()), reply
    assert json.loads(payload) == {"error": message}
    assert checksums(out.parent) == before and server.errors == []


def test_an_internal_error_is_a_500_without_its_text(served, monkeypatch):
    server, _ = served

    def broken():
        raise RuntimeError("secret internal detail")

    monkeypatch.setattr(server.session, "state", broken)
    status, reply, _ = request(server.port, "GET", "/api/state", server.token)
    assert status == 500 and reply == {"error": "internal error (the server records it; see --verbose)"}
    assert server.errors == ["RuntimeError('secret internal detail')"]


@pytest.mark.parametrize("version", ["1", 1.5, None], ids=["string", "float", "null"])
def test_a_score_model_with_a_bad_version_is_one_line(point, tmp_path, capsys, no_serving, version):
    import torch

    from sb3_pref.data.teacher import ScriptedTeacher
    from sb3_pref.reward.ensemble import RewardEnsemble

    path, ds = point
    prefs = ScriptedTeacher(segment_length=5).sample(ds, 10, 5, seed=0)
    model = tmp_path / "score.pt"
    RewardEnsemble(n_members=2, n_epochs=1).fit(prefs).save(model)
    obj = torch.load(model, weights_only=True)
    torch.save({**obj, "version": version}, model)
    before = checksums(tmp_path)
    argv = ["--dataset", str(path), "--out", str(tmp_path / "l.csv"), "--select", "disagreement", "--score-model", str(model)]
    assert label_main(argv) == 2
    assert capsys.readouterr().err == (
        f"sb3-pref label: error: {model}: field 'version': must be an integer, got {version!r}\n")
    assert checksums(tmp_path) == before
