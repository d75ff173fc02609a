"""Capture plans: built-ins, validation, travel-minimising order and the duration estimate."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from lightdome.models.plan import (
    BUILTIN_PLANS,
    CapturePlan,
    builtin_plan,
    estimate_plan,
    load_plan,
    move_time,
    order_min_travel,
)
from lightdome.models.rig_config import RigConfig, profile_move_time_s

RIG = RigConfig()


def _path_time(poses, start):
    cur, total = start, 0.0
    for p in poses:
        total += move_time(RIG, cur, p.as_dict())
        cur = p.as_dict()
    return total


@pytest.mark.parametrize("name,frames", [("tiny-8", 8), ("small-24", 24), ("paper-72", 72), ("dense-384", 384),
                                         ("dense-1080", 1080), ("dense-2016", 2016)])
def test_builtins_have_their_frame_counts_and_fit_the_default_rig(name, frames):
    plan = builtin_plan(name)
    plan.check_limits(RIG)
    assert len(plan.listed_poses()) == frames
    assert len({tuple(p.as_list()) for p in plan.listed_poses()}) == frames
    assert plan.background_lambdas() == sorted({p.lambda_ for p in plan.listed_poses()})


def test_min_travel_order_is_a_permutation_and_beats_the_listed_order():
    plan = builtin_plan("paper-72")
    start = dict(RIG.home)
    listed = plan.listed_poses()
    ordered = order_min_travel(listed, RIG, start)
    assert sorted(tuple(p.as_list()) for p in ordered) == sorted(tuple(p.as_list()) for p in listed)
    assert _path_time(ordered, start) < 0.9 * _path_time(listed, start)
    assert ordered == order_min_travel(listed, RIG, start)  # deterministic: a resume needs the same order


@pytest.mark.parametrize("name,minutes,tilts,lamps", [("dense-1080", (4.0, 5.0), 60, 90),
                                                      ("dense-2016", (7.0, 8.0), 75, 90)])
def test_dense_plans_cover_the_hemispheres_and_their_estimates_are_bounded_and_cheap(name, minutes, tilts, lamps,
                                                                                     move_time_calls):
    import lightdome.models.plan as plan_mod

    plan = builtin_plan(name)
    poses = plan.listed_poses()
    assert max(p.beta for p in poses) == tilts and min(p.lambda_ for p in poses) == 15
    assert max(p.lambda_ for p in poses) == lamps
    calls = move_time_calls
    est = estimate_plan(plan, RIG)
    assert len(poses) > plan_mod.GREEDY_MAX and calls[0] <= 2 * len(poses)  # the sweep: linear, no n² search
    assert est.frames == len(poses) and est.backgrounds == len({p.lambda_ for p in poses})
    assert minutes[0] * 60 < est.total_s < minutes[1] * 60
    assert f"about {est.total_s / 60:.1f} min at real-time speed" in plan.description  # the description says so
    # a serpentine: α turns one step at a time, also from one tilt or lamp angle to the next (no 350° fly-back)
    step = plan.grid.alpha.step
    ordered = plan.ordered_poses(RIG)
    assert sorted(tuple(p.as_list()) for p in ordered) == sorted(tuple(p.as_list()) for p in poses)
    assert max(abs(b.alpha - a.alpha) for a, b in zip(ordered[:-1], ordered[1:], strict=True)) <= step + 1e-9


def test_estimate_adds_motion_exposure_and_plates():
    plan = builtin_plan("tiny-8")
    est = estimate_plan(plan, RIG)
    assert est.frames == 8 and est.backgrounds == 2
    assert est.exposure_s == pytest.approx(10 * RIG.camera.exposure_ms / 1000)
    assert est.total_s == pytest.approx(est.motion_s + est.exposure_s + est.settle_s)
    # the motion model: the e-Manual's trapezoid, t = 64·Δ/V + 64·V/A ms
    assert profile_move_time_s(4096, 200, 50) == pytest.approx((64 * 4096 / 200 + 64 * 200 / 50) / 1000, rel=2e-3)
    assert est.motion_s > 0


def test_malformed_plans_are_refused_with_a_reason(tmp_path):
    with pytest.raises(ValidationError, match="exactly one of"):
        CapturePlan.model_validate({"name": "x"})
    with pytest.raises(ValidationError, match="exactly one of"):
        CapturePlan.model_validate({"grid": {"alpha": 0}, "poses": [{"alpha": 0}]})
    with pytest.raises(ValidationError, match="Extra inputs"):
        CapturePlan.model_validate({"poses": [{"alpha": 0, "delta": 3}]})
    with pytest.raises(ValueError, match="alpha=200.0° outside"):
        CapturePlan.model_validate({"poses": [{"alpha": 200}]}).check_limits(RIG)
    with pytest.raises(ValueError, match="neither a built-in plan"):
        load_plan(str(tmp_path / "missing.yaml"))
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"name": "mine", "poses": [{"alpha": 10, "lambda": 40}, {"alpha": 20}],
                             "order": "as-given"}))
    plan = load_plan(str(f))
    assert [p.alpha for p in plan.ordered_poses(RIG)] == [10, 20]
    assert set(BUILTIN_PLANS) >= {"paper-72", "tiny-8", "small-24"}


def test_sample_rig_configs_load_and_keep_home_inside_the_limits():
    from pathlib import Path

    import lightdome.rig

    configs = Path(lightdome.rig.__file__).parent / "configs"
    sim = RigConfig.load(configs / "sim.yaml")
    hw = RigConfig.load(configs / "hardware.yaml")
    assert sim.mode == "sim" and hw.mode == "hardware" and hw.camera.kind == "opencv"
    for plan in BUILTIN_PLANS:
        builtin_plan(plan).check_limits(sim)
    with pytest.raises(ValidationError, match="home beta=100"):
        RigConfig.model_validate({"home": {"alpha": 0, "beta": 100, "gamma": 0, "lambda": 30}})
