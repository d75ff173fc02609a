"""The web gateway over real HTTP: proxying, SSE pass-through, errors when a backend is down, health,
metrics, ground truth, the capture -> job helper and the dashboard's files (stand-in backends)."""

from __future__ import annotations

import io
import json
import re
import threading

import httpx
import numpy as np
import pytest
import zarr
from fastapi.testclient import TestClient
from PIL import Image

from lightdome.web.gateway import create_app
from lightdome.web.settings import GatewaySettings, dashboard_dir
from tests.conftest import wait_for
from tests.web.conftest import free_port

REQ = {"camera": {"position": [0, 100, 500], "width": 32, "height": 32},
       "lights": [{"direction": [0.3, 0.5, 1.0]}]}


def test_proxy_passes_answers_and_errors_through(stack):
    r = httpx.get(f"{stack.web}/api/rig/v1/servos")
    assert r.status_code == 200
    assert {s["axis"] for s in r.json()} == {"alpha", "beta", "gamma", "lambda"}
    r = httpx.get(f"{stack.web}/api/rig/v1/sessions/nope")
    assert r.status_code == 404 and "unknown session 'nope'" in r.json()["detail"]
    r = httpx.get(f"{stack.web}/api/jobs/v1/jobs", params={"x": "1"})
    assert r.status_code == 200 and r.json() == {"jobs": []}
    # structured log: one JSON line per proxied request
    def logged():
        lines = [json.loads(x) for x in (stack.root / "web.log").read_text().splitlines() if x.startswith("{")]
        return [x for x in lines if x.get("msg") == "proxy" and x["path"] == "/v1/sessions/nope"]
    entry = wait_for(logged, 10, what="the gateway's log line")[0]
    assert entry["backend"] == "rig" and entry["status"] == 404 and entry["ms"] >= 0


