"""Small stand-in backends for the gateway and dashboard tests (rig, job API, render service, dome).

They follow the documented APIs of the real services (``lightdome.models.session``, ``.jobs``,
``.render_request``) with the same request models, so validation errors look the same, but they do no
hardware, no processing and no rendering: a session adds a small synthetic frame every
``--frame-interval`` seconds, a job walks through the pipeline's stages and then "publishes" an object,
a render is a PNG whose pixels follow the request (so moving a slider changes the image); with
``?alpha=true`` RGBA, alpha 255 on the object's disc, and the ``X-Lightdome-Coverage`` header of the real
service (``lightdome.render.btfdata.coverage``) against the directions of a paper-72 capture.

One process serves them under /rig, /jobs, /render and /dome, sharing state, so a finished job's object
shows up in the render service. Run: ``python tests/web/standins.py --port P --token T``.
The dome's ``POST /v1/truth`` stands in for the simulator's ground truth (the same picture as the render
with noise on the object and a disc a little larger, so PSNR is finite and the object mask is the union of
two; ``?alpha=true``: RGBA as the real one).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import zarr
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse, Response
from PIL import Image
from pydantic import BaseModel, ConfigDict
from sse_starlette.sse import EventSourceResponse

from lightdome.common.security import token_dependency
from lightdome.models.jobs import STAGES, JobRequest
from lightdome.models.render_request import RenderRequest
from lightdome.models.session import JogRequest, RebootRequest, StartSession
from lightdome.render.objects import RenameRequest
from lightdome.sim.dome_truth import TruthRequest
from lightdome.stores.capture import CaptureStore

AXES = {"alpha": (1, -180, 180), "beta": (2, -90, 90), "gamma": (3, -180, 180), "lambda": (4, -5, 175)}
PLANS = {"tiny-6": 6, "small-12": 12, "paper-72": 72, "dense-250": 250}


def png(arr: np.ndarray, alpha: np.ndarray | None = None) -> bytes:
    """8-bit PNG of ``arr`` (H, W, 3); with ``alpha`` ((H, W) bool) RGBA, A = 255 where True, else 0."""
    buf = io.BytesIO()
    arr = arr.astype(np.uint8)
    if alpha is not None:
        arr = np.dstack([arr, np.where(alpha, 255, 0).astype(np.uint8)])
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def paper72_directions() -> tuple[np.ndarray, np.ndarray]:
    """Unit view and lamp directions in the object frame of a paper-72 capture (α = −165 + 30k, β 0/30/60,
    λ 30/60), what a real store's samples/camera_position and samples/lamp_position give."""
    from lightdome.core.conventions import lamp_direction, normalize, object_rotation

    views, lamps = [], []
    for a in range(-165, 180, 30):
        for b in (0.0, 30.0, 60.0):
            for lam in (30.0, 60.0):
                R = object_rotation(a, b, 0.0)
                views.append(R.T @ [0.0, 0.0, 1.0])
                lamps.append(R.T @ lamp_direction(lam))
    return normalize(np.array(views)), normalize(np.array(lamps))


CAPTURED = paper72_directions()
COVERAGE_THRESHOLD_DEG = 25.0  # the real service's default (RenderSettings.coverage_threshold_deg)


