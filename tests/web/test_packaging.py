"""The dashboard ships as package data: the gateway finds its files with importlib.resources, from the
checkout (services/lightdome/web/dashboard, a link to web/) and from a non-editable build, where the
files themselves are in the package (setuptools' build_py: what a wheel holds)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

from lightdome.web.settings import GatewaySettings, dashboard_dir
from tests.conftest import REPO

WEB = REPO / "web"


def _files(root) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def test_the_package_dashboard_is_the_repository_web_folder(monkeypatch):
    d = dashboard_dir()
    assert (d / "index.html").is_file() and (d / "js" / "endpoints.js").is_file()
    assert d.resolve() == WEB.resolve()
    monkeypatch.delenv("LIGHTDOME_WEB_STATIC", raising=False)
    assert GatewaySettings().static_dir == d


def test_a_non_editable_build_carries_every_dashboard_file(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    shutil.copytree(REPO / "services", src / "services", symlinks=True, ignore=ignore)
    shutil.copytree(WEB, src / "web", ignore=ignore)
    lib = tmp_path / "lib"
    out = subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py",
                          "--build-lib", str(lib)], cwd=src, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    built = lib / "lightdome" / "web" / "dashboard"
    assert built.is_dir() and not built.is_symlink(), "the build must hold the files, not the link"
    assert _files(built) == _files(WEB), "pyproject.toml's package-data misses some of web/"
    # the gateway of that build finds them, with nothing of the checkout on the path
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LIGHTDOME_WEB_STATIC")}
    env["PYTHONPATH"] = str(lib)
    probe = ("import json, lightdome.web.settings as s; d = s.dashboard_dir(); "
             "print(json.dumps([s.__file__, str(d), (d / 'index.html').is_file()]))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    module, found, has_index = json.loads(out.stdout)
    assert module.startswith(str(lib)) and found.startswith(str(lib)) and has_index
