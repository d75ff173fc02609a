"""The Capture page's time-scale control in headless Chromium against the real simulated stack: the dome
(`lightdome sim dome`, with its servo emulator), the rig service on it and the gateway, each its own
process. Setting the time scale on the page reaches the rig configuration, the dome's camera and the servo
emulator; the control is disabled while a session is active, and a refusal shows the server's sentence.
Screenshots go to the ``artifacts_dir`` fixture."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import httpx
import pytest

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

from lightdome.models.rig_config import RigConfig  # noqa: E402
from lightdome.rig.capture import SAMPLE_SIM_CONFIG  # noqa: E402
from lightdome.stack import commands  # noqa: E402
from tests.conftest import ready_process, wait_for  # noqa: E402
from tests.web.conftest import TOKEN, dashboard_page, free_port, healthy, start, start_gateway, stop  # noqa: E402

pytestmark = pytest.mark.browser
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def sim_stack():
    """Dome (with the servo emulator), rig and gateway: (gateway URL, rig URL, dome URL)."""
    base = Path(tempfile.mkdtemp(prefix="ldts-", dir="/tmp"))  # unix socket paths must stay short
    env = {"LIGHTDOME_TOKEN": TOKEN}  # the dome's token too: the rig's dome clients send it
    try:
        data = RigConfig.load(SAMPLE_SIM_CONFIG).model_dump(mode="json")
        data["serial"]["port"] = str(base / "dxl")
        data["scanner"]["kind"] = "none"
        data["time_scale"] = 1.0
        cfg = base / "rig.json"
        cfg.write_text(RigConfig.model_validate(data).model_dump_json())
        ready = base / "dome.json"
        argv = commands.argv(commands.dome(scene="can", config=cfg, port=0, ready_file=ready, time_scale=1,
                                           width=64, height=48, seed=1))
        with ready_process(argv, ready, {**os.environ, **env}, "lightdome sim dome") as (_, info):
            dome_url = info["url"]
            data["camera"]["url"] = dome_url
            cfg.write_text(RigConfig.model_validate(data).model_dump_json())
            rport, wport = free_port(), free_port()
            rig_url, web_url = f"http://127.0.0.1:{rport}", f"http://127.0.0.1:{wport}"
            procs = [start(commands.argv(commands.rig(config=cfg, data_dir=base / "captures", port=rport,
                                                      token=TOKEN)), base / "rig.log", env)]
            procs.append(start_gateway(wport, base / "web.log", rig=rig_url, jobs=None, render=None,
                                       objects_dir=base / "objects"))
            try:
                wait_for(lambda: httpx.get(rig_url + "/healthz", timeout=2).json()["ok"], 60, what="the rig")
                wait_for(lambda: healthy(web_url + "/healthz"), 60, what="the gateway")
                yield web_url, rig_url, dome_url
            finally:
                for p in procs:
                    stop(p)
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture
def page(browser, sim_stack):
    with dashboard_page(browser, sim_stack[0], height=900) as pg:
        yield pg


def test_the_capture_page_sets_the_time_scale_of_the_simulated_stack(page, sim_stack, artifacts_dir):
    _, rig_url, dome_url = sim_stack
    page.goto("/#/capture")
    shown, choice, set_btn = page.locator("#time-scale"), page.locator("#time-scale-choice"), page.locator("#time-scale-set")
    expect(shown).to_have_text("1.0×")
    expect(choice).to_have_value("1")
    expect(set_btn).to_be_enabled()
    choice.select_option("20")
    set_btn.click()
    expect(shown).to_have_text("20×")
    world = httpx.get(dome_url + "/v1/world").json()
    assert world["time_scale"] == 20 and world["emulator_time_scale"] == 20
    assert httpx.get(rig_url + "/v1/rig").json()["config"]["time_scale"] == 20
    page.screenshot(path=str(artifacts_dir / "capture-time-scale.png"), full_page=True)
    page.reload()  # the rig's state, not the page's
    expect(shown).to_have_text("20×")
    expect(choice).to_have_value("20")

    choice.select_option("0")
    set_btn.click()
    expect(shown).to_have_text("0 (instant)")
    assert httpx.get(dome_url + "/v1/world").json()["emulator_time_scale"] == 0

    # a value the rig refuses (only a hand-made request can send one): the server's sentence is shown
    page.evaluate("""() => { const s = document.querySelector('#time-scale-choice');
                             s.append(new Option('5000×', '5000')); s.value = '5000'; }""")
    set_btn.click()
    expect(page.locator("#time-scale-error")).to_contain_text("less than or equal to 1000")
    expect(shown).to_have_text("0 (instant)")


def test_the_time_scale_control_is_disabled_while_a_session_is_active(page, sim_stack, artifacts_dir):
    _, rig_url, dome_url = sim_stack
    assert httpx.put(rig_url + "/v1/rig/time_scale", json={"time_scale": 1}, headers=AUTH).status_code == 200
    page.goto("/#/capture")
    expect(page.locator("#time-scale")).to_have_text("1.0×")
    r = httpx.post(rig_url + "/v1/sessions", json={"name": "slow", "plan": "paper-72"}, headers=AUTH)
    assert r.status_code == 201, r.text
    try:
        expect(page.locator("#time-scale-set")).to_be_disabled()
        expect(page.locator("#time-scale-choice")).to_be_disabled()
        expect(page.locator("#time-scale-note")).to_have_text("blocked while session slow is active")
        page.screenshot(path=str(artifacts_dir / "capture-time-scale-blocked.png"), full_page=True)
        # the rig refuses it too, with a sentence (what the page would show had it tried)
        r = httpx.put(rig_url + "/v1/rig/time_scale", json={"time_scale": 20}, headers=AUTH)
        assert r.status_code == 409 and "while session 'slow'" in r.json()["detail"]
    finally:
        httpx.post(rig_url + "/v1/sessions/slow/abort", headers=AUTH)
    wait_for(lambda: httpx.get(rig_url + "/v1/sessions/slow").json()["state"] == "finished", 60,
             what="the session to stop")
    expect(page.locator("#time-scale-set")).to_be_enabled(timeout=10_000)
    expect(page.locator("#time-scale-note")).to_have_text("")
    assert httpx.get(dome_url + "/v1/world").json()["time_scale"] == 1