def test_actions_need_the_token_which_the_gateway_forwards(stack):
    body = {"pose": {"alpha": 10}, "relative": True}
    r = httpx.post(f"{stack.web}/api/rig/v1/jog", json=body)
    assert r.status_code == 401
    r = httpx.post(f"{stack.web}/api/rig/v1/jog", json=body, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401 and r.json()["detail"] == "wrong token"
    r = httpx.post(f"{stack.web}/api/rig/v1/jog", json=body, headers={"Authorization": f"Bearer {stack.token}"})
    assert r.status_code == 200 and r.json()["measured"]["alpha"] == 10
    # a move past a soft limit: the backend's 422 and its message reach the client unchanged
    r = httpx.post(f"{stack.web}/api/rig/v1/jog", json={"pose": {"beta": 120}},
                   headers={"Authorization": f"Bearer {stack.token}"})
    assert r.status_code == 422 and "soft limits" in r.json()["detail"]
    assert httpx.get(f"{stack.web}/api/auth/check").status_code == 401
    assert httpx.get(f"{stack.web}/api/auth/check",
                     headers={"Authorization": f"Bearer {stack.token}"}).status_code == 200


def test_sse_streams_through_unbuffered(stack):
    events: list[str] = []

    def listen():
        with httpx.stream("GET", f"{stack.web}/api/rig/v1/events", headers={"Accept": "text/event-stream"},
                          timeout=httpx.Timeout(20, connect=5)) as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            for line in r.iter_lines():
                if line.startswith("event:"):
                    events.append(line.split(":", 1)[1].strip())
                    if "estop" in events:
                        return

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    auth = {"Authorization": f"Bearer {stack.token}"}

    def poke():  # keep making events until the listener, connected by now, has seen one
        httpx.post(f"{stack.web}/api/rig/v1/estop", json={}, headers=auth)
        return "estop" in events
    wait_for(poke, 20, interval=0.3, what="an estop event through the gateway")
    t.join(5)


def test_backend_down_or_unset_is_a_clear_json_error():
    port = free_port()  # nothing listens there
    settings = GatewaySettings(rig_url=f"http://127.0.0.1:{port}", jobs_url=None, render_url=None,
                               connect_timeout_s=1, health_timeout_s=1, token="t")
    with TestClient(create_app(settings)) as c:
        r = c.get("/api/rig/v1/servos")
        assert r.status_code == 502
        assert r.json()["service"] == "rig" and "not reachable" in r.json()["detail"]
        r = c.post("/api/jobs/v1/jobs", json={}, headers={"Authorization": "Bearer t"})
        assert r.status_code == 503 and "not configured" in r.json()["detail"]
        assert c.get("/api/nothing/here").status_code == 404
        h = c.get("/healthz")
        assert h.status_code == 200 and h.json()["status"] == "degraded"
        assert h.json()["backends"]["rig"]["ok"] is False
        assert c.get("/healthz", params={"require": "all"}).status_code == 503
        m = c.get("/metrics").text
        assert 'lightdome_gateway_upstream_errors_total{backend="rig",kind="unreachable"} 1.0' in m
        assert c.post("/api/rig/v1/jog", content=b"x" * 100, headers={"Authorization": "Bearer t", "content-length": str(17 * 1024 * 1024)}).status_code == 413


def test_health_is_green_and_metrics_count_requests(stack):
    h = httpx.get(f"{stack.web}/healthz", params={"require": "all"})
    assert h.status_code == 200, h.text
    assert h.json()["status"] == "ok"
    assert all(b["ok"] for b in h.json()["backends"].values())
    httpx.get(f"{stack.web}/api/render/v1/objects")
    httpx.post(f"{stack.web}/api/render/v1/objects/nope/renders", json=REQ,
               headers={"Authorization": f"Bearer {stack.token}"})  # 404 from the render service
    m = httpx.get(f"{stack.web}/metrics").text
    assert 'lightdome_gateway_render_seconds_count{status="404"} 1.0' in m
    assert re.search(r'lightdome_gateway_requests_total\{backend="render",status="200"\} [1-9]', m)
    assert "lightdome_gateway_upstream_seconds_bucket" in m


def test_truth_is_the_domes_proxied_in_sim_mode(stack):
    """The dashboard's ground truth is the simulated dome's POST /v1/truth, through /api/dome/: the token
    goes through, the dome's answers (PNG, 422) come back; the gateway renders nothing itself."""
    auth = {"Authorization": f"Bearer {stack.token}"}
    assert httpx.post(f"{stack.web}/api/dome/v1/truth", json={"scene": "can", "request": REQ}).status_code == 401
    r = httpx.post(f"{stack.web}/api/dome/v1/truth", json={"scene": "can", "request": REQ}, timeout=60, headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(r.content)).size == (32, 32)
    bad = httpx.post(f"{stack.web}/api/dome/v1/truth", json={"scene": "can", "request": {**REQ, "lights": []}},
                     headers=auth)
    assert bad.status_code == 422 and "lights" in json.dumps(bad.json()["detail"])
    r = httpx.post(f"{stack.web}/api/dome/v1/truth", json={"scene": "nosuch", "request": REQ}, headers=auth)
    assert r.status_code == 422 and r.json()["detail"].startswith("unknown scene 'nosuch'")
    # the gateway's own /api/truth is gone: an unknown API path
    r = httpx.post(f"{stack.web}/api/truth", json={"scene": "can", "request": REQ}, headers=auth)
    assert r.status_code == 404 and "no such API path" in r.json()["detail"]
    config = httpx.get(f"{stack.web}/api/config").json()
    assert config["truth_available"] is True and config["backends"]["dome"] is True
    assert httpx.get(f"{stack.web}/healthz").json()["backends"]["dome"]["ok"] is True


def test_dome_is_404_in_hardware_mode_and_503_when_unset():
    with TestClient(create_app(GatewaySettings(mode="hardware", token=None, dome_url="http://127.0.0.1:9"))) as c:
        r = c.post("/api/dome/v1/truth", json={"scene": "can", "request": REQ})
        assert r.status_code == 404 and "only on the simulated dome" in r.json()["detail"], r.text
        assert "hardware" in r.json()["detail"]
        assert c.get("/api/dome/healthz").status_code == 404
        config = c.get("/api/config").json()
        assert config["truth_available"] is False and "dome" not in config["backends"]
        assert "dome" not in c.get("/healthz").json()["backends"]
    with TestClient(create_app(GatewaySettings(mode="sim", token=None, dome_url=None))) as c:
        r = c.post("/api/dome/v1/truth", json={"scene": "can", "request": REQ})
        assert r.status_code == 503 and "not configured" in r.json()["detail"]
        assert c.get("/api/config").json()["truth_available"] is False
        assert "dome" not in c.get("/healthz").json()["backends"]  # watched only where configured


def test_truth_with_alpha_is_rgba_with_the_object_coverage(stack):
    auth = {"Authorization": f"Bearer {stack.token}"}
    plain = Image.open(io.BytesIO(httpx.post(f"{stack.web}/api/dome/v1/truth",
                                             json={"scene": "can", "request": REQ}, timeout=60,
                                             headers=auth).content))
    r = httpx.post(f"{stack.web}/api/dome/v1/truth?alpha=true", json={"scene": "can", "request": REQ}, timeout=60,
                   headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    rgba = Image.open(io.BytesIO(r.content))
    assert plain.mode == "RGB" and rgba.mode == "RGBA"  # RGB stays the default
    a = np.asarray(rgba)
    assert set(np.unique(a[..., 3])) == {0, 255}
    assert np.array_equal(a[..., :3], np.asarray(plain))


def test_process_turns_a_finished_session_into_a_job(stack):
    auth = {"Authorization": f"Bearer {stack.token}"}
    r = httpx.post(f"{stack.web}/api/rig/v1/sessions", json={"name": "s1", "plan": "tiny-6"}, headers=auth)
    assert r.status_code == 200, r.text
    early = httpx.post(f"{stack.web}/api/process", json={"session": "s1"}, headers=auth)
    assert early.status_code == 409 and "only a session that finished" in early.json()["detail"]
    wait_for(lambda: httpx.get(f"{stack.web}/api/rig/v1/sessions/s1").json()["state"] == "finished", 30,
             what="session s1 to finish")
    objects = stack.root / "objects"
    objects.mkdir(exist_ok=True)

    def files() -> list[str]:  # the gateway writes nothing into the objects folder: only the jobs do
        return sorted(str(p.relative_to(objects)) for p in objects.rglob("*"))

    for headers in ({}, {"Authorization": "Bearer wrong"}):
        r = httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "o1"}, headers=headers)
        assert r.status_code == 401
    assert files() == []
    r = httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "o1"}, headers=auth)
    assert r.status_code == 202, r.text
    job = r.json()
    # the job reads the range scan the session took from the capture store: no scan file, no truth file
    assert job["request"]["capture"] == f"{stack.root}/captures/s1.zarr"
    assert job["request"]["out"] == f"{stack.root}/objects/o1.zarr"
    assert job["request"]["scan"] is None and job["request"]["replace"] is False
    assert files() == []
    # a second job for the object while that one runs: the job API's 409, passed on
    r = httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "o1", "replace": True},
                   headers=auth)
    assert r.status_code == 409 and job["id"] in r.json()["detail"], r.text
    wait_for(lambda: httpx.get(f"{stack.web}/api/jobs/v1/jobs/{job['id']}").json()["state"] == "succeeded", 30,
             what="the job")
    written = files()
    assert written and all(f == "o1.zarr" or f.startswith("o1.zarr/") for f in written)  # the job's store only
    r = httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "o1"}, headers=auth)
    assert r.status_code == 409 and "replace" in r.json()["detail"], r.text
    r = httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "o1", "replace": True},
                   headers=auth)
    assert r.status_code == 202 and r.json()["request"]["replace"] is True, r.text
    assert httpx.post(f"{stack.web}/api/process", json={"session": "s1", "object": "a/b"},
                      headers=auth).status_code == 422


