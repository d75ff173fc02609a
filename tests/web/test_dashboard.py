"""The dashboard in a real headless Chromium (Playwright) against the real gateway and stand-in backends.

Covers: the whole flow (capture to the end, process, open the object, move a render slider and see the
image change, ground truth and PSNR), pause/resume, abort, a failed session resumed, an error from a
service shown to the user, a service that is down, the token prompt, and the narrow layout. Screenshots
of each page go to the ``artifacts_dir`` fixture.
"""

from __future__ import annotations

import re

import pytest

playwright_sync = pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect, sync_playwright  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def page(browser, stack):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=stack.web)
    pg = ctx.new_page()
    pg.set_default_timeout(20_000)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def give_token(page, token):
    dialog = page.locator("#token-dialog")
    expect(dialog).to_be_visible()
    page.fill("#token-input", token)
    page.click("#token-ok")
    expect(dialog).to_be_hidden()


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
    page.screenshot(path=str(artifacts_dir / "capture.png"), full_page=True)

    submit_job(page, "flow1", "can1")  # the token is kept for the browser session: no prompt this time
    expect(page.locator("#job-state")).to_have_text("succeeded", timeout=30_000)
    expect(page.locator("#chart-residuals")).to_be_visible()
    expect(page.locator("#chart-ranks")).to_be_visible()
    page.screenshot(path=str(artifacts_dir / "jobs.png"), full_page=True)

    page.goto("/#/objects")
    page.click("button[data-object=can1]")
    table = page.locator("#compression-table")
    expect(table).to_contain_text("6.96")  # the paper's column
    expect(table).to_contain_text("6.10")  # this store's total
    expect(page.locator("#provenance")).to_contain_text("flow1")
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
    assert 20 < psnr < 80  # truth stand-in = render + small noise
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
