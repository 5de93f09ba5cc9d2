"""The appliance against a hostile page and careless clients (issue 11, defects 1, 2, 5 and 6): cross-site
requests, DNS rebinding, read auth, oversized and malformed bodies in-process (TestClient, which is httpx on
the ASGI app); SIGTERM with WebSocket clients come and gone, and a WebSocket client that stops reading, against
a real `mvcap run` on 127.0.0.1."""

from __future__ import annotations

import base64
import contextlib
import logging
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.error
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from appliance.compose import build_appliance
from appliance.config import AppConfig, parse_config
from bench.harness import MvcapRun
from mvcap.errors import ConfigError
from tests.test_browser import CHROMEDRIVER, CHROMIUM
from tests.test_browser import browser as chromium  # noqa: F401 - the fixture, registered here as `chromium`
from tests.waiting import wait_until
from web.app import create_app

TOKEN = "s3cret-token"
BASE = "http://127.0.0.1"  # TestClient's default Host, "testserver", is not one of the server's names
WS = "ws://127.0.0.1/api/v1/live"
EVIL = "http://evil.example"
JSON = {"Content-Type": "application/json"}


def make_config(tmp_path: Path, server: dict[str, Any] | None = None, **capture: Any) -> AppConfig:
    return parse_config(
        {
            "cameras": [{"url": f"mock://paper/{i}"} for i in range(2)],
            "capture": {"fps_hz": 30.0, "workers": "threads", **capture},
            "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
            "server": server or {},
        },
        "test",
    )


def client_for(config: AppConfig) -> TestClient:
    return TestClient(create_app(build_appliance(config)), base_url=BASE)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with client_for(make_config(tmp_path)) as c:
        yield c


# -- cross-site requests -------------------------------------------------------------------------------------
def test_a_page_on_another_site_cannot_stop_capture(client: TestClient) -> None:
    wait_until(lambda: client.get("/api/v1/capture").json()["running"], 10, "capture running")
    # the form a hostile page submits from a visitor's browser: its Origin is refused (403) ...
    r = client.post("/api/v1/capture/stop", data={"x": "1"}, headers={"Origin": EVIL})
    assert r.status_code == 403 and "evil.example" in r.json()["detail"]
    # ... and without an Origin (an old browser) its content type is (415)
    r = client.post("/api/v1/capture/stop", data={"x": "1"})
    assert r.status_code == 415 and "application/json" in r.json()["detail"]
    assert (
        client.post("/api/v1/capture/stop", content=b"", headers={"Content-Type": "text/plain"}).status_code
        == 415
    )
    assert client.post("/api/v1/capture/stop").status_code == 415  # no content type either
    assert client.get("/api/v1/capture").json()["running"] is True
    # the page's own request (same origin, JSON) works, from any of the local names and ports
    r = client.post("/api/v1/capture/stop", json={}, headers={"Origin": "http://localhost:8080"})
    assert r.status_code == 200 and r.json()["running"] is False


@pytest.mark.parametrize(
    "origin", [EVIL, "null", "http://127.0.0.1.evil.example", "file://", "ftp://localhost"]
)
def test_foreign_origins_are_refused_for_reads_and_the_websocket(client: TestClient, origin: str) -> None:
    assert client.get("/api/v1/status", headers={"Origin": origin}).status_code == 403
    with (
        pytest.raises(WebSocketDenialResponse) as denied,
        client.websocket_connect(WS, headers={"Origin": origin}),
    ):
        pass
    assert denied.value.status_code == 403


def test_local_origins_reach_the_websocket(client: TestClient) -> None:
    for origin in ("http://127.0.0.1:8080", "http://localhost", "https://[::1]:9443"):
        with client.websocket_connect(WS, headers={"Origin": origin}) as ws:
            assert ws.receive_json()["frame"] >= 0


