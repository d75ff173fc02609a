"""``lightdome evaluate``: renders of never-captured requests against the simulated world's truth.

The headline figure is **object-pixel PSNR**: PSNR over the pixels where the render *or* the truth shows
the object (the background, black in both, would otherwise inflate it: a fully back-lit view scores
60 dB over the whole frame). SSIM is computed over the object's bounding box (the union of both masks,
padded); whole-frame PSNR is kept only as a secondary column.

Two sets of requests:

* ``random_cases(n, seed, scene)`` (the default, ``--random N --seed S``): each case is a camera a user
  would choose — the dome's own distance and field of view, or another distance (0.6–1.5×) with another
  field of view, a rolled up vector and an off-centre aim — looking from a tilt of 0–60° at any turn; one
  to three lamps, point or distant, at 15–75° from the view (paper-72's λ = 30–60° and 15° beyond either
  way) in any azimuth about it; and a random deformation of bend, twist and taper. Each case is rendered
  undeformed and deformed. The ranges are fixed, so every store of a scene meets the same requests.
* ``fixed_cases()`` (``--fixed``): six virtual dome poses between paper-72's, one point lamp, the
  deformation bend 60° + twist 90°.

Each request is rendered by three methods — ``full`` (Phong + interpolated residual eigen-textures, the
service's default), ``phong`` (``options.model_only``) and ``nearest`` (``options.interpolation=nearest``) —
and scored against the truth renderer of the scene, from the truth plug-in
(:func:`lightdome.models.truth.require_truth`: the simulated world's). Every case also records its *coverage gap*: the angle
from the requested view and from each lamp to the nearest captured direction (object frame), so that a low
score can be told apart from a request far outside what was captured.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightdome.core.conventions import lamp_position, normalize, object_rotation
from lightdome.models.render_request import RenderRequest
from lightdome.models.truth import require_truth

from . import output
from .btfdata import coverage, load_btf
from .engine import render
from .raster import shared_rasterizer

DEFORMATION = [{"op": "bend", "angle_deg": 60.0, "axis": [1.0, 0.0, 0.0]},
               {"op": "twist", "angle_deg": 90.0, "axis": [0.0, 1.0, 0.0]}]
# fixed held-out virtual poses (α, β, λ): between paper-72's α steps (−165 + 30k), β ∈ {0, 30, 60}, λ ∈ {30, 60}
HELD_OUT = [(0.0, 15.0, 45.0), (90.0, 45.0, 40.0), (180.0, 20.0, 50.0), (-90.0, 10.0, 35.0),
            (45.0, 40.0, 45.0), (-135.0, 25.0, 55.0)]
METHODS = {"full": {}, "phong": {"model_only": True}, "nearest": {"interpolation": "nearest"}}
# ranges of the random requests: the dome's tilts, and lamp angles from the view 15° beyond paper-72's
# λ = 30–60° either way. Fixed, not taken from the store, so that every store of a scene (sparse or dense
# plan, other parameters) is scored on the same requests; each case's coverage gap says how far it lies
# from what that store captured.
RANDOM_BETA_DEG = (0.0, 60.0)
RANDOM_LAMBDA_DEG = (15.0, 75.0)
SSIM_PAD_PX = 4  # the SSIM box is the objects' bounding box grown by this much (and at least 7×7)
METRICS = ("psnr_object", "ssim_object", "psnr_frame", "truth_over_render", "render_ms")


# ---- the metric ----------------------------------------------------------------------------------------
def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of 8-bit ``a`` against ``b`` (any shape, all elements); ∞ when equal."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)) if np.size(a) else 0.0
    return float("inf") if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)


def object_box(mask: np.ndarray, pad: int = SSIM_PAD_PX, min_side: int = 7) -> tuple[slice, slice] | None:
    """The bounding box of ``mask`` grown by ``pad`` pixels and to at least ``min_side`` (within the image)."""
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return None
    H, W = mask.shape

    def span(lo, hi, n):
        lo, hi = max(lo - pad, 0), min(hi + pad + 1, n)
        short = min_side - (hi - lo)
        if short > 0:
            lo, hi = max(lo - (short + 1) // 2, 0), min(hi + short // 2 + 1, n)
            lo = max(min(lo, n - min_side), 0)
            hi = min(max(hi, lo + min_side), n)
        return slice(lo, hi)

    return span(int(ys.min()), int(ys.max()), H), span(int(xs.min()), int(xs.max()), W)


def scores(render_u8: np.ndarray, truth_u8: np.ndarray, object_mask: np.ndarray) -> dict:
    """Object-pixel PSNR (over ``object_mask``: object in the render or the truth), SSIM over the object's
    bounding box, whole-frame PSNR, and the mean truth ÷ render brightness over the object."""
    from skimage.metrics import structural_similarity

    out = {"psnr_frame": psnr(render_u8, truth_u8), "object_pixels": int(object_mask.sum())}
    if not object_mask.any():
        return out  # nothing of the object in either image: no object figure, rather than a made-up one
    out["psnr_object"] = psnr(render_u8[object_mask], truth_u8[object_mask])
    ys, xs = object_box(object_mask)
    t, r = truth_u8[ys, xs], render_u8[ys, xs]
    out["ssim_object"] = float(structural_similarity(t, r, channel_axis=2, data_range=255,
                                                     win_size=min(7, *t.shape[:2]) // 2 * 2 + 1))
    rs = float(render_u8[object_mask].astype(np.float64).mean())
    out["truth_over_render"] = float(truth_u8[object_mask].astype(np.float64).mean() / rs) if rs > 0 else None
    return out


def error_map(render_u8: np.ndarray, truth_u8: np.ndarray, object_mask: np.ndarray, gain: float = 4.0):
    """|render − truth| × ``gain`` as an 8-bit image; background pixels that are object in neither image
    are shown dark blue so the object's outline stays visible."""
    err = np.clip(np.abs(render_u8.astype(np.int16) - truth_u8.astype(np.int16)) * gain, 0, 255).astype(np.uint8)
    err[~object_mask] = (0, 0, 40)
    return err


