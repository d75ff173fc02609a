"""Benchmark (not a test): does processing scale with the work? Time per stage and peak memory per worker
against the frame count, on the simulated `can` at a reduced image size.

    .venv/bin/python bench/bench_scaling.py [--frames 72,288,1080] [--with-2016] [--width 160 --height 120]
        [--workers 2] [--n-patches N] [--out /tmp/bench-scaling]

For each frame count: the simulator renders the plan's poses straight into a capture store
(lightdome.sim.direct_capture; 72 = paper-72, 288 = 24 α × 3 β × 4 λ, 1080 = dense-1080, 2016 = dense-2016),
then the real pipeline processes it: a job on Redis (LIGHTDOME_REDIS_URL or 127.0.0.1:6379, keys under
LIGHTDOME_PREFIX-scaling-*) run by N fresh ``lightdome worker`` subprocesses, so each run's high-water marks
are its own. Prints one row per frame count: capture seconds, each stage's seconds (the quality report's
``timings_s``; blocks = the chord's wall time), the job's wall time, and the peak resident memory of each
worker: the report's ``workers_peak_rss_mib`` (what the pool process running a task held at its end) and,
as a check, VmHWM of every process of each worker read from /proc just before it is stopped.
The patch count is the one a job would choose for the capture (``n_patches`` null) unless --n-patches.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
import uuid
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

STAGES = ("prepare", "silhouettes", "carve", "align", "patches", "blocks", "fill")
GRID_288 = {"alpha": {"start": -172.5, "stop": 172.5, "step": 15}, "beta": [0, 30, 60], "gamma": 0,
            "lambda": [15, 35, 55, 75]}


def plan_for(frames: int):
    from lightdome.models.plan import CapturePlan, builtin_plan

    named = {72: "paper-72", 384: "dense-384", 1080: "dense-1080", 2016: "dense-2016"}
    if frames in named:
        return builtin_plan(named[frames])
    if frames == 288:
        return CapturePlan.model_validate({"name": "grid-288", "grid": GRID_288})
    raise SystemExit(f"no plan of {frames} frames (72, 288, 384, 1080, 2016)")


def capture(out: Path, frames: int, width: int, height: int) -> tuple[dict, float]:
    from lightdome.sim.direct_capture import write_capture
    from lightdome.sim.scan import write_scan

    plan = plan_for(frames)
    t0 = time.perf_counter()
    cap = out / "can.zarr"
    write_capture("can", [p.as_list() for p in plan.listed_poses()], str(cap),
                  backgrounds_lambda=plan.background_lambdas(), include_scan=False, width=width, height=height)
    seconds = time.perf_counter() - t0
    scan, _ = write_scan("can", out / "can-scan.ply")
    return {"capture": str(cap), "scan": str(scan), "plan": plan.name}, seconds


def vm_hwm_mib(pgid: int) -> float:
    """The largest VmHWM (MiB) among the live processes of process group ``pgid`` (a worker and its pool)."""
    best = 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[2]) != pgid:
                continue
            for line in (d / "status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    best = max(best, int(line.split()[1]) / 1024.0)
        except (OSError, ValueError, IndexError):
            continue
    return best


def process(spec: dict, n_workers: int, redis_url: str, logs: Path) -> dict:
    """The job on ``n_workers`` fresh worker processes; returns the quality report plus wall and VmHWM."""
    from bench_pipeline import job_on_fresh_workers  # bench/ is on sys.path: the scripts run as files

    from lightdome.stores.btf import BTFStore

    prefix = f"{os.environ.get('LIGHTDOME_PREFIX', 'bench')}-scaling-{uuid.uuid4().hex[:8]}"
    wall, hwm = job_on_fresh_workers(spec, n_workers, redis_url, prefix, logs=logs, poll_s=0.1,
                                     measure=lambda procs: [vm_hwm_mib(p.pid) for p in procs])
    store = BTFStore.open(spec["out"])
    return {"report": store.quality, "wall": wall, "vm_hwm_mib": hwm, "n_patches": store.n_patches,
            "n_blocks": int(store.attrs["n_blocks"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", default="72,288,1080", help="comma-separated frame counts (72, 288, 384, 1080, 2016)")
    ap.add_argument("--with-2016", action="store_true", help="add the 2,016-frame dense-2016 plan (minutes more)")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--n-patches", type=int, default=None, help="default: what a job chooses for the capture")
    ap.add_argument("--block-size", type=int, default=32)
    ap.add_argument("--out", default="/tmp/bench-scaling")
    a = ap.parse_args()
    frames = [int(x) for x in a.frames.split(",") if x.strip()] + ([2016] if a.with_2016 else [])
    redis_url = os.environ.get("LIGHTDOME_REDIS_URL", "redis://127.0.0.1:6379/0")
    from lightdome.models.jobs import JobRequest, PipelineParams

    rows = []
    for n in frames:
        out = Path(a.out) / f"f{n}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cap, cap_s = capture(out, n, a.width, a.height)
        spec = JobRequest(capture=cap["capture"], scan=cap["scan"], out=str(out / "btf.zarr"),
                          params=PipelineParams(n_patches=a.n_patches, block_size=a.block_size,
                                                max_rank=min(24, n))).model_dump()
        res = process(spec, a.workers, redis_url, out)
        rep = res["report"]
        row = {"frames": n, "plan": cap["plan"], "capture_s": round(cap_s, 1), "job_s": round(res["wall"], 1),
               "n_patches": res["n_patches"], "n_blocks": res["n_blocks"],
               "stages_s": {k: rep["timings_s"].get(k) for k in STAGES},
               "peak_rss_mib": rep.get("peak_rss_mib", {}),
               "workers_peak_rss_mib": rep.get("workers_peak_rss_mib", {}), "vm_hwm_mib": res["vm_hwm_mib"]}
        rows.append(row)
        print(json.dumps(row), flush=True)

    print(f"\n{a.width}×{a.height}, {a.workers} workers, block size {a.block_size}; seconds per stage; "
          "peak MiB: each worker's high-water mark (report; /proc VmHWM in brackets)")
    head = ["frames", "patches", "capture"] + list(STAGES) + ["job", "blocks/frame ms"]
    print(" ".join(f"{h:>11s}" for h in head) + "  peak MiB per worker")
    for r in rows:
        st = r["stages_s"]
        vals = [r["frames"], r["n_patches"], r["capture_s"]] + [st[k] for k in STAGES] + [r["job_s"]]
        per = 1000 * st["blocks"] / r["frames"] if st.get("blocks") else float("nan")
        cells = [f"{v:11.1f}" if isinstance(v, float) else f"{v!s:>11s}" for v in vals] + [f"{per:11.1f}"]
        peaks = sorted(r["workers_peak_rss_mib"].values(), reverse=True)
        hwm = sorted(r["vm_hwm_mib"], reverse=True)
        print(" ".join(cells) + "  " + ", ".join(f"{p:.0f}" for p in peaks)
              + " [" + ", ".join(f"{h:.0f}" for h in hwm) + "]")
    if len(rows) > 1:
        a0, a1 = rows[0], rows[-1]
        k = a1["frames"] / a0["frames"]
        print(f"\n{a1['frames']} vs {a0['frames']} frames ({k:.1f}×): " + ", ".join(
            f"{s} {a1['stages_s'][s] / a0['stages_s'][s]:.1f}×" for s in STAGES
            if a0["stages_s"].get(s) and a1["stages_s"].get(s)))


if __name__ == "__main__":
    main()