@pytest.mark.parametrize(
    "host", ["evil.example", "evil.example:8080", "127.0.0.1.nip.io", "localhost:bad", "[::1"]
)
def test_an_unknown_host_name_is_refused_dns_rebinding(client: TestClient, host: str) -> None:
    r = client.get("/api/v1/status", headers={"Host": host})
    assert r.status_code == 400 and "allowed_hosts" in r.json()["detail"]
    with (
        pytest.raises(WebSocketDenialResponse) as denied,
        client.websocket_connect(WS, headers={"Host": host}),
    ):
        pass
    assert denied.value.status_code == 400


def test_local_names_the_bind_address_and_configured_names_are_served(tmp_path: Path) -> None:
    config = make_config(
        tmp_path,
        {"host": "192.168.7.2", "token": TOKEN, "allowed_hosts": ["mocap.local"]},
        autostart=False,
    )
    with client_for(config) as c:
        for host in ("localhost:8080", "127.0.0.1", "[::1]:80", "192.168.7.2:8080", "MOCAP.local:8080"):
            assert c.get("/api/v1/health", headers={"Host": host}).status_code == 200, host
        # a page served as http://mocap.local:8080 may call the API
        ok = c.post(
            "/api/v1/capture/stop",
            json={},
            headers={
                "Host": "mocap.local:8080",
                "Origin": "http://mocap.local:8080",
                "Authorization": f"Bearer {TOKEN}",
            },
        )
        assert ok.status_code == 200


def test_no_cors_unless_configured(tmp_path: Path) -> None:
    preflight = {"Origin": "https://dash.example", "Access-Control-Request-Method": "POST"}
    with client_for(make_config(tmp_path, autostart=False)) as c:
        assert c.options("/api/v1/capture/stop", headers=preflight).status_code == 403
        r = c.get("/api/v1/health", headers={"Origin": "http://localhost:3000"})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    with client_for(make_config(tmp_path, {"cors_origins": ["https://dash.example"]}, autostart=False)) as c:
        r = c.options("/api/v1/capture/stop", headers=preflight)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://dash.example"
        r = c.post("/api/v1/capture/stop", json={}, headers={"Origin": "https://dash.example"})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://dash.example"
        assert c.get("/api/v1/health", headers={"Origin": EVIL}).status_code == 403


# -- tokens --------------------------------------------------------------------------------------------------
def ws_token_protocol(token: str) -> str:
    return "mvcap.bearer." + base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")


def test_token_reads_guards_every_read_and_the_websocket(tmp_path: Path) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with client_for(make_config(tmp_path, {"token": TOKEN, "token_reads": True})) as c:
        r = c.get("/api/v1/status")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/api/v1/status", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
        assert c.get("/api/v1/status", headers=auth).status_code == 200
        assert c.get("/api/v1/recordings/x/file").status_code == 401
        assert c.get("/").status_code == 200  # the page itself holds no data; it asks for the token
        with pytest.raises(WebSocketDenialResponse) as denied, c.websocket_connect(WS):
            pass
        assert denied.value.status_code == 401
        with (
            pytest.raises(WebSocketDenialResponse),
            c.websocket_connect(WS, ["mvcap.v1", ws_token_protocol("nope")]),
        ):
            pass
        with c.websocket_connect(WS, headers=auth) as ws:
            assert ws.receive_json()["frame"] >= 0
        # what the page does: the token as a subprotocol beside mvcap.v1, which the server accepts
        with c.websocket_connect(WS, ["mvcap.v1", ws_token_protocol(TOKEN)]) as ws:
            assert ws.accepted_subprotocol == "mvcap.v1"
            assert ws.receive_json()["frame"] >= 0


def test_without_token_reads_a_token_guards_only_mutations(tmp_path: Path) -> None:
    with client_for(make_config(tmp_path, {"token": TOKEN})) as c:
        assert c.get("/api/v1/status").status_code == 200
        with c.websocket_connect(WS) as ws:
            assert ws.receive_json()["frame"] >= 0
        assert c.post("/api/v1/capture/stop", json={}).status_code == 401


