"""Benchmark of the pipeline (not a test): the paper's table and timings on the `can`.

    .venv/bin/python bench/bench_pipeline.py [--n-patches 1764] [--frames 72] [--out /tmp/bench-pipeline]
        [--workers N] [--reuse] [--param KEY=JSON ...] [--store PATH] [--scene can]

Uses the simulator's ``can`` scene and the rig's ``paper-72`` plan when they are importable
(lightdome.sim.direct_capture, lightdome.models.plan), else the pipeline's built-in synthetic can with
72 poses of its own (α every 30° × β {-30, 0, 30} × λ {0, 45}). Runs in-process (one worker's worth of
CPU) and prints the paper's table beside ours, time per stage and peak memory (RSS).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

PAPER = {"fit": 2.0, "pca": 4.96, "total": 6.96, "no_clamp": 8.96, "pca_only": 6.95}


def make_capture(out: Path, frames: int, scene: str = "can") -> dict:
    try:
        from lightdome.models.plan import builtin_plan
        from lightdome.sim.direct_capture import write_capture
        from lightdome.sim.scan import write_scan

        plan = builtin_plan("paper-72")
        poses = [p.as_list() for p in plan.listed_poses()]
        while len(poses) < frames:  # 288: the plan four times with λ and α offsets would be better
            poses += [[a + 7.5 * (len(poses) // 72), b, g, lam] for a, b, g, lam in poses[:72]]
        cap = out / f"{scene}.zarr"
        write_capture(scene, poses[:frames], str(cap), backgrounds_lambda=plan.background_lambdas(),
                      include_scan=False)
        scan, _ = write_scan(scene, out / f"{scene}-scan.ply")
        return {"capture": str(cap), "scan": str(scan), "source": f"lightdome.sim {scene} + paper-72"}
    except ImportError as exc:
        if scene != "can":
            raise SystemExit(f"--scene {scene} needs lightdome.sim ({exc})") from exc
        import numpy as np

        from lightdome.sim.synthetic import paper72_poses, write_synthetic

        poses = paper72_poses()
        poses = np.concatenate([poses + [7.5 * k, 0, 0, 0] for k in range(-(-frames // 72))])[:frames]
        r = write_synthetic(out / "synthetic-can", shape="can", poses=poses, width=320, height=240)
        r["source"] = f"built-in synthetic can ({exc})"
        return r


def job_on_fresh_workers(spec: dict, n: int, redis_url: str, prefix: str, logs: Path | None = None,
                         measure=None, poll_s: float = 0.05):
    """Start ``n`` real ``lightdome worker`` processes (each its own process group; output to
    ``logs/worker-i.log`` when given), submit the job once they have connected, wait for it, and stop them.
    Returns (seconds from submit to succeeded, ``measure(procs)`` taken before the workers stop); the key
    prefix's Redis keys are removed afterwards. SystemExit if the job fails."""
    import signal
    import subprocess
    import sys

    import redis

    from lightdome.pipeline.board import open_board
    from lightdome.pipeline.settings import PipelineSettings
    from lightdome.pipeline.tasks import make_celery, submit

    exe = str(Path(sys.executable).parent / "lightdome")
    procs = []
    for i in range(n):
        out = dict(stdout=open(logs / f"worker-{i}.log", "wb"), stderr=subprocess.STDOUT) if logs else {}
        procs.append(subprocess.Popen([exe, "worker", "--redis", redis_url, "--prefix", prefix, "-c", "1",
                                       "--hostname", f"b{i}@%h", "--loglevel", "WARNING"],
                                      start_new_session=True, **out))
    try:
        time.sleep(6)  # let the workers import and connect (not counted in the job's wall time)
        s = PipelineSettings(redis_url=redis_url, prefix=prefix)
        board = open_board(s.board_url, prefix)
        t0 = time.perf_counter()
        job = submit(make_celery(s), board, spec)
        while board.get(job)["state"] not in ("succeeded", "failed", "cancelled"):
            time.sleep(poll_s)
        wall = time.perf_counter() - t0
        if board.get(job)["state"] != "succeeded":
            raise SystemExit(f"job failed: {board.get(job)['error']}")
        return wall, (measure(procs) if measure else None)
    finally:
        for p in procs:
            os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            p.wait(30)
        r = redis.Redis.from_url(redis_url)
        keys = list(r.scan_iter(f"{prefix}*"))
        if keys:
            r.delete(*keys)


