"""``POST /api/process``: a finished capture session becomes a processing job on the job API.

The gateway knows where the BTF stores live (``--objects-dir``), so the dashboard names only the session
and the object. It only composes: it asks the rig service for the session and posts a job request naming
the session's capture store (whose own range scan and scan truth the job reads: ``scan`` null) and the
object's store ``<objects>/<object>.zarr`` to the job API, whose answer it passes on. It writes no file and
reads no store; the job API checks the inputs (400), an existing store without ``replace`` and a second job
for one object (409).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import httpx
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lightdome.common.security import validate_name
from lightdome.models.api import json_body, validation_detail
from lightdome.models.jobs import JobStatus
from lightdome.web.proxy import error
from lightdome.web.settings import GatewaySettings


class ProcessRequest(BaseModel):
    """Body of ``POST /api/process``: process a finished capture session into an object's BTF store."""

    model_config = ConfigDict(extra="forbid")
    session: str = Field(..., description="capture session name (as the rig service knows it)")
    object: str | None = Field(None, description="object name; default: the session name")
    params: dict | None = Field(None, description="pipeline parameters (PipelineParams); default: defaults")
    replace: bool = Field(False, description="replace the object's existing BTF store (409 without it); the "
                                             "old store stays until the new one is complete")


def add_process_route(app: FastAPI, settings: GatewaySettings, check_token: Callable[[Request], None]) -> None:
    """Add ``POST /api/process``; ``check_token`` raises 401 unless the request's bearer token is right."""

    # the job API's answer is passed on as it came (202 with the job's status, or its error)
    @app.post("/api/process", tags=["dashboard"], openapi_extra=json_body(ProcessRequest), status_code=202,
              response_model=JobStatus)
    async def process(request: Request):
        """Submit a processing job for a capture session: the gateway knows where stores live, so the
        dashboard names only the session and the object. Needs the token (forwarded to the job API).

        The session must have finished with success (409 otherwise); the job reads the range scan the
        session took from its capture store. The job API's answer is passed on: 202 with the job's status,
        400 where the capture holds no scan, 409 where the object exists (without ``replace``) or a job is
        writing it. The gateway writes nothing."""
        check_token(request)
        try:
            body = ProcessRequest.model_validate_json(await request.body())
            validate_name(body.session, "session name")
            obj = validate_name(body.object or body.session, "object name")
        except ValidationError as exc:
            return JSONResponse({"detail": validation_detail(exc)}, status_code=422)
        except ValueError as exc:
            return error(422, str(exc))
        urls = settings.backend_urls()
        if urls["rig"] is None or urls["jobs"] is None:
            return error(503, "processing needs both the rig service and the job API configured")
        if settings.objects_dir is None:
            return error(503, "the gateway has no --objects-dir, so it cannot name the BTF store")
        client: httpx.AsyncClient = request.app.state.client
        auth = {"authorization": request.headers["authorization"]} if "authorization" in request.headers else {}
        try:
            r = await client.get(f"{urls['rig']}/v1/sessions/{body.session}")
        except httpx.HTTPError as exc:
            return error(502, f"the rig service is not reachable: {exc!r}", "rig")
        if r.status_code != 200:
            return JSONResponse(r.json() if "json" in r.headers.get("content-type", "") else
                                {"detail": r.text}, status_code=r.status_code)
        info = r.json()
        if info.get("exit_status") not in (None, "success") or info.get("state") != "finished":
            return error(409, f"session {body.session!r} is {info.get('state')}"
                              f"{' (' + str(info.get('exit_status')) + ')' if info.get('exit_status') else ''}; "
                              "only a session that finished with success can be processed")
        out = Path(settings.objects_dir) / f"{obj}.zarr"
        # the job API checks the rest (the capture holds a scan, out is free or replace, one job per
        # object) and answers for it: 400, 409 or 202 are passed on as they came
        job = job_request_for(info, str(out), body.params, body.replace)
        try:
            jr = await client.post(f"{urls['jobs']}/v1/jobs", json=job, headers=auth)
        except httpx.HTTPError as exc:
            return error(502, f"the job API is not reachable: {exc!r}", "jobs")
        return Response(jr.content, status_code=jr.status_code,
                        media_type=jr.headers.get("content-type", "application/json"))


def job_request_for(session: dict, out: str, params: dict | None, replace: bool = False) -> dict:
    """The job API's JobRequest for a finished capture session (SessionInfo of the rig service): its
    capture store with the range scan the session took (``scan`` null: the job reads it from the capture,
    its truth from the capture's attribute ``scan_truth``)."""
    job = {"capture": session["store"], "scan": None, "out": out}
    if replace:
        job["replace"] = True
    if params:
        job["params"] = params
    return job
