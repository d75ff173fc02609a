"""Capture plans: which poses to capture, in which order, with which background plates.

A plan is either an axis grid (the Cartesian product of per-axis values) or an explicit list of poses.
Poses are ordered to minimise travel time (greedy nearest neighbour under the servo profile model, then
2-opt), unless ``order: as-given``. :func:`estimate_plan` predicts frame count and duration before a run.

Built-in plans: ``tiny-8``, ``small-24`` (tests, demos), ``paper-72`` (72 frames like the paper's can),
``dense-384`` (denser views and lamp angles, λ 15–75°), ``dense-1080`` and ``dense-2016`` (tilts to 60° / 75°,
λ 15–90°; about 4.4 and 7.4 minutes at real-time speed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from lightdome.core.conventions import AXES
from lightdome.models.rig_config import RigConfig

MAX_FRAMES = 20_000


class AxisRange(BaseModel):
    """Evenly spaced values from ``start`` to ``stop`` inclusive (when ``stop`` falls on the grid)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    start: float
    stop: float
    step: float = Field(..., gt=0)

    def values(self) -> list[float]:
        if self.stop < self.start:
            raise ValueError(f"range stop {self.stop} is below start {self.start}")
        span = (self.stop - self.start) / self.step  # a tiny step overflows to inf: never int(inf)
        if not math.isfinite(span) or span + 1 > MAX_FRAMES:
            raise ValueError(f"range {self.start}..{self.stop} in steps of {self.step} has more than "
                             f"{MAX_FRAMES} values")
        n = int(math.floor(span + 1e-9)) + 1
        return [round(self.start + k * self.step, 9) for k in range(n)]


AxisValues = list[float] | AxisRange | float


def _axis_values(v: AxisValues) -> list[float]:
    if isinstance(v, AxisRange):
        return v.values()
    if isinstance(v, list):
        return [float(x) for x in v]
    return [float(v)]


class AxisGrid(BaseModel):
    """Every combination of the per-axis values. Each axis: a number, a list, or {start, stop, step}."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    alpha: AxisValues = 0.0
    beta: AxisValues = 0.0
    gamma: AxisValues = 0.0
    lambda_: AxisValues = Field(30.0, alias="lambda")

    @model_validator(mode="after")
    def _non_empty(self):
        for name in AXES:
            vals = _axis_values(getattr(self, "lambda_" if name == "lambda" else name))
            if not vals:
                raise ValueError(f"grid axis {name} has no values")
            if not all(math.isfinite(x) for x in vals):
                raise ValueError(f"grid axis {name} has a value that is not a finite number")
        return self

    def poses(self) -> list[Pose]:
        vals = [_axis_values(getattr(self, "lambda_" if n == "lambda" else n)) for n in AXES]
        total = math.prod(len(v) for v in vals)
        if total > MAX_FRAMES:
            raise ValueError(f"the grid has {total} poses, more than {MAX_FRAMES}")
        out = []
        for lam in vals[3]:
            for b in vals[1]:
                for g in vals[2]:
                    for a in vals[0]:
                        out.append(Pose(alpha=a, beta=b, gamma=g, **{"lambda": lam}))
        return out


class Pose(BaseModel):
    """One rig pose, degrees: platform Euler angles (α, β, γ) and light arm angle λ."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    alpha: float = 0.0
    beta: float = 0.0
    gamma: float = 0.0
    lambda_: float = Field(30.0, alias="lambda")

    @field_validator("alpha", "beta", "gamma", "lambda_")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("angles must be finite numbers")
        return v

    def as_dict(self) -> dict[str, float]:
        return {"alpha": self.alpha, "beta": self.beta, "gamma": self.gamma, "lambda": self.lambda_}

    def as_list(self) -> list[float]:
        return [self.alpha, self.beta, self.gamma, self.lambda_]


class Backgrounds(BaseModel):
    """Background plates (object removed), one per λ. ``auto``: one for every distinct λ of the plan."""

    model_config = ConfigDict(extra="forbid")
    lambdas: Literal["auto"] | list[float] = "auto"
    count_per_lambda: int = Field(1, ge=1, le=16, description="plates per λ (averaged by readers if > 1)")


