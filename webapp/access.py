"""Who may drive the lab: the websocket's Origin, an access token off loopback, a bound on the size
of a client's message, and one log line (rate-limited) per misbehaving client.

viser 1.1.1 has no hook into its websockets server: ``viser.infra.WebsockServer`` calls
``websockets.asyncio.server.serve(...)`` in its own thread while ``ViserServer.__init__`` waits for
it to listen. :func:`guarded_server` wraps that one call for the time of the construction (under a
lock, restored at once) and adds two of websockets' documented ``serve`` arguments:
``process_request``, the handshake hook, runs :meth:`AccessPolicy.refusal` before viser's own (which
serves the page), and ``max_size`` replaces viser's 50 MB. A refused handshake gets HTTP 403 before
viser sees the client, so a refused page never reaches the lab; a websocket that does not offer
viser's subprotocol is refused too (viser would let it in, then close it with two unthrottled lines
on stdout). A logging filter on websockets' "websockets.server" logger turns its traceback for a
client's unreadable message into one line.
"""

from __future__ import annotations

import hmac
import logging
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server as ws_server
from websockets.http11 import Request, Response

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
TOKEN_COOKIE = "hvslab_token"


def _origin(text: str) -> str:
    return text.strip().rstrip("/").lower()


def _same(given: str, token: str) -> bool:
    """Constant-time comparison (of bytes: compare_digest refuses non-ASCII text)."""
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), token.encode())


def _hostname(host_header: str) -> str:
    """'127.0.0.1:8080' -> '127.0.0.1', '[::1]:8080' -> '::1'; '' if it is no host."""
    try:
        return (urlsplit(f"//{host_header}").hostname or "").lower()
    except ValueError:  # '[::1' and the like
        return ""


VISER_PROTOCOL = f"viser-v{viser.__version__}"
"""The websocket subprotocol viser's page offers. viser closes any other connection itself, with
two unthrottled lines on stdout each: :meth:`AccessPolicy.refusal` refuses them first."""


def _protocol_refusal(request: Request) -> str | None:
    offered = {p.strip() for value in request.headers.get_all("Sec-WebSocket-Protocol") for p in value.split(",")}
    if VISER_PROTOCOL in offered:
        return None
    return f"websocket without the {VISER_PROTOCOL} subprotocol (not this lab's page)"


@dataclass(frozen=True)
class AccessPolicy:
    """What a handshake must show. The page's own origin is the one its Host header names."""

    allowed_origins: tuple[str, ...] = ()
    """Other origins whose pages may drive the lab (``--allow-origin``), e.g. ``http://lab.example:8000``."""
    token: str | None = None
    """Required on every request (``?token=`` once, then a cookie) when set; off loopback it is."""
    max_message_bytes: int = 1 << 20
    """The largest websocket message taken from a client (viser's uploads send 512 kB parts)."""

    @staticmethod
    def for_host(host: str, allowed_origins: tuple[str, ...] = ()) -> AccessPolicy:
        """Loopback needs no token; any other interface gets a fresh one."""
        token = None if host in LOOPBACK_NAMES else secrets.token_urlsafe(18)
        return AccessPolicy(tuple(_origin(o) for o in allowed_origins), token)

    def refusal(self, request: Request) -> str | None:
        """Why this handshake is refused, or None to let it through."""
        headers = request.headers
        twice = next((n for n in HANDSHAKE_HEADERS if len(headers.get_all(n)) > 1), None)
        if twice is not None:  # which one counts is ambiguous (and websockets' get() raises)
            return f"its {twice} header is given more than once"
        host = headers.get("Host", "")
        if self.token is None and _hostname(host) not in LOOPBACK_NAMES:
            # Without a token only loopback names: a DNS-rebound page (evil.example resolving to
            # 127.0.0.1) has its own origin and Host, but not a loopback Host.
            return f"Host {host!r} is not this machine's loopback address"
        if self.token is not None and not self._has_token(request):
            return "no valid access token (open the URL hvslab serve printed, with its ?token=)"
        if headers.get("Upgrade", "").lower() != "websocket":
            return None
        origin = headers.get("Origin")  # None: not a browser (every browser sends it on a websocket)
        own = {f"http://{host}".lower(), f"https://{host}".lower()}
        if origin is not None and _origin(origin) not in own and _origin(origin) not in self.allowed_origins:
            return f"Origin {origin!r} may not drive the lab (hvslab serve --allow-origin ORIGIN allows it)"
        return _protocol_refusal(request)

    def token_in_query(self, request: Request) -> bool:
        values = parse_qs(urlsplit(request.path).query).get("token", [])
        return self.token is not None and any(_same(v, self.token) for v in values)

    def _has_token(self, request: Request) -> bool:
        assert self.token is not None
        if self.token_in_query(request):
            return True
        cookie: SimpleCookie = SimpleCookie()
        try:
            cookie.load(request.headers.get("Cookie", ""))
        except CookieError:
            return False
        morsel = cookie.get(TOKEN_COOKIE)
        return morsel is not None and _same(morsel.value, self.token)