# ---- the requests ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One held-out request: camera, lamps and the deformation of its deformed variant (object frame)."""

    name: str
    camera: dict  # CameraSpec without width/height
    lights: list[dict]
    falloff: str
    deformation: list[dict] = field(default_factory=list)

    def request(self, size: int, *, deformed: bool, options: dict | None = None) -> RenderRequest:
        return RenderRequest.model_validate({
            "camera": {**self.camera, "width": size, "height": size}, "lights": self.lights,
            "falloff": self.falloff, "deformation": self.deformation if deformed else [],
            "background": [0, 0, 0], "options": options or {}})

    def describe(self) -> str:
        c = self.camera
        d = float(np.linalg.norm(np.subtract(c["position"], c["look_at"])))
        lamps = ", ".join(("point" if "position" in li else "distant") + f" ×{li['intensity']:.2f}"
                          for li in self.lights)
        ops = " + ".join(f"{o['op']} {o.get('angle_deg', o.get('factor'))}" for o in self.deformation)
        return f"{self.name}: camera at {d:.0f} mm, fov {c['fov_deg']:.0f}°; {lamps}; deformed: {ops or '-'}"


@dataclass(frozen=True)
class Coverage:
    """What was captured, in the object frame: unit view and lamp directions of every sample
    (:meth:`BTFData.captured_directions`), and the ranges of the dome's tilt β and lamp angle λ."""

    views: np.ndarray  # (M, 3)
    lamps: np.ndarray  # (M, 3)
    beta: tuple[float, float]
    lam: tuple[float, float]

    @classmethod
    def of(cls, data) -> Coverage:
        from lightdome.stores.btf import BTFStore

        poses = np.asarray(BTFStore.open(data.url).measured_poses(), np.float64)
        views, lamps = data.captured_directions()
        return cls(views, lamps, (float(poses[:, 1].min()), float(poses[:, 1].max())),
                   (float(poses[:, 3].min()), float(poses[:, 3].max())))

    def gaps(self, case: Case) -> dict:
        """Angles (°) from the case's view, from each of its lamps, and from each (lamp, view) pair to the
        nearest captured ones (the render service's X-Lightdome-Coverage, :func:`btfdata.coverage`)."""
        cov = coverage(self.views, self.lamps, case.request(8, deformed=False), threshold_deg=180.0)
        return {"view_gap_deg": cov.view, "lamp_gap_deg": max(cov.light), "pair_gap_deg": max(cov.pair),
                "lamp_gaps_deg": cov.light}


