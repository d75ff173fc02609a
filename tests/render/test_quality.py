"""End to end against ground truth: simulated capture → pipeline → render, scored by lightdome.sim.truth.

A small version of the issue's quality goal: the ``can`` scene captured with ``paper-72`` at 160×120
(lamp at 0.4 so that highlights do not saturate the 8-bit camera, see docs/render.md), cut into 96
patches of 10×10, rendered at held-out views, lamps and deformations at 96×96 and scored over the object's
pixels. The store is at unit
irradiance (the dome's falloff divided out, docs/stores.md), so the render and the truth apply the same
falloff once.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def can_store(tmp_path_factory):
    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.models.plan import builtin_plan
    from lightdome.pipeline import stages
    from lightdome.sim.direct_capture import write_capture
    from lightdome.sim.scenes import load_scene

    sc = load_scene("can")
    sc = sc.model_copy(update={"lamp": sc.lamp.model_copy(update={"intensity": 0.4})}).with_resolution(160, 120)
    plan = builtin_plan("paper-72")
    poses = np.array([p.as_list() for p in plan.listed_poses()], float)
    d = tmp_path_factory.mktemp("quality")
    cap = write_capture(sc, poses, str(d / "cap.zarr"), backgrounds_lambda=plan.background_lambdas())
    (d / "scan.ply").write_bytes(cap.scan())
    req = JobRequest(capture=str(d / "cap.zarr"), scan=str(d / "scan.ply"), out=str(d / "can.zarr"),
                     params=PipelineParams(n_patches=96, patch_size=10))
    stages.run_inline(req.model_dump())
    return str(d / "can.zarr"), sc


def test_held_out_renders_match_the_truth(can_store):
    from lightdome.render.evaluate import evaluate, fixed_cases

    store, scene = can_store
    rep = evaluate(store, scene, size=96, cases=fixed_cases(scene, 3))
    s = rep["summary"]
    und, dfm = s["undeformed"], s["deformed"]
    # measured over the object's pixels: 33.05 / 32.79 dB (full), 33.01 / 32.62 (Phong alone), 32.93 /
    # 32.75 (nearest) on this small scene (96 patches of 10×10 at 160×120)
    assert und["full"]["psnr_object"] >= 32.3
    assert dfm["full"]["psnr_object"] >= 32.0
    assert und["full"]["ssim_object"] >= 0.90
    # the background the images share makes the whole-frame figure higher: it is not the headline
    assert und["full"]["psnr_frame"] > und["full"]["psnr_object"] + 3
    assert store_radiometry(store) == "unit_irradiance"
    # each part of the model earns its place: residuals beat Phong alone, interpolation beats lookup
    for case in (und, dfm):
        # (at this small scale with the default 3 mm normal smoothing the margin is small; at the user's
        # scale, paper-72 at 640×480 on 12 random requests at 384², it is +1.0 / +0.8 dB, docs/render.md)
        assert case["full"]["psnr_object"] > case["phong"]["psnr_object"]
        assert case["full"]["psnr_object"] >= case["nearest"]["psnr_object"] - 0.1


def store_radiometry(store: str) -> str:
    from lightdome.stores.btf import BTFStore

    return BTFStore.open(store).attrs["radiometry"]["convention"]


def test_random_requests_span_cameras_lamps_and_deformations(can_store):
    """``random_cases``: reproducible, with the dome's and other cameras, 1–3 point and distant lamps up to
    15° beyond paper-72's λ range, and bend/twist/taper; the store's captured ranges are read too."""
    from lightdome.core.conventions import normalize
    from lightdome.render.btfdata import load_btf
    from lightdome.render.evaluate import Coverage, random_cases

    store, scene = can_store
    cov = Coverage.of(load_btf(store))
    assert cov.lam == (30.0, 60.0) and cov.beta[1] == 60.0  # paper-72
    cases = random_cases(40, 5, scene)
    assert [c.camera for c in cases] == [c.camera for c in random_cases(40, 5, scene)]
    assert [c.camera for c in cases] != [c.camera for c in random_cases(40, 6, scene)]
    distances, lamps, kinds, ops = [], [], set(), set()
    for c in cases:
        view = normalize(np.subtract(c.camera["position"], c.camera["look_at"]))
        distances.append(float(np.linalg.norm(np.subtract(c.camera["position"], c.camera["look_at"]))))
        assert 1 <= len(c.lights) <= 3 and c.deformation
        lamps.append(len(c.lights))
        for li in c.lights:
            kinds.add("point" if "position" in li else "distant")
            angle = np.degrees(np.arccos(np.dot(view, normalize(np.asarray(li.get("position") or li["direction"])))))
            assert 15.0 - 1e-6 <= angle <= 75.0 + 1e-6  # paper-72's λ 30–60°, 15° beyond either end
        ops.update(o["op"] for o in c.deformation)
        c.request(64, deformed=True)  # a valid RenderRequest
    assert kinds == {"point", "distant"} and set(lamps) == {1, 2, 3} and ops == {"bend", "twist", "taper"}
    assert min(distances) < 0.8 * scene.camera.distance_mm < scene.camera.distance_mm * 1.2 < max(distances)
    assert len({c.camera["fov_deg"] for c in cases}) > 10


def test_evaluate_command_scores_random_requests(can_store, tmp_path):
    """``lightdome evaluate --random N --seed S``: the object figures, per case, with error maps."""
    import json
    import subprocess
    import sys

    store, scene = can_store
    scene_file = tmp_path / "can-dim.json"  # the fixture's scene (dimmer lamp, smaller camera), as a file
    scene_file.write_text(scene.model_dump_json())
    images = tmp_path / "eval"
    out = subprocess.run([sys.executable, "-m", "lightdome", "evaluate", store, "--scene", str(scene_file),
                          "--random", "2", "--seed", "5", "--size", "48", "--methods", "full", "--json",
                          "--images", str(images)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert len(rep["cases"]) == 2 and len(rep["rows"]) == 4  # 2 requests × (undeformed, deformed) × 1 method
    # measured 36.7 / 36.1 dB (undeformed / deformed) over the object at 48²
    assert rep["summary"]["undeformed"]["full"]["psnr_object"] > 35.0
    assert rep["summary"]["deformed"]["full"]["psnr_object"] > 34.5
    assert all(0 <= r["view_gap_deg"] <= r["pair_gap_deg"] and r["lamp_gap_deg"] <= r["pair_gap_deg"]
               for r in rep["rows"])
    assert (images / "cases.csv").read_text().count("\n") == 5 and (images / "case00_def_full_error.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "lightdome", "evaluate", store, "--scene", str(scene_file),
                          "--methods", "best"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown method" in bad.stderr
