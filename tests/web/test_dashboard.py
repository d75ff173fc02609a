"""The dashboard in a real headless Chromium (Playwright) against the real gateway and stand-in backends.

Covers: the whole flow (capture to the end, process, open the object, move a render slider and see the
image change, ground truth and PSNR), pause/resume, abort, a failed session resumed, an error from a
service shown to the user, a service that is down, the token prompt, and the narrow layout. Screenshots
of each page go to the ``artifacts_dir`` fixture.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

playwright_sync = pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

from tests.web.conftest import dashboard_page  # noqa: E402

pytestmark = pytest.mark.browser



@pytest.fixture
def page(browser, stack):
    with dashboard_page(browser, stack.web, token=None) as pg:
        yield pg


def give_token(page, token):
    dialog = page.locator("#token-dialog")
    expect(dialog).to_be_visible()
    page.fill("#token-input", token)
    page.click("#token-ok")
    expect(dialog).to_be_hidden()


def use_token(page, stack):
    """Open the dashboard with the token already in this tab's sessionStorage (as after a prompt)."""
    page.goto("/")
    page.evaluate(f"sessionStorage.setItem('lightdome.token', {stack.token!r})")


def start_capture(page, token, plan: str, n_frames: int, name: str) -> None:
    """Start a session from the capture view; its first action asks for the token."""
    page.goto("/#/capture")
    page.select_option("#plan", plan)
    expect(page.locator("#estimate")).to_contain_text(f"{n_frames} frames")
    page.fill("#session-name", name)
    page.click("#start")
    give_token(page, token)


def submit_job(page, capture: str, obj: str, params: str | None = None) -> None:
    """Submit a processing job from the jobs view (the browser session keeps the token)."""
    page.goto("/#/jobs")
    expect(page.locator(f"#job-capture option[value={capture}]")).to_have_count(1)
    page.select_option("#job-capture", capture)
    page.fill("#job-object", obj)
    if params is not None:
        page.fill("#job-params", params)
    page.click("#submit-job")


def test_whole_flow_capture_process_object_render(page, stack, artifacts_dir):
    page.goto("/#/rig")
    expect(page.locator("#servo-table tbody tr")).to_have_count(4)
    expect(page.locator("#services li[data-service=rig]")).to_have_class(re.compile("up"))
    page.screenshot(path=str(artifacts_dir / "rig.png"), full_page=True)

    start_capture(page, stack.token, "tiny-6", 6, "flow1")
    expect(page.locator("#session-state")).to_contain_text("running")
    expect(page.locator("#session-state")).to_have_text("finished: success", timeout=30_000)
    expect(page.locator("#progress-text")).to_contain_text("Frame 6 of 6")
    expect(page.locator("#frames img")).to_have_count(6)
    expect(page.locator("#latest-img")).to_be_visible()
    # the next step: the Process form with this session chosen
    expect(page.locator("#process-next")).to_have_attribute("href", "#/jobs/flow1")
    page.screenshot(path=str(artifacts_dir / "capture.png"), full_page=True)

    submit_job(page, "flow1", "can1")  # the token is kept for the browser session: no prompt this time
    expect(page.locator("#job-state")).to_have_text("succeeded", timeout=30_000)
    expect(page.locator("#chart-residuals")).to_be_visible()
    expect(page.locator("#chart-ranks")).to_be_visible()
    # the one PSNR of the quality report, named for what it measures
    expect(page.locator("#fit-psnr")).to_have_text("31.42 dB")
    expect(page.locator("#job-detail")).to_contain_text("fit PSNR (captured samples, object texels)")
    page.screenshot(path=str(artifacts_dir / "jobs.png"), full_page=True)

    page.goto("/#/objects")
    page.click("button[data-object=can1]")
    table = page.locator("#compression-table")
    expect(table).to_contain_text("6.96")  # the paper's column
    expect(table).to_contain_text("6.10")  # this store's total
    expect(page.locator("#provenance")).to_contain_text("flow1")
    expect(page.locator("#object-detail")).to_contain_text("fit PSNR (captured samples, object texels)")
    expect(page.locator("#fit-psnr")).to_have_text("31.42 dB")
    page.screenshot(path=str(artifacts_dir / "objects.png"), full_page=True)

    page.click("text=Render this object")
    img = page.locator("#render-img")
    expect(img).to_have_attribute("data-renders", re.compile(r"[1-9]"))
    first = img.get_attribute("src")
    before = int(img.get_attribute("data-renders"))
    slider = page.locator("#slider-bend")
    slider.focus()
    for _ in range(15):  # drag with the keyboard: many input events, few renders
        page.keyboard.press("ArrowRight")
    expect(page.locator("#slider-bend-value")).to_have_text("15°")
    page.wait_for_function(f"Number(document.querySelector('#render-img').dataset.renders) > {before}")
    page.wait_for_function("!window.lightdomeRender.renderQ.busy && !window.lightdomeRender.renderQ.next")
    assert img.get_attribute("src") != first
    sent = page.evaluate("window.lightdomeRender.renderQ.sent")
    assert sent < before + 15, f"{sent} renders for 15 slider steps: requests were not coalesced"
    expect(page.locator("#psnr")).to_contain_text("dB", timeout=30_000)
    psnr = float(page.locator("#psnr").get_attribute("data-psnr"))
    assert 20 < psnr < 80  # truth stand-in = render + small noise on the object
    with page.expect_download() as dl:
        page.click("#download")
    assert dl.value.suggested_filename == "render.png"
    page.screenshot(path=str(artifacts_dir / "render.png"), full_page=True)