def dome_camera(alpha: float, beta: float, distance: float, fov_deg: float) -> dict:
    """The dome camera at pose (α, β, 0), seen from the object frame."""
    R = object_rotation(alpha, beta, 0.0)
    return {"position": (R.T @ np.array([0.0, 0.0, distance])).tolist(), "look_at": [0.0, 0.0, 0.0],
            "up": (R.T @ np.array([0.0, 1.0, 0.0])).tolist(), "fov_deg": fov_deg}


def fixed_cases(scene, n: int = 6) -> list[Case]:
    """The six virtual dome poses of :data:`HELD_OUT` (deformed: :data:`DEFORMATION`)."""
    out = []
    for a, b, lam in HELD_OUT[:n]:
        R = object_rotation(a, b, 0.0)
        lamp = R.T @ lamp_position(lam, scene.lamp.distance_mm)
        out.append(Case(f"pose a{a:+.0f} b{b:.0f} l{lam:.0f}",
                        dome_camera(a, b, scene.camera.distance_mm, scene.camera.fov_deg),
                        [{"position": lamp.tolist(), "intensity": 1.0}], scene.lamp.falloff, DEFORMATION))
    return out


def _rotate_towards(d: np.ndarray, angle_deg: float, azimuth_deg: float) -> np.ndarray:
    """``d`` tilted by ``angle_deg`` towards the direction at ``azimuth_deg`` about it."""
    d = normalize(d)
    helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = normalize(np.cross(helper, d))
    e2 = np.cross(d, e1)
    a, phi = math.radians(angle_deg), math.radians(azimuth_deg)
    return math.cos(a) * d + math.sin(a) * (math.cos(phi) * e1 + math.sin(phi) * e2)


def random_deformation(rng: np.random.Generator) -> list[dict]:
    """One to three of bend (about X), twist (about Y) and taper (along Y), random in amount and sign."""
    kinds = [k for k in ("bend", "twist", "taper") if rng.random() < 0.6] or [str(rng.choice(["bend", "twist",
                                                                                             "taper"]))]
    ops = []
    for k in kinds:
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if k == "bend":
            ops.append({"op": "bend", "angle_deg": round(sign * float(rng.uniform(20, 70)), 1), "axis": [1, 0, 0]})
        elif k == "twist":
            ops.append({"op": "twist", "angle_deg": round(sign * float(rng.uniform(30, 120)), 1),
                        "axis": [0, 1, 0]})
        else:
            ops.append({"op": "taper", "factor": round(float(rng.uniform(0.65, 1.35)), 2), "axis": [0, 1, 0]})
    return ops


