"""What every stage shares: the typed context a stage runs in (:class:`StageContext`, built from the job
request's dict at the stage's entry), the job's inputs (capture, scan) and their attributes, the BTF store
being written (its partial path, install over ``out``), and the record of each stage's figures."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from lightdome.core.camera import PinholeCamera
from lightdome.core.conventions import lamp_position, object_rotation
from lightdome.models.jobs import JobRequest, PipelineParams
from lightdome.stores.btf import BTFStore
from lightdome.stores.capture import CaptureStore, is_capture_store  # noqa: F401 (re-exported)
from lightdome.stores.damage import UNREACHABLE

Progress = Callable[[str, float, str], None]


class JobInputError(ValueError):
    """Bad input: the job fails with this message (never retried)."""


def _noop(stage: str, fraction: float, message: str = "") -> None:
    pass


@dataclass(frozen=True)
class StageContext:
    """A stage's inputs, typed: the job request (its parameters with the defaults of ``models/jobs.py``,
    the only ones), the job's id and the store the stages write (the job's partial store, else ``out``).

    Celery messages stay JSON dicts (``JobRequest.model_dump()`` plus ``job`` and ``work``, see
    :func:`with_work_path`); every stage builds its context from one with :meth:`of`."""

    request: JobRequest
    job: str | None = None
    work: str | None = None
    #: the parameters as the message carried them, for the store's provenance (validation would turn the
    #: default exponents' ints into floats there; the stages read :attr:`params`)
    submitted_params: dict | None = None

    @classmethod
    def of(cls, spec: dict | StageContext) -> StageContext:
        if isinstance(spec, StageContext):
            return spec
        try:
            request = JobRequest.model_validate({k: spec[k] for k in JobRequest.model_fields if k in spec})
        except ValidationError as exc:
            raise JobInputError(f"the job request is not valid: {exc.errors()[0]['msg']}") from exc
        return cls(request, spec.get("job"), spec.get("work"), spec.get("params"))

    @property
    def params(self) -> PipelineParams:
        return self.request.params

    @property
    def capture(self) -> str:
        return self.request.capture

    @property
    def scan(self) -> str | None:
        """The scan file; None: the capture's own range scan."""
        return self.request.scan

    @property
    def out(self) -> str:
        return self.request.out

    @property
    def work_path(self) -> str:
        """The store the stages write: the job's partial store (``work``), else ``out`` itself (``run_inline``
        without a job id, tests)."""
        return self.work or self.request.out


def as_params(params: PipelineParams | dict) -> PipelineParams:
    """``params`` as :class:`PipelineParams` (a dict, e.g. a store's ``provenance.parameters``, is validated)."""
    return params if isinstance(params, PipelineParams) else PipelineParams.model_validate(params)


def open_capture(url: str) -> CaptureStore:
    try:
        return CaptureStore.open(url, mode="r")
    except UNREACHABLE:
        raise  # the store is away for now (network, object store): the task is retried, the job goes on
    except (FileNotFoundError, ValueError) as exc:
        raise JobInputError(f"capture {url!r} cannot be opened as a capture store: {exc}") from exc
    except Exception as exc:  # zarr raises several kinds for a missing group
        raise JobInputError(f"capture {url!r} cannot be opened: {type(exc).__name__}: {exc}") from exc


def read_input(path: str) -> bytes | None:
    """The bytes of an input file beside the stores: a local path, or a URL through fsspec (``s3://…``,
    with the usual fsspec configuration, so a worker on another machine reads the same file); None when
    there is no such file."""
    if "://" not in path:
        p = Path(path)
        return p.read_bytes() if p.is_file() else None
    import fsspec

    try:
        with fsspec.open(path, "rb") as f:
            return f.read()
    except (FileNotFoundError, IsADirectoryError):
        return None


def load_scan(path: str | None, capture: str | None = None):
    """The scan as an Open3D TriangleMesh, or JobInputError if it is missing, not a mesh, or empty. A URL
    (``s3://bucket/scan.ply``) is read through fsspec into a temporary file (Open3D reads only files).
    ``path`` None: the capture's own range scan (array ``scan_ply`` of the capture store ``capture``)."""
    import tempfile

    import open3d as o3d

    label = f"scan {path!r}"
    if path is None or "://" in path:
        if path is None:
            if capture is None:
                raise JobInputError("the job names no scan and no capture to take it from")
            data = open_capture(capture).scan()
            if data is None:
                raise JobInputError(f"capture {capture!r} holds no range scan (its session took none); "
                                    "name a scan file")
            label = f"the range scan of capture {capture!r}"
        else:
            data = read_input(path)
            if data is None:
                raise JobInputError(f"scan {path!r} does not exist")
        with tempfile.TemporaryDirectory(prefix="lightdome-scan-") as tmp:
            local = Path(tmp) / "scan.ply"
            local.write_bytes(data)
            mesh = o3d.io.read_triangle_mesh(str(local))
    else:
        p = Path(path)
        if not p.is_file():
            raise JobInputError(f"scan {path!r} does not exist")
        mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0 or len(mesh.vertices) < 4:
        raise JobInputError(f"{label} is not a triangle mesh or is empty "
                            f"({len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles)")
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise JobInputError(f"{label} has non-finite vertices")
    return mesh


