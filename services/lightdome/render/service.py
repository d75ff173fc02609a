"""The render service: FastAPI app over a directory of BTF stores (``<stores>/<id>.zarr``).

Endpoints (reading needs no token; a render costs CPU, so it needs the token when the service has one):

* ``GET /healthz``
* ``GET /v1/objects`` — the stores with a summary each
* ``GET /v1/objects/{id}`` — attributes and the quality report of one store
* ``GET /v1/objects/{id}/quality`` — per-patch data of the dashboard's quality pictures (residual
  histogram, rank per patch on a texture layout, hemisphere coverage; :mod:`lightdome.render.quality`)
* ``DELETE /v1/objects/{id}`` and ``POST /v1/objects/{id}/rename`` (token) — remove or rename a store;
  409 while a job writes it (:mod:`lightdome.stores.objects`)
* ``GET /v1/objects/{id}/export`` — the store as a zip stream (``<id>.zarr/...``), up to
  ``max_export_bytes``; ``max_exports`` at a time
* ``POST /v1/objects/{id}/renders`` — body :class:`~lightdome.models.render_request.RenderRequest`;
  returns PNG (default), EXR or .npy (float32, linear) by ``?format=png|exr|npy`` or the Accept header;
  ``?alpha=true`` adds the object mask as an alpha channel (RGBA PNG: 255 object, 0 background). The
  ``X-Lightdome-Coverage`` header says how far the request's camera and lamps lie from the captured
  directions (:func:`lightdome.render.btfdata.coverage`, docs/render.md).

Overload: at most ``max_concurrent`` renders run at once and ``max_queue`` more may wait; anything beyond
that gets 503 with ``Retry-After`` at once instead of piling up.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import Counter, Gauge, Histogram
from pydantic import BaseModel, Field

from lightdome.common.observability import instrument
from lightdome.common.security import install_guard, token_dependency, validate_name
from lightdome.common.settings import ServiceSettings
from lightdome.models.api import document_errors, error_responses
from lightdome.models.render_request import RenderRequest
from lightdome.stores.btf import BTFStore

from . import output
from .btfdata import DamagedStore, NotABTFStore, StoreCache, coverage
from .engine import RenderInputError, render
from .objects import add_object_routes
from .quality import QualityPictures, quality_pictures
from .raster import shared_rasterizer


class RenderSettings(ServiceSettings):
    port: int = Field(8003, ge=0, le=65535)
    stores_dir: str = Field("stores", description="directory holding the BTF stores <id>.zarr")
    max_concurrent: int = Field(2, ge=1, le=64, description="renders running at once")
    max_queue: int = Field(4, ge=0, le=1024, description="renders allowed to wait; beyond: 503")
    retry_after_s: int = Field(1, ge=1, description="Retry-After of a 503")
    max_pixels: int = Field(2048 * 2048, gt=0, description="largest width×height served")
    max_body_bytes: int = Field(96 * 1024 * 1024, gt=0, description="uploaded 'vertices' can be large")
    max_export_bytes: int = Field(8 * 1024**3, gt=0, description="largest store GET .../export sends")
    max_exports: int = Field(2, ge=1, le=64, description="exports streaming at once; beyond: 503")
    coverage_threshold_deg: float = Field(25.0, gt=0, le=180, description="X-Lightdome-Coverage says "
                                          "outside=true beyond this angle to the captured directions")


COVERAGE_HEADER = "X-Lightdome-Coverage"
EXPOSED_HEADERS = f"X-Render-Time-Ms, X-Object-Id, {COVERAGE_HEADER}"


class ObjectSummary(BaseModel):
    id: str
    n_patches: int | None = None
    patch_size: int | None = None
    n_samples: int | None = None
    max_rank: int | None = None
    status: str | None = Field(None, description="the store's status (success, running…), or 'damaged' "
                                                 "when it cannot be read (reason says what)")
    reason: str | None = Field(None, description="why a damaged store cannot be read: the store and array")
    scene_name: str | None = None
    quality: dict = Field(default_factory=dict)


class ObjectList(BaseModel):
    objects: list[ObjectSummary]


class ObjectDetail(ObjectSummary):
    attrs: dict = Field(default_factory=dict)


class Health(BaseModel):
    ok: bool
    stores_dir: str
    in_flight: int


class _Admission:
    """Bounded admission: ``max_concurrent`` running, ``max_queue`` waiting, the rest refused."""

    def __init__(self, max_concurrent: int, max_queue: int):
        self.limit = max_concurrent + max_queue
        self.running = threading.BoundedSemaphore(max_concurrent)
        self._count = 0
        self._lock = threading.Lock()

    @property
    def in_flight(self) -> int:
        return self._count

    def try_enter(self) -> bool:
        with self._lock:
            if self._count >= self.limit:
                return False
            self._count += 1
            return True

    def leave(self) -> None:
        with self._lock:
            self._count -= 1


def _json_safe(x):
    """Store attributes with NaN/∞ replaced by None (JSON has no such numbers)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _summary_from_attrs(object_id: str, attrs: dict) -> dict:
    q = _json_safe(attrs.get("quality") or {})
    prov = attrs.get("provenance") or {}
    return {"id": object_id, "n_patches": attrs.get("n_patches"), "patch_size": attrs.get("patch_size"),
            "n_samples": attrs.get("n_samples"), "max_rank": attrs.get("max_rank"),
            "status": attrs.get("status"),
            "scene_name": attrs.get("scene_name") or prov.get("scene_name") or prov.get("scene"),
            "quality": q if isinstance(q, dict) else {}}