def test_a_remote_address_without_a_token_is_refused_unless_allowed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    for host in ("0.0.0.0", "::", "192.168.7.2", "mocap.local"):
        with pytest.raises(ConfigError, match="allow_unauthenticated_remote"):
            make_config(tmp_path, {"host": host})
    for host in ("127.0.0.1", "127.0.0.2", "localhost", "::1"):
        assert make_config(tmp_path, {"host": host}).server.host == host
    assert make_config(tmp_path, {"host": "0.0.0.0", "token": TOKEN}).server.token is not None
    with caplog.at_level(logging.WARNING, logger="appliance.config"):
        make_config(tmp_path, {"host": "0.0.0.0", "allow_unauthenticated_remote": True})
    assert "without a token" in caplog.text
    with pytest.raises(ConfigError, match="--host"):
        make_config(tmp_path).with_server(host="0.0.0.0")


def mvcap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cli", *args], capture_output=True, text=True, timeout=60, check=False
    )


@pytest.mark.slow
def test_check_config_and_run_refuse_a_remote_address_without_a_token(tmp_path: Path) -> None:
    remote = tmp_path / "remote.toml"
    remote.write_text('[server]\nhost = "0.0.0.0"\n[[cameras]]\nurl = "mock://paper/0"\n')
    r = mvcap("check-config", str(remote))
    assert r.returncode == 2, r.stderr
    assert str(remote) in r.stderr and "server" in r.stderr and "allow_unauthenticated_remote" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    local = tmp_path / "local.toml"
    local.write_text('[[cameras]]\nurl = "mock://paper/0"\n')
    r = mvcap("run", "--config", str(local), "--host", "0.0.0.0", "--port", "0")
    assert r.returncode == 2 and "--host" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    allowed = tmp_path / "allowed.toml"
    allowed.write_text(
        remote.read_text().replace("[server]\n", "[server]\nallow_unauthenticated_remote = true\n")
    )
    r = mvcap("check-config", str(allowed))
    assert r.returncode == 0 and "WARNING" in r.stderr and "without a token" in r.stderr, r.stderr