def test_pause_resume_and_abort(page, stack, artifacts_dir):
    page.goto("/#/capture")
    page.evaluate(f"sessionStorage.setItem('lightdome.token', {stack.token!r})")
    page.select_option("#plan", "small-12")
    page.fill("#session-name", "pr1")
    page.click("#start")
    expect(page.locator("#session-state")).to_contain_text("running")
    page.click("#pause")
    expect(page.locator("#session-state")).to_have_text("paused")
    held = page.locator("#progress").get_attribute("value")
    page.wait_for_timeout(600)  # paused: no frame may arrive meanwhile
    assert page.locator("#progress").get_attribute("value") == held
    page.screenshot(path=str(artifacts_dir / "paused.png"), full_page=True)
    page.click("#resume")
    expect(page.locator("#session-state")).to_have_text("finished: success", timeout=30_000)
    expect(page.locator("#frames img")).to_have_count(12)

    page.fill("#session-name", "ab1")
    page.select_option("#plan", "paper-72")
    page.click("#start")
    expect(page.locator("#session-state")).to_contain_text("running")
    page.click("#abort")
    expect(page.locator("#session-state")).to_have_text("finished: abort")
    expect(page.locator("#session-reason")).to_contain_text("aborted")
    expect(page.locator("#resume")).to_be_enabled()


def test_failed_session_shows_reason_and_resumes(page, stack, artifacts_dir):
    page.goto("/#/capture")
    page.evaluate(f"sessionStorage.setItem('lightdome.token', {stack.token!r})")
    page.select_option("#plan", "tiny-6")
    page.fill("#session-name", "fail1")
    page.click("#start")
    expect(page.locator("#session-state")).to_have_text("finished: fail", timeout=30_000)
    expect(page.locator("#session-reason")).to_contain_text("overload")
    page.screenshot(path=str(artifacts_dir / "failed.png"), full_page=True)
    page.click("#resume")
    expect(page.locator("#session-state")).to_have_text("finished: success", timeout=30_000)
    expect(page.locator("#frames img")).to_have_count(6)