def create_app(settings: RenderSettings | None = None) -> FastAPI:
    """The render service app; ``settings.stores_dir`` names the directory of BTF stores."""
    settings = settings or RenderSettings()
    cache = StoreCache(settings.stores_dir)
    admission = _Admission(settings.max_concurrent, settings.max_queue)
    rasterizer = shared_rasterizer()

    app = FastAPI(title="lightdome render service", version="1",
                  description="Renders BTF stores, deformed, under any camera and lamps (docs/render.md).")
    install_guard(app, settings)  # Host, token, Origin and body size, before any body is read
    document_errors(app, 409, 503)  # every status a route can answer, in the OpenAPI
    auth = Depends(token_dependency(settings.token))
    registry = instrument(app, "render")
    render_seconds = Histogram("lightdome_render_seconds", "successful renders: store read, render and "
                               "encoding (the X-Render-Time-Ms header)", registry=registry,
                               buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30))
    Gauge("lightdome_render_in_flight", "renders running or waiting for a slot",
          registry=registry).set_function(lambda: admission.in_flight)
    rejected = Counter("lightdome_render_rejected_total", "renders refused with 503 (overloaded)",
                       registry=registry)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI echoes the offending input, which may be NaN (not JSON) or a huge vertex list
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)
    app.state.settings = settings
    app.state.cache = cache
    app.state.rasterizer = rasterizer
    app.state.admission = admission

    def _object_id(object_id: str) -> str:
        try:
            return validate_name(object_id, "object id")
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from exc

    def _open_attrs(object_id: str) -> dict:
        path = cache.path(object_id)
        try:
            return cache.attrs(object_id)
        except FileNotFoundError as exc:
            raise HTTPException(404, f"unknown object {object_id!r} (no store {path.name} in the stores "
                                     "directory)") from exc
        except NotABTFStore as exc:
            raise HTTPException(404, f"{object_id!r} is not a BTF store: {exc}") from exc
        except DamagedStore as exc:
            raise HTTPException(409, f"object {object_id!r} is damaged: {exc}") from exc

    @app.get("/healthz", response_model=Health)
    def healthz() -> Health:
        return Health(ok=True, stores_dir=str(Path(settings.stores_dir).resolve()),
                      in_flight=admission.in_flight)

    @app.get("/v1/objects", response_model=ObjectList)
    def list_objects() -> ObjectList:
        out = []
        for oid in cache.list_ids():
            try:
                attrs = cache.attrs(oid)
            except (FileNotFoundError, NotABTFStore):
                continue  # gone since the listing, or not a BTF store at all
            except DamagedStore as exc:  # one broken store never breaks the listing
                out.append(ObjectSummary(id=oid, status="damaged", reason=str(exc)))
                continue
            except Exception as exc:
                out.append(ObjectSummary(id=oid, status="damaged", reason=f"{oid}.zarr: {type(exc).__name__}: {exc}"))
                continue
            summary = ObjectSummary(**_summary_from_attrs(oid, attrs))
            damage = cache.damage(oid)
            if damage:
                summary.status, summary.reason = "damaged", damage
            out.append(summary)
        return ObjectList(objects=out)

    @app.get("/v1/objects/{object_id}", response_model=ObjectDetail)
    def get_object(object_id: str) -> ObjectDetail:
        oid = _object_id(object_id)
        attrs = _open_attrs(oid)
        return ObjectDetail(**_summary_from_attrs(oid, attrs), attrs=_json_safe(attrs))

    @app.get("/v1/objects/{object_id}/quality", response_model=QualityPictures,
             response_model_exclude_unset=True,
             responses=error_responses(404, 409, 422, e404="unknown object",
                                       e409="the store is damaged (the detail names the store and the array)"))
    def object_quality(object_id: str) -> QualityPictures:
        """Per-patch data for the dashboard's quality pictures (residual histogram, rank per patch on the
        texture layout, hemisphere coverage), read from the object's BTF store; a part whose arrays the
        store lacks is left out."""
        oid = _object_id(object_id)
        _open_attrs(oid)  # 404 unknown, 409 damaged: as every object route
        path = cache.path(oid)
        try:
            return quality_pictures(BTFStore.open(str(path)))
        except FileNotFoundError as exc:  # gone since
            raise HTTPException(404, f"unknown object {oid!r}") from exc
        except NotABTFStore as exc:
            raise HTTPException(404, f"{oid!r} is not a BTF store: {exc}") from exc
        except DamagedStore as exc:
            raise HTTPException(409, f"object {oid!r} is damaged: {exc}") from exc
        except Exception as exc:  # anything else a broken store can raise: still say which store
            raise HTTPException(409, f"object {oid!r} is damaged: {path.name}: cannot be read "
                                     f"({type(exc).__name__}: {exc})") from exc

    add_object_routes(app, settings, cache, auth, _object_id)  # delete, rename, export

    @app.post("/v1/objects/{object_id}/renders", dependencies=[auth], response_class=Response,
              responses={200: {"content": {m: {} for m in output.FORMATS.values()},
                               "description": "the rendered image"},
                         404: {"description": "unknown object"}, 422: {"description": "invalid request"},
                         409: {"description": "the store is still being written (status not success) or "
                                               "is damaged (the detail names the store and the array)"},
                         503: {"description": "overloaded; retry after Retry-After seconds"}})
    def render_object(object_id: str, body: RenderRequest, request: Request,
                      format: str | None = Query(None, description="png (default), exr or npy"),
                      alpha: bool = Query(False, description="add the object mask as alpha: RGBA PNG (255 "
                                                             "object, 0 background), A channel in npy/EXR"),
                      ) -> Response:
        oid = _object_id(object_id)
        try:
            fmt = output.format_from(format, request.headers.get("accept"))
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from exc
        if body.camera.width * body.camera.height > settings.max_pixels:
            raise HTTPException(422, f"image of {body.camera.width}×{body.camera.height} pixels exceeds this "
                                     f"service's limit of {settings.max_pixels} pixels")
        status = _open_attrs(oid).get("status")
        if status not in (None, "success"):
            raise HTTPException(409, f"object {oid!r} is not ready to render (store status {status!r})")
        if not admission.try_enter():
            rejected.inc()
            return JSONResponse({"detail": "render service is busy; retry later"}, status_code=503,
                                headers={"Retry-After": str(settings.retry_after_s)})
        try:
            with admission.running:
                t0 = time.perf_counter()
                try:
                    data = cache.get(oid)
                except FileNotFoundError as exc:
                    raise HTTPException(404, f"unknown object {oid!r}") from exc
                except NotABTFStore as exc:
                    raise HTTPException(404, f"{oid!r} is not a BTF store: {exc}") from exc
                except DamagedStore as exc:
                    raise HTTPException(409, f"object {oid!r} is damaged: {exc}") from exc
                try:
                    result = render(data, body, rasterizer)
                except RenderInputError as exc:
                    raise HTTPException(422, str(exc)) from exc
                payload = output.encode(result.image, fmt, result.mask if alpha else None)
                view_dirs, light_dirs = data.captured_directions()
                cov = (coverage(view_dirs, light_dirs, body, settings.coverage_threshold_deg)
                       if len(view_dirs) else None)
                elapsed = time.perf_counter() - t0
                render_seconds.observe(elapsed)
                ms = elapsed * 1000.0
        finally:
            admission.leave()
        headers = {"X-Render-Time-Ms": f"{ms:.1f}", "X-Object-Id": oid,
                   "Access-Control-Expose-Headers": EXPOSED_HEADERS}
        if cov is not None:
            headers[COVERAGE_HEADER] = cov.header()
        return Response(payload, media_type=output.FORMATS[fmt], headers=headers)

    return app
