"""Mitsuba 3 as a second truth: its geometry pinned to the ray caster's, its radiometry calibrated to it,
and the scene files' ``mitsuba`` BSDFs validated strictly."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from lightdome.core.camera import PinholeCamera
from lightdome.models.scene import MaterialSpec, Scene
from lightdome.sim import mitsuba_truth
from lightdome.sim.scenes import load_scene
from lightdome.sim.truth import LABEL_OBJECT, LABEL_PLATFORM, TruthRenderer, new_renderer, renderer_for

pytestmark = pytest.mark.skipif(not mitsuba_truth.available(),
                                reason="Mitsuba 3 with its llvm_ad_rgb variant (libLLVM ≥ 16) is not installed")

POSES = [(0, 0, 0, 30), (40, 30, 10, 60), (200, -25, 50, -20)]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def can_pair():
    # an off-centre principal point, so that a sign or half-pixel error in the sensor shows
    s = load_scene("can").with_resolution(96, 72)
    s = s.model_copy(update={"camera": s.camera.model_copy(update={"cx": 41.3, "cy": 39.8})})
    return TruthRenderer(s), mitsuba_truth.MitsubaRenderer(s)


@pytest.mark.parametrize("pose", POSES)
def test_dome_poses_same_silhouettes_platform_and_depth(can_pair, pose):
    ray, mit = can_pair
    a, b = ray.render_pose(*pose), mit.render_pose(*pose)
    assert b.image.dtype == np.uint8 and b.image.shape == (72, 96, 3) and b.meta["renderer"] == "mitsuba"
    assert _iou(a.labels == LABEL_OBJECT, b.labels == LABEL_OBJECT) >= 0.98
    assert _iou(a.labels == LABEL_PLATFORM, b.labels == LABEL_PLATFORM) >= 0.98
    both = (a.labels > 0) & (b.labels > 0)
    assert np.abs(a.depth[both] - b.depth[both]).max() < 0.05  # mm
    np.testing.assert_allclose(b.linear[b.labels == 0], a.linear[a.labels == 0])  # the backdrop


def _coverage(labels: np.ndarray, k: int) -> np.ndarray:
    H, W = labels.shape[0] // k, labels.shape[1] // k
    return (labels == LABEL_OBJECT).reshape(H, k, W, k).mean(axis=(1, 3))


def _moments(cov: np.ndarray) -> np.ndarray:
    """Centroid (x, y) and the sub-pixel left/right/top/bottom of the silhouette's box (coverage-weighted
    first column/row edges)."""
    y, x = np.mgrid[: cov.shape[0], : cov.shape[1]]
    m = cov.sum()
    cols, rows = cov.max(axis=0), cov.max(axis=1)
    c0, c1 = np.flatnonzero(cols)[[0, -1]]
    r0, r1 = np.flatnonzero(rows)[[0, -1]]
    return np.array([(cov * x).sum() / m, (cov * y).sum() / m, c0 + 0.5 - cols[c0], c1 - 0.5 + cols[c1],
                     r0 + 0.5 - rows[r0], r1 - 0.5 + rows[r1]])


@pytest.mark.parametrize("pose", POSES[:2])
def test_mitsubas_own_film_agrees_with_the_pinhole_camera_to_a_tenth_of_a_pixel(can_pair, pose):
    """Mitsuba's own render loop (its film, random samples in each pixel, box filter) on the sensor built
    from the PinholeCamera: the silhouette's centroid and box edges, as coverage, within 0.1 px of the
    ray caster's (8 × 8 rays a pixel)."""
    mi, _ = mitsuba_truth._mitsuba()
    ray, mit = can_pair
    k = 8
    cam = ray.camera()
    fine = ray.camera(cam.width * k, cam.height * k)
    ray_cov = _coverage(ray.render_pose(*pose, width=cam.width * k, height=cam.height * k).labels, k)
    # the object alone, lit by nothing, on Mitsuba's alpha channel (coverage)
    from lightdome.core.conventions import object_rotation

    R = object_rotation(*pose[:3])
    mesh = mit._mesh("o", ray.mesh.vertices @ R.T, ray.mesh.faces, ray.vertex_normals(ray.mesh.vertices) @ R.T,
                     ray.mesh.corner_uv, mit._bsdfs[0])
    sensor = mitsuba_truth.sensor_dict(cam)
    sensor["film"]["pixel_format"] = "rgba"
    sensor["sampler"] = {"type": "stratified", "sample_count": 256}
    scene = mi.load_dict({"type": "scene", "o": mesh, "sensor": sensor, "integrator": {"type": "direct"}})
    alpha = np.array(mi.render(scene, seed=1))[..., 3]
    # the object's coverage in the ray caster (platform pixels in front of it do not matter: none here)
    assert fine.width == cam.width * k
    got, want = _moments(alpha), _moments(ray_cov)
    assert np.abs(got - want).max() < 0.1, (got, want)
    assert _iou(alpha > 0.5, ray_cov > 0.5) >= 0.98


