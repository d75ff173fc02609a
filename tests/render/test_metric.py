"""The evaluation's metric on images with a known answer (lightdome.render.evaluate.scores)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lightdome.render.evaluate import error_map, object_box, psnr, scores


def _pair(size=64, box=(slice(20, 40), slice(10, 30)), err=10):
    truth = np.zeros((size, size, 3), np.uint8)
    truth[box] = 120
    render = truth.copy()
    render[box] += np.uint8(err)
    mask = np.zeros((size, size), bool)
    mask[box] = True
    return render, truth, mask


def test_object_psnr_counts_only_object_pixels():
    render, truth, mask = _pair(err=10)
    s = scores(render, truth, mask)
    assert s["psnr_object"] == pytest.approx(20 * math.log10(255 / 10))  # 28.13 dB: every object pixel off by 10
    # the whole frame is 400 of 4,096 pixels object: the background adds 10·log10(4096/400) = 10.1 dB
    assert s["psnr_frame"] == pytest.approx(s["psnr_object"] + 10 * math.log10(4096 / 400))
    assert s["object_pixels"] == 400
    assert s["truth_over_render"] == pytest.approx(120 / 130)
    assert s["ssim_object"] < 1.0


def test_a_black_view_of_the_object_is_not_a_perfect_score():
    """Render and truth both black where the object is: the object figure is PSNR ∞ only if they agree;
    an all-black render of a bright object scores low over the object, whatever the frame says."""
    truth = np.zeros((64, 64, 3), np.uint8)
    truth[30:34, 30:34] = 200  # a small bright object in a black frame
    render = np.zeros_like(truth)
    mask = truth[..., 0] > 0
    s = scores(render, truth, mask)
    assert s["psnr_object"] == pytest.approx(20 * math.log10(255 / 200))  # 2.1 dB
    assert s["psnr_frame"] > 20  # what a whole-frame figure would have said
    assert "psnr_object" not in scores(render, render, np.zeros((64, 64), bool))  # no object: no figure


def test_ssim_box_and_identical_images():
    render, truth, mask = _pair(err=0)
    s = scores(render, truth, mask)
    assert s["psnr_object"] == math.inf and s["ssim_object"] == pytest.approx(1.0)
    ys, xs = object_box(mask, pad=4)
    assert (ys.start, ys.stop, xs.start, xs.stop) == (16, 44, 6, 34)
    tiny = np.zeros((64, 64), bool)
    tiny[0, 63] = True  # one pixel in a corner: the box still has 7×7 pixels, inside the image
    ys, xs = object_box(tiny, pad=0)
    assert (ys.stop - ys.start, xs.stop - xs.start) == (7, 7) and xs.stop == 64 and ys.start == 0


def test_psnr_and_error_map():
    assert psnr(np.full(5, 10, np.uint8), np.full(5, 10, np.uint8)) == math.inf
    assert psnr(np.zeros(4, np.uint8), np.full(4, 255, np.uint8)) == pytest.approx(0.0)
    render, truth, mask = _pair(err=10)
    e = error_map(render, truth, mask, gain=4)
    assert (e[mask] == 40).all() and (e[~mask] == (0, 0, 40)).all()
