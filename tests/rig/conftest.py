"""Rig service fixtures: the servo emulator in a subprocess on a pty, the rig app in-process on top of it.

The driver, bus and session code are the production ones (real dynamixel-sdk over the pty); the camera is
the synthetic one (64×48 test pattern, modelled exposure), so these tests do not need the simulated dome.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from lightdome.models.rig_config import RigConfig
from lightdome.rig.app import RigSettings, create_app
from lightdome.rig.controller import RigController
from lightdome.sim.servos.testing import spawn_emulator
from tests.conftest import wait_for

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def short_dir():
    d = Path(tempfile.mkdtemp(prefix="ldrig-", dir="/tmp"))  # unix socket paths must stay short
    yield d
    shutil.rmtree(d, ignore_errors=True)


def sim_config(link: Path, time_scale: float, **extra) -> RigConfig:
    data = {"serial": {"port": str(link)}, "time_scale": time_scale,
            "camera": {"kind": "synthetic", "width": 64, "height": 48, "exposure_ms": 20},
            "scanner": {"kind": "none"}}
    data.update(extra)
    return RigConfig.model_validate(data)


@dataclass
class SimRig:
    client: TestClient
    ctl: RigController
    emu: object
    data_dir: Path

    def post(self, path: str, json=None, auth: bool = True):
        return self.client.post(path, json=json, headers=AUTH if auth else {})

    def session(self, name: str) -> dict:
        r = self.client.get(f"/v1/sessions/{name}")
        assert r.status_code == 200, r.text
        return r.json()

    def wait_finished(self, name: str, timeout: float = 60) -> dict:
        return wait_for(lambda: (s := self.session(name))["state"] == "finished" and s, timeout,
                        what=f"session {name} to finish")


@contextlib.contextmanager
def sim_rig(base: Path, time_scale: float = 20.0, drop_rate: float = 0.0, seed: int = 0):
    with spawn_emulator(base / "dxl", time_scale=time_scale, drop_rate=drop_rate, seed=seed) as emu:
        ctl = RigController(sim_config(emu.link, time_scale), base / "data", monitor_interval_s=0.2)
        app = create_app(RigSettings(token=TOKEN), controller=ctl)
        with TestClient(app) as client:
            yield SimRig(client, ctl, emu, base / "data")


@pytest.fixture
def rig(short_dir):
    with sim_rig(short_dir) as r:
        yield r


@pytest.fixture
def move_time_calls(monkeypatch) -> list[int]:
    """A one-item list counting the plan estimator's move-time evaluations from now on (a plan's estimate
    must be linear in its poses, not a search over all pairs)."""
    import lightdome.models.plan as plan_mod

    calls = [0]
    real = plan_mod.move_time

    def counted(*a):
        calls[0] += 1
        return real(*a)

    monkeypatch.setattr(plan_mod, "move_time", counted)
    return calls
