"""End to end against ground truth: simulated capture → pipeline → render, scored by lightdome.sim.truth.

A small version of the issue's quality goal: the ``can`` scene captured with ``paper-72`` at 160×120
(lamp at 0.4 so that highlights do not saturate the 8-bit camera, see docs/render.md), cut into 96
patches of 10×10, rendered at held-out views, lamps and deformations at 96×96. The store is at unit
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
    from lightdome.render.evaluate import evaluate

    store, scene = can_store
    rep = evaluate(store, scene, size=96, n_views=3)
    s = rep["summary"]
    und, dfm = s["undeformed"], s["deformed"]
    # measured 39.72 / 39.30 dB (full), 39.45 / 38.98 (Phong alone, which the coupled diffuse and the
    # anisotropic lobes brought closer: 38.30 / 38.22 with Lambert and Phong's lobe only), 39.55 / 39.27
    # (nearest) on this small scene (96 patches of 10×10 at 160×120: few texels per highlight)
    assert und["full"]["psnr"] >= 39.0
    assert dfm["full"]["psnr"] >= 38.5
    assert und["full"]["ssim"] >= 0.95
    assert store_radiometry(store) == "unit_irradiance"
    # each part of the model earns its place: residuals beat Phong alone, interpolation beats lookup
    for case in (und, dfm):
        assert case["full"]["psnr"] > case["phong"]["psnr"] + 0.15
        assert case["full"]["psnr"] >= case["nearest"]["psnr"] - 0.1


def store_radiometry(store: str) -> str:
    from lightdome.stores.btf import BTFStore

    return BTFStore.open(store).attrs["radiometry"]["convention"]


def test_evaluate_command_scores_random_held_out_poses(can_store, tmp_path):
    """``lightdome evaluate --random N``: N reproducible random poses in the documented ranges."""
    import json
    import subprocess
    import sys

    from lightdome.render.evaluate import RANDOM_RANGES, random_cases

    cases = random_cases(3, seed=5)
    assert cases == random_cases(3, seed=5) and cases != random_cases(3, seed=6)
    for case in cases:
        for value, key in zip(case, ("alpha", "beta", "lambda"), strict=True):
            lo, hi = RANDOM_RANGES[key]
            assert lo <= value <= hi
    store, scene = can_store
    scene_file = tmp_path / "can-dim.json"  # the fixture's scene (dimmer lamp, smaller camera), as a file
    scene_file.write_text(scene.model_dump_json())
    out = subprocess.run([sys.executable, "-m", "lightdome", "evaluate", store, "--scene", str(scene_file), "--random", "2",
                          "--seed", "5", "--size", "48", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert [tuple(c) for c in rep["cases"]] == random_cases(2, seed=5)
    # measured 39.4 / 40.4 dB (undeformed / deformed) at 48²
    assert rep["summary"]["undeformed"]["full"]["psnr"] > 37.0
    assert rep["summary"]["deformed"]["full"]["psnr"] > 37.0
