"""The Objects and Render pages in a real Chromium against the real render service (``lightdome render
--serve`` over a folder of real BTF stores) behind the real gateway: rename and delete with their dialogs,
a delete refused while a job writes the object, provenance as a table, several lamps, camera distance and
field of view, a real failed render (the object deleted under the page) clearing the old results, and the
narrow layout. The Jobs page's next step (Render →) uses the stand-in job API, since a real job needs the
whole pipeline. Screenshots go to the ``artifacts_dir`` fixture."""

from __future__ import annotations

import math
import re
import shutil
import sys

import httpx
import pytest
import zarr

from lightdome.stack import commands
from tests.conftest import stop_process, wait_for
from tests.web.conftest import STANDINS, TOKEN, dashboard_page, free_port, healthy, start, start_gateway

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

AUTH = {"Authorization": f"Bearer {TOKEN}"}
PROVENANCE = {"capture": "/lab/captures/s1.zarr", "capture_session": "s1", "scan": "/lab/objects/can.scan.ply",
              "parameters": {"max_rank": 8, "block_size": 16}, "versions": {"lightdome": "0.1.0"},
              "timings_s": {"prepare": 0.125, "blocks": 3.5}, "job": "3f2a9c"}

pytestmark = pytest.mark.browser



@pytest.fixture(scope="module")
def cylinder(tmp_path_factory):
    """One synthetic BTF store (tests/render/synth.py), copied into each test's objects folder."""
    from tests.render.synth import write_store

    path = tmp_path_factory.mktemp("cylinder") / "cyl.zarr"
    write_store(path)
    zarr.open_group(str(path), mode="r+").attrs.update(provenance=PROVENANCE, scene_name="can")  # truth: can
    return path


@pytest.fixture
def real(tmp_path, cylinder):
    """The real render service over ``objects/`` (``can`` and ``other``) and the real gateway in front; the
    stand-in dome (tests/web/standins.py) for the ground truth."""
    objects = tmp_path / "objects"
    objects.mkdir()
    for name in ("can", "other"):
        shutil.copytree(cylinder, objects / f"{name}.zarr")
    rport, wport, dport = free_port(), free_port(), free_port()
    render, standins = f"http://127.0.0.1:{rport}", f"http://127.0.0.1:{dport}"
    procs = [start(commands.argv(commands.render(stores=objects, port=rport)), tmp_path / "render.log",
                   {"LIGHTDOME_TOKEN": TOKEN, "PYOPENGL_PLATFORM": "egl"}),
             start([sys.executable, str(STANDINS), "--port", str(dport), "--token", TOKEN,
                    "--data-dir", str(tmp_path / "captures")], tmp_path / "standins.log")]
    procs.append(start_gateway(wport, tmp_path / "web.log", rig=None, jobs=None, render=render, objects_dir=objects,
                               dome=f"{standins}/dome"))
    try:
        wait_for(lambda: healthy(f"{standins}/dome/healthz"), 60, what="stand-in dome")
        wait_for(lambda: healthy(f"{render}/healthz"), 90, what="render service")
        wait_for(lambda: healthy(f"http://127.0.0.1:{wport}/healthz"), 60, what="gateway")
        yield f"http://127.0.0.1:{wport}", objects
    finally:
        for p in procs:
            stop_process(p, timeout=10, group=True)


def open_page(browser, base: str, width: int = 1280):
    return dashboard_page(browser, base, width=width, timeout_ms=30_000)


@pytest.fixture
def page(browser, real):
    with open_page(browser, real[0]) as pg:
        yield pg


def listed(base: str) -> list[str]:
    return [o["id"] for o in httpx.get(f"{base}/api/render/v1/objects").json()["objects"]]


def test_provenance_is_a_table_and_the_discs_have_a_legend(page, real, artifacts_dir):
    page.goto("/#/objects/can")
    prov = page.locator("#provenance")
    expect(prov.locator("tr[data-key=capture_session] td").first).to_have_text("s1")
    expect(prov.locator("tr[data-key=capture_session] th").first).to_have_text("Capture session")
    expect(prov.locator("tr[data-key=parameters] tr[data-key=max_rank] td")).to_have_text("8")
    expect(prov.locator("tr[data-key=timings_s] tr[data-key=prepare] td")).to_have_text("0.125")
    assert "{" not in prov.inner_text()  # no raw JSON
    expect(page.locator("#coverage-legend")).to_contain_text("rings are θ 30°, 60° and 90°")
    page.screenshot(path=str(artifacts_dir / "objects-provenance.png"), full_page=True)