class CapturePlan(BaseModel):
    """What a capture session does. Exactly one of ``grid`` and ``poses``."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "description": f"What a capture session does. Exactly one of `grid` and `poses`; at most {MAX_FRAMES} "
                       "poses either way (a grid's product of axis values counts)."})
    name: str = Field("custom", max_length=64)
    description: str = Field("", max_length=2000)
    grid: AxisGrid | None = Field(None, description=f"every combination of the axis values, at most {MAX_FRAMES}")
    poses: list[Pose] | None = Field(None, max_length=MAX_FRAMES,
                                     description=f"explicit poses, at most {MAX_FRAMES}")
    backgrounds: Backgrounds | None = Field(default_factory=Backgrounds,
                                            description="null: no background plates")
    order: Literal["min-travel", "as-given"] = "min-travel"
    exposure_ms: float | None = Field(None, gt=0, le=60_000, description="null: the camera's default")
    settle_ms: float = Field(0.0, ge=0, le=10_000, description="wait after each move before the exposure")

    @model_validator(mode="after")
    def _one_source(self):
        if (self.grid is None) == (self.poses is None):
            raise ValueError("a plan needs exactly one of `grid` (axis values) or `poses` (explicit list)")
        if self.poses is not None and not self.poses:
            raise ValueError("`poses` is empty")
        return self

    def listed_poses(self) -> list[Pose]:
        return list(self.poses) if self.poses is not None else self.grid.poses()

    def background_lambdas(self) -> list[float]:
        if self.backgrounds is None:
            return []
        if self.backgrounds.lambdas == "auto":
            lams = sorted({p.lambda_ for p in self.listed_poses()})
        else:
            lams = list(self.backgrounds.lambdas)
        return [lam for lam in lams for _ in range(self.backgrounds.count_per_lambda)]

    # ---- against a rig ---------------------------------------------------------------------------------
    def check_limits(self, rig: RigConfig) -> None:
        """Raise ValueError naming the first poses outside the rig's soft limits."""
        bad = []
        for i, p in enumerate(self.listed_poses()):
            for name, deg in p.as_dict().items():
                if not rig.axes[name].within_limits(deg):
                    ax = rig.axes[name]
                    bad.append(f"pose {i}: {name}={deg}° outside [{ax.min_deg}°, {ax.max_deg}°]")
        for lam in self.background_lambdas():
            if not rig.axes["lambda"].within_limits(lam):
                bad.append(f"background plate at lambda={lam}° is outside the light arm's soft limits")
        if bad:
            more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
            raise ValueError("plan is outside the rig's soft limits: " + "; ".join(bad[:5]) + more)

    def ordered_poses(self, rig: RigConfig, start: dict[str, float] | None = None) -> list[Pose]:
        poses = self.listed_poses()
        if self.order == "as-given" or len(poses) < 3:
            return poses
        return order_min_travel(poses, rig, start or dict(rig.home))


def move_time(rig: RigConfig, a: dict[str, float], b: dict[str, float]) -> float:
    """Modelled real-time duration of a move: the slowest axis (all axes move at once)."""
    return max(rig.axes[n].move_time_s(a[n], b[n]) for n in AXES)


GREEDY_MAX = 400  # up to this many poses: greedy nearest neighbour + 2-opt (bounded cost); above: a sweep
SWEEP_BIN_DEG = 5.0


def _sweep(idx: list[int], pts: list[dict[str, float]], levels: tuple[str, ...], visits: list[int]) -> list[int]:
    """Boustrophedon over ``levels`` (5° bins, outer to inner), the last axis by value; O(n log n).

    Each level reverses its direction on every visit, counted over the whole sweep (``visits[depth]``), so
    every row starts where the one before it ended, also below a level with a single bin (γ = 0 in every
    built-in: a per-parent parity would run every α row the same way and fly back 350° each time)."""
    depth = len(visits) - len(levels)
    reverse = visits[depth] % 2 == 1
    visits[depth] += 1
    name = levels[0]
    if len(levels) == 1:
        return sorted(idx, key=lambda i: (pts[i][name], i), reverse=reverse)
    groups: dict[int, list[int]] = {}
    for i in idx:
        groups.setdefault(math.floor(pts[i][name] / SWEEP_BIN_DEG), []).append(i)
    out: list[int] = []
    for key in sorted(groups, reverse=reverse):
        out += _sweep(groups[key], pts, levels[1:], visits)
    return out


