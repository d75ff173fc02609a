"""Shared fixtures: a real Redis with a unique key prefix per test, waiting helpers, artefact dirs."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REDIS_URL = os.environ.get("LIGHTDOME_TEST_REDIS", "redis://127.0.0.1:6379/0")
# Starlette's TestClient sends "Host: testserver"; every service's Guard answers only its configured names.
os.environ.setdefault("LIGHTDOME_ALLOWED_HOSTS", "testserver")
ARTIFACTS = Path(os.environ.get("LIGHTDOME_TEST_ARTIFACTS", REPO / "test-artifacts"))


def wait_for(condition: Callable[[], object], timeout: float = 30.0, interval: float = 0.05,
             what: str = "condition"):
    """Poll ``condition`` until it returns something truthy; fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    last_exc: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = condition()
            if value:
                return value
        except Exception as exc:  # the condition may fail while a service starts
            last_exc = exc
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}" +
                         (f" (last error: {last_exc!r})" if last_exc else ""))


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0,
                 group: bool = False) -> int:
    """Send ``sig`` (to the process group with ``group``: for processes started with
    ``start_new_session``), wait up to ``timeout`` s, then SIGKILL; returns the exit status."""
    def send(s):
        try:
            os.killpg(proc.pid, s) if group else proc.send_signal(s)
        except ProcessLookupError:
            pass

    if proc.poll() is None:
        send(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            send(signal.SIGKILL)
            proc.wait()
    return proc.returncode


@contextlib.contextmanager
def ready_process(argv: list[str], ready: Path, env: dict, what: str,
                  timeout: float = 60.0, stop_timeout: float = 20.0) -> Iterator[tuple[subprocess.Popen, dict]]:
    """A subprocess that writes a JSON ready file when it serves: yields (process, the file's contents) and
    stops it (SIGTERM, then SIGKILL) on exit."""
    proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: ready.exists() or proc.poll() is not None, timeout, what=f"{what} to start")
        assert proc.poll() is None, f"{what} exited early"
        yield proc, json.loads(ready.read_text())
    finally:
        stop_process(proc, timeout=stop_timeout)


@pytest.fixture
def redis_url() -> str:
    import redis

    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError:
        pytest.fail(f"Redis is not reachable at {REDIS_URL}; .ci/run starts it")
    finally:
        client.close()
    return REDIS_URL


@pytest.fixture
def key_prefix() -> str:
    """A Redis key / queue prefix unique to this test, so parallel or repeated runs never collide."""
    return f"ldtest-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def artifacts_dir(request) -> Path:
    d = ARTIFACTS / request.node.name
    d.mkdir(parents=True, exist_ok=True)
    return d