def test_rename_asks_refuses_a_taken_name_and_renames(page, real, artifacts_dir):
    base, objects = real
    page.goto("/#/objects/can")
    dialog = page.locator("#object-dialog")
    page.click("#rename-object")
    expect(dialog).to_be_visible()
    page.click("#object-dialog-cancel")
    expect(dialog).to_have_count(0)
    assert listed(base) == ["can", "other"]

    page.click("#rename-object")
    page.fill("#object-new-name", "../x")
    page.click("#object-dialog-ok")
    expect(page.locator("#object-dialog-error")).to_contain_text("letters, digits")
    page.fill("#object-new-name", "other")
    page.click("#object-dialog-ok")
    expect(page.locator("#object-dialog-error")).to_contain_text("'other' already exists")
    page.screenshot(path=str(artifacts_dir / "objects-rename-refused.png"), full_page=True)
    assert listed(base) == ["can", "other"]
    page.fill("#object-new-name", "can-2")
    page.click("#object-dialog-ok")
    expect(dialog).to_have_count(0)
    expect(page.locator("#object-title")).to_have_text("can-2")
    expect(page.locator("button[data-object=can-2]")).to_be_visible()
    expect(page.locator("button[data-object=can]")).to_have_count(0)
    assert listed(base) == ["can-2", "other"] and (objects / "can-2.zarr" / "zarr.json").is_file()
    expect(page.locator("#render-link")).to_have_attribute("href", "#/render/can-2")


def test_delete_asks_then_the_object_is_gone_everywhere(page, real, artifacts_dir):
    base, objects = real
    page.goto("/#/objects/can")
    page.click("#delete-object")
    expect(page.locator("#object-dialog-text")).to_contain_text("cannot be undone")
    page.screenshot(path=str(artifacts_dir / "objects-delete-dialog.png"), full_page=True)
    page.click("#object-dialog-cancel")
    assert listed(base) == ["can", "other"]
    page.click("#delete-object")
    page.click("#object-dialog-ok")
    expect(page.locator("#object-gone")).to_have_text("can was deleted.")
    expect(page.locator("button[data-object=can]")).to_have_count(0)
    assert listed(base) == ["other"] and sorted(p.name for p in objects.iterdir()) == ["other.zarr"]
    assert httpx.get(f"{base}/api/render/v1/objects/can").status_code == 404
    assert httpx.get(f"{base}/api/render/v1/objects/can/quality").status_code == 404


def test_export_downloads_the_store_as_a_zip(page, real, tmp_path):
    import zipfile

    page.goto("/#/objects/can")
    with page.expect_download() as dl:
        page.click("#export-object")
    assert dl.value.suggested_filename == "can.zarr.zip"
    path = tmp_path / "can.zip"
    dl.value.save_as(path)
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None and "can.zarr/zarr.json" in zf.namelist()
        zf.extractall(tmp_path / "unpacked")
    got = zarr.open_group(str(tmp_path / "unpacked" / "can.zarr"), mode="r")
    assert got.attrs["provenance"]["capture_session"] == "s1"


def test_delete_is_refused_while_a_job_writes_the_object(page, real):
    base, objects = real
    partial = objects / "can.zarr.partial-job77"  # a job's store being written (pipeline.stages.partial_path)
    shutil.copytree(objects / "other.zarr", partial)
    zarr.open_group(str(partial), mode="r+").attrs["status"] = "running"
    page.goto("/#/objects/can")
    page.click("#delete-object")
    page.click("#object-dialog-ok")
    expect(page.locator("#object-dialog-error")).to_contain_text("job job77 is writing")
    expect(page.locator("#object-dialog")).to_be_visible()
    page.click("#object-dialog-cancel")
    assert listed(base) == ["can", "other"]


def wait_idle(page):
    page.wait_for_function("window.lightdomeRender && !window.lightdomeRender.renderQ.busy && "
                           "!window.lightdomeRender.renderQ.next && !window.lightdomeRender.truthQ.busy")


def renders_after(page, n: int):
    # the page may not be mounted yet right after goto: no element is no render yet
    page.wait_for_function(f"Number(document.querySelector('#render-img')?.dataset.renders ?? 0) > {n}")
    wait_idle(page)
    return int(page.locator("#render-img").get_attribute("data-renders"))