def test_requests_and_sub_pixel_grid_match(can_pair):
    ray, mit = can_pair
    req = {"camera": {"position": [120, 80, 450], "look_at": [0, 5, 0], "width": 64, "height": 48,
                      "fov_deg": 25}, "lights": [{"direction": [0.3, 0.4, 1.0]}]}
    a, b = ray.render_request(req, supersample=4), mit.render_request(req, supersample=4)
    assert b.meta["supersample"] == 4
    assert _iou(a.labels == LABEL_OBJECT, b.labels == LABEL_OBJECT) >= 0.98
    cov_a = _coverage(ray.render_request({**req, "camera": {**req["camera"], "width": 512, "height": 384}},
                                         supersample=1).labels, 8)
    cov_b = _coverage(mit.render_request({**req, "camera": {**req["camera"], "width": 512, "height": 384}},
                                         supersample=1).labels, 8)
    assert np.abs(_moments(cov_a) - _moments(cov_b)).max() < 0.1


def _sheet(falloff: str = "inverse_square") -> Scene:
    white = {"name": "lambert", "albedo": {"source": "constant", "value": [0.6, 0.6, 0.6]},
             "specular": {"strength": 0.0}, "mitsuba": {"type": "diffuse", "params": {"reflectance": 0.6}}}
    return Scene.model_validate({
        "name": "lambert-sheet", "shape": {"kind": "sheet", "width": 120, "height": 100, "segments": 16},
        "materials": [white], "platform": {"enabled": False},
        "camera": {"width": 64, "height": 48, "fov_deg": 20, "read_noise": 0, "shot_noise": 0},
        "lamp": {"falloff": falloff}})


def _as_diffuse_factor(nl, nv):
    """The ray caster's Ashikhmin–Shirley diffuse relative to Lambert (π f_r / ρ)."""
    return 28 / 23 * (1 - (1 - nl / 2) ** 5) * (1 - (1 - nv / 2) ** 5)


@pytest.mark.parametrize("light, falloff", [({"direction": [0.3, -0.2, 1.0], "intensity": 0.8}, "inverse"),
                                            ({"position": [150, 100, 300]}, "inverse_square"),
                                            ({"position": [-100, 50, 250], "intensity": 0.5}, "inverse"),
                                            ({"position": [50, -80, 200]}, "none")])
def test_lambert_patch_same_value_in_both(light, falloff):
    """A Lambert sheet in Mitsuba and the ray caster's Ashikhmin–Shirley diffuse sheet: once the AS
    factor (known per pixel from the geometry) is divided out, the same 8-bit values (the calibration
    I = π·u·D², E = π·u, × 255·gain, and the falloff applied per point)."""
    s = _sheet(falloff)
    ray, mit = TruthRenderer(s), mitsuba_truth.MitsubaRenderer(s)
    req = {"camera": {"position": [0, 0, 280], "width": 64, "height": 48, "fov_deg": 20}, "lights": [light],
           "falloff": falloff}
    a, b = ray.render_request(req, supersample=1), mit.render_request(req, supersample=1)
    cam = PinholeCamera.look_at([0, 0, 280], [0, 0, 0], [0, 1, 0], 64, 48, fov_deg=20)
    o, d = cam.pixel_rays()
    p = o + np.where(np.isfinite(a.depth), a.depth, 0.0)[..., None] * d
    if "position" in light:
        lv = np.asarray(light["position"], float) - p
    else:
        lv = np.broadcast_to(np.asarray(light["direction"], float), p.shape)
    nl = (lv / np.linalg.norm(lv, axis=-1, keepdims=True))[..., 2]
    nv = -d[..., 2]
    obj = (a.labels == LABEL_OBJECT) & (b.labels == LABEL_OBJECT) & np.isfinite(a.depth)
    assert obj.mean() > 0.5
    lambert = a.linear[obj] / _as_diffuse_factor(nl[obj], nv[obj])[:, None]
    assert np.mean(b.linear[obj]) == pytest.approx(np.mean(lambert), rel=1e-3)
    np.testing.assert_allclose(b.linear[obj], lambert, rtol=1e-4, atol=1e-3)
    assert np.mean(b.linear[obj]) > 20  # a real signal, not two black images


