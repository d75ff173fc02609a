"""The whole system as a user starts it: `lightdome up` (real simulated dome, rig service, job API, Celery
worker on a private Redis, render service, web gateway), driven through the gateway only.

Health checks, a capture, a job and a render; then the faults of the whole system: Redis restarted
during a job, the rig service killed during a session, the disk filling during a capture; a job whose
BTF store is on an S3-compatible server (moto); and Ctrl-C stopping every process.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import zarr
from PIL import Image

from tests.conftest import wait_for
from tests.system.conftest import TINY, capture, pid_alive, start_up, stop_up, wait_job
from tests.web.conftest import free_port

pytestmark = pytest.mark.slow

REQ = {"camera": {"position": [0, 80, 400], "width": 64, "height": 64, "fov_deg": 30},
       "lights": [{"direction": [0.3, 0.5, 1.0]}]}


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """moto's S3 server on a free port, or None when moto is not installed."""
    try:
        import moto  # noqa: F401
        import s3fs  # noqa: F401
    except ImportError:
        yield None
        return
    port = free_port()
    exe = shutil.which("moto_server", path=str(sys.executable.rsplit("/", 1)[0])) or "moto_server"
    proc = subprocess.Popen([exe, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    wait_for(lambda: httpx.get(url, timeout=1).status_code < 500, 60, what="moto S3 server")
    env = {"FSSPEC_S3_ENDPOINT_URL": url, "FSSPEC_S3_KEY": "test", "FSSPEC_S3_SECRET": "test",
           "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    yield {"url": url, "env": env}
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="module")
def up(tmp_path_factory, private_redis, s3):
    data = tmp_path_factory.mktemp("lab")
    # A task whose acknowledgement was lost with the Redis connection is redelivered after the
    # visibility timeout (30 s by default, renewed by the worker's lease while it lives); the tasks are idempotent, so a shorter one is safe here.
    env = {"LIGHTDOME_VISIBILITY_TIMEOUT": "15", **(s3 or {}).get("env", {})}
    stack = start_up(data, redis_url=private_redis.url, env=env)
    yield stack
    stop_up(stack)


def test_every_health_check_is_green(up):
    h = up.get("/healthz", params={"require": "all"})
    assert h.status_code == 200, h.text
    assert {n: b["ok"] for n, b in h.json()["backends"].items()} == {"rig": True, "jobs": True, "render": True,
                                                                      "dome": True}
    for name in ("rig", "jobs", "render", "dome"):
        r = httpx.get(f"http://127.0.0.1:{up.ports[name]}/healthz", timeout=5)
        assert r.status_code == 200 and r.json().get("ok") is not False, (name, r.text)
    assert "lightdome_gateway_requests_total" in up.get("/metrics").text
    assert up.get("/").status_code == 200  # the dashboard


def test_capture_job_and_render_through_the_gateway(up):
    s = capture(up, "s1")
    assert s["exit_status"] == "success" and s["progress"]["frame"] == 8
    assert up.get("/api/rig/v1/sessions/s1/frames/7/thumbnail").headers["content-type"] == "image/png"
    r = up.post("/api/process", {"session": "s1", "object": "o1", "params": TINY})
    assert r.status_code in (200, 202), r.text
    job = wait_job(up, r.json()["id"])
    assert job["state"] == "succeeded", job
    # the job read the scan the session took from the capture store, and the dome's true scan transform
    # with it (the capture's attribute scan_truth), so the alignment is scored against it; the gateway
    # wrote no file beside the object's store
    assert job["request"]["scan"] is None
    assert zarr.open_group(str(up.data / "captures" / "s1.zarr"), mode="r").attrs["scan_truth"]
    assert not list((up.data / "objects").glob("o1.scan*"))
    quality = next(o for o in up.get("/api/render/v1/objects").json()["objects"] if o["id"] == "o1")["quality"]
    assert "rotation_error_deg" in quality.get("alignment", {}), quality
    objects = {o["id"] for o in up.get("/api/render/v1/objects").json()["objects"]}
    assert "o1" in objects
    plain = up.post("/api/render/v1/objects/o1/renders", REQ)
    bent = up.post("/api/render/v1/objects/o1/renders",
                   {**REQ, "deformation": [{"op": "bend", "angle_deg": 60, "axis": [1, 0, 0]}]})
    assert plain.status_code == bent.status_code == 200, (plain.text, bent.text)
    a, b = (np.asarray(Image.open(io.BytesIO(x.content))) for x in (plain, bent))
    assert a.shape[:2] == (64, 64) and a.any(), "the render is empty"
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 0, "bending did not change the image"
    truth = up.post("/api/dome/v1/truth", {"scene": "can", "request": REQ})
    assert truth.status_code == 200 and truth.headers["content-type"] == "image/png"
    pics = up.get("/api/render/v1/objects/o1/quality").json()
    assert len(pics["rank_per_patch"]) == 16 and sum(pics["residual_histogram"]["counts"]) > 0


def test_redis_restarted_during_a_job_finishes(up, private_redis):
    if not (up.data / "captures" / "s1.zarr").exists():
        capture(up, "s1")
    # the outage falls inside a block task (each sleeps 2 s): the running task goes on, and publishing the
    # chord's next step waits for Redis. (An outage in the few milliseconds between one task's end and
    # the next one's publish can still lose that step until the visibility timeout: a known gap.)
    r = up.post("/api/process", {"session": "s1", "object": "o-redis", "params": {**TINY, "fault_delay_s": 2.0}})
    assert r.status_code in (200, 202), r.text
    jid = r.json()["id"]
    wait_for(lambda: up.get(f"/api/jobs/v1/jobs/{jid}").json()["stage"] == "blocks", 90,
             what="the job to reach its blocks")
    private_redis.restart(down_s=2.0)
    job = wait_job(up, jid, timeout=90)
    assert job["state"] == "succeeded", job
    assert zarr.open_group(str(up.data / "objects" / "o-redis.zarr"), mode="r").attrs["status"] == "success"


def test_rig_killed_during_a_session_resumes_without_losing_a_frame(up):
    r = up.post("/api/rig/v1/sessions", {"name": "k1", "plan": "small-24"})
    assert r.status_code in (200, 201), r.text
    wait_for(lambda: up.get("/api/rig/v1/sessions/k1").json()["progress"]["frame"] >= 3, 60,
             interval=0.05, what="three frames")
    store = zarr.open_group(str(up.data / "captures" / "k1.zarr"), mode="r")
    first = np.asarray(store["images"][0])
    old_pid = up.pids()["rig"]
    import os
    import signal

    os.kill(old_pid, signal.SIGKILL)
    # `lightdome up` restarts the rig service by itself
    wait_for(lambda: up.pids()["rig"] != old_pid, 30, what="the supervisor to restart the rig")
    wait_for(lambda: httpx.get(f"http://127.0.0.1:{up.ports['rig']}/healthz", timeout=2).json().get("ok"), 90,
             interval=0.3, what="the restarted rig to be healthy")
    before = up.get("/api/rig/v1/sessions/k1")
    assert before.status_code == 200, before.text
    done_before = int(np.asarray(zarr.open_group(str(up.data / "captures" / "k1.zarr"), mode="r")["written"]).sum())
    assert 0 < done_before < 24
    res = up.post("/api/rig/v1/sessions/k1/resume")
    assert res.status_code == 200, res.text
    s = wait_for(lambda: (lambda x: x if x["state"] == "finished" else None)(
        up.get("/api/rig/v1/sessions/k1").json()), 120, interval=0.2, what="the resumed session")
    assert s["exit_status"] == "success", s
    store = zarr.open_group(str(up.data / "captures" / "k1.zarr"), mode="r")
    assert np.asarray(store["written"]).all(), "a frame is missing after the resume"
    assert np.array_equal(np.asarray(store["images"][0]), first), "frame 0 was overwritten"
    assert np.isfinite(np.asarray(store["poses/measured"])).all()


def test_disk_full_during_capture_fails_with_reason_and_keeps_frames(up):
    captures = up.data / "captures"
    # a 128 KiB tmpfs over the rig's data directory: room for a few 64x48 frames, not for 24
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(captures)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.strip()})")
    try:
        s = capture(up, "full1", plan="small-24")
        assert s["exit_status"] == "fail", s
        assert "space" in (s["reason"] or "").lower() or "ENOSPC" in (s["reason"] or ""), s["reason"]
        store = zarr.open_group(str(captures / "full1.zarr"), mode="r")
        written = np.asarray(store["written"])
        assert 0 < written.sum() < 24, written
        for i in np.flatnonzero(written):  # every frame marked written is really there
            assert np.asarray(store["images"][int(i)]).any()
    finally:
        subprocess.run(["umount", str(captures)], check=False)
    # with room again the rig goes on: a new session succeeds
    assert capture(up, "after-full")["exit_status"] == "success"