def camera_of(cap: CaptureStore) -> PinholeCamera:
    return PinholeCamera.from_dict(cap.attrs["camera"])


def lamp_of(cap: CaptureStore) -> tuple[float, float]:
    lamp = cap.attrs.get("lamp") or {}
    return float(lamp.get("distance_mm", 500.0)), float(lamp.get("intensity", 1.0))


def lamp_falloff_of(cap: CaptureStore) -> str:
    """How the capture lamp's irradiance falls with distance (``inverse_square`` unless stated)."""
    f = (cap.attrs.get("lamp") or {}).get("falloff") or "inverse_square"
    if f not in ("inverse_square", "inverse", "none"):
        raise JobInputError(f"capture lamp falloff {f!r} is not one of inverse_square, inverse, none")
    return f


def platform_of(cap: CaptureStore):
    """The capture's platform (``RigConfig.platform``), or None where the capture does not describe one."""
    from pydantic import ValidationError

    from lightdome.models.rig_config import PlatformConfig

    p = cap.attrs.get("platform")
    if p is None:
        return None
    try:
        return PlatformConfig.model_validate(p)
    except ValidationError as exc:
        raise JobInputError(f"the capture's platform description is not valid: {exc.errors()[0]['msg']}") from exc


def nominal_exposure_of(cap: CaptureStore) -> tuple[float, str]:
    """The exposure (ms) the BTF is normalised to, and where it came from.

    The camera's default exposure: the simulated scene's camera (whose images at that exposure the truth
    renders), else the rig configuration's camera, else the median exposure of the frames.
    """
    a = cap.attrs
    cam = (a.get("scene") or {}).get("camera") or {}
    if cam.get("exposure_ms"):
        return float(cam["exposure_ms"]), "scene camera exposure_ms"
    rig_cam = (a.get("rig_config") or {}).get("camera") or {}
    if rig_cam.get("exposure_ms"):
        return float(rig_cam["exposure_ms"]), "rig_config camera exposure_ms"
    exp = np.asarray(cap.read("exposure_ms"), np.float64)
    exp = exp[np.isfinite(exp) & (exp > 0)]
    return (float(np.median(exp)) if exp.size else 1.0), "median frame exposure_ms"


def frame_gains(cap: CaptureStore) -> np.ndarray:
    """(N,) exposure of each frame relative to the nominal exposure (1 where a frame has none recorded)."""
    nominal, _ = nominal_exposure_of(cap)
    exp = np.asarray(cap.read("exposure_ms"), np.float64)
    return np.where(np.isfinite(exp) & (exp > 0), exp / nominal, 1.0)


def radiometry_attrs(cap: CaptureStore) -> dict:
    """The store's radiometric convention (docs/stores.md, attrs ``radiometry``)."""
    d, intensity = lamp_of(cap)
    nominal, source = nominal_exposure_of(cap)
    return {
        "convention": "unit_irradiance",
        "units": "8-bit image units of the capture camera at the nominal exposure",
        "nominal_exposure_ms": nominal, "nominal_exposure_source": source,
        "lamp_distance_mm": d, "lamp_intensity": intensity, "capture_falloff": lamp_falloff_of(cap),
        "meaning": "each sample divided by the capture lamp's falloff weight w(d) at its texel (w = 1 at the "
                   "lamp distance D; (D/d)^2 for inverse_square) and by its frame's exposure / nominal "
                   "exposure: values are what the capture lamp (its intensity and colour) would give at "
                   "distance D from the texel, imaged at the nominal exposure. Renderers multiply by the "
                   "request's falloff weight and intensity.",
    }


def sample_geometry(cap: CaptureStore) -> tuple[np.ndarray, np.ndarray]:
    """Camera and lamp positions (M, 3) in the object frame at every frame's measured pose."""
    cam = camera_of(cap)
    lamp_d, _ = lamp_of(cap)
    poses = cap.measured_poses()
    cams = np.zeros((len(poses), 3))
    lamps = np.zeros((len(poses), 3))
    for m, pose in enumerate(poses):
        R = object_rotation(*pose[:3])
        cams[m] = R.T @ cam.position
        lamps[m] = R.T @ lamp_position(pose[3], lamp_d)
    return cams, lamps


