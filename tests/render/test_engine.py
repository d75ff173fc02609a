"""The render engine on a small synthetic store: linearity, invariance (eq. 3), consistency, options."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core.conventions import lamp_position, object_rotation, rot_x, rot_y
from lightdome.models.render_request import RenderRequest
from lightdome.render.engine import RenderInputError, render

from .synth import CAMERA_DISTANCE, LAMP_DISTANCE, capture_poses

SIZE = 96


def _req(**kw) -> RenderRequest:
    body = {"camera": {"position": [60, 80, 380], "fov_deg": 22, "width": SIZE, "height": SIZE},
            "lights": [{"position": [200, 250, 400], "intensity": 1.0}], "falloff": "inverse"}
    body.update(kw)
    return RenderRequest.model_validate(body)


def test_render_shows_the_object_and_respects_the_background(cyl, rasterizer):
    import cv2

    res = render(cyl, _req(background=[0.2, 0.4, 0.6], options={"pixel_filter_px": 0.6}), rasterizer)
    assert res.image.shape == (SIZE, SIZE, 3) and res.image.dtype == np.float32
    assert 0.05 < res.mask.mean() < 0.6
    # the pixel filter (σ = 0.6 px) blends only a few pixels around the silhouette
    near = cv2.dilate(res.mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert np.allclose(res.image[~near], [0.2, 0.4, 0.6])
    assert res.image[res.mask].mean() > 0.05
    # without the filter every pixel off the object is the background exactly
    sharp = render(cyl, _req(background=[0.2, 0.4, 0.6], options={"pixel_filter_px": 0}), rasterizer)
    np.testing.assert_array_equal(sharp.mask, res.mask)
    assert np.allclose(sharp.image[~sharp.mask], [0.2, 0.4, 0.6])


def test_the_pixel_filter_anti_aliases_the_silhouette(cyl, rasterizer):
    # silhouette pixels become a blend of object and background: the filtered image is the sharp one
    # convolved with the Gaussian, so its edge pixels lie strictly between the two
    import cv2

    sharp = render(cyl, _req(background=[1.0, 1.0, 1.0], options={"pixel_filter_px": 0}), rasterizer)
    soft = render(cyl, _req(background=[1.0, 1.0, 1.0], options={"pixel_filter_px": 0.8}), rasterizer)
    np.testing.assert_allclose(soft.image, cv2.GaussianBlur(sharp.image, (0, 0), 0.8,
                                                            borderType=cv2.BORDER_REPLICATE), atol=1e-6)
    ring = (cv2.dilate(sharp.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & ~sharp.mask
    assert ring.any()
    assert np.all(soft.image[ring].mean(axis=1) < 0.999)  # background pixels next to the object darken


def test_lamps_add_linearly(cyl, rasterizer):
    a = {"position": [200, 250, 400], "intensity": 1.0}
    b = {"direction": [-0.5, 0.2, 1.0], "intensity": 0.7, "color": [1.0, 0.6, 0.3]}
    deformation = [{"op": "bend", "angle_deg": 40, "axis": [1, 0, 0]}]
    ra = render(cyl, _req(lights=[a], deformation=deformation), rasterizer).image
    rb = render(cyl, _req(lights=[b], deformation=deformation), rasterizer).image
    rab = render(cyl, _req(lights=[a, b], deformation=deformation), rasterizer).image
    assert np.abs(ra - rb).max() > 0.05  # the two lamps light the object differently
    assert np.allclose(rab, ra + rb, atol=1e-5)


@pytest.mark.parametrize("store", ["cyl", "cyl_texel"])
def test_turning_object_camera_and_lamp_together_changes_nothing(store, request, rasterizer):
    """The paper's equation 3: appearance depends on the relative pose only (patch and texel Phong)."""
    cyl = request.getfixturevalue(store)
    R = rot_y(np.deg2rad(35)) @ rot_x(np.deg2rad(-20))
    cam, up, lamp = np.array([60.0, 80, 380]), np.array([0.0, 1, 0]), np.array([200.0, 250, 400])
    base = render(cyl, _req(), rasterizer)
    turned = _req(camera={"position": (R @ cam).tolist(), "up": (R @ up).tolist(), "fov_deg": 22,
                          "width": SIZE, "height": SIZE},
                  lights=[{"position": (R @ lamp).tolist(), "intensity": 1.0}],
                  deformation=[{"op": "vertices", "positions": (cyl.vertices @ R.T).tolist()}])
    res = render(cyl, turned, rasterizer)
    both = base.mask & res.mask
    assert (base.mask != res.mask).mean() < 0.003  # a few silhouette pixels may round differently
    diff = np.abs(base.image - res.image)[both]
    assert np.percentile(diff, 99) < 2e-3
    assert base.image[both].mean() > 0.05