def test_job_with_its_btf_store_on_s3(up, s3):
    if s3 is None:
        pytest.skip("moto[server] and s3fs are not installed")
    import s3fs

    fs = s3fs.S3FileSystem(key="test", secret="test", client_kwargs={"endpoint_url": s3["url"]})
    fs.mkdir("ldtest")
    if not (up.data / "captures" / "s1.zarr").exists():
        capture(up, "s1")
    body = {"capture": str(up.data / "captures" / "s1.zarr"), "scan": None,  # the capture's own scan
            "out": "s3://ldtest/o-s3.zarr", "params": TINY}
    r = up.post("/api/jobs/v1/jobs", body)
    assert r.status_code in (200, 202), r.text
    job = wait_job(up, r.json()["id"], timeout=300)
    assert job["state"] == "succeeded", job
    g = zarr.open_group("s3://ldtest/o-s3.zarr", mode="r",
                        storage_options={"key": "test", "secret": "test", "endpoint_url": s3["url"]})
    assert g.attrs["status"] == "success"
    assert np.asarray(g["pca/rank"]).shape == (16,)


@pytest.mark.browser
def test_dashboard_whole_flow_on_the_real_services(up, artifacts_dir):
    """The dashboard in headless Chromium on the real stack: capture, process, object, render, truth."""
    sync_api = pytest.importorskip("playwright.sync_api")
    from tests.web.conftest import ARGS, CHROMIUM
    from tests.web.test_dashboard import start_capture, submit_job

    expect = sync_api.expect
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        page = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=up.web).new_page()
        page.set_default_timeout(30_000)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto("/#/rig")
        expect(page.locator("#servo-table tbody tr")).to_have_count(4)
        page.screenshot(path=str(artifacts_dir / "rig.png"), full_page=True)

        start_capture(page, up.token, "tiny-8", 8, "b1")
        expect(page.locator("#session-state")).to_have_text("finished: success", timeout=120_000)
        expect(page.locator("#frames img")).to_have_count(8)
        page.screenshot(path=str(artifacts_dir / "capture.png"), full_page=True)

        submit_job(page, "b1", "b1", json.dumps(TINY))
        expect(page.locator("#job-state")).to_have_text("succeeded", timeout=180_000)
        expect(page.locator("#chart-ranks")).to_be_visible()
        page.screenshot(path=str(artifacts_dir / "jobs.png"), full_page=True)

        page.goto("/#/objects")
        page.click("button[data-object=b1]")
        expect(page.locator("#compression-table")).to_contain_text("6.96")
        page.screenshot(path=str(artifacts_dir / "objects.png"), full_page=True)

        page.click("text=Render this object")
        page.select_option("#render-size", "128")
        img = page.locator("#render-img")
        page.wait_for_function("Number(document.querySelector('#render-img').dataset.renders || 0) > 0")
        page.wait_for_function("!window.lightdomeRender.renderQ.busy && !window.lightdomeRender.renderQ.next")
        before, src = int(img.get_attribute("data-renders")), img.get_attribute("src")
        page.locator("#slider-bend").focus()
        for _ in range(20):
            page.keyboard.press("ArrowRight")
        page.wait_for_function(f"Number(document.querySelector('#render-img').dataset.renders) > {before}")
        page.wait_for_function("!window.lightdomeRender.renderQ.busy && !window.lightdomeRender.renderQ.next")
        assert img.get_attribute("src") != src
        expect(page.locator("#psnr")).to_contain_text("dB", timeout=60_000)
        page.screenshot(path=str(artifacts_dir / "render.png"), full_page=True)

        # pause, resume and abort a longer session on the real rig
        page.goto("/#/capture")
        page.select_option("#plan", "paper-72")
        page.fill("#session-name", "pa1")
        page.click("#start")
        expect(page.locator("#session-state")).to_have_text("running")
        page.click("#pause")
        expect(page.locator("#session-state")).to_have_text("paused")
        page.click("#resume")
        expect(page.locator("#session-state")).to_have_text("running")
        page.click("#abort")
        expect(page.locator("#session-state")).to_have_text("finished: abort")
        expect(page.locator("#session-reason")).to_contain_text("abort")
        page.screenshot(path=str(artifacts_dir / "aborted.png"), full_page=True)
        # an error from the real rig service, shown where the user is looking
        page.fill("#session-name", "b1")
        page.select_option("#plan", "tiny-8")
        page.click("#start")
        expect(page.locator("#capture-error")).to_contain_text("already exists")
        browser.close()
    assert not errors, errors


