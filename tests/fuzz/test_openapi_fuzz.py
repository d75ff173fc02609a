"""Schemathesis against every service's own OpenAPI document, in process (``create_app``), with the token:
no 500 and every answer as documented (status code, content type, body schema).

A few examples per operation keep the module near a minute on two cores; the examples are derandomised,
so a run is reproducible and a finding stays found until it is fixed.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

from tests.fuzz.harness import fuzz

TOKEN = "fuzz-token"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}
HOSTS = ["testserver"]  # the Host schemathesis' in-process client sends
EXAMPLES = int(os.environ.get("LIGHTDOME_FUZZ_EXAMPLES", 25))  # per operation
pytestmark = pytest.mark.fuzz


@contextlib.contextmanager
def lifespans():
    """Schemathesis starts each app's lifespan on first use and keeps it; stop them with the test."""
    from schemathesis.python import asgi

    try:
        yield
    finally:
        asgi.shutdown_lifespans()


def check(app, **kw) -> None:
    with lifespans():
        found = fuzz(app, headers=HEADERS, max_examples=kw.pop("max_examples", EXAMPLES), **kw)
    assert found.calls > 0
    slowest = sorted(found.seconds.items(), key=lambda kv: -kv[1])[:4]
    print(f"{found.calls} calls, answers {dict(sorted(found.statuses.items()))}; slowest: "
          + ", ".join(f"{op} {sec:.1f} s" for op, sec in slowest))
    assert not found.failures, f"{len(found.failures)} findings in {found.calls} calls:\n{found.report()}"


def test_jobs_api(redis_url, key_prefix, tmp_path):
    import redis

    from lightdome.pipeline.api import create_app
    from lightdome.pipeline.settings import PipelineSettings

    for d in ("objects", "captures"):
        (tmp_path / d).mkdir()
    settings = PipelineSettings(redis_url=redis_url, prefix=key_prefix, token=TOKEN, allowed_hosts=HOSTS,
                                data_root=str(tmp_path), objects_dir=str(tmp_path / "objects"),
                                captures_dir=str(tmp_path / "captures"))
    try:
        check(create_app(settings))
    finally:
        r = redis.Redis.from_url(redis_url)
        keys = list(r.scan_iter(f"{key_prefix}*"))
        if keys:
            r.delete(*keys)


def render_requests():
    """Valid render requests with extreme geometry: far, tiny or degenerate cameras and lamps, deformed."""
    import hypothesis.strategies as st

    coord = st.floats(-1e6, 1e6, allow_nan=False) | st.sampled_from([0.0, 1e-300, -1e-300, 1e6, 20.0])
    vec = st.lists(coord, min_size=3, max_size=3)
    light = st.fixed_dictionaries({"direction": vec, "intensity": st.floats(0, 1000),
                                   "color": st.lists(st.floats(0, 1000), min_size=3, max_size=3)})
    axis = vec.filter(lambda v: sum(x * x for x in v) > 1e-12)
    deform = st.one_of(
        st.fixed_dictionaries({"op": st.just("bend"), "angle_deg": st.floats(-360, 360), "axis": axis}),
        st.fixed_dictionaries({"op": st.just("twist"), "angle_deg": st.floats(-1080, 1080), "axis": axis}),
        st.fixed_dictionaries({"op": st.just("taper"), "factor": st.floats(1e-6, 10), "axis": axis}),
        st.fixed_dictionaries({"op": st.just("scale"), "factor": st.floats(-1000, 1000)}))
    camera = st.fixed_dictionaries({"position": vec, "look_at": vec, "up": vec,
                                    "fov_deg": st.floats(1e-3, 178.9), "width": st.integers(8, 48),
                                    "height": st.integers(8, 48)})
    return st.fixed_dictionaries({"camera": camera, "lights": st.lists(light, min_size=1, max_size=2),
                                  "deformation": st.lists(deform, max_size=2)})


def test_render_service(tmp_path):
    from lightdome.render.service import RenderSettings, create_app
    from tests.render.synth import write_store

    write_store(tmp_path / "cyl.zarr")
    app = create_app(RenderSettings(stores_dir=str(tmp_path), token=TOKEN, allowed_hosts=HOSTS, max_queue=8))
    check(app, known={"object_id": ["cyl"]},
          bodies={"POST /v1/objects/{object_id}/renders": render_requests()})


def test_sim_dome():
    from lightdome.sim.dome import DomeSettings, create_app

    # the truth renderer fails at once (502, documented): fuzzing checks the route, not Open3D's speed
    app = create_app(DomeSettings(token=TOKEN, allowed_hosts=HOSTS, width=64, height=48, seed=0,
                                   time_scale=0, truth_command=[sys.executable, "-c", "raise SystemExit(3)"]))
    check(app, known={"index": ["0"]})


def test_gateway(tmp_path):
    from lightdome.web.gateway import create_app
    from lightdome.web.settings import GatewaySettings

    closed = "http://127.0.0.1:9"  # discard port: nothing listens, so proxied calls answer 502 at once
    settings = GatewaySettings(token=TOKEN, allowed_hosts=HOSTS, rig_url=closed, jobs_url=closed,
                               render_url=closed, dome_url=closed, captures_dir=tmp_path, objects_dir=tmp_path)
    check(create_app(settings))


def test_rig_service():
    from lightdome.rig.app import RigSettings, create_app
    from lightdome.rig.controller import RigController
    from lightdome.sim.servos.testing import spawn_emulator
    from tests.rig.conftest import sim_config

    base = Path(tempfile.mkdtemp(prefix="ldfuzz-", dir="/tmp"))  # unix socket paths must stay short
    try:
        with spawn_emulator(base / "dxl", time_scale=50.0) as emu:
            ctl = RigController(sim_config(emu.link, 50.0), base / "data", monitor_interval_s=0.2)
            app = create_app(RigSettings(token=TOKEN, allowed_hosts=HOSTS), controller=ctl)
            # GET /v1/events streams until the client leaves (a quiet rig sends a ping every 15 s); its one
            # input, ?since, is FastAPI-validated
            check(app, known={"name": ["paper-72", "s1"], "index": ["0", "0"]},
                  skip=frozenset({"GET /v1/events"}))
    finally:
        shutil.rmtree(base, ignore_errors=True)