def test_lambert_white_patch_head_on_reads_255_gain_u_rho():
    """A white Lambert patch facing the lamp at the dome's lamp distance: 255·gain·u·ρ."""
    s = _sheet()
    mit = mitsuba_truth.MitsubaRenderer(s)
    D = s.lamp.distance_mm
    req = {"camera": {"position": [0, 0, 500], "width": 64, "height": 48, "fov_deg": 20},
           "lights": [{"position": [0, 0, D], "intensity": 0.9}]}
    b = mit.render_request(req, supersample=1)
    assert b.linear[24, 32, 0] == pytest.approx(255 * mit.gain() * 0.9 * 0.6, rel=1e-3)


def test_can_ggx_scene_renders_its_gold_band():
    s = load_scene("can-ggx").with_resolution(64, 64)
    assert s.materials[0].mitsuba.type == "blendbsdf"
    mit, ray = mitsuba_truth.MitsubaRenderer(s), TruthRenderer(s)
    b, a = mit.render_pose(0, 0, 0, 0), ray.render_pose(0, 0, 0, 0)
    assert _iou(a.labels == 1, b.labels == 1) >= 0.98
    cam = ray.camera()
    # the band is at 38–52 % of the height: its row is yellow (R, G ≫ B), the paper above it is not gold
    (u, v_band), _ = cam.project(np.array([0.0, -0.05 * 120, 33.0]))
    (_, v_paper), _ = cam.project(np.array([0.0, 0.3 * 120, 33.0]))
    band = b.linear[int(round(v_band)), int(round(u)) - 3: int(round(u)) + 4].mean(axis=0)
    paper = b.linear[int(round(v_paper)), int(round(u)) - 3: int(round(u)) + 4].mean(axis=0)
    assert band[1] > 1.5 * band[2] and band[1] > 2 * paper[1]


def test_renderer_selection_and_refusals():
    s = load_scene("can").with_resolution(32, 24)
    assert isinstance(renderer_for(s, "mitsuba"), mitsuba_truth.MitsubaRenderer)
    assert renderer_for(s, "mitsuba") is renderer_for(s, "mitsuba")
    assert type(renderer_for(s)) is TruthRenderer
    with pytest.raises(ValueError, match="unknown renderer 'pbrt'"):
        renderer_for(s, "pbrt")
    with pytest.raises(ValueError, match="unknown renderer"):
        new_renderer(s, "pbrt")
    squashed = s.model_copy(update={"camera": s.camera.model_copy(update={"fx": 60.0, "fy": 80.0})})
    with pytest.raises(ValueError, match="square pixels"):
        mitsuba_truth.MitsubaRenderer(squashed).render_pose(0, 0, 0, 0)


def test_dome_world_and_direct_capture_render_with_mitsuba(tmp_path):
    from lightdome.sim.direct_capture import write_capture
    from lightdome.sim.dome import DomeWorld

    world = DomeWorld("can", time_scale=0, width=32, height=24, seed=0, renderer="mitsuba")
    try:
        image, meta = world.capture()
        assert isinstance(world.renderer, mitsuba_truth.MitsubaRenderer) and image.shape == (24, 32, 3)
    finally:
        world.close()
    with pytest.raises(ValueError, match="unknown renderer"):
        DomeWorld("can", renderer="pbrt")
    store = write_capture("can", [[0, 0, 0, 30], [90, 0, 0, 30]], str(tmp_path / "m.zarr"), width=32,
                          height=24, noise=False, include_scan=False, renderer="mitsuba")
    assert store.group.attrs["simulation"]["renderer_kind"] == "mitsuba"
    labels = np.asarray(store.group["truth/labels"])
    ray = TruthRenderer(load_scene("can").with_resolution(32, 24))
    assert _iou(labels[1] == 1, ray.render_pose(90, 0, 0, 30).labels == 1) >= 0.98