FRAME_CACHE_MIB_DEFAULT = 256  # env LIGHTDOME_FRAME_CACHE_MIB: a worker process keeps one capture this small
_frame_cache: dict = {}  # {"key": ..., "images": (N, H, W, 3) uint8}: the last capture read whole


def frame_cache_bytes() -> int:
    import os

    return int(float(os.environ.get("LIGHTDOME_FRAME_CACHE_MIB", FRAME_CACHE_MIB_DEFAULT)) * 2**20)


def _frames(cap: CaptureStore, batch: int = 12):
    """The capture's images in order, read a few at a time (zarr decodes a batch's chunks concurrently).

    A capture whose images fit in :func:`frame_cache_bytes` is decoded once per process and kept (only the
    last such capture): every block of a job reads every frame, and decoding them was a quarter of a
    paper-scale block's time. Bigger captures are streamed, so a worker's memory stays bounded."""
    import json

    n = cap.n_frames
    batches = (cap.read("images", slice(a, min(a + batch, n))) for a in range(0, n, batch))
    nbytes = cap.images_nbytes
    if nbytes > frame_cache_bytes():
        for images in batches:
            yield from images
        return
    key = (cap.url, nbytes, json.dumps(cap.attrs, sort_keys=True, default=str))
    if _frame_cache.get("key") != key:
        _frame_cache.clear()  # the old capture's frames go before the new ones are read
        _frame_cache.update(key=key, images=np.concatenate(list(batches)))
    yield from _frame_cache["images"]


def peak_rss_mib() -> float:
    """This process's resident-memory high-water mark so far, MiB (``ru_maxrss``: KiB on Linux). A worker
    process serves many tasks: its mark after a task is the most that worker has held, this task included."""
    import resource
    import sys

    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1024.0 if sys.platform == "darwin" else 1.0)
    return round(kib / 1024.0, 1)


def worker_name() -> str:
    """``host:pid`` of the process running a stage (a Celery worker's pool process, or the inline runner)."""
    import os
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def record(store: BTFStore, stage: str, t0: float, figures: dict) -> dict:
    figures = dict(figures)
    figures["seconds"] = round(time.perf_counter() - t0, 4)
    figures["finished_at"] = time.time()
    figures["peak_rss_mib"] = peak_rss_mib()
    figures["worker"] = worker_name()
    prev = dict((store.attrs.get("stages") or {}).get(stage) or {})
    prev.update(figures)
    store.merge_attr("stages", {stage: prev})
    return figures


def partial_path(out: str, job_id: str) -> str:
    """Where job ``job_id`` writes the store it will install at ``out``: beside it, named so that no
    reader takes it for an object (``<out>.partial-<job>``; the render service lists ``*.zarr`` only).
    On object storage (``s3://``) too: there the install is a copy (:func:`install`)."""
    return f"{out.rstrip('/')}.partial-{job_id}"


def with_work_path(spec: dict, job_id: str) -> dict:
    """The spec every task of job ``job_id`` gets: the request plus ``job`` and ``work`` (the partial store)."""
    return {**spec, "job": job_id, "work": partial_path(spec["out"], job_id)}


def work_path(spec: dict | StageContext) -> str:
    """The store the stages write: the job's partial store (``spec["work"]``), else ``out`` itself
    (``run_inline`` without a job id, tests)."""
    if isinstance(spec, StageContext):
        return spec.work_path
    return spec.get("work") or spec["out"]


def open_out(spec: dict | StageContext) -> BTFStore:
    return BTFStore.open(work_path(spec), mode="r+")


def mark_work(spec: dict | StageContext, status: str, reason: str | None = None) -> None:
    """Best effort: set ``status`` (failed / cancelled) and ``reason`` on the job's own partial store, so
    nobody takes it for a store being written. Never touches an installed store."""
    work = work_path(spec)
    if work == (spec.out if isinstance(spec, StageContext) else spec["out"]):
        return
    try:
        if "://" not in work and not (Path(work) / "zarr.json").is_file():
            return
        BTFStore.open(work, mode="r+").update_attrs(status=status, reason=reason)
    except Exception:  # a store that cannot even be opened stays as it is; the job board has the error
        pass


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    import ctypes
    import os

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange)
    return rc == 0


