"""The simulated range scanner: noise and misalignment statistics, PLY output and the truth file."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest

from lightdome.sim.scan import misalignment, simulate_scan
from lightdome.sim.scenes import load_scene
from lightdome.sim.shapes import build_object_mesh


def _distance_to_truth(scene, points):
    mesh = build_object_mesh(scene)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                     o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return rs.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize("name", ["can", "dog"])
def test_noise_and_misalignment_statistics(name):
    scene = load_scene(name)
    scan = simulate_scan(scene)
    T = np.asarray(scan.truth()["object_from_scan"])
    back = scan.vertices @ T[:3, :3].T + T[:3, 3]
    d = _distance_to_truth(scene, back)
    sigma = scene.scanner.noise_mm
    assert abs(np.mean(d)) < 0.1 * sigma
    assert np.std(d) == pytest.approx(sigma, rel=0.15)
    # in its own frame the scan is visibly misaligned
    raw = np.abs(_distance_to_truth(scene, scan.vertices))
    assert np.median(raw) > 5 * sigma
    R = misalignment(scene)[:3, :3]
    angle = np.degrees(np.arccos((np.trace(R) - 1) / 2))
    assert angle > 2.0


def test_zero_noise_scan_is_exactly_the_moved_shape():
    scene = load_scene("can")
    scene = scene.model_copy(update={"scanner": scene.scanner.model_copy(update={"noise_mm": 0.0})})
    scan = simulate_scan(scene)
    T = np.asarray(scan.truth()["object_from_scan"])
    back = scan.vertices @ T[:3, :3].T + T[:3, 3]
    assert np.max(np.abs(_distance_to_truth(scene, back))) < 1e-3


def test_scan_command_writes_ply_and_truth(tmp_path):
    out = tmp_path / "can_scan.ply"
    res = subprocess.run([sys.executable, "-m", "lightdome", "sim", "scan", "--scene", "can", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    mesh = o3d.io.read_triangle_mesh(str(out))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_normals()
    truth = json.loads((tmp_path / "can_scan.truth.json").read_text())
    T = np.asarray(truth["scan_from_object"])
    np.testing.assert_allclose(T @ np.asarray(truth["object_from_scan"]), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(T, misalignment(load_scene("can")))
    # the one documented sidecar that scoring reads (lightdome.models.truth)
    from lightdome.models.truth import read_scan_truth

    st = read_scan_truth(out)
    np.testing.assert_allclose(st.T, np.asarray(truth["object_from_scan"]))
    assert st.scene_name == "can"