def test_truth_command_renderer_option(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "m.png"
    cmd = [sys.executable, "-m", "lightdome", "sim", "truth", "--scene", "can-ggx", "--pose", "30,0,0,30",
           "--width", "48", "--height", "48", "-o", str(out)]
    res = subprocess.run([*cmd, "--renderer", "mitsuba"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and out.exists(), res.stderr
    res = subprocess.run([*cmd, "--renderer", "pbrt"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "unknown renderer 'pbrt'" in res.stderr


# ---- scene files' mitsuba BSDFs ------------------------------------------------------------------------

GOOD = [
    {"type": "diffuse", "params": {"reflectance": [0.2, 0.3, 0.4]}},
    {"type": "roughplastic", "params": {"distribution": "ggx", "alpha": 0.1, "int_ior": 1.49},
     "reflectance": {"source": "skimage:coffee"}},
    {"type": "roughconductor", "params": {"material": "Au", "alpha_u": 0.05, "alpha_v": 0.3}},
    {"type": "conductor", "params": {"eta": [0.2, 0.4, 1.4], "k": [3.9, 2.4, 1.6]}},
    {"type": "blendbsdf", "params": {"weight": 0.3}, "bsdfs": [{"type": "diffuse"}, {"type": "plastic"}]},
    {"type": "principled", "params": {"base_color": [0.8, 0.1, 0.1], "clearcoat": 0.8, "roughness": 0.4}},
]
BAD = [
    ({"type": "glass"}, "Input should be 'diffuse'"),
    ({"type": "diffuse", "params": {"albedo": 0.5}}, "has no parameter 'albedo'"),
    ({"type": "roughplastic", "params": {"alpha": 0.0}}, r"'alpha' must lie in \[0.001, 1.0\]"),
    ({"type": "roughplastic", "params": {"distribution": "phong"}}, "must be one of beckmann, ggx"),
    ({"type": "roughconductor", "params": {"material": "Unobtainium"}}, "must be one of none"),
    ({"type": "roughconductor", "params": {"material": "Au", "eta": 0.2}}, "'material' or 'eta'/'k'"),
    ({"type": "diffuse", "params": {"reflectance": [0.2, 0.3]}}, "RGB list of 3"),
    ({"type": "diffuse", "params": {"reflectance": 1.5}}, r"must lie in \[0.0, 1.0\]"),
    ({"type": "diffuse", "params": {"reflectance": "red"}}, "must be numeric"),
    ({"type": "plastic", "params": {"nonlinear": 1.0}}, "true or false"),
    ({"type": "diffuse", "params": {"reflectance": 0.5}, "reflectance": {"source": "skimage:coffee"}},
     "not both"),
    ({"type": "blendbsdf", "bsdfs": [{"type": "diffuse"}]}, "exactly two 'bsdfs'"),
    ({"type": "diffuse", "bsdfs": [{"type": "diffuse"}, {"type": "diffuse"}]}, "only for mitsuba blendbsdf"),
    ({"type": "diffuse", "weight_map": {"source": "skimage:brick"}}, "only for mitsuba blendbsdf"),
    ({"type": "diffuse", "colour": 1}, "Extra inputs are not permitted"),
    ({"type": "diffuse", "params": {f"p{i}": 0.1 for i in range(20)}}, "at most 12"),
    ({"type": "blendbsdf", "bsdfs": [
        {"type": "blendbsdf", "bsdfs": [
            {"type": "blendbsdf", "bsdfs": [{"type": "diffuse"}, {"type": "diffuse"}]}, {"type": "diffuse"}]},
        {"type": "diffuse"}]}, "nesting is limited to 3 levels"),
]


@pytest.mark.parametrize("spec", GOOD)
def test_good_mitsuba_bsdfs_load_and_build(spec):
    m = MaterialSpec.model_validate({"mitsuba": spec})
    mi, _ = mitsuba_truth._mitsuba()
    mi.load_dict(mitsuba_truth.bsdf_dict(m.mitsuba, None))


@pytest.mark.parametrize("spec, message", BAD)
def test_bad_mitsuba_bsdfs_are_refused_with_a_clear_message(spec, message):
    with pytest.raises(ValidationError, match=message):
        MaterialSpec.model_validate({"mitsuba": spec})


def test_a_scene_with_a_bad_mitsuba_bsdf_is_refused():
    bad = load_scene("can-ggx").model_dump()
    bad["materials"][1]["mitsuba"]["params"]["alpha"] = 3.0
    with pytest.raises(ValidationError, match="materials.1.mitsuba"):
        Scene.model_validate(bad)