def test_process_answers_the_job_apis_400_for_a_capture_without_a_scan(stack):
    auth = {"Authorization": f"Bearer {stack.token}"}
    r = httpx.post(f"{stack.web}/api/rig/v1/sessions", json={"name": "noscan", "plan": "tiny-6"}, headers=auth)
    assert r.status_code == 200, r.text
    wait_for(lambda: httpx.get(f"{stack.web}/api/rig/v1/sessions/noscan").json()["state"] == "finished", 30,
             what="session noscan to finish")
    g = zarr.open_group(str(stack.root / "captures" / "noscan.zarr"), mode="r+")
    del g["scan_ply"]  # a session that took no scan
    r = httpx.post(f"{stack.web}/api/process", json={"session": "noscan"}, headers=auth)
    assert r.status_code == 400 and "holds no range scan" in r.json()["detail"], r.text
    assert not (stack.root / "objects").exists() or not any((stack.root / "objects").iterdir())


def test_dashboard_files_are_served_and_load_nothing_from_outside(stack):
    r = httpx.get(f"{stack.web}/")
    assert r.status_code == 200 and "<title>lightdome</title>" in r.text
    assert httpx.get(f"{stack.web}/js/app.js").headers["content-type"].startswith(("text/javascript",
                                                                                   "application/javascript"))
    # Offline: no asset refers to another origin.
    for f in dashboard_dir().rglob("*"):
        if f.suffix in (".html", ".js", ".css"):
            text = f.read_text()
            assert not re.search(r"""(src|href)\s*=\s*["']https?://|@import\s+url\(\s*["']?https?:|from\s+["']https?://""",
                                 text), f"{f} loads from outside"


