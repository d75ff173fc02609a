"""``lightdome evaluate``: renders of never-captured views, lamps and deformations against the truth.

The held-out cases are *virtual dome poses* between the captured ones: the camera and a point lamp are
placed where the dome's camera and lamp would be, seen from the object, for a pose (α, β, λ) that the
capture plan did not contain (by default α halfway between the plan's 30° steps, β and λ between its
values). Each case is rendered undeformed and with a deformation (bend 60° about X, then twist 90° about
Y), by three methods:

* ``full`` — Phong + interpolated residual eigen-textures (the service's default),
* ``phong`` — Phong alone (``options.model_only``; the paper's figure 6a),
* ``nearest`` — Phong + the residual of the nearest captured sample (``options.interpolation=nearest``),

and scored against :func:`lightdome.sim.truth.render_request` with PSNR and SSIM from skimage.metrics on
the 8-bit images: over the whole frame (as the images are compared pixel for pixel) and over the object
alone (pixels that are object in the render or in the truth).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightdome.core.conventions import lamp_position, object_rotation
from lightdome.models.render_request import RenderRequest

from . import output
from .btfdata import load_btf
from .engine import render
from .raster import shared_rasterizer

DEFORMATION = [{"op": "bend", "angle_deg": 60.0, "axis": [1.0, 0.0, 0.0]},
               {"op": "twist", "angle_deg": 90.0, "axis": [0.0, 1.0, 0.0]}]
# held-out virtual poses (α, β, λ): between paper-72's α steps (−165 + 30k), β ∈ {0, 30, 60}, λ ∈ {30, 60}
HELD_OUT = [(0.0, 15.0, 45.0), (90.0, 45.0, 40.0), (180.0, 20.0, 50.0), (-90.0, 10.0, 35.0),
            (45.0, 40.0, 45.0), (-135.0, 25.0, 55.0)]
METHODS = {"full": {}, "phong": {"model_only": True}, "nearest": {"interpolation": "nearest"}}
# ranges of random held-out poses: any α, β up to paper-72's largest tilt, λ a little beyond its 30°–60°
RANDOM_RANGES = {"alpha": (-180.0, 180.0), "beta": (0.0, 60.0), "lambda": (25.0, 65.0)}


def random_cases(n: int, seed: int = 42) -> list[tuple[float, float, float]]:
    """``n`` random held-out poses (α, β, λ), uniform in :data:`RANDOM_RANGES`, drawn case by case in
    that order from ``numpy.random.default_rng(seed)`` (docs/render.md quotes seed 42)."""
    rng = np.random.default_rng(seed)
    return [tuple(float(rng.uniform(*RANDOM_RANGES[k])) for k in ("alpha", "beta", "lambda")) for _ in range(n)]


def held_out_request(alpha: float, beta: float, lam: float, *, camera_distance: float, fov_deg: float,
                     lamp_distance: float, falloff: str, size: int, deformation=None,
                     options: dict | None = None) -> RenderRequest:
    """The request that sees the object as the dome would at pose (α, β, 0, λ), in the object frame."""
    R = object_rotation(alpha, beta, 0.0)
    cam = R.T @ np.array([0.0, 0.0, camera_distance])
    up = R.T @ np.array([0.0, 1.0, 0.0])
    lamp = R.T @ lamp_position(lam, lamp_distance)
    return RenderRequest.model_validate({
        "camera": {"position": cam.tolist(), "look_at": [0, 0, 0], "up": up.tolist(), "fov_deg": fov_deg,
                   "width": size, "height": size},
        "lights": [{"position": lamp.tolist(), "intensity": 1.0}],
        "falloff": falloff, "deformation": deformation or [], "background": [0, 0, 0],
        "options": options or {}})


def scores(render_u8: np.ndarray, truth_u8: np.ndarray, object_mask: np.ndarray) -> dict:
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    def psnr(a, b):
        mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
        return float("inf") if mse == 0 else float(peak_signal_noise_ratio(b, a, data_range=255))

    out = {"psnr": psnr(render_u8, truth_u8),
           "ssim": float(structural_similarity(truth_u8, render_u8, channel_axis=2, data_range=255))}
    if object_mask.any():
        out["psnr_object"] = psnr(render_u8[object_mask], truth_u8[object_mask])
    return out


def evaluate(store: str, scene: str, *, size: int = 128, n_views: int = 6,
             images_dir: str | None = None, methods: dict | None = None,
             cases=None) -> dict:
    """The report: per case, deformation and method PSNR/SSIM, and their means."""
    from lightdome.sim.scenes import load_scene
    from lightdome.sim.truth import renderer_for

    sc = load_scene(scene)
    truth = renderer_for(sc)
    data = load_btf(store)
    methods = methods or METHODS
    cases = list(cases or HELD_OUT[:n_views])
    outdir = Path(images_dir) if images_dir else None
    if outdir:
        outdir.mkdir(parents=True, exist_ok=True)
    rows = []
    rasterizer = shared_rasterizer()
    for deformed in (False, True):
        for (a, b, lam) in cases:
            common = dict(camera_distance=sc.camera.distance_mm, fov_deg=sc.camera.fov_deg,
                          lamp_distance=sc.lamp.distance_mm, falloff=sc.lamp.falloff, size=size,
                          deformation=DEFORMATION if deformed else None)
            t = truth.render_request(held_out_request(a, b, lam, **common))
            t_u8 = t.image
            for name, opts in methods.items():
                req = held_out_request(a, b, lam, options=opts, **common)
                res = render(data, req, rasterizer)
                r_u8 = output.to_uint8(res.image)
                obj = res.mask | (t.labels == 1)
                row = {"alpha": a, "beta": b, "lambda": lam, "deformed": deformed, "method": name,
                       **scores(r_u8, t_u8, obj), "render_ms": res.timings.get("total", 0) * 1000}
                rows.append(row)
                if outdir:
                    tag = f"{'def' if deformed else 'rest'}_a{a:+.0f}_b{b:.0f}_l{lam:.0f}"
                    (outdir / f"{tag}_{name}.png").write_bytes(output.encode(res.image, "png"))
                    (outdir / f"{tag}_truth.png").write_bytes(output.encode(t.linear / 255.0, "png"))
    summary = {}
    for deformed in (False, True):
        key = "deformed" if deformed else "undeformed"
        summary[key] = {}
        for name in methods:
            sel = [r for r in rows if r["deformed"] == deformed and r["method"] == name]
            summary[key][name] = {m: float(np.mean([r[m] for r in sel if m in r]))
                                  for m in ("psnr", "psnr_object", "ssim", "render_ms")}
    return {"store": store, "scene": sc.name, "size": size, "deformation": DEFORMATION,
            "cases": [list(c) for c in cases], "summary": summary, "rows": rows}


def format_report(report: dict) -> str:
    lines = [f"store {report['store']}  scene {report['scene']}  {report['size']}×{report['size']}, "
             f"{len(report['cases'])} held-out views (α, β, λ)",
             f"{'':12s}{'method':9s}{'PSNR dB':>9s}{'PSNR obj':>10s}{'SSIM':>8s}{'ms':>8s}"]
    for key, methods in report["summary"].items():
        for name, s in methods.items():
            lines.append(f"{key:12s}{name:9s}{s['psnr']:9.2f}{s['psnr_object']:10.2f}{s['ssim']:8.4f}"
                         f"{s['render_ms']:8.0f}")
    return "\n".join(lines)
