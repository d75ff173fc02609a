"""The dashboard's Rig and Capture pages in headless Chromium against the real rig service (its own
process, the real driver over the servo emulator's pty) behind the real gateway.

Covers: the E-STOP shown until torque is on again (jogs, Home and Start blocked meanwhile), Home asking
before it moves every axis, drift-free 0.5° jogs, a wrong plan as a readable sentence, the time scale, and
the watched session kept across a visit to another page. Screenshots go to the ``artifacts_dir`` fixture.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

import httpx
import pytest

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

from lightdome.sim.servos.testing import spawn_emulator  # noqa: E402
from lightdome.stack import commands  # noqa: E402
from tests.conftest import wait_for  # noqa: E402
from tests.rig.conftest import sim_config  # noqa: E402
from tests.web.conftest import TOKEN, dashboard_page, free_port, healthy, start, start_gateway, stop  # noqa: E402

pytestmark = pytest.mark.browser
TIME_SCALE = 20.0



@pytest.fixture
def real_rig():
    """The rig service on the emulator and the gateway in front: (gateway URL, rig URL)."""
    base = Path(tempfile.mkdtemp(prefix="ldweb-", dir="/tmp"))  # unix socket paths must stay short
    try:
        with spawn_emulator(base / "dxl", time_scale=TIME_SCALE) as emu:
            cfg = base / "rig.json"
            cfg.write_text(sim_config(emu.link, TIME_SCALE).model_dump_json())
            rport, wport = free_port(), free_port()
            rig_url, web_url = f"http://127.0.0.1:{rport}", f"http://127.0.0.1:{wport}"
            procs = [start(commands.argv(commands.rig(config=cfg, data_dir=base / "captures", port=rport,
                                                      token=TOKEN)), base / "rig.log")]
            procs.append(start_gateway(wport, base / "web.log", rig=rig_url, jobs=None, render=None,
                                       objects_dir=base / "objects"))
            try:
                wait_for(lambda: httpx.get(rig_url + "/healthz", timeout=2).json()["ok"], 60, what="the rig")
                wait_for(lambda: healthy(web_url + "/healthz"), 60, what="the gateway")
                yield web_url, rig_url
            finally:
                for p in procs:
                    stop(p)
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture
def page(browser, real_rig):
    with dashboard_page(browser, real_rig[0]) as pg:
        yield pg


def servo(rig_url: str, axis: str) -> dict:
    return next(s for s in httpx.get(rig_url + "/v1/servos").json() if s["axis"] == axis)


def test_estop_stays_shown_and_blocks_moves_until_torque_on(page, real_rig, artifacts_dir):
    _, rig_url = real_rig
    page.goto("/#/rig")
    expect(page.locator("#servo-table tbody tr")).to_have_count(4)
    expect(page.locator("#estop-state")).to_be_hidden()
    page.click("#estop")
    notice = page.locator("#estop-state")
    expect(notice).to_contain_text("E-STOP in effect")
    expect(page.locator("button[aria-label='jog alpha plus']")).to_be_disabled()
    expect(page.locator("button[aria-label='jog beta minus']")).to_be_disabled()
    expect(page.locator("#home")).to_be_disabled()
    page.screenshot(path=str(artifacts_dir / "rig-estopped.png"), full_page=True)
    page.reload()  # persistent: it is the rig's state, not a message of the moment
    expect(notice).to_contain_text("E-STOP in effect")
    page.goto("/#/capture")
    expect(page.locator("#capture-estop")).to_be_visible()
    expect(page.locator("#start")).to_be_disabled()
    page.screenshot(path=str(artifacts_dir / "capture-estopped.png"), full_page=True)
    page.goto("/#/rig")
    page.click("#torque-on")
    expect(notice).to_be_hidden()
    expect(page.locator("button[aria-label='jog alpha plus']")).to_be_enabled()
    assert httpx.get(rig_url + "/v1/rig").json()["state"] == "ready"
    assert all(s["torque_enabled"] for s in httpx.get(rig_url + "/v1/servos").json())


def test_home_asks_before_moving_every_axis(page, real_rig, artifacts_dir):
    _, rig_url = real_rig
    page.goto("/#/rig")
    page.click("button[aria-label='jog alpha plus']")  # 5° steps
    alpha = page.locator("output[aria-label='alpha position']")
    expect(alpha).to_have_text(" 5.0° ")
    page.click("#home")
    dialog = page.locator("#home-confirm")
    expect(dialog).to_be_visible()
    expect(dialog).to_contain_text("α 0.0°")
    page.screenshot(path=str(artifacts_dir / "home-confirm.png"))
    page.click("#home-confirm-cancel")
    expect(dialog).to_be_hidden()
    assert round(servo(rig_url, "alpha")["goal_position_deg"]) == 5  # nothing moved
    page.click("#home")
    page.click("#home-confirm-ok")
    expect(alpha).to_have_text(" 0.0° ")


def test_six_half_degree_jogs_show_beta_at_three_degrees(page, real_rig):
    _, rig_url = real_rig
    page.goto("/#/rig")
    page.select_option("#jog-step", "0.5")
    for _ in range(6):
        page.click("button[aria-label='jog beta plus']")
    expect(page.locator("output[aria-label='beta position']")).to_have_text(" 3.0° ")
    wait_for(lambda: abs(servo(rig_url, "beta")["goal_position_deg"] - 3.0) < 360 / 4096, 20,
             what="beta's goal at 3.0° (within a tick)")


def test_a_wrong_plan_reads_as_a_sentence(page):
    page.goto("/#/capture")
    page.fill("#plan-json", '{"grid": {"alpha": {"start": 0, "stop": 10, "step": -1}}}')
    page.locator("#plan-json").dispatch_event("change")
    estimate = page.locator("#estimate")
    expect(estimate).to_contain_text("plan.grid.alpha.step: Input should be greater than 0")
    page.click("#start")
    error = page.locator("#capture-error")
    expect(error).to_contain_text("plan.grid.alpha.step: Input should be greater than 0")
    for shown in (estimate.text_content(), error.text_content()):
        assert not re.search(r"function-after|CapturePlan|valid string|AxisRange", shown), shown
    page.fill("#plan-json", '{"name": "empty"}')
    page.click("#start")
    expect(error).to_have_text("rig: plan: a plan needs exactly one of `grid` (axis values) or `poses` (explicit list)")


def test_capture_shows_the_time_scale_and_keeps_the_watched_session(page, artifacts_dir):
    page.goto("/#/capture")
    expect(page.locator("#time-scale")).to_have_text("20×")
    # this rig's camera is the synthetic one: no dome, so no time scale to change (the rig refuses it too)
    expect(page.locator("#time-scale-set")).to_be_disabled()
    expect(page.locator("#time-scale-note")).to_contain_text("no simulated dome")
    page.select_option("#plan", "tiny-8")
    page.fill("#session-name", "kept1")
    page.click("#start")
    expect(page.locator("#session-state")).to_have_text("finished: success", timeout=60_000)
    page.click("nav a[data-page=rig]")
    expect(page.locator("#servo-table tbody tr")).to_have_count(4)
    page.click("nav a[data-page=capture]")
    expect(page.locator("#session-id")).to_have_text("kept1")
    expect(page.locator("#session-state")).to_have_text("finished: success")
    expect(page.locator("#frames img")).to_have_count(8)
    page.screenshot(path=str(artifacts_dir / "capture-kept.png"), full_page=True)
