"""The render service's routes that change or export stores: ``DELETE /v1/objects/{id}``, ``POST
/v1/objects/{id}/rename`` (token) and ``GET /v1/objects/{id}/export`` (a zip stream). The file system work
is :mod:`lightdome.stores.objects` and :mod:`lightdome.stores.export`; here: HTTP answers, one change at a
time, no change to a store while it is being exported, and the render caches forgetting changed names."""

from __future__ import annotations

import threading
from typing import Literal

from fastapi import FastAPI, HTTPException
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator
from starlette.background import BackgroundTask

from lightdome.common.security import NAME_PATTERN, validate_name
from lightdome.models.api import error_responses
from lightdome.stores import export as store_export
from lightdome.stores import objects as object_stores


class RenameRequest(BaseModel):
    """Body of ``POST /v1/objects/{id}/rename``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., description="the new object name (the store becomes <name>.zarr)",
                      pattern=NAME_PATTERN, max_length=64)

    @field_validator("name")
    @classmethod
    def _safe(cls, v: str) -> str:
        return validate_name(v, "object name")


class ObjectChange(BaseModel):
    """What a delete or rename did."""

    id: str = Field(..., description="the object's name now (deleted: the name it had)")
    action: Literal["deleted", "renamed"]
    previous_id: str | None = Field(None, description="rename: the name it had")


def add_object_routes(app: FastAPI, settings, cache, auth, object_id_of) -> None:
    """Add the routes to ``app``: ``cache`` is the service's StoreCache, ``auth`` its token dependency,
    ``object_id_of`` its id check (422 for an unsafe name)."""
    changes = threading.Lock()  # one delete or rename at a time in this service
    exporting: dict[str, int] = {}  # object id -> exports streaming now (guarded by ``changes``)

    def _change(fn, *names: str) -> None:
        try:
            with changes:
                if any(exporting.get(n) for n in names):
                    raise object_stores.StoreBusy(f"{names[0]!r} is being exported; try again when the "
                                                  "download has finished")
                fn()
        except object_stores.StoreMissing as exc:
            raise HTTPException(404, str(exc)) from exc
        except (object_stores.StoreBusy, object_stores.StoreExists) as exc:
            raise HTTPException(409, str(exc)) from exc
        finally:
            for n in names:  # the listing, attributes and loaded data of both names are stale now
                cache.forget(n)

    @app.delete("/v1/objects/{object_id}", response_model=ObjectChange, dependencies=[auth],
                responses=error_responses(401, 404, 409, 422, e409="a job is writing this object, or it "
                                          "is a capture store"))
    def delete_object(object_id: str) -> ObjectChange:
        """Remove the object's store: renamed out of sight at once, then deleted from the disk."""
        oid = object_id_of(object_id)
        _change(lambda: object_stores.delete(cache.root, oid), oid)
        return ObjectChange(id=oid, action="deleted")

    @app.post("/v1/objects/{object_id}/rename", response_model=ObjectChange, dependencies=[auth],
              responses=error_responses(401, 404, 409, 422, e409="the new name is taken, or a job is "
                                        "writing either name"))
    def rename_object(object_id: str, body: RenameRequest) -> ObjectChange:
        """Give the object's store a new name; never replaces an existing object."""
        oid = object_id_of(object_id)
        if body.name == oid:
            raise HTTPException(409, f"object {oid!r} already has that name")
        _change(lambda: object_stores.rename(cache.root, oid, body.name), oid, body.name)
        return ObjectChange(id=body.name, action="renamed", previous_id=oid)

    @app.get("/v1/objects/{object_id}/export", response_class=StreamingResponse,
             responses={200: {"content": {"application/zip": {}}, "description": "the store's folder as a "
                              "zip archive (entries stored, not compressed)"},
                        **error_responses(404, 409, 413, 422, 503, e409="a job is writing the object",
                                          e413="the store is larger than max_export_bytes",
                                          e503="max_exports exports are streaming; retry after Retry-After")})
    def export_object(object_id: str) -> StreamingResponse:
        """Download the object's BTF store as a zip; delete and rename wait until it has been sent."""
        oid = object_id_of(object_id)
        store = cache.path(oid)
        with changes:
            if not (store / "zarr.json").is_file() or store.is_symlink():
                raise HTTPException(404, f"unknown object {oid!r} (no store {store.name} in the stores directory)")
            busy = object_stores.writers(cache.root, oid)
            if busy:
                raise HTTPException(409, "; ".join(busy) + "; export it when the job has finished")
            if sum(exporting.values()) >= settings.max_exports:
                return JSONResponse({"detail": "exports are busy; retry later"}, status_code=503,
                                    headers={"Retry-After": str(settings.retry_after_s)})
            try:
                files = store_export.files_of(store, settings.max_export_bytes)
            except store_export.ExportTooLarge as exc:
                raise HTTPException(413, str(exc)) from exc
            exporting[oid] = exporting.get(oid, 0) + 1

        released: list[bool] = []

        def release() -> None:  # once, whether the stream ended, broke or never started
            with changes:
                if not released:
                    released.append(True)
                    exporting[oid] -= 1

        def stream():
            try:
                yield from store_export.zip_stream(files)
            finally:
                release()

        return StreamingResponse(stream(), media_type="application/zip", background=BackgroundTask(release),
                                 headers={"Content-Disposition": f'attachment; filename="{oid}.zarr.zip"'})