def random_cases(n: int, seed: int, scene, beta_deg: tuple[float, float] = RANDOM_BETA_DEG,
                 lambda_deg: tuple[float, float] = RANDOM_LAMBDA_DEG) -> list[Case]:
    """``n`` random requests (module docstring), reproducible from ``seed`` (and the scene's camera and
    lamp distances)."""
    rng = np.random.default_rng(seed)
    lam_lo, lam_hi = lambda_deg
    D, fov0 = scene.camera.distance_mm, scene.camera.fov_deg
    cases = []
    for i in range(n):
        alpha = float(rng.uniform(-180, 180))
        beta = float(rng.uniform(*beta_deg))
        view = object_rotation(alpha, beta, 0.0).T @ np.array([0.0, 0.0, 1.0])
        if rng.random() < 1 / 3:  # the dome's own camera at an uncaptured pose
            dist, fov, roll, aim = D, fov0, 0.0, np.zeros(3)
            kind = "dome camera"
        else:  # a camera of the user's: closer or farther, another lens, rolled, aimed off-centre
            dist = D * float(rng.uniform(0.6, 1.5))
            fov = float(np.clip(fov0 * D / dist * rng.uniform(0.7, 1.5), 8.0, 60.0))
            roll, aim = float(rng.uniform(-30, 30)), rng.normal(0.0, 0.02 * D * math.tan(math.radians(fov0)), 3)
            kind = "user camera"
        up0 = object_rotation(alpha, beta, 0.0).T @ np.array([0.0, 1.0, 0.0])
        up = _rotate_towards(up0, roll, 0.0) if roll else up0
        up = normalize(up - np.dot(up, view) * view)
        camera = {"position": (aim + dist * view).tolist(), "look_at": aim.tolist(), "up": up.tolist(),
                  "fov_deg": round(fov, 2)}
        n_lamps = int(rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
        share = {1: 1.0, 2: 0.7, 3: 0.55}[n_lamps]
        lights = []
        for _ in range(n_lamps):
            d = _rotate_towards(view, float(rng.uniform(lam_lo, lam_hi)), float(rng.uniform(0, 360)))
            intensity = round(share * float(rng.uniform(0.6, 1.0)), 3)
            if rng.random() < 0.6:
                lights.append({"position": (d * scene.lamp.distance_mm * rng.uniform(0.7, 1.4)).tolist(),
                               "intensity": intensity})
            else:
                lights.append({"direction": d.tolist(), "intensity": intensity})
        cases.append(Case(f"random {i} ({kind})", camera, lights, scene.lamp.falloff, random_deformation(rng)))
    return cases


# ---- the evaluation ----------------------------------------------------------------------------------
def evaluate(store: str, scene: str, *, size: int = 384, cases: list[Case] | None = None, n_random: int = 12,
             seed: int = 0, images_dir: str | None = None, methods: dict | None = None,
             truth: str = "raycast") -> dict:
    """The report: per case, variant (undeformed/deformed) and method the scores, and their means.

    ``cases`` defaults to :func:`random_cases` (``n_random``, ``seed``). With ``images_dir`` the render,
    the truth and the error map of every case are written there as PNGs, with ``cases.csv``.
    """
    plugin = require_truth()
    sc = plugin.scene(scene)
    truth_renderer = plugin.renderer(sc, kind=truth)
    data = load_btf(store)
    captured = Coverage.of(data)
    methods = methods or METHODS
    cases = list(cases) if cases is not None else random_cases(n_random, seed, sc)
    outdir = Path(images_dir) if images_dir else None
    if outdir:
        outdir.mkdir(parents=True, exist_ok=True)
    rows = []
    rasterizer = shared_rasterizer()
    for deformed in (False, True):
        for i, case in enumerate(cases):
            t = truth_renderer.render_request(case.request(size, deformed=deformed))
            gaps = captured.gaps(case)
            for name, opts in methods.items():
                res = render(data, case.request(size, deformed=deformed, options=opts), rasterizer)
                r_u8 = output.to_uint8(res.image)
                obj = res.mask | (t.labels == 1)
                row = {"case": i, "name": case.name, "deformed": deformed, "method": name,
                       "lamps": len(case.lights), **gaps, **scores(r_u8, t.image, obj),
                       "render_ms": res.timings.get("total", 0) * 1000}
                rows.append(row)
                if outdir:
                    tag = f"case{i:02d}_{'def' if deformed else 'rest'}"
                    (outdir / f"{tag}_{name}.png").write_bytes(output.encode(res.image, "png"))
                    (outdir / f"{tag}_{name}_error.png").write_bytes(
                        output.encode(error_map(r_u8, t.image, obj) / 255.0, "png"))
                    if name == next(iter(methods)):
                        (outdir / f"{tag}_truth.png").write_bytes(output.encode(t.image / 255.0, "png"))
    summary = {}
    for deformed in (False, True):
        key = "deformed" if deformed else "undeformed"
        summary[key] = {}
        for name in methods:
            sel = [r for r in rows if r["deformed"] == deformed and r["method"] == name]
            summary[key][name] = {m: _mean([r.get(m) for r in sel]) for m in METRICS}
    report = {"store": store, "scene": sc.name, "truth": truth, "size": size,
              "cases": [{"name": c.name, "description": c.describe(), "camera": c.camera, "lights": c.lights,
                         "falloff": c.falloff, "deformation": c.deformation} for c in cases],
              "coverage": {"beta_deg": list(captured.beta), "lambda_deg": list(captured.lam),
                           "samples": int(len(captured.views))},
              "summary": summary, "rows": rows}
    if outdir:
        write_table(rows, outdir / "cases.csv")
    return report


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def write_table(rows: list[dict], path: Path) -> None:
    cols = ["case", "name", "deformed", "method", "lamps", "view_gap_deg", "lamp_gap_deg", "pair_gap_deg",
            "psnr_object",
            "ssim_object", "psnr_frame", "truth_over_render", "object_pixels", "render_ms"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})