def install(spec: dict | StageContext) -> str:
    """Put the finished partial store in place at ``out``: a plain rename where nothing is there; over an
    existing store only with ``replace`` (an atomic exchange, then the old store is removed, so ``out``
    always holds a complete store). Returns ``out``."""
    import os
    import shutil

    ctx = StageContext.of(spec)
    work, out = ctx.work_path, ctx.out
    if work == out:
        return out
    if "://" in out:
        return _install_on_object_storage(ctx)
    w, o = Path(work), Path(out)
    if not o.exists() and not o.is_symlink():
        os.rename(w, o)
        return out
    if not ctx.request.replace:
        raise JobInputError(f"out {out!r} exists (written since the job was submitted) and the job was not "
                            "submitted with replace: true; the new store is left at " + repr(work))
    if is_capture_store(o) or not (o / "zarr.json").is_file():
        raise JobInputError(f"out {out!r} is not a BTF store; it is never replaced")
    if _exchange(w, o):
        shutil.rmtree(w)  # now the old store
        return out
    old = Path(f"{out.rstrip('/')}.old-{ctx.job or 'inline'}")
    os.rename(o, old)
    try:
        os.rename(w, o)
    except OSError:
        os.rename(old, o)
        raise
    shutil.rmtree(old)
    return out


def _install_on_object_storage(ctx: StageContext) -> str:
    """``install`` where there is no rename (S3): copy the partial store's objects to ``out`` with the
    group's ``zarr.json`` last, so a reader sees no store at ``out`` until all its data is there; an old
    store is removed first (its ``zarr.json`` first), only once the new one is complete beside it. A worker
    lost halfway leaves the complete partial store, and the retry's install starts over from it."""
    import fsspec

    from lightdome.stores.capture import store_kind

    work, out = ctx.work_path.rstrip("/"), ctx.out.rstrip("/")
    fs, out_path = fsspec.core.url_to_fs(out)
    work_path_ = fsspec.core.url_to_fs(work)[1]
    kind = store_kind(out)
    if kind is not None:
        if not ctx.request.replace:
            raise JobInputError(f"out {out!r} exists (written since the job was submitted) and the job was "
                                "not submitted with replace: true; the new store is left at " + repr(work))
        if kind == "capture":
            raise JobInputError(f"out {out!r} is a capture store; it is never replaced")
    if fs.exists(out_path):
        if fs.exists(f"{out_path}/zarr.json"):
            fs.rm(f"{out_path}/zarr.json")
        fs.rm(out_path, recursive=True)
    files = [f for f in fs.find(work_path_) if f != f"{work_path_}/zarr.json"]
    if files:
        fs.copy(files, [out_path + f[len(work_path_):] for f in files])
    fs.copy(f"{work_path_}/zarr.json", f"{out_path}/zarr.json")
    fs.rm(work_path_, recursive=True)
    return ctx.out


def _installed_by(ctx: StageContext) -> dict | None:
    """The report of ``out`` when this job already installed it there (else None)."""
    work, out = ctx.work_path, ctx.out
    if work == out or not ctx.job:
        return None
    if "://" in out:
        from lightdome.stores.capture import store_kind

        if store_kind(work) is not None or store_kind(out) is None:  # not installed yet, or nothing there
            return None
    elif Path(work).exists() or not (Path(out) / "zarr.json").is_file():
        return None
    try:
        st = BTFStore.open(out)
    except Exception:
        return None
    if st.attrs.get("status") == "success" and st.provenance.get("job") == ctx.job:
        return st.quality
    return None


def record_blocks(spec: dict | StageContext, results: list) -> dict:
    """The block tasks' peak memory (their results, as the chord hands them to fill) in ``stages.blocks``:
    ``peak_rss_mib`` the largest, ``workers`` {worker: its largest}. Blocks run concurrently and must not
    write attributes themselves; results without figures (a redelivered, skipped block) are passed over."""
    workers: dict[str, float] = {}
    for r in results or []:
        if isinstance(r, dict) and isinstance(r.get("peak_rss_mib"), int | float) and r.get("worker"):
            workers[r["worker"]] = max(workers.get(r["worker"], 0.0), float(r["peak_rss_mib"]))
    if not workers:
        return {}
    figures = {"peak_rss_mib": max(workers.values()), "workers": workers}
    store = open_out(spec)
    store.merge_attr("stages", {"blocks": {**(store.attrs.get("stages", {}).get("blocks") or {}), **figures}})
    return figures


def mark_started(spec: dict | StageContext, stage: str) -> None:
    """Remember when a stage began (used to time the chord, which has no single task)."""
    store = open_out(spec)
    store.merge_attr("stages", {stage: {**(store.attrs.get("stages", {}).get(stage) or {}),
                                        "started_at": time.time()}})


def n_blocks_of(params: dict | PipelineParams) -> int:
    """Block tasks of a job whose ``n_patches`` is resolved (:func:`lightdome.pipeline.sizing.resolve`)."""
    if isinstance(params, PipelineParams):
        return math.ceil(params.n_patches / params.block_size)
    return math.ceil(params["n_patches"] / params["block_size"])