@pytest.mark.parametrize("m", [0, 7, 16])
def test_a_captured_configuration_is_reproduced_by_every_scheme(cyl, rasterizer, m):
    """At a captured pose, Shepard and barycentric weights put everything on that sample, like nearest."""
    a, b, g, lam = capture_poses()[m]
    R = object_rotation(a, b, g)
    cam = R.T @ np.array([0, 0, CAMERA_DISTANCE])
    req = dict(camera={"position": cam.tolist(), "up": (R.T @ [0, 1, 0]).tolist(), "fov_deg": 22,
                       "width": SIZE, "height": SIZE},
               lights=[{"position": (R.T @ lamp_position(lam, LAMP_DISTANCE)).tolist()}], falloff="none")
    near = render(cyl, _req(**req, options={"interpolation": "nearest"}), rasterizer).image
    shep = render(cyl, _req(**req), rasterizer).image
    bary = render(cyl, _req(**req, options={"interpolation": "barycentric"}), rasterizer).image
    phong = render(cyl, _req(**req, options={"model_only": True}), rasterizer).image
    assert np.abs(phong - near).max() > 0.01  # the residual matters
    assert np.allclose(shep, near, atol=1e-4)
    assert np.allclose(bary, near, atol=1e-4)


def test_interpolation_is_smooth_between_captured_directions(cyl, rasterizer):
    """A small turn of the lamp changes a Shepard render a little; nearest may jump."""
    def at(angle):
        L = rot_y(np.deg2rad(angle)) @ np.array([0.0, 100, 480])
        return _req(lights=[{"position": L.tolist()}], options={"shadows": False})
    imgs = [render(cyl, at(x), rasterizer).image for x in np.linspace(-20, 20, 9)]
    steps = [np.abs(b - a).max() for a, b in zip(imgs, imgs[1:], strict=False)]
    assert max(steps) < 0.12


def test_falloff_scales_point_lamps(cyl, rasterizer):
    lamp = (np.array([0.0, 0, 1]) * 2 * LAMP_DISTANCE).tolist()
    kw = dict(lights=[{"position": lamp}], options={"shadows": False})
    none = render(cyl, _req(falloff="none", **kw), rasterizer)
    inv = render(cyl, _req(falloff="inverse", **kw), rasterizer)
    inv2 = render(cyl, _req(falloff="inverse_square", **kw), rasterizer)
    lit = none.mask & (none.image.sum(-1) > 0.1)
    ratio = inv.image[lit].sum() / none.image[lit].sum()
    ratio2 = inv2.image[lit].sum() / none.image[lit].sum()
    assert ratio == pytest.approx(0.5, rel=0.05)
    assert ratio2 == pytest.approx(0.25, rel=0.08)


def test_cast_shadows_follow_the_deformed_shape(cyl, rasterizer):
    """Lamp above a cylinder bent by 90°: the overhanging half shadows the rest, only with shadows on."""
    def shadowed_fraction(deformation):
        kw = dict(camera={"position": [400, 0, 0], "fov_deg": 40, "width": SIZE, "height": SIZE},
                  lights=[{"direction": [0, 1, 0]}], deformation=deformation)
        lit = render(cyl, _req(**kw, options={"shadows": False}), rasterizer)
        shadowed = render(cyl, _req(**kw), rasterizer).image
        assert (shadowed <= lit.image + 1e-6).all()
        return ((lit.image.sum(-1) - shadowed.sum(-1)) > 0.05)[lit.mask].mean()

    bent = shadowed_fraction([{"op": "bend", "angle_deg": 90, "axis": [1, 0, 0]}])
    straight = shadowed_fraction([])
    assert bent > straight + 0.05


def test_patch_borders_debug_view(cyl, rasterizer):
    res = render(cyl, _req(options={"patch_borders": True}), rasterizer)
    red = np.all(res.image == np.array([1.0, 0.0, 0.0], np.float32), axis=-1)
    assert 0.05 < red[res.mask].mean() < 0.9


def test_wrong_vertex_count_is_an_input_error(cyl, rasterizer):
    with pytest.raises(RenderInputError, match="positions"):
        render(cyl, _req(deformation=[{"op": "vertices", "positions": [[0, 0, 0]] * 5}]), rasterizer)


def test_object_behind_the_camera_renders_background(cyl, rasterizer):
    res = render(cyl, _req(camera={"position": [0, 0, 400], "look_at": [0, 0, 900], "width": 32,
                                   "height": 32}), rasterizer)
    assert not res.mask.any() and np.all(res.image == 0)