def order_min_travel(poses: list[Pose], rig: RigConfig, start: dict[str, float]) -> list[Pose]:
    """Greedy nearest neighbour from ``start`` under the motion model, improved by 2-opt (deterministic).

    Up to :data:`GREEDY_MAX` poses (every built-in plan); a larger plan is swept instead (λ, β, γ in 5° bins,
    serpentine, α innermost), in O(n log n), so that ordering and estimating a 20,000-pose plan stay cheap.
    """
    pts = [p.as_dict() for p in poses]
    n = len(pts)
    if n > GREEDY_MAX:
        levels = ("lambda", "beta", "gamma", "alpha")
        return [poses[i] for i in _sweep(list(range(n)), pts, levels, [0] * len(levels))]
    remaining = list(range(n))
    tour: list[int] = []
    cur = start
    while remaining:
        j = min(remaining, key=lambda k: (move_time(rig, cur, pts[k]), k))
        tour.append(j)
        remaining.remove(j)
        cur = pts[j]
    if n <= 400:  # 2-opt on an open path starting at `start`; O(n²) per pass
        nodes = [start] + [pts[i] for i in tour]
        idx = [-1] + tour
        cost = {}

        def c(i: int, j: int) -> float:
            key = (idx[i], idx[j])
            if key not in cost:
                cost[key] = move_time(rig, nodes[i], nodes[j])
            return cost[key]

        for _ in range(20):
            improved = False
            for i in range(0, len(nodes) - 2):
                for j in range(i + 2, len(nodes)):
                    # reverse nodes[i+1 .. j]
                    before = c(i, i + 1) + (c(j, j + 1) if j + 1 < len(nodes) else 0.0)
                    after = c(i, j) + (c(i + 1, j + 1) if j + 1 < len(nodes) else 0.0)
                    if after + 1e-9 < before:
                        nodes[i + 1:j + 1] = nodes[i + 1:j + 1][::-1]
                        idx[i + 1:j + 1] = idx[i + 1:j + 1][::-1]
                        improved = True
            if not improved:
                break
        tour = idx[1:]
    return [poses[i] for i in tour]


class PlanEstimate(BaseModel):
    """What a plan will take on a rig, before running it (real time, at time scale 1)."""

    plan: str
    frames: int
    backgrounds: int
    motion_s: float = Field(..., description="modelled servo motion time, all frames and plates")
    exposure_s: float
    settle_s: float
    total_s: float = Field(..., description="motion + exposure + settle")
    travel_deg: dict[str, float] = Field(..., description="total travel per axis")


def estimate_plan(plan: CapturePlan, rig: RigConfig, start: dict[str, float] | None = None,
                  exposure_ms: float | None = None) -> PlanEstimate:
    """Frames and modelled duration: background plates first (λ moves only), then the ordered frames.

    Linear in the pose count beyond :data:`GREEDY_MAX` poses (O(n log n) for the sweep order)."""
    cur = dict(start or rig.home)
    motion = 0.0
    travel = {n: 0.0 for n in AXES}
    lams = plan.background_lambdas()
    for lam in lams:
        nxt = dict(cur, **{"lambda": lam})
        motion += move_time(rig, cur, nxt)
        travel["lambda"] += abs(lam - cur["lambda"])
        cur = nxt
    for p in plan.ordered_poses(rig, cur):
        nxt = p.as_dict()
        motion += move_time(rig, cur, nxt)
        for n in AXES:
            travel[n] += abs(nxt[n] - cur[n])
        cur = nxt
    frames = len(plan.listed_poses())
    exp_ms = plan.exposure_ms or exposure_ms or rig.camera.exposure_ms
    exposure = (frames + len(lams)) * exp_ms / 1000.0
    settle = (frames + len(lams)) * plan.settle_ms / 1000.0
    return PlanEstimate(plan=plan.name, frames=frames, backgrounds=len(lams), motion_s=motion,
                        exposure_s=exposure, settle_s=settle, total_s=motion + exposure + settle,
                        travel_deg=travel)