# -- input limits --------------------------------------------------------------------------------------------
def test_a_body_over_the_limit_is_refused_before_it_is_read_or_authorised(tmp_path: Path) -> None:
    config = make_config(tmp_path, {"token": TOKEN, "max_body_bytes": 4096}, autostart=False)
    with client_for(config) as c:
        big = b'{"name": "' + b"x" * 10_000 + b'"}'
        r = c.post("/api/v1/recordings", content=big, headers=JSON)  # no token: the size is checked first
        assert r.status_code == 413 and "max_body_bytes" in r.json()["detail"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
            yield b'{"name": "'
            for _ in range(100):
                yield b"x" * 1000
            yield b'"}'

        auth = {**JSON, "Authorization": f"Bearer {TOKEN}"}
        assert c.post("/api/v1/recordings", content=chunks(), headers=auth).status_code == 413
        assert (
            c.post("/api/v1/recordings", content=b"[]", headers={**JSON, "Content-Length": "x"}).status_code
            == 400
        )
        assert c.get("/api/v1/recordings", headers=auth).status_code == 200  # the server is fine


def test_validation_errors_echo_little_of_the_input(client: TestClient) -> None:
    r = client.post("/api/v1/recordings", json={"name": "x" * 500_000})
    assert r.status_code == 422 and len(r.content) < 2000
    assert r.json()["detail"][0]["loc"] == ["body", "name"]
    r = client.post(
        "/api/v1/recordings", json={"name": "ok", **{f"k{'y' * 300}{i}": "v" * 300 for i in range(200)}}
    )
    assert r.status_code == 422 and len(r.content) < 20_000
    assert "more errors" in r.json()["detail"][-1]["msg"]
    r = client.patch("/api/v1/cameras/0", json=list(range(100_000)))
    assert r.status_code == 422 and len(r.content) < 2000


@pytest.mark.parametrize(
    "body",
    [
        b'{"name":"\\ud83d"}',
        b'{"name":"ok","\\udc00":1}',
        b'{"name":"\\udfff\\ud800"}',
        b'{"name":' + b"[" * 100_000,
    ],
)
def test_malformed_text_is_refused_not_a_500(client: TestClient, body: bytes) -> None:
    r = client.post("/api/v1/recordings", content=body, headers=JSON)
    assert r.status_code in (400, 422), r.text
    assert client.get("/api/v1/recordings").json() == []


@pytest.mark.parametrize("depth", [500, 900, 980])
@pytest.mark.parametrize("where", ["body", "field", "extra"])
def test_a_deeply_nested_body_that_parses_is_a_422_not_a_500(
    client: TestClient, depth: int, where: str
) -> None:
    # found by R11 against a real `mvcap run`: 900 nested `[` parse, then the surrogate check recursed into a 500
    nested = "[" * depth + "]" * depth
    body = {"body": nested, "field": f'{{"name":{nested}}}', "extra": f'{{"name":"ok","x":{nested}}}'}[where]
    for path, send in (("/api/v1/recordings", client.post), ("/api/v1/cameras/0", client.patch)):
        r = send(path, content=body.encode(), headers=JSON)
        assert r.status_code in (400, 422), (path, r.status_code, r.text[:300])
        assert len(r.content) < 20_000
    assert client.get("/api/v1/recordings").json() == []


# -- against a real `mvcap run` ------------------------------------------------------------------------------
def write_run_config(
    tmp_path: Path, live_stall_s: float = 2.0, autostart: bool = True, server: tuple[str, ...] = ()
) -> Path:
    path = tmp_path / "mvcap.toml"
    path.write_text(
        "\n".join(
            [
                'rig = "paper"',
                'scene = "walk"',
                "[capture]",
                "fps_hz = 60.0",
                'workers = "threads"',
                f"autostart = {str(autostart).lower()}",
                "[recording]",
                f'folder = "{tmp_path / "takes"}"',
                "min_free_mb = 1.0",
                "[server]",
                "port = 0",
                f"live_stall_s = {live_stall_s}",
                *server,
                *(f'[[cameras]]\nurl = "mock://paper/{i}"' for i in range(2)),
            ]
        )
        + "\n"
    )
    return path


def sigterm_and_wait(run: MvcapRun, within_s: float) -> float:
    """SIGTERM; the seconds until it exited (AssertionError naming the log if it did not within `within_s`)."""
    t0 = time.monotonic()
    run.proc.send_signal(signal.SIGTERM)
    try:
        code = run.proc.wait(timeout=within_s)
    except subprocess.TimeoutExpired:
        raise AssertionError(
            f"mvcap run still running {within_s} s after SIGTERM: {run.log_text()[-1500:]}"
        ) from None
    # uvicorn re-raises the SIGTERM it handled once it has shut down; the cancelling is the last resort
    assert code in (0, -signal.SIGTERM), run.log_text()[-1500:]
    assert "timeout graceful shutdown exceeded" not in run.log_text(), run.log_text()[-1500:]
    return time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.e2e
def test_sigterm_exits_promptly_after_a_websocket_client_came_and_went_with_capture_stopped(
    tmp_path: Path,
) -> None:
    with MvcapRun(write_run_config(tmp_path), tmp_path / "run.log") as run:
        r = httpx.post(f"{run.url}/api/v1/capture/stop", json={}, timeout=10)
        assert r.status_code == 200 and r.json()["running"] is False
        with connect(run.url.replace("http", "ws") + "/api/v1/live", open_timeout=10):
            wait_until(lambda: run.status()["live"]["clients"] == 1, 10, "the client subscribed")
        wait_until(lambda: run.status()["live"]["clients"] == 0, 5, "the handler saw the client leave")
        sigterm_and_wait(run, 3.0)


def raw_websocket(url: str, path: str, rcvbuf_bytes: int = 4096) -> socket.socket:
    """A WebSocket handshake on a plain socket with a small receive buffer, and nothing read after it."""
    host, port = url.removeprefix("http://").rsplit(":", 1)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
    sock.settimeout(10)
    sock.connect((host, int(port)))
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        byte = sock.recv(1)  # one byte at a time: leave every frame unread
        assert byte, "the server closed the connection during the handshake"
        head += byte
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def close_codes(sock: socket.socket, timeout_s: float) -> list[int] | None:
    """Read the server's frames until the connection ends; the codes of the close frames among them (None: the
    connection was still open after `timeout_s`)."""
    sock.settimeout(timeout_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except ConnectionResetError:
        pass
    except TimeoutError:
        return None
    codes, i = [], 0
    while i + 2 <= len(data):
        opcode, n = data[i] & 0x0F, data[i + 1] & 0x7F
        i += 2
        if n == 126:
            (n,), i = struct.unpack("!H", data[i : i + 2]), i + 2
        elif n == 127:
            (n,), i = struct.unpack("!Q", data[i : i + 8]), i + 8
        if opcode == 0x8 and n >= 2 and i + 2 <= len(data):
            codes.append(struct.unpack("!H", data[i : i + 2])[0])
        i += n
    return codes


@pytest.mark.slow
@pytest.mark.e2e
def test_a_websocket_client_that_stops_reading_is_dropped_with_1008_and_counted(tmp_path: Path) -> None:
    with MvcapRun(write_run_config(tmp_path, live_stall_s=0.5), tmp_path / "run.log") as run:
        with connect(run.url.replace("http", "ws") + "/api/v1/live", open_timeout=10) as healthy:
            received = [0]

            def read_healthy() -> None:
                with contextlib.suppress(ConnectionClosed):
                    for _ in healthy:
                        received[0] += 1

            reader = threading.Thread(target=read_healthy, name="healthy-client", daemon=True)
            reader.start()
            stalled = raw_websocket(run.url, "/api/v1/live?blobs=true")
            try:
                wait_until(
                    lambda: run.status()["live"]["stalled_disconnects"] == 1, 60, "the stalled client dropped"
                )
                # What it finds once it reads again: the connection cut, after the 1008 close frame when the
                # client drained its buffers within the server's closing wait (on a loaded machine it may not).
                codes = close_codes(stalled, 10.0)
                assert codes is not None and set(codes) <= {1008}, codes
            finally:
                stalled.close()
            live = run.status()["live"]
            assert live["clients"] == 1 and live["stalled_disconnects"] == 1
            before = received[0]
            wait_until(lambda: received[0] >= before + 10, 10, "the healthy client still receiving")
        reader.join(10)
        sigterm_and_wait(run, 3.0)


@pytest.mark.slow
@pytest.mark.e2e
def test_sigterm_exits_promptly_with_a_websocket_client_that_stopped_reading(tmp_path: Path) -> None:
    with MvcapRun(write_run_config(tmp_path, live_stall_s=600), tmp_path / "run.log") as run:
        stalled = raw_websocket(run.url, "/api/v1/live?blobs=true")
        try:
            # its frames pile up once the socket buffers are full: the handler waits on a send that cannot finish
            wait_until(lambda: run.status()["live"]["dropped"] > 0, 60, "the client's queue overflowing")
            sigterm_and_wait(run, 3.0)
        finally:
            stalled.close()


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None, reason="chromium / chromedriver not installed")
def test_the_page_with_a_token_reads_status_and_the_live_feed_when_reads_need_it(
    request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By

    driver = request.getfixturevalue("chromium")

    config = write_run_config(tmp_path, server=(f'token = "{TOKEN}"', "token_reads = true"))
    with MvcapRun(config, tmp_path / "run.log") as run:
        driver.get(run.url + "/")
        assert (
            wait_until(  # the page says "connecting…" until its first status request is answered
                lambda: (
                    driver.find_element(By.ID, "state").text not in ("", "connecting…")
                    and driver.find_element(By.ID, "state").text
                ),
                20,
                "status shown",
            )
            == "token needed"
        )
        assert "token is missing" in driver.find_element(By.ID, "api-banner").text
        driver.execute_script("localStorage.setItem('mvcap-token', arguments[0]);", TOKEN)
        driver.refresh()
        live = driver.find_element(By.ID, "live")
        wait_until(
            lambda: int(live.get_attribute("data-frames")) >= 10,
            30,
            "frames over the WebSocket",
            ignore=(Exception,),
        )
        wait_until(
            lambda: driver.find_element(By.ID, "state").text.startswith("capturing"),
            20,
            "status",
            ignore=(Exception,),
        )
        with pytest.raises(urllib.error.HTTPError):  # what the page read needs the token
            run.status()