def test_back_side_shows_the_front_in_the_mirrored_frame(cyl, rasterizer):
    """Seen from inside the cylinder the wall is a back face: two-sided, lit by a lamp inside."""
    inside = _req(camera={"position": [0, 0, 0], "look_at": [0, 0, 30], "fov_deg": 60, "width": 48,
                          "height": 48},
                  lights=[{"position": [0, 0, 5], "intensity": 1.0}], falloff="none")
    res = render(cyl, inside, rasterizer)
    assert res.mask.mean() > 0.9  # the wall fills the view
    assert np.median(res.image[res.mask].sum(-1)) > 0.1  # and it is lit (a one-sided model is black)


def test_texel_phong_stores_shade_each_texel_with_its_own_normal(cyl, cyl_texel, rasterizer):
    """phong_normals = "texel": shading follows the texel normals, so it changes inside a patch where
    the patch-level model is flat; both agree on average."""
    kw = dict(lights=[{"direction": [1.0, 0.0, 0.3]}], options={"model_only": True, "shadows": False})
    flat = render(cyl, _req(**kw), rasterizer)
    smooth = render(cyl_texel, _req(**kw), rasterizer)
    both = flat.mask & smooth.mask
    assert np.abs(flat.image - smooth.image)[both].max() > 0.02
    assert abs(flat.image[both].mean() - smooth.image[both].mean()) < 0.1 * flat.image[both].mean()


def test_the_default_pixel_filter_grows_to_two_texels_in_close_ups(cyl, rasterizer):
    from lightdome.core.camera import PinholeCamera
    from lightdome.render.engine import (
        PIXEL_FILTER_MAX_PX,
        PIXEL_FILTER_MIN_PX,
        _deformed_geometry,
        auto_pixel_filter,
    )

    geo = _deformed_geometry(cyl, [])

    def sigma(distance, size):
        cam = PinholeCamera.look_at([0, 0, distance], [0, 0, 0], [0, 1, 0], size, size, fov_deg=22)
        return auto_pixel_filter(cyl, geo, cam), cam

    far, _ = sigma(3000, 32)
    mid, cam = sigma(900, 96)
    near, _ = sigma(150, 1024)
    assert far == PIXEL_FILTER_MIN_PX  # texels smaller than pixels
    mm_per_px = np.linalg.norm(geo.centres.mean(0) - cam.position) / cam.fy
    assert mid == pytest.approx(2 * cyl.texel_pitch_mm / mm_per_px) and PIXEL_FILTER_MIN_PX < mid < PIXEL_FILTER_MAX_PX
    assert near == PIXEL_FILTER_MAX_PX  # the silhouette stays sharp
    # the default render is the explicit one with that σ
    body = dict(camera={"position": [0, 0, 150], "fov_deg": 22, "width": 256, "height": 256})
    auto = render(cyl, _req(**body), rasterizer).image
    s, _ = sigma(150, 256)
    explicit = render(cyl, _req(**body, options={"pixel_filter_px": s}), rasterizer).image
    np.testing.assert_array_equal(auto, explicit)


def test_coupled_diffuse_patches_darken_towards_grazing_and_lambert_ones_do_not_change(cyl, cyl_coupled,
                                                                                      rasterizer):
    """phong/diffuse = 1 (coupled): the same kd renders darker, the more so the more grazing the view (the
    cylinder's flanks); Lambert patches of the same store render exactly as before."""
    kw = dict(camera={"position": [0, 0, 400], "fov_deg": 22, "width": SIZE, "height": SIZE},
              lights=[{"position": [0, 0, 400], "intensity": 1.0}], falloff="none",
              options={"model_only": True, "shadows": False, "pixel_filter_px": 0})
    lam = render(cyl, _req(**kw), rasterizer)
    cpl = render(cyl_coupled, _req(**kw), rasterizer)
    assert np.array_equal(lam.mask, cpl.mask)
    diff = lam.image.sum(-1) - cpl.image.sum(-1)  # > 0 exactly on the coupled patches
    obj = lam.mask & (lam.image.sum(-1) > 0.02)
    assert np.all(diff[obj] > -1e-6)  # never brighter
    darker = obj & (diff > 1e-4)
    assert 0.3 < darker.sum() / obj.sum() < 0.7  # about every other patch
    same = obj & ~darker
    np.testing.assert_allclose(lam.image[same], cpl.image[same], atol=1e-6)
    # the ratio falls off towards the silhouette (grazing view and light): the cylinder's axis is y
    cols = np.nonzero(darker.any(0))[0]
    centre, edge = cols.mean(), np.abs(cols - cols.mean()).max()
    ratio = cpl.image.sum(-1) / np.maximum(lam.image.sum(-1), 1e-9)
    colpos = np.abs(np.arange(lam.mask.shape[1]) - centre)[None, :].repeat(lam.mask.shape[0], 0)
    inner = darker & (colpos < 0.3 * edge)
    outer = darker & (colpos > 0.8 * edge)
    assert inner.any() and outer.any()
    assert ratio[outer].mean() < ratio[inner].mean() - 0.1
