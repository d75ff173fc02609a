"""Fixtures of the system tests: `lightdome up` as the user runs it, a private Redis, an S3 server."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from lightdome.stack import commands
from lightdome.stack.commands import StackOptions
from tests.conftest import REPO, wait_for
from tests.web.conftest import free_port

TOKEN = "system-test-token"
TINY = {"n_patches": 16, "block_size": 8, "voxel_resolution": 32, "patch_size": 6}  # small, fast jobs


class PrivateRedis:
    """A redis-server of the test's own on a free port, with an append-only file so a restart keeps
    the queue (never the shared 6379 one)."""

    def __init__(self, directory: Path):
        self.dir = directory
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "yes", "--appendfsync", "always", "--dir", str(self.dir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        wait_for(self.ping, 20, what="private redis")

    def ping(self) -> bool:
        import redis

        c = redis.Redis.from_url(self.url, socket_connect_timeout=0.5)
        try:
            return bool(c.ping())
        except redis.ConnectionError:
            return False
        finally:
            c.close()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: redis flushes its append-only file and exits
            self.proc.wait(20)

    def restart(self, down_s: float = 2.0) -> None:
        self.stop()
        time.sleep(down_s)
        self.start()


@dataclass
class Up:
    """A running `lightdome up`."""

    proc: subprocess.Popen
    log: Path
    data: Path
    web: str
    token: str = TOKEN
    ports: dict = field(default_factory=dict)

    @property
    def auth(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"}

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def pids(self) -> dict[str, int]:
        """Latest pid of each child, from the supervisor's log."""
        return {n: int(p) for n, p in re.findall(r"^\[up\] (\S+) has pid (\d+)$", self.text(), re.M)}

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.web + path, timeout=30, **kw)

    def post(self, path: str, json=None, **kw) -> httpx.Response:
        return httpx.post(self.web + path, json=json, headers=self.auth, timeout=60, **kw)


def start_up(data: Path, *, redis_url: str | None, env: dict | None = None, time_scale: float = 0.0) -> Up:
    port = commands.free_stack_port()
    log = data / "up.log"
    data.mkdir(parents=True, exist_ok=True)
    argv = commands.argv(commands.up(data_dir=data, port=port, scene="can", width=64, height=48,
                                     time_scale=time_scale, redis_url=redis_url,
                                     prefix=f"ldsys{port}" if redis_url else None))
    fh = open(log, "wb")
    proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
                            env={**os.environ, "LIGHTDOME_TOKEN": TOKEN, **(env or {})})
    up = Up(proc, log, data, f"http://127.0.0.1:{port}", ports=StackOptions.ports(port))

    def ready():
        if proc.poll() is not None:
            raise AssertionError(f"lightdome up exited ({proc.returncode}):\n{up.text()[-3000:]}")
        return "lightdome is up" in up.text()
    try:
        wait_for(ready, 180, interval=0.5, what="lightdome up to print its URLs")
    except AssertionError:
        stop_up(up)
        raise
    return up


def stop_up(up: Up) -> int:
    """Ctrl-C, as a user would; returns the exit status."""
    if up.proc.poll() is None:
        up.proc.send_signal(signal.SIGINT)
        try:
            up.proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(up.proc.pid, signal.SIGKILL)
            up.proc.wait()
    return up.proc.returncode


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purpose
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def capture(up: Up, name: str, plan: str = "tiny-8", timeout: float = 120) -> dict:
    r = up.post("/api/rig/v1/sessions", {"name": name, "plan": plan})
    assert r.status_code in (200, 201), r.text
    return wait_for(lambda: _finished(up, name), timeout, interval=0.2, what=f"session {name} to finish")


def _finished(up: Up, name: str):
    s = up.get(f"/api/rig/v1/sessions/{name}").json()
    return s if s["state"] == "finished" else None


def wait_job(up: Up, job_id: str, timeout: float = 240) -> dict:
    def done():
        j = up.get(f"/api/jobs/v1/jobs/{job_id}").json()
        return j if j["state"] in ("succeeded", "failed", "cancelled") else None
    return wait_for(done, timeout, interval=0.5, what=f"job {job_id}")


@pytest.fixture(scope="module")
def private_redis(tmp_path_factory):
    r = PrivateRedis(tmp_path_factory.mktemp("redis"))
    r.start()
    yield r
    r.stop()