@pytest.mark.parametrize("stack", [{"frame_interval": 0.01}], indirect=True)
def test_frame_grid_shows_a_long_session_a_page_at_a_time(page, stack):
    """A dense session's frames: one page of thumbnails (FRAMES_PAGE = 96 in web/js/pages/capture.js) that
    follows the capture, never one image per frame at once; earlier pages on request."""
    start_capture(page, stack.token, "dense-250", 250, "long1")
    expect(page.locator("#session-state")).to_have_text("finished: success", timeout=30_000)
    frames = page.locator("#frames img")
    expect(frames).to_have_count(250 - 2 * 96)  # the last page, followed while the frames came in
    expect(page.locator("#frames-page")).to_contain_text("frames 193–250 of 250 (page 3 of 3)")
    assert frames.first.get_attribute("data-index") == "192"
    expect(page.locator("#frames-next")).to_be_disabled()
    page.click("#frames-prev")
    expect(frames).to_have_count(96)
    assert frames.first.get_attribute("data-index") == "96" and frames.last.get_attribute("data-index") == "191"
    page.click("#frames-prev")
    expect(page.locator("#frames-page")).to_contain_text("frames 1–96 of 250 (page 1 of 3)")
    expect(page.locator("#frames-prev")).to_be_disabled()
    page.click("#frames-next")
    page.click("#frames-next")
    expect(frames).to_have_count(58)


def test_service_errors_are_shown(page, stack, artifacts_dir):
    page.goto("/#/rig")
    page.evaluate(f"sessionStorage.setItem('lightdome.token', {stack.token!r})")
    page.select_option("#jog-step", "30")
    for _ in range(3):  # beta 0 -> 90 is allowed, the fourth step would leave the soft limit
        page.click("button[aria-label='jog beta plus']")
        page.wait_for_timeout(300)
    expect(page.locator("#servo-table tr[data-axis=beta]")).to_contain_text("90.00")
    expect(page.locator("button[aria-label='jog beta plus']")).to_be_disabled()  # the limit, shown
    page.goto("/#/capture")
    page.fill("#plan-json", '{"poses": []}')
    page.locator("#plan-json").dispatch_event("change")
    expect(page.locator("#estimate")).to_contain_text("non-empty 'poses'")
    page.fill("#session-name", "bad name!")
    page.fill("#plan-json", "")
    page.click("#start")
    expect(page.locator("#capture-error")).to_contain_text(re.compile(r"rig: name: .*(pattern|invalid)"))
    page.screenshot(path=str(artifacts_dir / "error.png"), full_page=True)


def test_token_prompt_rejects_a_wrong_token_and_cancel_does_nothing(page, stack, artifacts_dir):
    page.goto("/#/rig")
    page.click("#estop")
    dialog = page.locator("#token-dialog")
    expect(dialog).to_be_visible()
    page.fill("#token-input", "wrong")
    page.click("#token-ok")
    expect(page.locator("#token-error")).to_contain_text("not right")
    page.screenshot(path=str(artifacts_dir / "token.png"))
    page.click("#token-cancel")
    expect(dialog).to_be_hidden()
    expect(page.locator("#servo-table tr[data-axis=alpha]")).to_contain_text("on")  # torque untouched
    assert page.evaluate("sessionStorage.getItem('lightdome.token')") is None
    page.keyboard.press("Alt+s")  # the e-stop from the keyboard
    give_token(page, stack.token)
    expect(page.locator("#servo-table tr[data-axis=alpha]")).to_contain_text("off")
    assert page.evaluate("sessionStorage.getItem('lightdome.token')") == stack.token


@pytest.mark.parametrize("stack", [{"render_down": True}], indirect=True)
def test_service_down_is_a_clear_state(page, stack, artifacts_dir):
    page.set_viewport_size({"width": 420, "height": 800})  # narrow window
    page.goto("/#/objects")
    expect(page.locator("#banner")).to_contain_text("Service down: Render")
    expect(page.locator("#services li[data-service=render]")).to_have_class(re.compile("down"))
    expect(page.locator("#objects-state")).to_contain_text("Render service unavailable")
    expect(page.locator("#estop")).to_be_visible()
    page.screenshot(path=str(artifacts_dir / "render-down-narrow.png"), full_page=True)
    page.goto("/#/rig")
    expect(page.locator("#servo-table tbody tr")).to_have_count(4)  # the others still work


