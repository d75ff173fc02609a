"""A capture store rendered straight from the truth renderer at exact poses, without servos or HTTP.

For fast pipeline tests: the store has the layout of ``docs/stores.md`` (the same writer as the rig,
:class:`lightdome.stores.capture.CaptureStore`), commanded = measured poses (unless you pass measured
ones), background plates with the object removed at pose (0, 0, 0, λ), the scan PLY in ``scan_ply``,
and in the attributes the scene, the lamp and the camera.
"""

from __future__ import annotations

import time

import numpy as np

from lightdome.models.rig_config import RigConfig
from lightdome.models.scene import Scene
from lightdome.sim.scan import scan_ply
from lightdome.sim.scenes import load_scene
from lightdome.sim.sensor import expose
from lightdome.sim.truth import TruthRenderer, new_renderer
from lightdome.stores.capture import CaptureStore


def capture_attrs(scene: Scene, renderer: TruthRenderer, session: str) -> dict:
    """Attributes a simulated capture store carries (also used by the dome for its camera info)."""
    cam = renderer.camera()
    rig = RigConfig(camera_distance_mm=scene.camera.distance_mm, lamp_distance_mm=scene.lamp.distance_mm)
    return {
        "session": session,
        "camera": cam.to_dict(),
        "lamp": {"distance_mm": scene.lamp.distance_mm, "intensity": scene.lamp.intensity,
                 "falloff": scene.lamp.falloff, "color": list(scene.lamp.color)},
        "rig_config": rig.model_dump(mode="json"),
        "platform": scene.platform.described(),
        "scene": scene.model_dump(mode="json"),
        "scene_name": scene.name,
    }


def write_capture(scene: Scene | str, poses, out_url: str, *, backgrounds_lambda=(0.0,),
                  measured=None, noise: bool = True, seed: int = 0, session: str | None = None,
                  width: int | None = None, height: int | None = None, exposure_ms: float | None = None,
                  include_scan: bool = True, truth_labels: bool = True,
                  renderer: str = "raycast") -> CaptureStore:
    """Render ``poses`` ((N, 4) α, β, γ, λ in degrees) of ``scene`` into a new capture store at ``out_url``.

    ``measured`` (N, 4): poses to render at and record as measured (default: the commanded ``poses``),
    to imitate servo mis-positioning. ``width``/``height`` override the scene camera's resolution.
    ``noise=False`` gives the noise-free truth (rounded and saturated). ``truth_labels`` adds the exact
    label image of every frame as ``truth/labels`` (N, H, W) uint8 (0 backdrop, 1 object, 2 platform), for
    scoring silhouettes only. ``renderer``: ``"raycast"`` (the Open3D ray caster, default) or ``"mitsuba"``
    (:mod:`lightdome.sim.mitsuba_truth`, needs Mitsuba 3). Returns the open store.
    Raises ``zarr``'s error if ``out_url`` already exists (a capture never overwrites).
    """
    scene = load_scene(scene)
    if width is not None or height is not None:
        scene = scene.with_resolution(width or scene.camera.width, height or scene.camera.height)
    poses = np.asarray(poses, dtype=float).reshape(-1, 4)
    measured = poses if measured is None else np.asarray(measured, dtype=float).reshape(-1, 4)
    if measured.shape != poses.shape:
        raise ValueError(f"measured poses {measured.shape} do not match commanded {poses.shape}")
    kind, renderer = renderer, new_renderer(scene, renderer)
    lams = [float(x) for x in backgrounds_lambda]
    attrs = capture_attrs(scene, renderer, session or f"direct-{scene.name}")
    attrs["plan"] = {"kind": "direct", "poses": poses.tolist(), "backgrounds_lambda": lams}
    attrs["simulation"] = {"noise": noise, "seed": seed, "renderer": type(renderer).__module__,
                            "renderer_kind": kind}
    cam = scene.camera
    store = CaptureStore.create(out_url, n_frames=len(poses), height=cam.height, width=cam.width,
                                n_backgrounds=len(lams), attrs=attrs)
    labels = None
    if truth_labels:
        labels = store.group.require_group("truth").create_array(
            "labels", shape=(len(poses), cam.height, cam.width), chunks=(1, cam.height, cam.width),
            dtype="uint8", fill_value=0)
        store.group["truth"].attrs["meaning"] = "exact labels per frame: 0 backdrop, 1 object, 2 platform " \
                                                "(simulation ground truth, for scoring only)"
    rng = np.random.default_rng(seed)
    exp = exposure_ms if exposure_ms is not None else cam.exposure_ms
    for j, lam in enumerate(lams):
        img = renderer.render_pose(0.0, 0.0, 0.0, lam, object_present=False, exposure_ms=exp)
        store.write_background(j, expose(img.linear, cam, rng, noise), lam)
    t0 = time.time()
    for i, (cmd, meas) in enumerate(zip(poses, measured, strict=True)):
        img = renderer.render_pose(*meas, exposure_ms=exp)
        if labels is not None:
            labels[i] = img.labels
        store.write_frame(i, expose(img.linear, cam, rng, noise), cmd, meas, t0 + i * exp / 1000.0, exp)
    if include_scan:
        data, truth = scan_ply(scene)
        store.write_scan(data, truth)  # the truth: attribute scan_truth, for scoring alignment only
    store.set_status("success")
    return store