def run_on_workers(spec: dict, n: int) -> dict:
    """Submit the job to ``n`` real ``lightdome worker`` processes on Redis and wait for it."""
    import uuid

    from lightdome.stores.btf import BTFStore

    redis_url = os.environ.get("LIGHTDOME_REDIS_URL", "redis://127.0.0.1:6379/0")
    job_wall, _ = job_on_fresh_workers(spec, n, redis_url, f"bench-{uuid.uuid4().hex[:8]}")
    print(f"job wall {job_wall:.1f} s (submit to succeeded, {n} workers already running)")
    return BTFStore.open(spec["out"]).quality


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-patches", type=int, default=1764)
    ap.add_argument("--frames", type=int, default=72)
    ap.add_argument("--block-size", type=int, default=128)
    ap.add_argument("--out", default="/tmp/bench-pipeline")
    ap.add_argument("--workers", type=int, default=0,
                    help="0: in-process; N: a job on Redis (LIGHTDOME_REDIS_URL or 127.0.0.1) with N workers")
    ap.add_argument("--reuse", action="store_true", help="reuse the capture of an earlier run")
    ap.add_argument("--pca-error", choices=("energy", "rms"), default="energy",
                    help="PCA stopping rule (see docs/pipeline.md)")
    ap.add_argument("--param", action="append", default=[], metavar="KEY=JSON",
                    help="override a pipeline parameter, e.g. --param normal_smoothing_mm=0 (repeatable)")
    ap.add_argument("--store", help="write the BTF store here (default OUT/f<frames>/btf.zarr)")
    ap.add_argument("--scene", default="can",
                    help="simulated scene to capture (built-in name or file; default can); a scene other "
                         "than the can gets its own folder, OUT/<scene>-f<frames>")
    a = ap.parse_args()
    overrides = {}
    for kv in a.param:
        key, _, val = kv.partition("=")
        overrides[key] = json.loads(val)
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import stages

    out = Path(a.out) / (f"f{a.frames}" if a.scene == "can" else f"{Path(a.scene).stem}-f{a.frames}")
    import shutil

    t0 = time.perf_counter()
    if a.reuse and (out / "capture.json").exists():
        cap = json.loads((out / "capture.json").read_text())
    else:
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cap = make_capture(out, a.frames, a.scene)
        (out / "capture.json").write_text(json.dumps(cap))
    print(f"capture: {cap['source']}, {a.frames} frames, {time.perf_counter() - t0:.1f} s")
    spec = JobRequest(capture=cap["capture"], scan=cap["scan"], out=a.store or str(out / "btf.zarr"),
                      params=PipelineParams(**{"n_patches": a.n_patches, "block_size": a.block_size,
                                               "max_rank": min(32, a.frames), "pca_error": a.pca_error,
                                               **overrides})).model_dump()
    t1 = time.perf_counter()
    if a.workers:
        rep = run_on_workers(spec, a.workers)
    else:
        rep = stages.run_inline(spec)
    total = time.perf_counter() - t1
    ipp = rep["images_per_patch"]
    print(f"{'':10s} {'paper':>7s} {'ours':>7s}")
    for k in PAPER:
        print(f"{k:10s} {PAPER[k]:7.2f} {ipp[k]:7.2f}")
    print("timings_s", json.dumps(rep["timings_s"]))
    print(f"total wall {total:.1f} s (incl. worker start-up); compression ratio {rep['compression_ratio']:.2f}; rms {rep['rms_error']:.2f}")
    print("alignment", json.dumps(rep["alignment"]), "silhouette_iou", rep["silhouette_iou"], "hull_iou",
          rep["hull_iou"])
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