def test_keyboard_only_jog_keeps_focus_across_refreshes(page, stack):
    page.goto("/#/rig")
    page.evaluate(f"sessionStorage.setItem('lightdome.token', {stack.token!r})")
    plus = page.locator("button[aria-label='jog alpha plus']")
    plus.focus()
    page.keyboard.press("Enter")
    expect(page.locator("#servo-table tr[data-axis=alpha]")).to_contain_text("5.00")
    page.wait_for_timeout(1500)  # the servo table refreshes every second
    assert page.evaluate("document.activeElement.getAttribute('aria-label')") == "jog alpha plus"
    page.keyboard.press("Enter")
    expect(page.locator("#servo-table tr[data-axis=alpha]")).to_contain_text("10.00")
    # every control on the page has an accessible name
    unnamed = page.evaluate("""[...document.querySelectorAll('button, select, input, textarea')]
        .filter(el => !(el.labels && el.labels.length) && !el.getAttribute('aria-label') && !el.textContent.trim())
        .map(el => el.outerHTML)""")
    assert not unnamed, unnamed


def test_live_stream_reconnects_after_a_backend_restart(page, stack):
    from tests.conftest import wait_for
    from tests.web.conftest import healthy, stop

    page.goto("/#/capture")
    state = page.locator("#stream-state")
    expect(state).to_have_text("· live")
    stop(stack.procs["standins"])
    expect(state).to_have_text("· reconnecting…")
    expect(page.locator("#banner")).to_contain_text("Service down")
    stack.procs["standins"] = stack.restart_backends()
    wait_for(lambda: healthy(f"{stack.backends}/rig/healthz"), 60, what="stand-ins back")
    expect(state).to_have_text("· live", timeout=30_000)
    expect(page.locator("#banner")).to_be_hidden(timeout=10_000)


# ---- the Render page's scores and coverage warning (web/js/metrics.js, docs/dashboard.md) -----------------
def make_object(stack, name: str) -> None:
    """A finished capture processed into an object of the stand-in render service, over HTTP (no browser)."""
    import httpx

    from tests.conftest import wait_for

    auth = {"Authorization": f"Bearer {stack.token}"}
    r = httpx.post(f"{stack.web}/api/rig/v1/sessions", json={"name": f"{name}-s", "plan": "tiny-6"}, headers=auth)
    assert r.status_code == 200, r.text
    wait_for(lambda: httpx.get(f"{stack.web}/api/rig/v1/sessions/{name}-s").json()["state"] == "finished", 30,
             what="the session")
    job = httpx.post(f"{stack.web}/api/process", json={"session": f"{name}-s", "object": name}, headers=auth).json()
    wait_for(lambda: httpx.get(f"{stack.web}/api/jobs/v1/jobs/{job['id']}").json()["state"] == "succeeded", 30,
             what="the job")


def _synthetic_pair():
    """Render and truth (40×30 RGBA) with a known answer. Render: a 20×15 object of value 100, and one
    background pixel (alpha 0) of value 30 that only the whole frame counts. Truth: the same object at
    110 and one more column of object (value 50) where the render shows background."""
    a = np.zeros((30, 40, 4), np.uint8)
    b = np.zeros((30, 40, 4), np.uint8)
    a[5:20, 5:25] = (100, 100, 100, 255)
    b[5:20, 5:25] = (110, 110, 110, 255)
    b[5:20, 25] = (50, 50, 50, 255)
    a[0, 0] = (30, 30, 30, 0)
    # the known answer: 300 pixels off by 10 and 15 off by 50, R, G, B
    mse = (300 * 100 + 15 * 2500) / 315
    return a, b, 10 * np.log10(255 ** 2 / mse)