def _fmt(v, spec: str, width: int) -> str:
    return f"{v:{width}{spec}}" if v is not None else f"{'–':>{width}s}"


def format_report(report: dict, per_case: bool = False) -> str:
    n = len(report["cases"])
    cov = report["coverage"]
    lines = [f"store {report['store']}  scene {report['scene']}  truth {report['truth']}  "
             f"{report['size']}×{report['size']}, {n} held-out requests × (undeformed, deformed)",
             f"captured: β {cov['beta_deg'][0]:.0f}–{cov['beta_deg'][1]:.0f}°, λ {cov['lambda_deg'][0]:.0f}–"
             f"{cov['lambda_deg'][1]:.0f}°, {cov['samples']} samples",
             f"{'':12s}{'method':9s}{'PSNR obj':>10s}{'SSIM obj':>10s}{'(frame)':>9s}{'t÷r':>7s}{'ms':>7s}"]
    for key, methods in report["summary"].items():
        for name, s in methods.items():
            lines.append(f"{key:12s}{name:9s}{_fmt(s['psnr_object'], '.2f', 10)}{_fmt(s['ssim_object'], '.4f', 10)}"
                         f"{_fmt(s['psnr_frame'], '.2f', 9)}{_fmt(s['truth_over_render'], '.3f', 7)}"
                         f"{_fmt(s['render_ms'], '.0f', 7)}")
    lines.append("PSNR obj: over pixels that are object in the render or the truth (dB); SSIM obj: over the "
                 "object's bounding box; (frame): whole-frame PSNR, background included")
    if per_case:
        lines.append("")
        lines.append(f"{'case':>4s} {'variant':9s}{'method':9s}{'lamps':>6s}{'view gap':>9s}{'lamp gap':>9s}"
                     f"{'pair gap':>9s}{'PSNR obj':>10s}{'SSIM obj':>10s}")
        for r in report["rows"]:
            lines.append(f"{r['case']:4d} {'deformed' if r['deformed'] else 'rest':9s}{r['method']:9s}"
                         f"{r['lamps']:6d}{r['view_gap_deg']:9.1f}{r['lamp_gap_deg']:9.1f}{r['pair_gap_deg']:9.1f}"
                         f"{_fmt(r.get('psnr_object'), '.2f', 10)}{_fmt(r.get('ssim_object'), '.4f', 10)}")
        for i, c in enumerate(report["cases"]):
            lines.append(f"{i:4d} {c['description']}")
    return "\n".join(lines)
