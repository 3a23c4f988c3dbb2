"""Other web pages cannot drive the lab: a real websocket client against a guarded server on
127.0.0.1 (port 0) tries another Origin, a DNS-rebound Host, no token, oversized and garbage frames."""

from __future__ import annotations

import asyncio
import os
import urllib.error
import urllib.request

import pytest
import viser
from hypothesis import given, settings
from hypothesis import strategies as st
from websockets.asyncio.client import connect
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.http11 import Request

from tests.webapp.test_serve import served  # noqa: F401  (fixture)
from webapp.access import HANDSHAKE_HEADERS, AccessPolicy, ClientLog, guarded_server

PROTOCOL = [f"viser-v{viser.__version__}"]


class Guarded:
    def __init__(self, policy: AccessPolicy):
        self.lines: list[str] = []
        self.server = guarded_server("127.0.0.1", 0, policy, ClientLog(write=self.lines.append))
        self.port = self.server.get_port()

    def open(self, path: str = "", origin: str | None = "own", **kwargs):
        origin = f"http://127.0.0.1:{self.port}" if origin == "own" else origin
        return connect(f"ws://127.0.0.1:{self.port}{path}", subprotocols=PROTOCOL, origin=origin, **kwargs)


@pytest.fixture(scope="module")
def lab():
    g = Guarded(AccessPolicy(allowed_origins=("http://lab.example:8000",)))
    yield g
    g.server.stop()


@pytest.fixture(scope="module")
def token_lab():
    g = Guarded(AccessPolicy(token="s3cret-token"))
    yield g
    g.server.stop()


async def first_message(ws) -> bytes:
    return await asyncio.wait_for(ws.recv(), 10)


async def refused(opening) -> int:
    with pytest.raises(InvalidStatus) as info:
        async with opening:
            pass
    return info.value.response.status_code


def test_the_pages_own_origin_and_allowed_ones_connect(lab):
    async def walk():
        for origin in ("own", "http://lab.example:8000", None):
            async with lab.open(origin=origin) as ws:
                assert len(await first_message(ws)) > 0

    asyncio.run(walk())


def test_another_origin_and_a_rebound_host_are_refused(lab):
    async def walk():
        assert await refused(lab.open(origin="http://evil.example")) == 403
        assert await refused(lab.open(origin="null")) == 403
        # DNS rebinding: evil.example resolves to 127.0.0.1, so its page's origin matches the Host.
        rebound = connect(
            f"ws://evil.example:{lab.port}",
            host="127.0.0.1",
            port=lab.port,
            subprotocols=PROTOCOL,
            origin=f"http://evil.example:{lab.port}",
        )
        assert await refused(rebound) == 403

    asyncio.run(walk())
    assert any("evil.example" in line and "refused" in line for line in lab.lines)


def test_oversized_messages_close_the_connection(lab):
    async def walk(size: int) -> int:
        async with lab.open() as ws:
            await first_message(ws)
            with pytest.raises(ConnectionClosed) as info:
                # In 1 MB fragments: the server closes mid-message; one 20 MB send() would
                # trip over its own aborted transport.
                await ws.send(os.urandom(1 << 20) for _ in range(size >> 20))
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            assert info.value.rcvd is not None
            return info.value.rcvd.code

    assert asyncio.run(walk(2 << 20)) == 1009
    assert asyncio.run(walk(20 << 20)) == 1009


def test_garbage_frames_give_one_line_per_client_and_no_traceback(capsys):
    lab = Guarded(AccessPolicy())  # its own log: the rate limit counts from zero

    async def walk(clients: int):
        for k in range(clients):
            async with lab.open() as ws:
                for frame in (b"garbage", os.urandom(64), "text", b"\x81\xa4type\xa4Nope"):
                    try:
                        await ws.send(frame)
                    except ConnectionClosed:
                        break
                try:
                    while True:
                        await asyncio.wait_for(ws.recv(), 10)
                except ConnectionClosed:
                    pass

    asyncio.run(walk(3))
    assert len(lab.lines) == 3 and all("cannot read" in line for line in lab.lines), lab.lines
    asyncio.run(walk(9))  # 36 more garbage frames: at most 5 lines in 10 s
    lab.server.stop()
    assert len(lab.lines) == 5
    assert "Traceback" not in capsys.readouterr().err


def test_the_token_is_required_on_the_page_and_the_websocket(token_lab):
    lab = token_lab
    page = f"http://127.0.0.1:{lab.port}/"
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(page, timeout=10)
    assert info.value.code == 403
    with urllib.request.urlopen(page + "?token=s3cret-token", timeout=10) as r:
        assert r.status == 200
        cookie = r.headers["Set-Cookie"].split(";")[0]
    assert cookie == "hvslab_token=s3cret-token"

    async def walk():
        assert await refused(lab.open()) == 403
        assert await refused(lab.open("/?token=wrong")) == 403
        for opening in (lab.open("/?token=s3cret-token"), lab.open(additional_headers={"Cookie": cookie})):
            async with opening as ws:
                assert len(await first_message(ws)) > 0

    asyncio.run(walk())


