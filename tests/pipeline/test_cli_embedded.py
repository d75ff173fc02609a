"""``lightdome process`` from the command line: --eager, and through the embedded SQLite broker (no Redis)
with a real ``lightdome worker``; both give the same store."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lightdome.stores.btf import BTFStore
from tests.conftest import REPO, stop_process
from tests.pipeline.conftest import SMALL


def _exe() -> str:
    return shutil.which("lightdome", path=str(Path(sys.executable).parent)) or "lightdome"


@pytest.fixture(scope="module", autouse=True)
def lonely_job(synth_capture, tmp_path_factory):
    """``lightdome process`` on the embedded SQLite broker with no worker anywhere (prefix ``lonely``, a data
    folder of its own): it waits, idle, until its --timeout, so it is started with the module's first test
    and runs beside the others (it shares no file, port or queue with them);
    :func:`test_a_job_no_worker_takes_says_how_to_start_one` checks what it did."""
    from lightdome.pipeline.cli import NO_WORKER_HINT_S

    tmp = tmp_path_factory.mktemp("lonely")
    env = {k: v for k, v in os.environ.items() if k not in ("LIGHTDOME_REDIS_URL", "LIGHTDOME_BROKER_URL")}
    env.update(LIGHTDOME_DATA_DIR=str(tmp / "data"), LIGHTDOME_PREFIX="lonely", COLUMNS="200")
    with open(tmp / "stdout", "w+") as stdout, open(tmp / "stderr", "w+") as stderr:
        proc = subprocess.Popen([_exe(), "process", synth_capture["capture"], "--scan", synth_capture["scan"],
                                 "--params", json.dumps(SMALL), "--out", str(tmp / "o.zarr"),
                                 "--timeout", str(NO_WORKER_HINT_S + 3)], env=env, stdout=stdout,
                                stderr=stderr, stdin=subprocess.DEVNULL, text=True, cwd=REPO)
        try:
            yield {"proc": proc, "stdout": tmp / "stdout", "stderr": tmp / "stderr"}
        finally:
            stop_process(proc, timeout=5)


@pytest.mark.slow
def test_process_eager_and_embedded_broker_agree(synth_capture, tmp_path, artifacts_dir):
    env = {k: v for k, v in os.environ.items() if k not in ("LIGHTDOME_REDIS_URL", "LIGHTDOME_BROKER_URL")}
    env.update(LIGHTDOME_DATA_DIR=str(tmp_path / "data"), LIGHTDOME_PREFIX="embedded", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1")
    args = [synth_capture["capture"], "--scan", synth_capture["scan"], "--params", json.dumps(SMALL)]
    # the eager run needs no broker or worker: it runs beside the worker's start and the queued job
    eager_log = open(tmp_path / "eager.log", "w+")
    eager = subprocess.Popen([_exe(), "process", *args, "--out", str(tmp_path / "eager.zarr"), "--eager"],
                             env=env, stdout=eager_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             cwd=REPO)
    log = open(artifacts_dir / "embedded-worker.log", "wb")
    worker = subprocess.Popen([_exe(), "worker", "--concurrency", "1"], env=env, stdout=log,
                              stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        queued = subprocess.run([_exe(), "process", *args, "--out", str(tmp_path / "queued.zarr"),
                                 "--timeout", "200"], env=env, capture_output=True, text=True, timeout=240,
                                cwd=REPO)
        assert queued.returncode == 0, queued.stdout + queued.stderr
        eager.wait(timeout=200)
        assert eager.returncode == 0, (tmp_path / "eager.log").read_text()
    finally:
        stop_process(eager)
        stop_process(worker, timeout=15, group=True)
        log.close()
        eager_log.close()
    assert (tmp_path / "data" / "broker.sqlite").exists()  # the embedded broker really carried it
    q = BTFStore.open(str(tmp_path / "queued.zarr")).quality
    assert q["images_per_patch"]["total"] > 2
    # as a reader gets them: a packed store's derived and compact arrays keep no chunks of their own
    a, b = BTFStore.open(str(tmp_path / "eager.zarr")), BTFStore.open(str(tmp_path / "queued.zarr"))
    for name in ("phong/kd", "pca/coeffs", "samples/dirs", "mesh/vertices"):
        np.testing.assert_array_equal(np.asarray(a._a(name)), np.asarray(b._a(name)), err_msg=name)


def test_a_job_no_worker_takes_says_how_to_start_one(lonely_job):
    """With no broker configured the job goes to the embedded SQLite broker; with no worker there it would
    wait silently until --timeout: after NO_WORKER_HINT_S it says where it waits and what to start."""
    proc = lonely_job["proc"]
    proc.wait(timeout=120)
    stdout, stderr = lonely_job["stdout"].read_text(), lonely_job["stderr"].read_text()
    assert proc.returncode == 3, stdout + stderr  # timed out following the job
    text = " ".join((stdout + stderr).split())
    assert "still queued" in text and "embedded SQLite broker" in text, text
    assert "lightdome worker --prefix lonely" in text and "--eager" in text, text


def test_process_without_scan_takes_the_captures_own_and_writes_no_scan_file(synth_capture, tmp_path):
    """No --scan: the job reads the range scan the capture session took from the capture store (scan
    null); a capture without one is refused before any job."""
    from lightdome.stores.capture import CaptureStore

    cap = tmp_path / "cap.zarr"
    shutil.copytree(synth_capture["capture"], cap)
    env = {k: v for k, v in os.environ.items() if k not in ("LIGHTDOME_REDIS_URL", "LIGHTDOME_BROKER_URL")}
    env.update(LIGHTDOME_DATA_DIR=str(tmp_path / "data"), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out = tmp_path / "objects" / "o.zarr"
    argv = [_exe(), "process", str(cap), "--out", str(out), "--eager", "--params", json.dumps(SMALL)]
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and "holds no range scan; pass --scan" in r.stderr, r.stdout + r.stderr
    CaptureStore.open(str(cap), mode="r+").write_scan(Path(synth_capture["scan"]).read_bytes())
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=200, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scan: the capture's own (read from the capture store)" in r.stdout
    assert sorted(p.name for p in out.parent.iterdir()) == ["o.zarr"]  # no <out>.scan.ply beside it
    assert BTFStore.open(str(out)).attrs["provenance"]["scan"] is None
