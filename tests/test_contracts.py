"""Schemas are the contract: schemas/ matches the code, every schema is valid JSON Schema, every
service's OpenAPI document builds, and every command documents itself in --help."""

import json
import subprocess
import sys

import jsonschema
import pytest

from lightdome import schemagen
from tests.conftest import REPO


def test_schema_files_are_current():
    assert schemagen.stale_files(REPO / "schemas") == [], "run `lightdome schemas`"


def test_every_schema_is_valid_json_schema():
    files = sorted((REPO / "schemas").glob("*.schema.json"))
    assert files, "no schemas written"
    for f in files:
        jsonschema.Draft202012Validator.check_schema(json.loads(f.read_text()))


def test_openapi_documents_have_paths():
    docs = sorted((REPO / "schemas").glob("openapi-*.json"))
    assert docs, "no OpenAPI documents written"
    for f in docs:
        doc = json.loads(f.read_text())
        assert doc["openapi"].startswith("3."), f.name
        assert doc["paths"], f"{f.name} has no paths"


def _service_apps():
    import importlib

    for module in schemagen.CONTRACT_MODULES:
        for name, ref in getattr(importlib.import_module(module), "APPS", {}).items():
            yield name, schemagen._load(ref)()


def test_every_documented_json_route_declares_its_response_model():
    """A route that answers JSON names its model (so the OpenAPI check sees its shape); one that answers
    images, files or events names its response class instead."""
    from fastapi.datastructures import DefaultPlaceholder
    from fastapi.responses import JSONResponse
    from fastapi.routing import APIRoute

    bare, seen = [], 0
    for name, app in _service_apps():
        for route in app.routes:
            if not isinstance(route, APIRoute) or not route.include_in_schema:
                continue
            seen += 1
            cls = route.response_class
            cls = cls.value if isinstance(cls, DefaultPlaceholder) else cls
            if route.response_model is None and issubclass(cls, JSONResponse) and route.status_code != 204:
                bare.append(f"{name} {sorted(route.methods)} {route.path}")
    assert seen > 50, seen
    assert bare == [], bare


def _help(*args):
    return subprocess.run([sys.executable, "-m", "lightdome", *args, "--help"], capture_output=True,
                          text=True, timeout=60)


def test_top_level_help_lists_every_process():
    out = _help()
    assert out.returncode == 0, out.stderr
    for cmd in ("rig", "worker", "render", "web", "sim", "up", "capture", "process", "report", "evaluate",
                "schemas"):
        assert cmd in out.stdout, f"`lightdome {cmd}` missing from --help"


@pytest.mark.parametrize("cmd", [["sim", "servos"], ["sim", "dome"], ["sim", "truth"], ["sim", "scan"],
                                 ["rig"], ["capture"], ["worker"], ["process"], ["report"], ["render"],
                                 ["evaluate"], ["web"], ["up"]])
def test_subcommand_help(cmd):
    out = _help(*cmd)
    assert out.returncode == 0, out.stderr
    assert "Usage" in out.stdout
