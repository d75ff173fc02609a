"""Rate–distortion of the BTF store (not a test): store bytes, compression ratio and object-pixel PSNR.

    PYTHONPATH=services .venv/bin/python bench/bench_compression.py STORE.zarr [STORE2.zarr ...]
        [--scene can] [--random 12] [--size 384] [--seed 0] [--profiles asis,float16,q16,q8,q8d]
        [--level 9] [--work /tmp/bench-compression] [--json out.json]

For every store given (e.g. the pipeline's output with the default ``max_rank`` and one processed with
``--params '{"max_rank": 8}'``) and every storage profile (``asis``: the store as the pipeline wrote it;
the others: a copy packed with ``BTFStore.pack(profile)``, lightdome.stores.btf.STORAGE_PROFILES; a trailing
``d``, e.g. ``q8d``: ``pack(profile, derive=True)``, the derivable geometry and directions without chunks), prints

* the renderer's bytes as stored (``BTFStore.byte_counts``: appearance, geometry, metadata) and the
  compression ratio = raw captured object pixels (silhouette pixels × frames × 3 bytes) ÷ those bytes,
* object-pixel PSNR of ``lightdome evaluate COPY --scene can --random 12 --size 384 --methods full --json``
  (``summary.{undeformed,deformed}.full.psnr_object``; run in-process here, the same function),
* the PSNR difference to the first row (the first store as written).

Measured (paper-scale can, paper-72, 1,803 patches; raw object pixels 9.20 MB; 12 requests at 384², seed 0):

    profile   renderer MB  ratio   PSNR und./def. (dB)
    asis         19.00      0.48   32.81 / 28.67
    float16       9.16      1.00   32.81 / 28.67
    q8d           2.09      4.41   32.81 / 28.67
    q5d           1.19      7.75   32.81 / 28.67
    q4d           0.96      9.61   32.75 / 28.63
    q43d          0.87     10.51   32.72 / 28.61
    q3d           0.81     11.34   32.33 / 28.27
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


_TRUTH: dict = {}


def _cache_truth() -> None:
    """The truth images are the same for every store of a scene: render each request once per run."""
    import lightdome.sim.truth as truth

    if getattr(truth, "_bench_cached", False):
        return
    orig = truth.renderer_for

    def renderer_for(*a, **kw):
        r = orig(*a, **kw)
        inner = r.render_request

        def render_request(req, *args, **kw):
            key = (req.model_dump_json() if hasattr(req, "model_dump_json") else json.dumps(req, sort_keys=True),
                   args, tuple(sorted(kw.items())))
            if key not in _TRUTH:
                _TRUTH[key] = inner(req, *args, **kw)
            return _TRUTH[key]

        r.render_request = render_request
        return r

    truth.renderer_for, truth._bench_cached = renderer_for, True


def psnr_of(store: str, scene: str, n: int, size: int, seed: int) -> dict:
    from lightdome.render.evaluate import evaluate

    _cache_truth()

    rep = evaluate(store, scene, size=size, n_random=n, seed=seed, methods={"full": {}})  # the service default
    s = rep["summary"]
    return {"undeformed": s["undeformed"]["full"]["psnr_object"], "deformed": s["deformed"]["full"]["psnr_object"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+")
    ap.add_argument("--scene", default="can")
    ap.add_argument("--random", type=int, default=12)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profiles", default="asis,float16,q16,q8,q8d")
    ap.add_argument("--level", type=int, default=9)
    ap.add_argument("--work", default="/tmp/bench-compression")
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument("--no-psnr", action="store_true", help="bytes only (no evaluation)")
    a = ap.parse_args()
    from lightdome.stores.btf import BTFStore

    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for src in a.stores:
        st0 = BTFStore.open(src)
        label = f"{Path(src).name} (max_rank {st0.max_rank})"
        for prof in a.profiles.split(","):
            t0 = time.perf_counter()
            if prof == "asis":
                path = src
            else:
                path = str(work / f"{Path(src).name.removesuffix('.zarr')}-{prof}.zarr")
                shutil.rmtree(path, ignore_errors=True)
                shutil.copytree(src, path)
                st = BTFStore.open(path, "r+")
                st.pack(prof.removesuffix("d"), level=a.level, derive=prof.endswith("d"))
                st.consolidate()
            bc = BTFStore.open(path).byte_counts()
            t_pack = time.perf_counter() - t0
            row = {"store": label, "profile": prof, "renderer_bytes": bc["renderer"],
                   "appearance": bc["appearance"], "geometry": bc["geometry"], "metadata": bc["metadata"],
                   "total_bytes": bc["total"], "raw_object_bytes": bc["raw_object_bytes"],
                   "ratio": bc["compression_ratio"], "pack_s": round(t_pack, 1),
                   "top_arrays": dict(list(bc["arrays"].items())[:6])}
            if not a.no_psnr:
                row.update(psnr_of(path, a.scene, a.random, a.size, a.seed))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    base = rows[0]
    print(f"\nraw captured object pixels: {base['raw_object_bytes'] / 1e6:.2f} MB "
          f"({a.random} random requests at {a.size}², seed {a.seed}, scene {a.scene})")
    print(f"{'store':28s}{'profile':9s}{'renderer MB':>12s}{'appear.':>9s}{'geom.':>8s}{'meta':>7s}"
          f"{'ratio':>8s}{'PSNR und.':>10s}{'PSNR def.':>10s}{'Δ und.':>8s}{'Δ def.':>8s}")
    for r in rows:
        line = (f"{r['store'][:27]:28s}{r['profile']:9s}{r['renderer_bytes'] / 1e6:12.2f}{r['appearance'] / 1e6:9.2f}"
                f"{r['geometry'] / 1e6:8.2f}{r['metadata'] / 1e6:7.2f}{r['ratio']:8.2f}")
        if "undeformed" in r:
            line += (f"{r['undeformed']:10.2f}{r['deformed']:10.2f}{r['undeformed'] - base['undeformed']:8.2f}"
                     f"{r['deformed'] - base['deformed']:8.2f}")
        print(line)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
