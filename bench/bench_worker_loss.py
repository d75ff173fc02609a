"""Benchmark (not a test): how soon the task of a worker whose main process was SIGKILLed runs again.

    .venv/bin/python bench/bench_worker_loss.py [--redis redis://127.0.0.1:6379/0] [--visibility-timeout S]
        [--runs 3]

Per run: two ``lightdome worker`` processes (default settings unless --visibility-timeout), a job on the
built-in synthetic capture with one block that sleeps 30 s; when a worker holds that block, its main
process gets SIGKILL. Prints the seconds from the kill until the other worker holds the message again (kombu's sweep
requeued it, the idle worker took it), and whether the job then succeeded.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def wait(cond, timeout: float, what: str, interval: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(interval)
    raise SystemExit(f"timed out after {timeout}s waiting for {what}")


def start_worker(redis_url: str, prefix: str, name: str, vt: float | None, log: Path) -> subprocess.Popen:
    exe = shutil.which("lightdome", path=str(Path(sys.executable).parent)) or "lightdome"
    argv = [exe, "worker", "--redis", redis_url, "--prefix", prefix, "--concurrency", "1",
            "--hostname", f"{name}@%h"] + (["--visibility-timeout", str(vt)] if vt else [])
    return subprocess.Popen(argv, stdout=open(log, "ab"), stderr=subprocess.STDOUT, start_new_session=True)


def one_run(redis_url: str, vt: float | None, cap: dict, tmp: Path) -> dict:
    import redis

    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline.board import open_board
    from lightdome.pipeline.settings import PipelineSettings
    from lightdome.pipeline.tasks import make_celery, submit

    prefix = f"bench-loss-{uuid.uuid4().hex[:8]}"
    r = redis.Redis.from_url(redis_url)
    index, unacked = f"{prefix}:unacked_index", f"{prefix}:unacked"
    settings = PipelineSettings(redis_url=redis_url, prefix=prefix)
    app, board = make_celery(settings), open_board(settings.board_url, prefix)
    spec = JobRequest(capture=cap["capture"], scan=cap["scan"], out=str(tmp / f"{prefix}.zarr"),
                      params=PipelineParams(n_patches=48, block_size=48, voxel_resolution=48,
                                            fault_delay_s=30)).model_dump()
    a = start_worker(redis_url, prefix, "a", vt, tmp / "a.log")
    procs = [a]
    try:
        job = submit(app, board, spec)
        wait(lambda: board.get(job)["stage"] == "blocks", 300, "the blocks stage")
        (tag,) = wait(lambda: r.hkeys(unacked), 30, "worker a to hold the block")
        procs.append(start_worker(redis_url, prefix, "b", vt, tmp / "b.log"))
        time.sleep(8)  # let b start and sit idle (the chord's only block is a's)
        os.kill(a.pid, signal.SIGKILL)
        killed = time.time()
        # requeued, then at once taken by b: kombu re-adds the same tag with the time b received it
        wait(lambda: (r.zscore(index, tag) or 0) > killed, 600, "worker b to hold the block", interval=0.2)
        held = time.time() - killed
        wait(lambda: board.get(job)["state"] in ("succeeded", "failed"), 600, "the job")
        return {"back_on_a_worker_s": round(held, 1), "state": board.get(job)["state"]}
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        keys = list(r.scan_iter(f"{prefix}*"))
        if keys:
            r.delete(*keys)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--redis", default=os.environ.get("LIGHTDOME_REDIS_URL", "redis://127.0.0.1:6379/0"))
    ap.add_argument("--visibility-timeout", type=float, default=None, help="default: the workers' own")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    from lightdome.pipeline.settings import PipelineSettings
    from lightdome.sim.synthetic import write_synthetic

    vt = args.visibility_timeout or PipelineSettings().visibility_timeout_s
    print(f"visibility timeout {vt} s")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cap = write_synthetic(tmp / "blob", shape="blob")
        for i in range(args.runs):
            print(f"run {i + 1}: {one_run(args.redis, args.visibility_timeout, cap, tmp)}", flush=True)


if __name__ == "__main__":
    main()
