"""Safe names, and the Guard every service puts in front of its routes: Host, token, Origin, body size.

The streamed-body tests run a real uvicorn server and upload a chunked body from a generator; they assert
on the bytes the app behind the Guard received, not on timing."""

import socket
import threading
import time

import httpx
import pytest
import uvicorn
from fastapi import Depends, FastAPI, Request
from fastapi.testclient import TestClient

from lightdome.common.security import Guard, allowed_host_names, token_dependency, validate_name

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.mark.parametrize("name", ["can", "session-01", "dog_2.v3", "A"])
def test_good_names(name):
    assert validate_name(name) == name


@pytest.mark.parametrize("name", ["", "../etc", "a/b", ".hidden", "a..b", "x" * 65, "név", "a b", "a\\b",
                                  "a\x00b"])
def test_bad_names(name):
    with pytest.raises(ValueError, match="invalid"):
        validate_name(name)


class _Counter:
    """Below the Guard: counts the body bytes that reach the app."""

    def __init__(self, app):
        self.app, self.received, self.calls = app, 0, 0

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            self.calls += 1

        async def counting():
            msg = await receive()
            if msg["type"] == "http.request":
                self.received += len(msg.get("body", b""))
            return msg

        await self.app(scope, counting, send)


def _app(max_bytes=100, token=TOKEN, hosts=("testserver",)):
    app = FastAPI()

    @app.post("/move", dependencies=[Depends(token_dependency(token))])
    def move(body: dict):
        return {"ok": True, "n": len(str(body))}

    @app.post("/raw")
    async def raw(request: Request):
        return {"n": len(await request.body())}

    @app.get("/read")
    def read():
        return {"ok": True}

    counter = _Counter(app)
    guarded = Guard(counter, token=token, max_body_bytes=max_bytes, allowed_hosts=allowed_host_names(None, hosts))
    return guarded, counter


def test_token_required():
    app, counter = _app()
    c = TestClient(app)
    assert c.post("/move", json={}).status_code == 401
    r = c.post("/move", json={}, headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and r.json()["detail"] == "wrong token"
    assert c.post("/move", json={}, headers=AUTH).json()["ok"] is True
    assert c.post("/raw", content=b"x").status_code == 401  # every non-GET method, not only declared ones
    assert c.get("/read").status_code == 200  # reading is open
    assert counter.calls == 2  # the refused requests never reached the app


def test_body_limit_by_content_length():
    app, counter = _app()
    r = TestClient(app).post("/move", json={"x": "y" * 200}, headers=AUTH)
    assert r.status_code == 413 and "exceeds" in r.json()["detail"]
    assert counter.calls == 0


def test_host_header_checked():
    app, _ = _app()
    c = TestClient(app)
    assert c.get("/read", headers={"Host": "evil.example:8080"}).status_code == 400
    assert c.get("/read", headers={"Host": "127.0.0.1:8001"}).status_code == 200
    assert c.get("/read", headers={"Host": "localhost"}).status_code == 200
    assert c.get("/read", headers={"Host": "[::1]:80"}).status_code == 200
    assert "0.0.0.0" in allowed_host_names("0.0.0.0") and socket.gethostname().lower() in allowed_host_names("0.0.0.0")
    anyhost, _ = _app(hosts=("*",))
    assert TestClient(anyhost).get("/read", headers={"Host": "whatever"}).status_code == 200


def test_cross_origin_refused():
    app, _ = _app(token=None, max_bytes=10_000)
    c = TestClient(app)
    r = c.post("/move", json={}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    assert c.post("/move", json={}, headers={"Origin": "http://localhost:8080"}).status_code == 200
    assert c.post("/move", json={}, headers={"Origin": "null"}).status_code == 403
    # a "simple" request a foreign page could send without a preflight: refused without the token header
    r = c.post("/raw", content=b'{"a": 1}', headers={"Content-Type": "text/plain"})
    assert r.status_code == 415
    assert c.post("/raw", content=b"a=1", headers={"Content-Type": "application/x-www-form-urlencoded"}
                  ).status_code == 415
    assert c.post("/raw", content=b"{}", headers={"Content-Type": "text/plain", **AUTH}).status_code == 200
    assert c.post("/raw", json={}).status_code == 200


# ------------------------------------------------------------------------------ a real server, streamed bodies
@pytest.fixture
def server():
    """The guarded app on a real uvicorn server (port chosen by the OS)."""
    app, counter = _app(max_bytes=1 << 20)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    t = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    deadline = time.monotonic() + 10
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}", counter
    srv.should_exit = True
    t.join(10)
    sock.close()


CHUNK = 64 * 1024
TOTAL = 300 * 1024 * 1024


def _chunks(sent: list[int]):
    block = b"x" * CHUNK
    for _ in range(TOTAL // CHUNK):
        sent[0] += CHUNK
        yield block


@pytest.mark.parametrize("path", ["/move", "/raw"])
def test_chunked_without_token_is_401_before_any_byte(server, path):
    url, counter = server
    sent = [0]
    r = httpx.post(url + path, content=_chunks(sent), timeout=30)
    assert r.status_code == 401
    assert counter.received == 0 and counter.calls == 0
    assert r.headers["connection"] == "close"


@pytest.mark.parametrize("path", ["/move", "/raw"])
def test_chunked_over_limit_is_413_after_one_limit(server, path):
    url, counter = server
    sent = [0]
    r = httpx.post(url + path, content=_chunks(sent), headers=AUTH, timeout=30)
    assert r.status_code == 413
    # the app saw at most the limit plus one chunk of the 300 MiB, however uvicorn splits them
    assert counter.received <= (1 << 20) + 2 * CHUNK


def test_chunked_within_limit_passes(server):
    url, counter = server
    r = httpx.post(url + "/raw", content=iter([b"a" * 1000] * 100), headers=AUTH, timeout=30)
    assert r.status_code == 200 and r.json() == {"n": 100_000}


def test_content_length_over_limit_refused_at_once(server):
    url, counter = server
    r = httpx.post(url + "/raw", content=b"x" * ((1 << 20) + 1), headers=AUTH, timeout=30)
    assert r.status_code == 413 and counter.calls == 0


def test_a_refused_body_does_not_stay_in_memory(server):
    """The exception that stops an over-limit read is in a reference cycle with the frame holding the chunks
    read so far; the Guard collects it at once instead of leaving up to the limit per refusal to a later full
    collection (the render service grew 96 MB per refused upload before)."""
    import gc

    from lightdome.common.security import BodyTooLarge

    url, counter = server
    gc.disable()
    try:
        r = httpx.post(url + "/move", content=_chunks([0]), headers=AUTH, timeout=30)  # FastAPI parses the body
        assert r.status_code == 413 and counter.received > 0
        held = [o for o in gc.get_objects() if isinstance(o, BodyTooLarge)
                or (isinstance(o, list) and len(o) > 4 and all(isinstance(x, bytes) for x in o)
                    and sum(map(len, o)) > 256 * 1024)]
        assert not held
    finally:
        gc.enable()
