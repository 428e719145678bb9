"""``LabelServer``: the labeling page on a standard-library ``ThreadingHTTPServer``, bound to 127.0.0.1.

IPv4 and IPv6 addresses (``::1``, ``::``) and host names are accepted as ``host``; ``0.0.0.0`` / ``::`` listen on
every address. At most ``max_threads`` connections are served at once (one more gets a 503 and is closed), and
each request must arrive whole within ``timeout`` seconds (one deadline per request, not per ``recv``: a client that
trickles a byte a second gets a 408), so idle or slow clients cannot hold the server. Headers are parsed strictly:
a duplicate or non-numeric ``Content-Length`` is a 400. A server-side error is a 500 that does not show its text
(a failed log write, an OSError, does).

Every request must carry the session token (``?token=...``; compared in constant time). Requests are
validated before anything changes: the Host header, the path, the query parameters, the body size,
its content type, its JSON shape, the pair id and the label. A malformed request gets a 4xx answer
with a JSON ``{"error": ...}`` and changes nothing.

Routes: ``GET /`` (the page), ``GET /api/state``, ``GET /api/segment?pair=ID&side=0|1`` (a JPEG sprite of the
segment's frames), ``POST /api/answer`` ``{"pair_id", "label", "seconds"}``, ``POST /api/skip`` ``{"pair_id"}``,
``POST /api/undo`` ``{"pair_id"}`` (the pair of the last answer or skip).
"""

from __future__ import annotations

import errno
import hmac
import io
import ipaddress
import json
import math
import operator
import secrets
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

from sb3_pref.label.page import PAGE
from sb3_pref.label.session import LabelSession, StaleRequest
from sb3_pref.label.store import LABELS
from sb3_pref.utils import DataError

MAX_BODY = 1024
MAX_PAIR_ID = 2**31 - 1
MAX_SECONDS = 24 * 3600.0
MAX_THREADS = 16  # connections served at once (a browser opens about 6)
TIMEOUT = 30.0  # seconds a connection may sit idle or stall mid-request
# route -> (method, allowed query keys besides token, body schema {key: required})
ROUTES: dict[str, tuple[str, frozenset[str], dict[str, bool] | None]] = {
    "/": ("GET", frozenset(), None),
    "/api/state": ("GET", frozenset(), None),
    "/api/segment": ("GET", frozenset({"pair", "side"}), None),
    "/api/answer": ("POST", frozenset(), {"pair_id": True, "label": True, "seconds": False}),
    "/api/skip": ("POST", frozenset(), {"pair_id": True}),
    "/api/undo": ("POST", frozenset(), {"pair_id": True}),
}
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Permissions-Policy": "camera=(), microphone=(), geolocation=()",
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self'; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
}


class BadRequest(Exception):
    """A request to refuse: carries the HTTP status and the message returned as JSON."""

    def __init__(self, status: HTTPStatus, message: str) -> None:
        super().__init__(message)
        self.status = status


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _pair_id(value: Any, name: str = "pair_id", from_query: bool = False) -> int:
    """A JSON integer (body) or a string of digits (query) in [0, 2**31)."""
    if from_query and isinstance(value, str):
        if not (value.isascii() and value.isdigit()) or len(value) > 10:
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"{name} must be a non-negative integer, got {value[:20]!r}")
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_PAIR_ID:
        raise BadRequest(HTTPStatus.BAD_REQUEST, f"{name} must be a non-negative integer, got {str(value)[:20]!r}")
    return value