@pytest.mark.parametrize("stack", [{"render_down": True}], indirect=True)
def test_one_backend_down_leaves_the_others_working(stack):
    assert httpx.get(f"{stack.web}/api/rig/v1/servos").status_code == 200
    r = httpx.get(f"{stack.web}/api/render/v1/objects")
    assert r.status_code == 502 and r.json()["service"] == "render"
    h = httpx.get(f"{stack.web}/healthz").json()
    assert h["backends"]["render"]["ok"] is False and h["backends"]["rig"]["ok"] is True


def test_host_origin_and_bad_paths(stack):
    auth = {"Authorization": f"Bearer {stack.token}"}
    port = stack.web.rsplit(":", 1)[1]
    assert httpx.get(f"{stack.web}/api/config", headers={"Host": f"rebind.example:{port}"}).status_code == 400
    assert httpx.get(f"{stack.web}/api/config", headers={"Host": f"localhost:{port}"}).status_code == 200
    r = httpx.post(f"{stack.web}/api/rig/v1/jog", json={"pose": {"alpha": 1}, "relative": True},
                   headers={**auth, "Origin": "http://evil.example"})
    assert r.status_code == 403
    r = httpx.get(f"{stack.web}/api/render/v1/objects/a%00b")  # httpx.InvalidURL on the way out
    assert r.status_code == 400 and "invalid path" in r.json()["detail"]


def test_chunked_upload_without_token_is_refused_before_the_body(stack):
    sent = [0]

    def body():
        for _ in range(300 * 16):  # 300 MiB in 64 KiB chunks
            sent[0] += 65536
            yield b"x" * 65536

    r = httpx.post(f"{stack.web}/api/jobs/v1/jobs", content=body(), timeout=60)
    assert r.status_code == 401
    r = httpx.post(f"{stack.web}/api/jobs/v1/jobs", content=body(), timeout=60,
                   headers={"Authorization": f"Bearer {stack.token}"})
    assert r.status_code == 413


def test_idempotent_requests_are_retried_once_on_a_dropped_connection(caplog):
    """A backend that closes a kept-alive connection without answering (as uvicorn does when its keep-alive
    ends just as a request arrives): GET goes again once and succeeds; POST does not; both are logged."""
    import socket

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    port = srv.getsockname()[1]
    seen = []

    def serve():
        n = 0
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            data = conn.recv(65536)
            seen.append(data.split(b"\r\n", 1)[0])
            n += 1
            if n % 2 == 1:  # every first try: drop it
                conn.close()
                continue
            conn.sendall(b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 2\r\n"
                         b"connection: close\r\n\r\n[]")
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    settings = GatewaySettings(rig_url=f"http://127.0.0.1:{port}", jobs_url=None, render_url=None, token="t")
    try:
        with TestClient(create_app(settings)) as c, caplog.at_level("WARNING", logger="lightdome.web"):
            r = c.get("/api/rig/v1/sessions")
            assert r.status_code == 200 and r.json() == []
            assert seen == [b"GET /v1/sessions HTTP/1.1"] * 2
            r = c.post("/api/rig/v1/sessions", json={}, headers={"Authorization": "Bearer t"})
            assert r.status_code == 502  # not idempotent: never sent twice
            assert len(seen) == 3
            m = c.get("/metrics").text
            assert 'lightdome_gateway_upstream_errors_total{backend="rig",kind="protocol"} 2.0' in m
        errors = [rec for rec in caplog.records if rec.getMessage() == "upstream error"]
        assert [rec.fields["retrying"] for rec in errors] == [True, False]
        assert all(rec.fields["backend"] == "rig" for rec in errors)
    finally:
        srv.close()