# ---- built-in plans ----------------------------------------------------------------------------------------
BUILTIN_PLANS: dict[str, dict] = {
    "tiny-8": {
        "name": "tiny-8",
        "description": "8 frames for tests: 4 turns of the platform under 2 lamp angles.",
        "grid": {"alpha": [-135, -45, 45, 135], "beta": 0, "gamma": 0, "lambda": [30, 60]},
    },
    "small-24": {
        "name": "small-24",
        "description": "24 frames for tests and demos: 6 turns x 2 tilts x 2 lamp angles.",
        "grid": {"alpha": {"start": -150, "stop": 150, "step": 60}, "beta": [0, 30], "gamma": 0,
                 "lambda": [30, 75]},
    },
    "paper-72": {
        "name": "paper-72",
        "description": "72 frames like the paper's can capture: 12 turns (30° steps) x 3 tilts x 2 lamp angles.",
        "grid": {"alpha": {"start": -165, "stop": 165, "step": 30}, "beta": [0, 30, 60], "gamma": 0,
                 "lambda": [30, 60]},
    },
    "dense-384": {
        "name": "dense-384",
        "description": "384 frames of denser view and light coverage: 24 turns (15° steps) x 4 tilts "
                       "(0-60°) x 4 lamp angles (15-75°, beyond paper-72's 30-60°).",
        "grid": {"alpha": {"start": -172.5, "stop": 172.5, "step": 15}, "beta": [0, 20, 40, 60], "gamma": 0,
                 "lambda": [15, 35, 55, 75]},
    },
    # The dense plans sample the view hemisphere in rings like a BTF lab's goniometer (tilts in 15° steps, up
    # to 60° / 75°) and light the object from 15° to 90° off the camera; the estimates (default rig, 50 ms
    # exposure, no settle) are what `lightdome plan estimate` prints; tests/rig/test_plans.py keeps them so.
    "dense-1080": {
        "name": "dense-1080",
        "description": "1,080 frames, about 4.4 min at real-time speed: 36 turns (10° steps) x 5 tilts "
                       "(0-60° in 15° steps) x 6 lamp angles (15-90° in 15° steps).",
        "grid": {"alpha": {"start": -175, "stop": 175, "step": 10}, "beta": {"start": 0, "stop": 60, "step": 15},
                 "gamma": 0, "lambda": {"start": 15, "stop": 90, "step": 15}},
    },
    "dense-2016": {
        "name": "dense-2016",
        "description": "2,016 frames, about 7.4 min at real-time speed: 48 turns (7.5° steps) x 6 tilts "
                       "(0-75° in 15° steps) x 7 lamp angles (15-90° in 12.5° steps).",
        "grid": {"alpha": {"start": -176.25, "stop": 176.25, "step": 7.5},
                 "beta": {"start": 0, "stop": 75, "step": 15}, "gamma": 0,
                 "lambda": {"start": 15, "stop": 90, "step": 12.5}},
    },
}


def builtin_plan(name: str) -> CapturePlan:
    if name not in BUILTIN_PLANS:
        raise KeyError(f"unknown built-in plan {name!r} (built-ins: {', '.join(BUILTIN_PLANS)})")
    return CapturePlan.model_validate(BUILTIN_PLANS[name])


def load_plan(ref: str) -> CapturePlan:
    """A built-in plan by name, or a plan file (YAML or JSON)."""
    if ref in BUILTIN_PLANS:
        return builtin_plan(ref)
    path = Path(ref)
    if not path.exists():
        raise ValueError(f"{ref!r} is neither a built-in plan ({', '.join(BUILTIN_PLANS)}) nor a plan file")
    text = path.read_text()
    data = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)
    return CapturePlan.model_validate(data)