class _Deadline(io.RawIOBase):
    """The connection's input with one deadline per request (not per ``recv``): a client that trickles a byte at a
    time still has to finish its request within the timeout. ``received`` counts the request's bytes so far."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.deadline = math.inf
        self.received = 0
        self.expired = False

    def start(self, seconds: float) -> None:
        self.deadline, self.received, self.expired = time.monotonic() + seconds, 0, False

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            self.expired = True
            raise TimeoutError("request deadline passed")
        self.sock.settimeout(left)
        try:
            n = self.sock.recv_into(buffer)
        except TimeoutError:
            self.expired = True
            raise
        self.received += n
        return n


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    server_version = "sb3-pref-label"
    disable_nagle_algorithm = True  # headers and body go out as two writes: do not hold the second for an ACK
    sys_version = ""

    # ------------------------------------------------------------------ plumbing
    def setup(self) -> None:
        self.timeout = self.server.request_timeout  # StreamRequestHandler applies it to the socket
        super().setup()
        self._input = _Deadline(self.connection)
        self.rfile = io.BufferedReader(self._input)

    def handle_one_request(self) -> None:
        """One request within one deadline; a request begun but not finished by then gets a 408 (a keep-alive
        connection that sends nothing more is closed without a word)."""
        self._input.start(self.server.request_timeout)
        self._replied = False
        super().handle_one_request()  # http.server closes the connection on a timeout while reading the head
        if self._input.expired and self._input.received and not self._replied:
            self.close_connection = True
            self.command, self.request_version = None, "HTTP/1.1"
            self.requestline = getattr(self, "requestline", "")
            try:
                self._timed_out()
            except OSError:
                pass

    def _timed_out(self) -> None:
        self._refuse(HTTPStatus.REQUEST_TIMEOUT, f"the request did not arrive within {self.server.request_timeout:g} s")

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """http.server's own refusals (bad request line, headers too long...) as JSON, with the same headers."""
        try:
            status = HTTPStatus(code)
        except ValueError:
            status = HTTPStatus.BAD_REQUEST
        self._refuse(status, message or status.phrase)

    def log_message(self, format: str, *args: Any) -> None:  # http.server's signature
        if self.server.verbose:
            super().log_message(format, *args)

    def _send(self, status: HTTPStatus, body: bytes, content_type: str, cache: str = "no-store") -> None:
        self._replied = True
        self.connection.settimeout(self.server.request_timeout)  # the reply gets its own time to be read
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        if self.close_connection:
            self.send_header("Connection", "close")
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        if getattr(self, "command", None) != "HEAD":
            self.wfile.write(body)

    def _json(self, status: HTTPStatus, obj: Any) -> None:
        self._send(status, json.dumps(obj, allow_nan=False).encode(), "application/json; charset=utf-8")

    def _refuse(self, status: HTTPStatus, message: str) -> None:
        self.close_connection = True  # an unread body must not be parsed as the next request
        self._json(status, {"error": message})

    def _handle(self) -> None:
        try:
            self._dispatch()
        except BadRequest as exc:
            self._refuse(exc.status, str(exc))
        except StaleRequest as exc:
            self._refuse(HTTPStatus.CONFLICT, str(exc))
        except (DataError, KeyError) as exc:
            self._refuse(HTTPStatus.BAD_REQUEST, str(exc.args[0] if exc.args else exc))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except TimeoutError:  # the body did not arrive (or the reply was not read) within the request deadline
            self.close_connection = True
            try:
                self._timed_out()
            except OSError:
                pass
        except Exception as exc:  # a bug or a failed render: recorded in server.errors, not shown to the client
            self.server.errors.append(repr(exc))
            # a failed write of the log (a full disk) is the labeler's to know; any other error's text stays here
            shown = f"OSError: {exc}" if isinstance(exc, OSError) else "internal error (the server records it; see --verbose)"
            self._refuse(HTTPStatus.INTERNAL_SERVER_ERROR, shown)
            if self.server.verbose:
                self.log_error("internal error: %r", exc)

    do_GET = do_POST = _handle

    def _method_not_allowed(self) -> None:
        self._refuse(HTTPStatus.METHOD_NOT_ALLOWED, f"method {self.command} is not allowed")

    do_PUT = do_DELETE = do_PATCH = do_HEAD = do_OPTIONS = _method_not_allowed

    # ------------------------------------------------------------------ validation
    def _check_host(self) -> None:
        """The Host header must name this server (against DNS rebinding). On a wildcard address (0.0.0.0, ::) any
        IP literal is accepted too: a rebinding attack needs a domain name."""
        host = self.headers.get("Host", "")
        if host in self.server.allowed_hosts:
            return
        if self.server.wildcard:
            name, _, port = host.rpartition(":")
            try:
                ipaddress.ip_address(name[1:-1] if name.startswith("[") and name.endswith("]") else name)
            except ValueError:
                pass
            else:
                if port == str(self.server.server_address[1]):
                    return
        raise BadRequest(HTTPStatus.MISDIRECTED_REQUEST, f"Host {host[:60]!r} is not this server")

    def _query(self, allowed: frozenset[str]) -> dict[str, str]:
        parts = urlsplit(self.path)
        try:
            raw = parse_qs(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query), max_num_fields=8)
        except ValueError as exc:
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"malformed query string ({exc})") from exc
        token = raw.pop("token", [""])
        if len(token) != 1 or not hmac.compare_digest(token[0].encode(), self.server.token.encode()):
            raise BadRequest(HTTPStatus.FORBIDDEN, "missing or wrong session token: open the URL printed by sb3-pref label")
        unknown = sorted(set(raw) - allowed)
        if unknown:
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"unknown query parameters {unknown}")
        if any(len(v) != 1 for v in raw.values()):
            raise BadRequest(HTTPStatus.BAD_REQUEST, "query parameters must not repeat")
        return {k: v[0] for k, v in raw.items()}

    def _body(self, schema: dict[str, bool]) -> dict[str, Any]:
        if self.headers.get("Transfer-Encoding"):
            raise BadRequest(HTTPStatus.LENGTH_REQUIRED, "chunked bodies are not accepted; send Content-Length")
        lengths = self.headers.get_all("Content-Length") or []
        if not lengths:
            raise BadRequest(HTTPStatus.LENGTH_REQUIRED, "Content-Length is required")
        if len(lengths) > 1:
            raise BadRequest(HTTPStatus.BAD_REQUEST, "Content-Length is given more than once")
        length = lengths[0].strip()
        if not (length.isascii() and length.isdigit()) or len(length) > 9:  # no sign, no "1_0", no "²"
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"Content-Length must be a number of bytes, got {length[:20]!r}")
        if int(length) > MAX_BODY:
            raise BadRequest(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body of {length} bytes is over the {MAX_BODY}-byte limit")
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise BadRequest(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, f"Content-Type must be application/json, got {ctype!r}")
        raw = self.rfile.read(int(length))
        try:
            body = json.loads(raw.decode("utf-8"), parse_constant=float)  # NaN, Infinity: refused by the field checks
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"body is not valid JSON ({exc})") from exc
        if not isinstance(body, dict):
            raise BadRequest(HTTPStatus.BAD_REQUEST, "body must be a JSON object")
        unknown = sorted(set(body) - set(schema))
        missing = sorted(k for k, req in schema.items() if req and k not in body)
        if unknown or missing:
            raise BadRequest(HTTPStatus.BAD_REQUEST, f"body fields: unknown {unknown}, missing {missing}")
        return body

    def _dispatch(self) -> None:
        self._check_host()
        route = urlsplit(self.path).path
        if route == "/favicon.ico" and self.command == "GET":  # asked for by every browser; holds nothing
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon", cache="max-age=86400")
            return
        if route not in ROUTES:
            raise BadRequest(HTTPStatus.NOT_FOUND, f"no such page {route[:60]!r}")
        method, allowed, schema = ROUTES[route]
        if self.command != method:
            raise BadRequest(HTTPStatus.METHOD_NOT_ALLOWED, f"{route} takes {method}, not {self.command}")
        query = self._query(allowed)
        session = self.server.session
        if session is None:
            raise BadRequest(HTTPStatus.SERVICE_UNAVAILABLE, "the labeling session is still starting")
        if route == "/":
            self._send(HTTPStatus.OK, PAGE.encode(), "text/html; charset=utf-8")
        elif route == "/api/state":
            self._json(HTTPStatus.OK, session.state())
        elif route == "/api/segment":
            if set(query) != {"pair", "side"}:
                raise BadRequest(HTTPStatus.BAD_REQUEST, "segment needs pair= and side=")
            pid = _pair_id(query["pair"], "pair", from_query=True)
            if query["side"] not in ("0", "1"):
                raise BadRequest(HTTPStatus.BAD_REQUEST, f"side must be 0 or 1, got {query['side'][:10]!r}")
            try:
                data = session.segment_image(pid, int(query["side"]))
            except KeyError as exc:
                raise BadRequest(HTTPStatus.NOT_FOUND, str(exc.args[0])) from exc
            if pid == session.current():
                session.mark_shown(pid)
            self._send(HTTPStatus.OK, data, "image/jpeg", cache="private, max-age=3600")
        else:
            assert schema is not None
            body = self._body(schema)
            pid = _pair_id(body["pair_id"])
            if route == "/api/answer":
                label = body["label"]
                if not isinstance(label, str) or label not in LABELS:
                    raise BadRequest(HTTPStatus.BAD_REQUEST, f"label must be one of {sorted(LABELS)}, got {str(label)[:20]!r}")
                seconds = body.get("seconds")
                if seconds is not None:
                    ok = isinstance(seconds, (int, float)) and not isinstance(seconds, bool)
                    if not ok or not math.isfinite(seconds) or not 0 <= seconds <= MAX_SECONDS:
                        got = str(seconds)[:20]
                        raise BadRequest(HTTPStatus.BAD_REQUEST,
                                         f"seconds must be a finite number in [0, {MAX_SECONDS:.0f}], got {got!r}")
                session.answer(pid, label, seconds)
            elif route == "/api/skip":
                session.skip(pid)
            else:
                session.undo(pid)
            self._json(HTTPStatus.OK, session.state())