def picture(req: RenderRequest, jitter: int = 0, grow: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic image of a request: a disc lit from the lamp direction, warped by bend/twist; and
    its object mask. ``jitter``: noise of ±jitter on the object's pixels; ``grow``: a larger disc."""
    w, h = req.camera.width, req.camera.height
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    bend = sum(op.angle_deg for op in req.deformation if op.op == "bend")
    twist = sum(op.angle_deg for op in req.deformation if op.op == "twist")
    u = u + 0.004 * bend * v * v
    ang = np.deg2rad(twist) * v * 0.5
    u, v = u * np.cos(ang) - v * np.sin(ang) * 0.2, v
    r2 = 0.6 + grow
    inside = u * u + v * v < r2
    light = np.asarray(req.lights[0].direction or req.lights[0].position, dtype=np.float32)
    light /= np.linalg.norm(light) + 1e-9
    cam = np.asarray(req.camera.position, dtype=np.float32)
    z = np.sqrt(np.clip(r2 - u * u - v * v, 0, None))
    shade = np.clip(u * light[0] - v * light[1] + z * light[2], 0, 1)
    stripes = 0.5 + 0.5 * np.sin(8 * u + cam[0] / 60.0)
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = 220 * shade * stripes
    img[..., 1] = 180 * shade
    img[..., 2] = 120 * shade * (1 - stripes) + 40 * shade
    img[~inside] = 0
    if jitter:
        img[inside] += np.random.default_rng(0).integers(-jitter, jitter + 1, img.shape)[inside]
    return np.clip(img, 0, 255), inside


def write_capture(url: str, n: int) -> None:
    """A real (tiny) capture store with a range scan inside, as the rig service leaves one."""
    st = CaptureStore.create(url, n_frames=n, height=4, width=4, n_backgrounds=1,
                             attrs={"session": url.rsplit("/", 1)[-1].removesuffix(".zarr")})
    st.write_scan(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    st.set_status("success")


def write_btf(url: str, P: int = 16, M: int = 6) -> None:
    """The per-patch arrays of a BTF store that the quality pictures read (docs/stores.md)."""
    rng = np.random.default_rng(1)
    g = zarr.open_group(url, mode="w", zarr_format=3)
    g.attrs.update({"lightdome_btf_version": 1, "status": "success"})
    ang = np.linspace(0, 2 * np.pi, P, endpoint=False)
    arrays = {"pca/rank": rng.integers(0, 8, P).astype("int16"),
              "quality/rms_error": np.abs(rng.normal(3, 1.5, P)).astype("float32"),
              "quality/n_valid_samples": np.full(P, M, "int32"),
              "patches/centre": np.stack([40 * np.sin(ang), np.repeat([-30.0, 30.0], P // 2), 40 * np.cos(ang)],
                                         1).astype("float32"),
              "samples/dirs": np.concatenate([rng.uniform(0, 80, (P, M, 1)), rng.uniform(-180, 180, (P, M, 1)),
                                              rng.uniform(0, 80, (P, M, 1)), rng.uniform(-180, 180, (P, M, 1))],
                                             2).astype("float32"),
              "samples/valid": np.ones((P, M), bool)}
    for name, a in arrays.items():
        g.create_array(name, data=a)


class Estimate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    plan: str | dict


class World:
    """Shared state of the three stand-ins."""

    def __init__(self, frame_interval: float, job_step: float, data_dir: str):
        self.data_dir = data_dir
        self.frame_interval = frame_interval
        self.job_step = job_step
        self.lock = threading.Lock()
        self.pose = {"alpha": 0.0, "beta": 0.0, "gamma": 0.0, "lambda": 30.0}
        self.torque = True
        self.sessions: dict[str, dict] = {}
        self.jobs: dict[str, dict] = {}
        self.objects: dict[str, dict] = {}
        self.stores: dict[str, str] = {}  # object id -> the BTF store its job wrote (the quality pictures)
        self.token = 0
        self.events: list[tuple[int, str, dict]] = []

    def emit(self, kind: str, data: dict) -> None:
        with self.lock:
            self.token += 1
            self.events.append((self.token, kind, data))
            del self.events[:-500]


def rig_router(world: World, auth) -> APIRouter:
    r = APIRouter()

    @r.get("/healthz")
    def healthz():
        return {"ok": True, "service": "rig", "estop": not world.torque, "fault": None}

    @r.get("/v1/servos")
    def servos():
        return [{"axis": a, "id": i, "present_position_deg": world.pose[a], "goal_position_deg": world.pose[a],
                 "moving": False, "torque_enabled": world.torque, "present_velocity_dps": 0.0,
                 "present_current_ma": 12.0, "temperature_c": 31.0, "voltage_v": 12.1, "hardware_error": 0,
                 "hardware_error_names": [], "min_deg": lo, "max_deg": hi} for a, (i, lo, hi) in AXES.items()]

    @r.post("/v1/jog", dependencies=[Depends(auth)])
    def jog(req: JogRequest):
        new = dict(world.pose)
        for axis, deg in req.pose.items():
            new[axis] = (world.pose[axis] + deg) if req.relative else deg
            _, lo, hi = AXES[axis]
            if not lo <= new[axis] <= hi:
                raise HTTPException(422, f"{axis}={new[axis]:g}° is outside its soft limits [{lo}°, {hi}°]")
        world.pose = new
        world.torque = True
        world.emit("servos", {})
        return {"measured": world.pose}

    @r.post("/v1/home", dependencies=[Depends(auth)])
    def home():
        world.pose = {"alpha": 0.0, "beta": 0.0, "gamma": 0.0, "lambda": 30.0}
        return {"measured": world.pose}

    @r.post("/v1/estop", dependencies=[Depends(auth)])
    def estop():
        world.torque = False
        world.emit("estop", {})
        return {"estop": True}

    @r.post("/v1/reboot", dependencies=[Depends(auth)])
    def reboot(req: RebootRequest | None = None):
        return {"rebooted": (req.axes if req else None) or list(AXES)}

    @r.get("/v1/plans")
    def plans():
        return {n: f"{f} frames" for n, f in PLANS.items()}

    def frames_of(plan) -> int:
        if isinstance(plan, str):
            if plan not in PLANS:
                raise HTTPException(422, f"unknown plan {plan!r}; built-ins: {', '.join(PLANS)}")
            return PLANS[plan]
        poses = plan.get("poses")
        if not isinstance(poses, list) or not poses:
            raise HTTPException(422, "plan: an inline plan needs a non-empty 'poses' list")
        return len(poses)

    @r.get("/v1/plans/{name}/estimate")
    def builtin_estimate(name: str):
        if name not in PLANS:
            raise HTTPException(404, f"unknown plan {name!r}; built-ins: {', '.join(PLANS)}")
        return estimate(Estimate(plan=name))

    @r.post("/v1/plans/estimate", dependencies=[Depends(auth)])
    def estimate(req: Estimate):
        n = frames_of(req.plan)
        return {"plan": req.plan if isinstance(req.plan, str) else "custom", "frames": n, "backgrounds": 1,
                "motion_s": n * world.frame_interval, "exposure_s": 0.0, "settle_s": 0.0,
                "total_s": n * world.frame_interval, "travel_deg": {}}

    def info(s: dict) -> dict:
        return {k: v for k, v in s.items() if not k.startswith("_")}

    def run_session(name: str) -> None:
        s = world.sessions[name]
        while True:
            time.sleep(world.frame_interval)
            with world.lock:
                if s["state"] == "aborting":
                    s.update(state="finished", exit_status="abort", reason="aborted by the user")
                    break
                if s["state"] == "pausing":
                    s["state"] = "paused"
                if s["state"] == "paused":
                    continue
                p = s["progress"]
                if s["_fail_at"] is not None and p["frame"] == s["_fail_at"]:
                    s["_fail_at"] = None
                    s.update(state="finished", exit_status="fail",
                             reason="servo 2 (beta): overload error (hardware error bit 5); reboot and resume")
                    break
                p["frame"] += 1
                p["latest_frame"] = p["frame"] - 1
                p["eta_s"] = (p["total"] - p["frame"]) * world.frame_interval
                if p["frame"] >= p["total"]:
                    write_capture(s["store"], p["total"])
                    s.update(state="finished", exit_status="success", finished_at=time.time())
                    break
            world.emit("progress", {"session": name, **p})
        world.emit("state", {"session": name, "state": s["state"]})

    @r.post("/v1/sessions", dependencies=[Depends(auth)])
    def start(req: StartSession):
        with world.lock:
            if any(s["state"] != "finished" for s in world.sessions.values()):
                raise HTTPException(409, "a session is already running on this rig")
            if req.name in world.sessions:
                raise HTTPException(409, f"session {req.name!r} exists; resume it or choose another name")
        plan = req.plan if isinstance(req.plan, str) else req.plan.model_dump(mode="json", by_alias=True)
        n = frames_of(plan)
        s = {"name": req.name, "state": "running", "exit_status": None, "reason": None,
             "plan": plan if isinstance(plan, str) else "custom", "store": f"{world.data_dir}/{req.name}.zarr",
             "progress": {"frame": 0, "total": n, "eta_s": n * world.frame_interval, "elapsed_s": 0.0,
                          "backgrounds_done": 1, "backgrounds_total": 1, "latest_frame": None, "pose": None},
             "started_at": time.time(), "finished_at": None,
             "_fail_at": n // 2 if req.name.startswith("fail") else None}
        world.sessions[req.name] = s
        threading.Thread(target=run_session, args=(req.name,), daemon=True).start()
        world.emit("state", {"session": req.name, "state": "running"})
        return info(s)

    @r.get("/v1/sessions")
    def sessions():
        return [info(s) for s in world.sessions.values()]

    def get(name: str) -> dict:
        if name not in world.sessions:
            raise HTTPException(404, f"unknown session {name!r}")
        return world.sessions[name]

    @r.get("/v1/sessions/{name}")
    def session(name: str):
        return info(get(name))

    def act(name: str, action: str):
        s = get(name)
        with world.lock:
            if action == "pause" and s["state"] == "running":
                s["state"] = "pausing"
            elif action == "abort" and s["state"] in ("running", "pausing", "paused"):
                s["state"] = "aborting"
            elif action == "resume" and (s["state"] == "paused" or s["exit_status"] in ("fail", "abort")):
                restart = s["state"] == "finished"
                s.update(state="running", exit_status=None, reason=None)
                if restart:
                    threading.Thread(target=run_session, args=(name,), daemon=True).start()
            else:
                raise HTTPException(409, f"cannot {action} a session that is {s['state']}")
        world.emit("state", {"session": name, "state": s["state"]})
        return info(s)

    @r.post("/v1/sessions/{name}/pause", dependencies=[Depends(auth)])
    def pause(name: str):
        return act(name, "pause")

    @r.post("/v1/sessions/{name}/resume", dependencies=[Depends(auth)])
    def resume(name: str):
        return act(name, "resume")

    @r.post("/v1/sessions/{name}/abort", dependencies=[Depends(auth)])
    def abort(name: str):
        return act(name, "abort")

    def frame(name: str, index: int, kind: str):
        s = get(name)
        if not 0 <= index < s["progress"]["frame"]:
            raise HTTPException(404, f"frame {index} of {name!r} is not written yet")
        w, h = (32, 24) if kind == "thumbnail" else (64, 48)
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = (index * 37) % 255
        img[h // 4: 3 * h // 4, w // 4: 3 * w // 4, 1] = 200
        return Response(png(img), media_type="image/png")

    @r.get("/v1/sessions/{name}/frames/{index}/image")
    def frame_image(name: str, index: int):
        return frame(name, index, "image")

    @r.get("/v1/sessions/{name}/frames/{index}/thumbnail")
    def frame_thumbnail(name: str, index: int):
        return frame(name, index, "thumbnail")

    @r.get("/v1/events")
    async def events(request: Request):
        async def gen():
            seen = world.token
            while not await request.is_disconnected():
                for tok, kind, data in list(world.events):
                    if tok > seen:
                        seen = tok
                        yield {"event": kind, "id": str(tok), "data": json.dumps({"type": kind, "token": tok,
                                                                                  "data": data})}
                await asyncio.sleep(0.05)
        return EventSourceResponse(gen(), ping=5)

    return r


def jobs_router(world: World, auth) -> APIRouter:
    r = APIRouter()

    @r.get("/healthz")
    def healthz():
        return {"ok": True, "queue": "lightdome"}

    def run_job(jid: str) -> None:
        j = world.jobs[jid]
        j.update(state="running", started=time.time())
        for i, stage in enumerate(STAGES):
            if j["state"] == "cancelled":
                return
            j.update(stage=stage, percent=100.0 * i / len(STAGES), eta_s=(len(STAGES) - i) * world.job_step)
            if stage == "blocks":
                j["n_blocks"] = 4
                for b in range(4):
                    j["blocks_done"] = b + 1
                    time.sleep(world.job_step / 4)
            else:
                time.sleep(world.job_step)
            j["_events"].append({"kind": "stage", "stage": stage, "percent": j["percent"]})
            if j["request"]["capture"].endswith("broken.zarr") and stage == "align":
                j.update(state="failed", error="align: reprojection IoU 0.21 is below min_alignment_iou 0.6")
                j["_events"].append({"kind": "error"})
                return
        obj = j["request"]["out"].rstrip("/").split("/")[-1].removesuffix(".zarr")
        write_btf(j["request"]["out"])
        world.stores[obj] = j["request"]["out"]
        j.update(state="succeeded", percent=100.0, eta_s=0.0, finished=time.time())
        world.objects[obj] = {"id": obj, "n_patches": 16, "patch_size": 4, "n_samples": 6, "max_rank": 8,
                              "status": "complete", "scene_name": "can", "quality": report(),
                              "attrs": {"provenance": {"capture_session": j["request"]["capture"], "job": jid,
                                                       "versions": {"lightdome": "0.1.0"}}}}
        j["_events"].append({"kind": "state"})

    def report() -> dict:
        return {"images_per_patch": {"fit": 2, "pca": 4.1, "total": 6.1, "no_clamp": 7.9, "pca_only": 6.4},
                "compression_ratio": 11.3, "silhouette_iou": 0.97, "hull_iou": 0.91,
                "alignment": {"rotation_error_deg": 0.12, "translation_error_mm": 0.18},
                # the pipeline's fit PSNR over observed object texels (quality_report's fit_psnr_object_db)
                "fit_psnr_object_db": 31.42,
                "timings_s": {s: 0.1 for s in STAGES}}

    def status(j: dict) -> dict:
        return {k: v for k, v in j.items() if not k.startswith("_")}

    @r.post("/v1/jobs", status_code=202, dependencies=[Depends(auth)])
    def submit(req: JobRequest):
        # the real job API's refusals (lightdome.pipeline.api): a capture without a scan where the job
        # names none, an existing store without replace, a second job writing one store
        if req.scan is None and not CaptureStore.open(req.capture, mode="r").has_scan():
            raise HTTPException(400, f"capture {req.capture!r} holds no range scan (its session took none) "
                                     "and the job names no scan file")
        out = Path(req.out)
        if (out / "zarr.json").is_file() and not req.replace:
            raise HTTPException(409, f"out {req.out!r} already holds a store; submit with \"replace\": true "
                                     "to replace it")
        for other in world.jobs.values():
            if other["state"] not in ("succeeded", "failed", "cancelled") and other["request"]["out"] == req.out:
                raise HTTPException(409, f"job {other['id']} ({other['state']}) writes {req.out!r}; wait for "
                                         "it or cancel it first")
        jid = uuid.uuid4().hex[:8]
        world.jobs[jid] = {"id": jid, "state": "queued", "stage": None, "percent": 0.0, "eta_s": None,
                           "error": None, "blocks_done": 0, "n_blocks": 0, "created": time.time(),
                           "started": None, "finished": None, "request": req.model_dump(mode="json"),
                           "attempt": 1, "_events": []}
        threading.Thread(target=run_job, args=(jid,), daemon=True).start()
        return status(world.jobs[jid])

    @r.get("/v1/jobs")
    def jobs():
        return {"jobs": [status(j) for j in world.jobs.values()]}

    def get(jid: str) -> dict:
        if jid not in world.jobs:
            raise HTTPException(404, f"unknown job {jid!r}")
        return world.jobs[jid]

    @r.get("/v1/jobs/{jid}")
    def job(jid: str):
        return status(get(jid))

    def act(jid: str, action: str):
        j = get(jid)
        if action == "cancel" and j["state"] in ("queued", "running"):
            j["state"] = "cancelled"
        elif action == "retry" and j["state"] in ("failed", "cancelled"):
            j.update(state="queued", error=None, attempt=j["attempt"] + 1)
            threading.Thread(target=run_job, args=(jid,), daemon=True).start()
        else:
            raise HTTPException(409, f"cannot {action} a job that is {j['state']}")
        return status(j)

    @r.post("/v1/jobs/{jid}/cancel", dependencies=[Depends(auth)])
    def cancel(jid: str):
        return act(jid, "cancel")

    @r.post("/v1/jobs/{jid}/retry", dependencies=[Depends(auth)])
    def retry(jid: str):
        return act(jid, "retry")

    @r.get("/v1/jobs/{jid}/events")
    async def events(jid: str, request: Request):
        j = get(jid)

        async def gen():
            seen = 0
            while not await request.is_disconnected():
                evs = j["_events"]
                for i, e in enumerate(evs[seen:], start=seen):
                    yield {"event": e["kind"], "id": str(i), "data": json.dumps({"seq": i, "job": jid, **e})}
                seen = len(evs)
                await asyncio.sleep(0.05)
        return EventSourceResponse(gen(), ping=5)

    return r


def render_router(world: World, auth) -> APIRouter:
    r = APIRouter()

    @r.get("/healthz")
    def healthz():
        return {"ok": True, "stores_dir": world.data_dir, "in_flight": 0}

    @r.get("/v1/objects")
    def objects():
        return {"objects": [{k: v for k, v in o.items() if k != "attrs"} for o in world.objects.values()]}

    @r.get("/v1/objects/{oid}")
    def obj(oid: str):
        if oid not in world.objects:
            raise HTTPException(404, f"unknown object {oid!r}")
        return world.objects[oid]

    # the real service's lightdome.render.objects routes: ObjectChange answers, 404 unknown, 409 name taken
    @r.delete("/v1/objects/{oid}", dependencies=[Depends(auth)])
    def delete_object(oid: str):
        with world.lock:
            if world.objects.pop(oid, None) is None:
                raise HTTPException(404, f"unknown object {oid!r}")
            world.stores.pop(oid, None)
        return {"id": oid, "action": "deleted", "previous_id": None}

    @r.post("/v1/objects/{oid}/rename", dependencies=[Depends(auth)])
    def rename_object(oid: str, body: RenameRequest):
        with world.lock:
            if oid not in world.objects:
                raise HTTPException(404, f"unknown object {oid!r}")
            if body.name == oid:
                raise HTTPException(409, f"object {oid!r} already has that name")
            if body.name in world.objects:
                raise HTTPException(409, f"object {body.name!r} exists; choose another name")
            world.objects[body.name] = {**world.objects.pop(oid), "id": body.name}
            if oid in world.stores:
                world.stores[body.name] = world.stores.pop(oid)
        return {"id": body.name, "action": "renamed", "previous_id": oid}

    @r.get("/v1/objects/{oid}/quality", response_model_exclude_unset=True)
    def quality(oid: str):
        """The real service's data of the quality pictures, from the (small) store the job wrote."""
        from lightdome.render.quality import QualityPictures, quality_pictures

        if oid not in world.objects or oid not in world.stores:
            raise HTTPException(404, f"unknown object {oid!r}")
        return QualityPictures.model_validate(quality_pictures(world.stores[oid])).model_dump(exclude_unset=True)

    @r.post("/v1/objects/{oid}/renders")
    def renders(oid: str, req: RenderRequest, alpha: bool = False):
        from lightdome.render.btfdata import coverage

        if oid not in world.objects:
            raise HTTPException(404, f"unknown object {oid!r}")
        time.sleep(0.05)  # a render takes a moment, so coalescing has something to do
        img, mask = picture(req)
        cov = coverage(*CAPTURED, req, COVERAGE_THRESHOLD_DEG)
        return Response(png(img, mask if alpha else None), media_type="image/png",
                        headers={"X-Lightdome-Coverage": cov.header(), "X-Object-Id": oid})

    return r


def dome_router(auth) -> APIRouter:
    """The simulated dome's routes the gateway and the dashboard use: health and ground truth (the same
    picture as the render with noise on the object and a disc a little larger, so PSNR is finite and the
    object mask is the union of two; the real one runs ``lightdome sim truth``: lightdome.sim.dome_truth)."""
    r = APIRouter()
    busy = threading.Lock()

    @r.get("/healthz")
    def healthz():
        return {"ok": True, "scene": "can", "emulator": False}

    @r.post("/v1/truth", dependencies=[Depends(auth)])
    def truth(body: TruthRequest, alpha: bool = False):
        scene = body.scene or "can"
        if scene not in ("can", "cloth", "dog"):  # the real dome's answer for a name it does not offer
            raise HTTPException(422, f"unknown scene {scene!r}: use one of can, cloth, dog")
        if not busy.acquire(blocking=False):
            return JSONResponse({"detail": "a ground-truth render is already running; retry shortly"},
                                status_code=503, headers={"Retry-After": "1"})
        try:
            time.sleep(0.05)
            img, mask = picture(body.request, jitter=3, grow=0.02)
        finally:
            busy.release()
        return Response(png(img, mask if alpha else None), media_type="image/png")

    return r


def create_app(token: str | None, frame_interval: float = 0.15, job_step: float = 0.15,
               data_dir: str = "/tmp") -> FastAPI:
    world = World(frame_interval, job_step, data_dir)
    auth = token_dependency(token)
    app = FastAPI(title="lightdome stand-in backends")
    app.include_router(rig_router(world, auth), prefix="/rig")
    app.include_router(jobs_router(world, auth), prefix="/jobs")
    app.include_router(render_router(world, auth), prefix="/render")
    app.include_router(dome_router(auth), prefix="/dome")
    app.state.world = world
    return app


def main() -> None:
    import uvicorn

    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--token", default=None)
    p.add_argument("--frame-interval", type=float, default=0.15)
    p.add_argument("--job-step", type=float, default=0.15)
    p.add_argument("--data-dir", required=True, help="where the finished sessions' capture stores go")
    a = p.parse_args()
    uvicorn.run(create_app(a.token, a.frame_interval, a.job_step, a.data_dir), host="127.0.0.1", port=a.port,
                log_level="warning")


if __name__ == "__main__":
    main()
