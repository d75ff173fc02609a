"""``POST /api/process``: a finished capture session becomes a processing job on the job API.

The gateway knows where the BTF stores live (``--objects-dir``), so the dashboard names only the session
and the object. Before the job is submitted the range scan is taken out of the capture store
(:func:`extract_scan`) and written beside the object's store; the object's earlier scan files are set
aside and put back if anything fails, so a refused job leaves them as they were.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from pathlib import Path

import httpx
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lightdome.common.security import validate_name
from lightdome.models.api import json_body, validation_detail
from lightdome.models.jobs import JobStatus
from lightdome.models.truth import scan_truth_path
from lightdome.web.proxy import error
from lightdome.web.settings import GatewaySettings

log = logging.getLogger("lightdome.web")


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

        Nothing is written before the token, the body, the session and the object are checked: the scan
        files are written only when no job is writing that object and, where the object exists, only with
        ``replace``; if the job API then refuses the job, the object's earlier scan files are put back."""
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
        objects_dir = Path(settings.objects_dir)
        out = objects_dir / f"{obj}.zarr"
        if (out.exists() or out.is_symlink()) and not body.replace:
            return error(409, f"object {obj!r} already exists; process with replace to replace it (the old "
                              "store stays until the new one is complete)")
        try:
            jl = await client.get(f"{urls['jobs']}/v1/jobs")
            jobs = jl.json().get("jobs", []) if jl.status_code == 200 else None
        except (httpx.HTTPError, ValueError) as exc:
            return error(502, f"the job API is not reachable: {exc!r}", "jobs")
        if jobs is None:
            return error(502, f"the job API answered {jl.status_code} to the job list", "jobs")
        for j in jobs:
            if j.get("state") not in ("succeeded", "failed", "cancelled") and \
                    str(Path((j.get("request") or {}).get("out", "")).resolve()) == str(out.resolve()):
                return error(409, f"job {j.get('id')} ({j.get('state')}) is writing object {obj!r}; wait "
                                  "for it or cancel it first")
        scan_path = objects_dir / f"{obj}.scan.ply"
        truth_path = scan_truth_path(scan_path)
        kept = await asyncio.to_thread(_set_aside, [scan_path, truth_path])
        try:
            has_scan = await asyncio.to_thread(extract_scan, info["store"], scan_path)
        except Exception as exc:  # the store is unreadable from here: say so, not 500
            await asyncio.to_thread(_put_back, kept)
            return error(502, f"cannot read the capture store {info['store']!r} of session "
                              f"{body.session!r} from the gateway: {exc}")
        if not has_scan:
            await asyncio.to_thread(_put_back, kept)
            return error(409, f"session {body.session!r} has no range scan in its capture store")
        if settings.mode == "sim" and settings.dome_url:
            await _write_scan_truth(client, settings.dome_url, scan_path)
        job = job_request_for(info, str(out), str(scan_path), body.params)
        if body.replace:
            job["replace"] = True
        try:
            jr = await client.post(f"{urls['jobs']}/v1/jobs", json=job, headers=auth)
        except httpx.HTTPError as exc:
            await asyncio.to_thread(_put_back, kept)
            return error(502, f"the job API is not reachable: {exc!r}", "jobs")
        await asyncio.to_thread(_put_back if jr.status_code >= 300 else _drop, kept)
        return Response(jr.content, status_code=jr.status_code,
                        media_type=jr.headers.get("content-type", "application/json"))

def job_request_for(session: dict, out: str, scan: str, params: dict | None) -> dict:
    """The job API's JobRequest for a finished capture session (SessionInfo of the rig service)."""
    job = {"capture": session["store"], "scan": scan, "out": out}
    if params:
        job["params"] = params
    return job


async def _write_scan_truth(client: httpx.AsyncClient, dome_url: str, scan_path: Path) -> None:
    """Simulated dome: put the scanner's true transform beside the scan (``<scan>.truth.json``, as
    ``lightdome sim scan`` does), so the job scores its alignment against it. Best effort."""
    try:
        r = await client.get(f"{dome_url}/v1/scanner/truth", timeout=10)
        if r.status_code == 200:
            scan_truth_path(scan_path).write_text(r.text)
        else:
            log.warning("no scan truth from the dome", extra={"fields": {"status": r.status_code}})
    except httpx.HTTPError as exc:
        log.warning("no scan truth from the dome", extra={"fields": {"error": repr(exc)}})


def _set_aside(paths: list[Path]) -> list[tuple[Path, Path | None]]:
    """Move existing files out of the way (``<name>.prev``) before new ones are written."""
    kept = []
    for p in paths:
        backup = p.with_name(p.name + ".prev")
        if p.exists():
            p.replace(backup)
            kept.append((p, backup))
        else:
            kept.append((p, None))
    return kept


def _put_back(kept: list[tuple[Path, Path | None]]) -> None:
    """Undo :func:`_set_aside`: the files written since go, the earlier ones come back."""
    for p, backup in kept:
        if backup is not None:
            backup.replace(p)
        else:
            p.unlink(missing_ok=True)


def _drop(kept: list[tuple[Path, Path | None]]) -> None:
    for _, backup in kept:
        if backup is not None:
            backup.unlink(missing_ok=True)


def extract_scan(store_url: str, ply_path: Path) -> bool:
    """Write the range scan kept inside a capture store (array ``scan_ply``) to a PLY file for the job.

    False when the session took no scan. The file is written beside the object's store, where every
    worker that reaches the store also reaches it."""
    from lightdome.stores.capture import CaptureStore

    ply = CaptureStore.open(store_url, mode="r").scan()
    if ply is None:
        return False
    ply_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = ply_path.with_suffix(".tmp")
    tmp.write_bytes(ply)
    tmp.replace(ply_path)
    return True