class _Server(ThreadingHTTPServer):
    """A ``ThreadingHTTPServer`` with at most ``max_threads`` handler threads (a connection over the cap gets a
    503 from the accepting thread and is closed) and a socket timeout per connection."""

    daemon_threads = True
    allow_reuse_address = True

    session: LabelSession | None
    token: str
    allowed_hosts: set[str]
    wildcard: bool
    verbose: bool
    errors: list[str]

    def __init__(self, address: tuple[Any, ...], family: socket.AddressFamily, max_threads: int, timeout: float) -> None:
        self.address_family = family
        self.max_threads = int(max_threads)
        self.request_timeout = float(timeout)
        self._slots = threading.BoundedSemaphore(self.max_threads)
        self._count_lock = threading.Lock()
        self.active_threads = 0
        self.peak_threads = 0
        self.busy_refusals = 0
        super().__init__(address, _Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            self.busy_refusals += 1
            self._refuse_busy(request)
            self.shutdown_request(request)
            return
        with self._count_lock:
            self.active_threads += 1
            self.peak_threads = max(self.peak_threads, self.active_threads)
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release()

    def _release(self) -> None:
        with self._count_lock:
            self.active_threads -= 1
        self._slots.release()

    def _refuse_busy(self, request: socket.socket) -> None:
        body = json.dumps({"error": f"the server is busy ({self.max_threads} connections open); try again"}).encode()
        head = ["HTTP/1.1 503 Service Unavailable", "Content-Type: application/json; charset=utf-8",
                f"Content-Length: {len(body)}", "Cache-Control: no-store", "Connection: close", "Retry-After: 1"]
        head += [f"{k}: {v}" for k, v in SECURITY_HEADERS.items()]
        try:
            request.settimeout(1.0)
            request.sendall(("\r\n".join(head) + "\r\n\r\n").encode() + body)
            request.shutdown(socket.SHUT_WR)
            # read what the client already sent, briefly: closing with unread data would reset the connection
            # and could destroy the 503 before the client reads it
            request.settimeout(0.05)
            for _ in range(16):
                if not request.recv(4096):
                    break
        except OSError:
            pass


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_bind_address(host: str) -> tuple[socket.AddressFamily, str]:
    """The address family and address to bind for ``host`` (an IPv4/IPv6 literal, ``[::1]`` or a name)."""
    if not isinstance(host, str) or not host.strip():
        raise DataError(f"must be an IP address or a host name, got {host!r}", field="--host")
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if name == "localhost":
        return socket.AF_INET, "127.0.0.1"
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        try:
            infos = socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise DataError(f"cannot resolve {host!r} ({getattr(exc, 'strerror', None) or exc})", field="--host") from exc
        family, _, _, _, sockaddr = infos[0]
        return socket.AddressFamily(family), str(sockaddr[0])
    return (socket.AF_INET6 if ip.version == 6 else socket.AF_INET), str(ip)


class LabelServer:
    """Serves a ``LabelSession`` on ``host:port`` (port 0 = a free port) with a random session token.

    ``url`` is the address to open (it holds the token). ``start()`` serves on a background thread,
    ``serve_forever()`` on this one; ``close()`` stops serving and the renderer. The socket is bound here, so
    ``session`` may be ``None`` and ``attach``-ed later: ``sb3-pref label`` binds before it writes anything.
    A failure to bind is a ``DataError`` naming ``--host`` or ``--port``.

    :param max_threads: connections served at once; one more gets a 503 and is closed
    :param timeout: seconds a connection may be idle (keep-alive) or stall in the middle of a request
    """

    def __init__(self, session: LabelSession | None, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 verbose: bool = False, max_threads: int = MAX_THREADS, timeout: float = TIMEOUT) -> None:
        try:
            ok = not isinstance(port, bool) and 0 <= operator.index(port) <= 65535  # an int (numpy's too)
        except TypeError:
            ok = False
        if not ok:
            raise DataError(f"must be in [0, 65535], got {port!r}", field="--port")
        port = operator.index(port)
        if not (isinstance(max_threads, int) and max_threads >= 1):
            raise DataError(f"must be a positive integer, got {max_threads!r}", field="max_threads")
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
            raise DataError(f"must be a positive number of seconds, got {timeout!r}", field="timeout")
        family, address = resolve_bind_address(host)
        try:
            self._httpd = _Server((address, port), family, max_threads, timeout)
        except OSError as exc:
            shown = f"[{address}]:{port}" if family == socket.AF_INET6 else f"{address}:{port}"
            reason = exc.strerror or str(exc)
            if exc.errno == errno.EADDRINUSE:
                raise DataError(f"port {port} is in use on {address} ({reason}); choose another --port, or 0 for "
                                "any free port", field="--port") from exc
            if exc.errno == errno.EACCES:
                raise DataError(f"not allowed to listen on {shown} ({reason}); ports below 1024 need privileges",
                                field="--port") from exc
            hint = " (is IPv6 enabled on this machine?)" if family == socket.AF_INET6 else ""
            raise DataError(f"cannot listen on {shown} ({reason}){hint}", field="--host") from exc
        self.session = session
        self.token = token or secrets.token_urlsafe(24)
        self._httpd.session = session
        self._httpd.token = self.token
        self._httpd.verbose = verbose
        self._httpd.errors = []
        self.host, self.port = host, int(self._httpd.server_address[1])
        self.address, self.family = address, family
        self.wildcard = ipaddress.ip_address(address).is_unspecified if _is_ip(address) else False
        self._httpd.wildcard = self.wildcard
        if family == socket.AF_INET6:
            names = {f"[{address}]"}
        else:
            names = {address}
        if _loopback(address) or self.wildcard:
            names |= {"localhost", "127.0.0.1", "[::1]"}
        if self.wildcard:
            names |= {socket.gethostname(), socket.getfqdn()}
        if not _is_ip(host.strip("[]")):
            names.add(host)
        self._httpd.allowed_hosts = {f"{h}:{self.port}" for h in names}
        self._thread: threading.Thread | None = None

    def attach(self, session: LabelSession) -> LabelServer:
        """Serve ``session`` (for a server made with ``session=None``)."""
        self.session = session
        self._httpd.session = session
        return self

    @property
    def max_threads(self) -> int:
        return self._httpd.max_threads

    @property
    def timeout(self) -> float:
        return self._httpd.request_timeout

    @property
    def threads(self) -> dict[str, int]:
        """Handler threads now (``active``), the most at once (``peak``), connections refused at the cap (``refused``)."""
        return {"active": self._httpd.active_threads, "peak": self._httpd.peak_threads,
                "refused": self._httpd.busy_refusals}

    @property
    def url(self) -> str:
        """The page's address on this machine (for a wildcard bind: its loopback address)."""
        if self.wildcard:
            shown = "[::1]" if self.family == socket.AF_INET6 else "127.0.0.1"
        elif _is_ip(self.host.strip("[]")):
            shown = f"[{self.address}]" if self.family == socket.AF_INET6 else self.address
        else:
            shown = self.host
        return f"http://{shown}:{self.port}/?token={self.token}"

    @property
    def errors(self) -> list[str]:
        """Server-side exceptions met while handling requests (500 answers)."""
        return self._httpd.errors

    def start(self) -> LabelServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="sb3-pref-label", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._httpd.serve_forever()

    def close(self, close_session: bool = True) -> None:
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(timeout=10)
        self._httpd.server_close()
        if close_session and self.session is not None:
            self.session.close()

    def __enter__(self) -> LabelServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()