def test_compare_scores_a_known_pair_exactly(page, stack):
    """compare() of the Render page on a synthetic pair with a known MSE over a known mask, both from
    ImageData and through the page's PNG decoder, against the Python reference (tests/web/metric.py)."""
    import base64
    import io

    from PIL import Image

    from tests.web import metric

    a, b, expected = _synthetic_pair()
    ref = metric.scores(a, b)
    assert ref["psnr_object"] == pytest.approx(expected, abs=1e-9)  # 24.823 dB
    pngs = []
    for arr in (a, b):
        buf = io.BytesIO()
        Image.fromarray(arr, "RGBA").save(buf, format="PNG")
        pngs.append(base64.b64encode(buf.getvalue()).decode())
    # and the render service's own encoder (OpenCV) for the render: the page decodes it to the same bytes
    from lightdome.render.output import encode

    cv_png = encode(a[..., :3].astype(np.float32) / 255, "png", a[..., 3] == 255)
    page.goto("/#/rig")
    got = page.evaluate("""async ([a, b, pngs]) => {
        const { compare, parseCoverage, coverageWarnings } = await import('/js/pages/render.js');
        const { decodePng } = await import('/js/png.js');
        const img = (x) => ({ width: 40, height: 30, data: new Uint8ClampedArray(x) });
        const fromData = compare(img(a), img(b));
        const bytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0)).buffer;
        const [pa, pb] = await Promise.all(pngs.map((s) => decodePng(bytes(s))));
        const canvas = document.createElement('canvas');
        const fromPng = compare(pa, pb, canvas);
        const cv = await decodePng(bytes(pngs[2]));
        const same = cv.hasAlpha && cv.data.every((v, i) => v === pa.data[i]);
        const c = parseCoverage('view=3.0; light=4.0,31.6; pair=5.0,33.0; threshold=25; outside=true');
        const strip = (s) => ({ psnrObject: s.psnrObject, ssimObject: s.ssimObject, psnrFrame: s.psnrFrame,
                               objectPixels: s.objectPixels, box: s.box });
        return { fromData: strip(fromData), fromPng: strip(fromPng), canvas: [canvas.width, canvas.height], same,
                 warnings: coverageWarnings(c),
                 inside: coverageWarnings(parseCoverage('view=3; light=4; pair=5; threshold=25; outside=false')) };
    }""", [a.ravel().tolist(), b.ravel().tolist(), [*pngs, base64.b64encode(cv_png).decode()]])
    assert got["same"]
    for s in (got["fromData"], got["fromPng"]):
        assert s["objectPixels"] == ref["object_pixels"] == 315
        assert s["psnrObject"] == pytest.approx(ref["psnr_object"], abs=1e-9)
        assert s["psnrFrame"] == pytest.approx(ref["psnr_frame"], abs=1e-9)  # the alpha-0 pixel counted
        assert s["ssimObject"] == pytest.approx(ref["ssim_object"], abs=1e-9)
        assert s["box"] == {"x0": 1, "y0": 1, "x1": 30, "y1": 24}  # the object's box grown by 4 px
    assert ref["psnr_frame"] > ref["psnr_object"] + 4  # the shared background inflates the whole frame
    assert got["canvas"] == [40, 30]
    assert got["warnings"] == ["Lamp 2 is 32° from any captured lamp direction: the render extrapolates."]
    assert got["inside"] is None


def _shown_pair(page, stack):
    """The render and the truth of the request on show, fetched again over HTTP (both are deterministic)."""
    import httpx

    from tests.web import metric

    req = page.evaluate("window.lightdomeRender.shown()")
    oid = page.locator("#render-object").input_value()
    r = httpx.post(f"{stack.web}/api/render/v1/objects/{oid}/renders?alpha=true", json=req, timeout=30,
                   headers={"Authorization": f"Bearer {stack.token}"})
    t = httpx.post(f"{stack.web}/api/dome/v1/truth?alpha=true", json={"scene": "can", "request": req}, timeout=60,
                   headers={"Authorization": f"Bearer {stack.token}"})
    assert r.status_code == 200 and t.status_code == 200
    return metric.decode(r.content), metric.decode(t.content), r.headers