def test_all_interfaces_get_a_token_loopback_none():
    assert AccessPolicy.for_host("127.0.0.1").token is None
    tokens = {AccessPolicy.for_host("0.0.0.0").token for _ in range(3)}
    assert None not in tokens and len(tokens) == 3 and all(len(t) >= 20 for t in tokens)


def test_hvslab_serve_refuses_other_origins_and_takes_allow_origin(served):  # noqa: F811
    s = served("--no-records", "--allow-origin", "http://lab.example:8000")
    url = s.url()
    port = int(url.rsplit(":", 1)[1])

    async def walk():
        options = {"subprotocols": PROTOCOL, "max_size": None}  # the lab's first message is ~2.5 MB
        assert await refused(connect(f"ws://127.0.0.1:{port}", origin="http://evil.example", **options)) == 403
        for origin in (f"http://127.0.0.1:{port}", "http://lab.example:8000"):
            async with connect(f"ws://127.0.0.1:{port}", origin=origin, **options) as ws:
                assert len(await first_message(ws)) > 0
        async with connect(f"ws://127.0.0.1:{port}", origin=f"http://127.0.0.1:{port}", **options) as ws:
            await ws.send(b"garbage")

    asyncio.run(walk())
    assert s.stop() == 0
    assert not any("Traceback" in line for line in s.err), s.err
    assert sum("hvslab: client" in line for line in s.err) == 2, s.err


HEADER = st.text(st.characters(min_codepoint=0x20, max_codepoint=0xFF, exclude_characters="\x7f"), max_size=40)
"""What an HTTP parser lets through in a header value (websockets refuses control characters)."""


@settings(max_examples=200, deadline=None)
@given(HEADER, st.one_of(st.none(), HEADER), HEADER, st.text(max_size=40))
def test_any_handshake_gets_an_answer_and_none_gets_in_without_the_token(host, origin, cookie, query):
    """Whatever a client writes in Host, Origin, Cookie or the query, the policy answers (no
    exception: that would drop the connection with a traceback) and never lets it in unless it
    shows the token."""
    headers = Headers({"Host": host, "Upgrade": "websocket", "Cookie": cookie})
    if origin is not None:
        headers["Origin"] = origin
    request = Request(path="/?" + query, headers=headers)
    assert AccessPolicy(token="the-token").refusal(request) is not None
    AccessPolicy().refusal(request)  # answers


@pytest.mark.parametrize("name", HANDSHAKE_HEADERS)
def test_a_header_given_twice_is_refused_with_a_reason(name):
    """Two Host headers got an HTTP 500 (websockets' get() raised in the policy), not a refusal."""
    ok = {"Host": "127.0.0.1:8080", "Upgrade": "websocket", "Origin": "http://127.0.0.1:8080",
          "Cookie": "a=b", "Sec-WebSocket-Protocol": PROTOCOL[0]}
    assert AccessPolicy().refusal(Request(path="/", headers=Headers(ok))) is None
    headers = Headers(ok)
    headers[name] = ok[name]  # Headers appends: the same header a second time
    assert AccessPolicy().refusal(Request(path="/", headers=headers)) == f"its {name} header is given more than once"


def test_the_token_opens_from_the_query_or_the_cookie_only():
    def ask(path="/", **headers):
        return AccessPolicy(token="t0k").refusal(
            Request(path=path, headers=Headers({"Host": "10.0.0.2:8080", **headers}))
        )

    assert ask() is not None and ask("/?token=t0K") is not None and ask(Cookie="hvslab_token=t0") is not None
    assert ask("/?token=t0k") is None and ask(Cookie="a=b; hvslab_token=t0k") is None
    assert ask("/?token=t0k", Upgrade="websocket", Origin="http://evil.example") is not None
    handshake = {"Upgrade": "websocket", "Sec-WebSocket-Protocol": PROTOCOL[0]}
    assert ask("/?token=t0k", Origin="http://10.0.0.2:8080", **handshake) is None


def test_a_client_without_the_labs_subprotocol_is_refused_with_one_rate_limited_line(capsys):
    """Issue 19 item 10, re-walked: viser printed two unthrottled lines ("Version mismatch -
    connection rejected") for every websocket that did not offer its subprotocol (30 such
    clients, 60 lines). They are refused at the handshake and logged as any misbehaving client."""
    lab = Guarded(AccessPolicy())  # its own log: the rate limit counts from zero

    async def walk(clients: int) -> list[int]:
        codes = []
        for _ in range(clients):
            opening = connect(f"ws://127.0.0.1:{lab.port}", origin=f"http://127.0.0.1:{lab.port}")
            try:
                async with opening as ws:
                    await asyncio.wait_for(ws.recv(), 10)
                codes.append(101)
            except InvalidStatus as refusal:
                codes.append(refusal.response.status_code)
            except ConnectionClosed:
                codes.append(101)  # let in, then closed by viser
        return codes

    try:
        codes = asyncio.run(walk(8))

        async def own_page() -> int:
            async with lab.open() as ws:
                return len(await first_message(ws))

        assert asyncio.run(own_page()) > 0  # viser's own client still connects
    finally:
        lab.server.stop()
    assert codes == [403] * 8, codes
    assert len(lab.lines) == 5 and all("subprotocol" in line for line in lab.lines), lab.lines
    assert "Version mismatch" not in capsys.readouterr().out
