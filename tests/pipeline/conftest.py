"""Fixtures of the pipeline tests: small simulated captures (160×120, 16 frames), made once per session."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO


@pytest.fixture(scope="session")
def synth_capture(tmp_path_factory) -> dict:
    """A capture store, scan, truth transform and true masks of the built-in asymmetric blob."""
    from lightdome.sim.synthetic import write_synthetic

    return write_synthetic(tmp_path_factory.mktemp("synth") / "blob", shape="blob")


SMALL = {"n_patches": 48, "block_size": 12, "voxel_resolution": 48}


@pytest.fixture(scope="session")
def inline_store(synth_capture, tmp_path_factory) -> str:
    """The BTF store of an in-process run on the synthetic capture (shared by the stage tests), unpacked
    (``pack: false``): the stage tests read the fitted float32 arrays as the stages wrote them."""
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import stages

    out = str(tmp_path_factory.mktemp("btf") / "inline.zarr")
    spec = JobRequest(capture=synth_capture["capture"], scan=synth_capture["scan"], out=out,
                      params=PipelineParams(**SMALL, pack=False)).model_dump()
    stages.run_inline(spec)
    return out


@pytest.fixture(scope="session")
def packed_store(synth_capture, tmp_path_factory) -> str:
    """The shared synthetic capture processed in-process with ``SMALL`` and otherwise the defaults: the
    store comes out packed (read by the interop tests, and the reference of the capture's-own-scan job)."""
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import stages

    out = str(tmp_path_factory.mktemp("packed") / "packed.zarr")
    spec = JobRequest(capture=synth_capture["capture"], scan=synth_capture["scan"], out=out,
                      params=PipelineParams(**SMALL)).model_dump()
    stages.run_inline(spec)
    return out


class Worker:
    """A real ``lightdome worker`` subprocess in its own process group (so a test can SIGKILL it all)."""

    def __init__(self, redis_url: str, prefix: str, log: Path, name: str, visibility_timeout: float = 8):
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        exe = shutil.which("lightdome", path=str(Path(sys.executable).parent)) or "lightdome"
        self.log = open(log, "ab")
        self.proc = subprocess.Popen(
            [exe, "worker", "--redis", redis_url, "--prefix", prefix, "--concurrency", "1",
             "--visibility-timeout", str(visibility_timeout), "--hostname", f"{name}@%h", "--loglevel", "INFO"],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=REPO, start_new_session=True)

    def kill(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self) -> None:
        import signal

        if self.proc.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
                self.proc.wait(5)
        self.kill(signal.SIGKILL)  # whatever outlived its main process (a test may kill only that)
        self.log.close()


@pytest.fixture
def workers(redis_url, key_prefix, artifacts_dir):
    """Start workers with ``workers(n)``; all are stopped at the end of the test."""
    started: list[Worker] = []

    def start(n: int = 1, visibility_timeout: float = 8) -> list[Worker]:
        new = [Worker(redis_url, key_prefix, artifacts_dir / f"worker-{len(started) + i}.log",
                      f"w{len(started) + i}-{key_prefix}", visibility_timeout) for i in range(n)]
        started.extend(new)
        return new

    yield start
    for w in started:
        w.stop()
    import redis

    r = redis.Redis.from_url(redis_url)
    keys = list(r.scan_iter(f"{key_prefix}*"))
    if keys:
        r.delete(*keys)


def digest(path) -> str:
    """SHA-256 of every file name and content below ``path``: a store byte for byte."""
    h = hashlib.sha256()
    for root, _, files in sorted(os.walk(path)):
        for f in sorted(files):
            h.update(f.encode())
            h.update(Path(root, f).read_bytes())
    return h.hexdigest()


def store_arrays(url: str) -> dict:
    """Every array of a zarr group (a path or an fsspec URL), read whole: name → numpy array."""
    import numpy as np
    import zarr

    g = zarr.open_group(url, mode="r")
    return {name: np.asarray(a[...]) for name, a in g.members(max_depth=None) if isinstance(a, zarr.Array)}


def assert_same_arrays(a_url: str, b_url: str) -> None:
    """Two stores hold the same arrays, array for array (names, shapes, dtypes and every value)."""
    import numpy as np

    a, b = store_arrays(a_url), store_arrays(b_url)
    assert a.keys() == b.keys(), f"arrays only in one store: {sorted(a.keys() ^ b.keys())}"
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