def test_three_lamps_point_or_distant_camera_distance_and_fov(page, real, artifacts_dir):
    page.goto("/#/render/can")
    n = renders_after(page, 0)
    shown = lambda: page.evaluate("window.lightdomeRender.shown()")  # noqa: E731
    assert len(shown()["lights"]) == 1 and "direction" in shown()["lights"][0]
    page.click("#add-lamp")
    n = renders_after(page, n)
    page.click("#add-lamp")  # the third starts as a point lamp
    n = renders_after(page, n)
    expect(page.locator("#add-lamp")).to_be_disabled()
    lights = shown()["lights"]
    assert len(lights) == 3 and "direction" in lights[1] and "position" in lights[2]
    assert math.dist(lights[2]["position"], (0, 0, 0)) == pytest.approx(400)
    page.select_option("#lamp2-kind", "point")
    n = renders_after(page, n)
    page.fill("#slider-lamp2_distance", "800")
    n = renders_after(page, n)
    assert math.dist(shown()["lights"][1]["position"], (0, 0, 0)) == pytest.approx(800)
    page.fill("#slider-lamp3_intensity", "1.5")
    n = renders_after(page, n)
    assert shown()["lights"][2]["intensity"] == 1.5
    page.fill("#slider-cam_dist", "900")
    n = renders_after(page, n)
    page.fill("#slider-fov", "20")
    n = renders_after(page, n)
    cam = shown()["camera"]
    assert math.dist(cam["position"], (0, 0, 0)) == pytest.approx(900) and cam["fov_deg"] == 20
    expect(page.locator("#slider-fov-value")).to_have_text("20°")
    expect(page.locator("#render-status")).to_contain_text("Rendered")
    page.screenshot(path=str(artifacts_dir / "render-three-lamps.png"), full_page=True)
    page.click("#remove-lamp-1")
    n = renders_after(page, n)
    lights = shown()["lights"]
    assert len(lights) == 2 and math.dist(lights[0]["position"], (0, 0, 0)) == pytest.approx(800)
    expect(page.locator("#add-lamp")).to_be_enabled()
    expect(page.locator("#coverage")).to_contain_text(re.compile("lamp 2", re.I))  # two lamps scored


def test_a_failed_render_clears_the_image_difference_and_psnr(page, real, artifacts_dir):
    base, _ = real
    page.goto("/#/render/can")
    psnr = page.locator("#psnr")
    expect(psnr).to_have_attribute("data-psnr", re.compile(r"\d"), timeout=60_000)
    wait_idle(page)
    assert page.evaluate("document.querySelector('#diff').width") > 0
    # a real failure: the object is deleted under the page, so the next render answers 404
    assert httpx.delete(f"{base}/api/render/v1/objects/can", headers=AUTH).status_code == 200
    page.fill("#slider-bend", "30")
    expect(page.locator("#render-status")).to_contain_text("unknown object 'can'")
    expect(psnr).to_have_text("No comparison: the render failed.")
    assert psnr.get_attribute("data-psnr") is None
    expect(page.locator("#psnr-frame")).to_have_text("")
    assert page.locator("#render-img").get_attribute("src") is None
    wait_idle(page)
    assert page.evaluate("document.querySelector('#diff').width") == 0
    expect(psnr).to_have_text("No comparison: the render failed.")  # the truth that came after changes nothing
    page.screenshot(path=str(artifacts_dir / "render-failed-real.png"), full_page=True)


def test_at_420_px_the_render_is_above_the_sliders(browser, real, artifacts_dir):
    with open_page(browser, real[0], width=420) as page:
        page.goto("/#/render/can")
        renders_after(page, 0)
        img = page.locator("#render-img").bounding_box()
        first = page.locator("#slider-bend").bounding_box()
        assert img["width"] > 200 and img["y"] + img["height"] <= first["y"], (img, first)
        assert img["y"] < 800 / 2  # starts on the first screen
        page.screenshot(path=str(artifacts_dir / "render-narrow.png"), full_page=True)


def test_a_finished_job_links_to_render_its_object(browser, stack, artifacts_dir):
    """Jobs page, next step: Render → for a succeeded job (stand-in job API), none for a failed one."""
    from tests.web.test_dashboard import make_object

    make_object(stack, "linked")
    with open_page(browser, stack.web) as page:
        page.goto("/#/jobs")
        link = page.locator("#jobs a[data-render=linked]")
        expect(link).to_have_text("Render →")
        expect(link).to_have_attribute("href", "#/render/linked")
        page.click("#jobs tr >> text=Details")
        expect(page.locator("#job-render-link")).to_have_attribute("href", "#/render/linked")
        page.screenshot(path=str(artifacts_dir / "jobs-next-step.png"), full_page=True)
        link.click()
        expect(page.locator("#render-object")).to_have_value("linked")
        expect(page.locator("#render-img")).to_have_attribute("data-renders", re.compile(r"[1-9]"))


def test_jobs_page_opens_with_the_session_of_its_link(browser, stack):
    """#/jobs/<session> (the next step a capture page can link to) chooses that session in the form."""
    import httpx as client

    r = client.post(f"{stack.web}/api/rig/v1/sessions", json={"name": "done-s", "plan": "tiny-6"}, headers=AUTH)
    assert r.status_code == 200, r.text
    wait_for(lambda: client.get(f"{stack.web}/api/rig/v1/sessions/done-s").json()["state"] == "finished", 30,
             what="the session")
    with open_page(browser, stack.web) as page:
        page.goto("/#/jobs/done-s")
        expect(page.locator("#job-capture")).to_have_value("done-s")
        page.goto("/#/jobs/never-ran")
        expect(page.locator("#job-error")).to_contain_text("never-ran is not a finished capture")