HANDSHAKE_HEADERS = ("Host", "Origin", "Upgrade", "Cookie", "Sec-WebSocket-Protocol")
"""The headers :meth:`AccessPolicy.refusal` reads; each must come at most once."""


@dataclass
class ClientLog:
    """One stderr line per misbehaving client, at most ``burst`` lines per ``period_s``; the
    lines held back are counted in the next one."""

    period_s: float = 10.0
    burst: int = 5
    write: Callable[[str], None] = field(default=lambda line: print(line, file=sys.stderr, flush=True))
    _times: list[float] = field(default_factory=list)
    _held: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def report(self, client: str, what: str) -> bool:
        """Log ``what`` about ``client``; False if the rate limit held it back."""
        now = time.monotonic()
        with self._lock:
            self._times = [t for t in self._times if now - t < self.period_s]
            if len(self._times) >= self.burst:
                self._held += 1
                return False
            self._times.append(now)
            held, self._held = self._held, 0
        more = f" ({held} more held back)" if held else ""
        self.write(f"hvslab: client {client}: {what}{more}")
        return True


def _peer(connection: Any) -> str:
    address = getattr(connection, "remote_address", None)
    return f"{address[0]}:{address[1]}" if address else "?"


class _MisbehaviourFilter(logging.Filter):
    """Turns websockets' tracebacks about one client into one :class:`ClientLog` line."""

    failures = {"connection handler failed": "sent a message the lab cannot read; disconnected"}
    """(viser itself silences "opening handshake failed": browsers trigger it when they drop a
    half-open connection.)"""

    def __init__(self, log: ClientLog):
        super().__init__()
        self.log = log

    def filter(self, record: logging.LogRecord) -> bool:
        what = self.failures.get(record.getMessage())
        if what is None:
            return True
        error = record.exc_info[1] if record.exc_info else None
        reason = f" ({type(error).__name__})" if error is not None else ""
        self.log.report(_peer(getattr(record, "websocket", None)), what + reason)
        return False


_construction = threading.Lock()


def guarded_server(host: str, port: int, policy: AccessPolicy, log: ClientLog | None = None) -> viser.ViserServer:
    """A ViserServer whose websockets server applies ``policy`` (see the module docstring)."""
    log = log or ClientLog()
    real_serve = ws_server.serve

    def process_request_chain(inner: Callable[..., Response | None] | None) -> Callable[..., Response | None]:
        def process_request(connection: ws_server.ServerConnection, request: Request) -> Response | None:
            refusal = policy.refusal(request)
            if refusal is not None:
                log.report(_peer(connection), f"refused: {refusal}")
                return connection.respond(HTTPStatus.FORBIDDEN, refusal + "\n")
            response = inner(connection, request) if inner is not None else None
            if response is not None and policy.token_in_query(request):
                response.headers["Set-Cookie"] = f"{TOKEN_COOKIE}={policy.token}; Path=/; HttpOnly; SameSite=Strict"
            return response

        return process_request

    def serve(*args: Any, **kwargs: Any) -> ws_server.serve:
        kwargs["process_request"] = process_request_chain(kwargs.get("process_request"))
        kwargs["max_size"] = policy.max_message_bytes
        return real_serve(*args, **kwargs)

    logger = logging.getLogger("websockets.server")
    with _construction:
        ws_server.serve = serve  # type: ignore[misc,assignment]
        try:
            server = viser.ViserServer(host=host, port=port, verbose=False)
        finally:
            ws_server.serve = real_serve  # type: ignore[misc]
    for old in [f for f in logger.filters if isinstance(f, _MisbehaviourFilter)]:
        logger.removeFilter(old)
    logger.addFilter(_MisbehaviourFilter(log))
    return server
