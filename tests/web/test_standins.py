"""The stand-in backends (tests/web/standins.py) are held to the real services: every route they serve
exists in the real app's OpenAPI with the same method, and what they answer validates against the real
response schema; for jog, home, sessions and jobs also against the real pydantic models, with no key the
real model does not have."""

from __future__ import annotations

import time

import jsonschema
import pytest
from fastapi.testclient import TestClient

from lightdome.models.dome import DomeHealth
from lightdome.models.jobs import JobList, JobStatus
from lightdome.models.plan import PlanEstimate
from lightdome.models.session import MeasuredPose, RigHealth, ServoInfo, SessionInfo
from lightdome.render.objects import ObjectChange
from lightdome.render.quality import QualityPictures
from lightdome.render.service import Health, ObjectDetail, ObjectList
from tests.web import real_apis, standins

PREFIXES = {"/rig": "rig", "/jobs": "jobs", "/render": "render", "/dome": "dome"}


def standin_routes() -> list[tuple[str, str, str]]:
    """(service, path template without the prefix, method) of every stand-in route, from the stand-ins'
    own OpenAPI document (the routes FastAPI serves)."""
    out = []
    for path, item in standins.create_app(None).openapi()["paths"].items():
        prefix = "/" + path.split("/")[1]
        assert prefix in PREFIXES, f"stand-in route {path} is under no service"
        for m in item:
            if m in real_apis.METHODS:
                out.append((PREFIXES[prefix], path[len(prefix):], m.upper()))
    return sorted(out)


ROUTES = standin_routes()


@pytest.mark.parametrize("service,path,method", ROUTES, ids=[f"{m} {s}{p}" for s, p, m in ROUTES])
def test_standin_route_exists_in_the_real_service(service, path, method):
    real = {real_apis.normalise(t): ms for t, ms in real_apis.operations(service).items()}
    assert real_apis.normalise(path) in real, f"the real {service} service has no {path}"
    assert method in real[real_apis.normalise(path)], f"the real {service} service does not answer {method} {path}"


def _real_template(service: str, path: str) -> str:
    hit = real_apis.match(service, path)
    assert hit, f"{service} has no {path}"
    return hit[0]


def _check(service: str, method: str, path: str, body, model=None):
    """``body`` validates against the real OpenAPI response schema (and ``model``, keys included)."""
    doc = real_apis.openapi(service)
    schema = dict(real_apis.response_schema(service, _real_template(service, path), method))
    schema["components"] = doc.get("components", {})
    jsonschema.Draft202012Validator(schema).validate(body)
    if model is not None:
        items = body if isinstance(body, list) else [body]
        for item in items:
            model.model_validate(item)
            extra = set(item) - set(model.model_fields)
            assert not extra, f"{method} {path}: keys the real {model.__name__} does not have: {sorted(extra)}"


@pytest.fixture
def client(tmp_path):
    with TestClient(standins.create_app(None, frame_interval=0.01, job_step=0.01,
                                        data_dir=str(tmp_path))) as c:
        yield c


def _wait(fn, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError("timed out")


def test_standin_answers_have_the_real_shapes(client, tmp_path):
    def call(service, method, path, model=None, **kw):
        r = client.request(method, f"/{service}{path}", **kw)
        assert r.status_code < 300, (path, r.status_code, r.text)
        _check(service, method, path, r.json(), model)
        return r.json()

    call("rig", "GET", "/healthz", RigHealth)
    call("rig", "GET", "/v1/servos", ServoInfo)
    call("rig", "POST", "/v1/jog", MeasuredPose, json={"pose": {"alpha": 10}, "relative": True})
    call("rig", "POST", "/v1/home", MeasuredPose)
    call("rig", "POST", "/v1/estop")
    call("rig", "POST", "/v1/reboot", json={"axes": ["beta"]})
    call("rig", "GET", "/v1/plans")
    call("rig", "POST", "/v1/plans/estimate", PlanEstimate, json={"plan": "paper-72"})
    call("rig", "POST", "/v1/sessions", SessionInfo, json={"name": "s1", "plan": "tiny-6"})
    call("rig", "POST", "/v1/sessions/s1/pause", SessionInfo)
    _wait(lambda: call("rig", "GET", "/v1/sessions/s1", SessionInfo)["state"] == "paused")
    call("rig", "POST", "/v1/sessions/s1/resume", SessionInfo)
    _wait(lambda: call("rig", "GET", "/v1/sessions/s1", SessionInfo)["state"] == "finished")
    call("rig", "GET", "/v1/sessions", SessionInfo)

    call("jobs", "GET", "/healthz")
    req = {"capture": str(tmp_path / "s1.zarr"), "scan": str(tmp_path / "s1.scan.ply"),
           "out": str(tmp_path / "obj.zarr")}
    jid = call("jobs", "POST", "/v1/jobs", JobStatus, json=req)["id"]
    _wait(lambda: call("jobs", "GET", f"/v1/jobs/{jid}", JobStatus)["state"] == "succeeded")
    call("jobs", "GET", "/v1/jobs", JobList)

    call("render", "GET", "/healthz", Health)
    call("render", "GET", "/v1/objects", ObjectList)
    call("render", "GET", "/v1/objects/obj", ObjectDetail)
    call("dome", "GET", "/healthz", DomeHealth)
    pics = call("render", "GET", "/v1/objects/obj/quality", QualityPictures)
    assert {"residual_histogram", "rank_per_patch", "patch_layout", "coverage"} <= set(pics)
    assert call("render", "POST", "/v1/objects/obj/rename", ObjectChange, json={"name": "obj2"}) == \
        {"id": "obj2", "action": "renamed", "previous_id": "obj"}
    assert client.post("/render/v1/objects/obj2/rename", json={"name": "obj2"}).status_code == 409
    assert call("render", "DELETE", "/v1/objects/obj2", ObjectChange)["action"] == "deleted"
    assert client.get("/render/v1/objects/obj2").status_code == 404
    assert client.delete("/render/v1/objects/obj2").status_code == 404
