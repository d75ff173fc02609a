"""Fixtures for the gateway and dashboard tests: stand-in backends and a real gateway, as subprocesses."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from lightdome.stack import commands
from tests.conftest import REPO, stop_process, wait_for

# Debian's Chromium, driven headless by Playwright (the browser tests, marker ``browser``)
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


TOKEN = "test-token-7"


@contextlib.contextmanager
def dashboard_page(browser, base: str, *, width: int = 1280, height: int = 800, timeout_ms: int = 20_000,
                   token: str | None = TOKEN):
    """A page of the dashboard at ``base`` in a fresh browser context, with ``token`` in its session storage
    as after the token prompt (None: no token given). On leaving, no JavaScript error may have happened."""
    ctx = browser.new_context(viewport={"width": width, "height": height}, base_url=base)
    errors: list[str] = []
    try:
        page = ctx.new_page()
        page.set_default_timeout(timeout_ms)
        page.on("pageerror", lambda e: errors.append(str(e)))
        if token is not None:
            page.goto("/")
            page.evaluate(f"sessionStorage.setItem('lightdome.token', {token!r})")
        yield page
    finally:
        ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"
STANDINS = Path(__file__).with_name("standins.py")


def free_port() -> int:
    return commands.free_port()


def start(argv: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    fh = open(log, "wb")
    return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(
                                [str(REPO / "services"), str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]),
                                 **(env or {})})


def stop(proc: subprocess.Popen) -> None:
    stop_process(proc, timeout=10, group=True)


def healthy(url: str) -> bool:
    return httpx.get(url, timeout=1).status_code == 200


@dataclass
class Stack:
    web: str  # gateway base URL
    backends: str  # stand-ins base URL
    token: str
    procs: dict
    root: Path  # captures/ and objects/ live here
    restart_backends: object = None  # () -> Popen: start the stand-ins again on the same port


def start_gateway(port: int, log: Path, *, rig: str | None, jobs: str | None, render: str | None,
                  objects_dir: Path, mode: str = "sim", token: str = TOKEN, dome: str | None = None
                  ) -> subprocess.Popen:
    argv = commands.argv(commands.web(port=port, rig_url=rig, jobs_url=jobs, render_url=render,
                                      objects_dir=objects_dir, mode=mode, scene="can", dome_url=dome))
    return start(argv, log, {"LIGHTDOME_TOKEN": token})


@pytest.fixture
def stack(tmp_path, request):
    """Stand-in rig/jobs/render/dome in one process and the real gateway (``lightdome web``) in front.

    Parametrise indirectly with {"render_down": True} to leave the render service unreachable.
    """
    opts = getattr(request, "param", {}) or {}
    bport, wport = free_port(), free_port()
    backends = f"http://127.0.0.1:{bport}"
    standins_argv = [sys.executable, str(STANDINS), "--port", str(bport), "--token", TOKEN,
                     "--frame-interval", str(opts.get("frame_interval", 0.15)),
                     "--data-dir", str(tmp_path / "captures")]
    procs = {"standins": start(standins_argv, tmp_path / "standins.log")}
    render = f"http://127.0.0.1:{free_port()}" if opts.get("render_down") else f"{backends}/render"
    procs["web"] = start_gateway(wport, tmp_path / "web.log", rig=f"{backends}/rig", jobs=f"{backends}/jobs",
                                 render=render, objects_dir=tmp_path / "objects", dome=f"{backends}/dome")
    try:
        wait_for(lambda: healthy(f"{backends}/rig/healthz"), 60, what="stand-in backends")
        wait_for(lambda: healthy(f"http://127.0.0.1:{wport}/healthz"), 60, what="gateway")
        yield Stack(f"http://127.0.0.1:{wport}", backends, TOKEN, procs, tmp_path,
                    lambda: start(standins_argv, tmp_path / "standins2.log"))
    finally:
        for p in procs.values():
            stop(p)