def test_render_page_shows_object_psnr_of_the_pair_on_show(page, stack, artifacts_dir):
    from tests.web import metric

    make_object(stack, "obj1")
    use_token(page, stack)  # renders and truths cost CPU: they need the token
    page.goto("/#/render/obj1")
    psnr = page.locator("#psnr")
    expect(psnr).to_contain_text("Object PSNR", timeout=30_000)
    expect(psnr).to_have_attribute("data-psnr", re.compile(r"\d"))
    page.wait_for_function("!window.lightdomeRender.renderQ.busy && !window.lightdomeRender.truthQ.busy")
    render, truth, headers = _shown_pair(page, stack)
    assert render.shape[2] == 4 and set(np.unique(render[..., 3])) == {0, 255}
    ref = metric.scores(render, truth)
    assert float(psnr.get_attribute("data-psnr")) == pytest.approx(ref["psnr_object"], abs=1e-6)
    assert float(psnr.get_attribute("data-ssim")) == pytest.approx(ref["ssim_object"], abs=1e-6)
    assert float(psnr.get_attribute("data-psnr-frame")) == pytest.approx(ref["psnr_frame"], abs=1e-6)
    assert ref["psnr_frame"] > ref["psnr_object"]  # the black background is shared
    expect(psnr).to_contain_text(f"{ref['psnr_object']:.2f} dB")
    expect(page.locator("#psnr-frame")).to_contain_text(f"Whole frame {ref['psnr_frame']:.2f} dB")
    # the default lamp and camera lie inside a paper-72 capture's directions: no warning
    cov = page.locator("#coverage")
    expect(cov).to_have_attribute("data-outside", "false")
    expect(cov).to_contain_text("Within the captured directions")
    assert "x-lightdome-coverage" in headers  # the gateway passes the render service's header through
    page.screenshot(path="/tmp/render-page.png", full_page=True)
    page.screenshot(path=str(artifacts_dir / "render-scores.png"), full_page=True)


def test_render_page_warns_for_a_lamp_outside_the_coverage(page, stack, artifacts_dir):
    make_object(stack, "obj2")
    use_token(page, stack)  # renders and truths cost CPU: they need the token
    page.goto("/#/render/obj2")
    cov = page.locator("#coverage")
    expect(cov).to_have_attribute("data-outside", "false", timeout=30_000)
    page.fill("#slider-lamp_el", "89")  # the lamp straight above: a paper-72 capture never lit from there
    expect(cov).to_have_attribute("data-outside", "true")
    expect(cov).to_contain_text(re.compile(r"Lamp 1 is 3\d° from any captured lamp direction: the render extrapolates"))
    expect(cov).to_have_attribute("role", "alert")
    page.wait_for_function("!window.lightdomeRender.renderQ.busy && !window.lightdomeRender.truthQ.busy")
    page.screenshot(path="/tmp/render-warning.png", full_page=True)
    page.screenshot(path=str(artifacts_dir / "render-warning.png"), full_page=True)
    page.fill("#slider-lamp_el", "40")
    expect(cov).to_have_attribute("data-outside", "false")


def test_render_failure_clears_the_scores(page, stack, artifacts_dir):
    make_object(stack, "obj3")
    use_token(page, stack)  # renders and truths cost CPU: they need the token
    page.goto("/#/render/obj3")
    psnr = page.locator("#psnr")
    expect(psnr).to_have_attribute("data-psnr", re.compile(r"\d"), timeout=30_000)
    # (a 503 is a queue: the page retries it; a 502 is a failure)
    page.route("**/renders*", lambda route: route.fulfill(
        status=502, content_type="application/json", body='{"detail": "render service is unreachable"}'))
    page.fill("#slider-bend", "20")
    expect(page.locator("#render-status")).to_contain_text("unreachable")
    expect(psnr).to_have_text("No comparison: the render failed.")
    assert psnr.get_attribute("data-psnr") is None
    expect(page.locator("#psnr-frame")).to_have_text("")
    expect(page.locator("#coverage")).to_have_text("")
    assert page.locator("#render-img").get_attribute("src") is None
    page.screenshot(path=str(artifacts_dir / "render-failed.png"), full_page=True)
    page.unroute("**/renders*")
    page.fill("#slider-bend", "25")
    expect(psnr).to_have_attribute("data-psnr", re.compile(r"\d"), timeout=30_000)


def test_a_busy_render_is_retried_not_shown_as_a_failure(page, stack):
    """503 (the render queue or the truth renderer busy) is retried after a pause; the pair is then scored."""
    make_object(stack, "obj5")
    use_token(page, stack)
    calls = {"n": 0}

    def busy_once(route):
        calls["n"] += 1
        if calls["n"] == 1:
            route.fulfill(status=503, content_type="application/json", headers={"Retry-After": "1"},
                          body='{"detail": "render queue full; retry shortly"}')
        else:
            route.continue_()

    page.route("**/renders*", busy_once)
    page.goto("/#/render/obj5")
    expect(page.locator("#psnr")).to_have_attribute("data-psnr", re.compile(r"\d"), timeout=30_000)
    assert calls["n"] >= 2