def test_ctrl_c_stops_every_process(up):
    pids = up.pids()
    assert {"dome", "rig", "jobs", "worker-1", "render", "web"} <= set(pids)
    assert all(pid_alive(p) for p in pids.values())
    code = stop_up(up)
    assert code == 0, up.text()[-2000:]
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(pid_alive(p) for p in pids.values()):
        time.sleep(0.2)
    assert not [n for n, p in pids.items() if pid_alive(p)], "processes left running after Ctrl-C"
    assert "all processes stopped" in up.text()


def test_embedded_broker_without_redis(tmp_path):
    """No Redis URL: the job API and the worker use the embedded SQLite broker; a job still runs."""
    stack = start_up(tmp_path / "lab", redis_url=None, env={"LIGHTDOME_REDIS_URL": ""})
    try:
        assert "broker      embedded" in stack.text()
        assert stack.get("/healthz", params={"require": "all"}).status_code == 200
        assert capture(stack, "e1")["exit_status"] == "success"
        r = stack.post("/api/process", {"session": "e1", "object": "e1", "params": TINY})
        assert r.status_code in (200, 202), r.text
        job = wait_job(stack, r.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        assert (tmp_path / "lab" / "run" / "broker").is_dir()
    finally:
        assert stop_up(stack) == 0, stack.text()[-2000:]
