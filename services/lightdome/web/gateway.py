"""The web gateway: one origin for the dashboard and every backend.

``/api/rig/*``, ``/api/jobs/*`` and ``/api/render/*`` are reverse-proxied with httpx to the rig service,
the job API and the render service; responses (SSE streams included) are streamed through unbuffered.
The browser only ever talks to this origin, so no CORS is needed: every response header of a backend but
the hop-by-hop ones reaches the page (the render service's ``X-Lightdome-Coverage`` included). When a
backend is unset the answer is 503, when it cannot be reached 502, when it is too slow 504 -- always JSON
with a ``detail`` that says which service and why, so the dashboard can show it.

Besides the proxy: ``/healthz`` (this gateway plus every backend's ``/healthz``), ``/metrics``
(Prometheus), ``/api/config`` (what the dashboard needs to know), ``/api/auth/check`` (is this token
right?) and, in simulated mode, ``POST /api/truth`` (the simulator's ground-truth image for a render
request). Everything else is the dashboard's static files from ``web/``.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import tempfile
import time
from contextlib import asynccontextmanager
from pathlib import Path

import httpx
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from prometheus_client import CollectorRegistry, Counter, Histogram
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.background import BackgroundTask

from lightdome.common.observability import JsonFormatter, mount_metrics  # noqa: F401 (web/cli.py)
from lightdome.common.security import install_guard, validate_name
from lightdome.models.api import document_errors, error_responses, json_body, validation_detail
from lightdome.models.gateway import AuthCheck, QualityPictures
from lightdome.models.render_request import RenderRequest
from lightdome.models.truth import scan_truth_path
from lightdome.web.settings import BACKENDS, GatewaySettings

log = logging.getLogger("lightdome.web")

# Hop-by-hop headers (RFC 9110 §7.6.1) are never forwarded; host is set by httpx for the backend.
_HOP_BY_HOP = {"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
               "transfer-encoding", "upgrade", "host"}


class TruthRequest(BaseModel):
    """Body of ``POST /api/truth``: a render request and the scene to render it from."""

    model_config = ConfigDict(extra="forbid")
    scene: str | None = Field(None, description="built-in scene name; default: the dome's scene")
    request: RenderRequest


class ProcessRequest(BaseModel):
    """Body of ``POST /api/process``: process a finished capture session into an object's BTF store."""

    model_config = ConfigDict(extra="forbid")
    session: str = Field(..., description="capture session name (as the rig service knows it)")
    object: str | None = Field(None, description="object name; default: the session name")
    params: dict | None = Field(None, description="pipeline parameters (PipelineParams); default: defaults")
    replace: bool = Field(False, description="replace the object's existing BTF store (409 without it); the "
                                             "old store stays until the new one is complete")


class BackendHealth(BaseModel):
    url: str | None
    ok: bool
    status_code: int | None = None
    detail: str | None = None
    latency_ms: float | None = None


class GatewayHealth(BaseModel):
    service: str = "web"
    status: str = Field(..., description="'ok' when every backend answers, else 'degraded'")
    mode: str
    backends: dict[str, BackendHealth]


class GatewayConfig(BaseModel):
    """What the dashboard asks the gateway at start-up."""

    mode: str
    scene: str | None
    token_required: bool
    backends: dict[str, bool] = Field(..., description="backend name -> configured")
    truth_available: bool


class _Metrics:
    """Per-app registry, so several gateways (tests) never share counters."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("lightdome_gateway_requests_total", "proxied requests",
                                ["backend", "status"], registry=self.registry)
        self.upstream_errors = Counter("lightdome_gateway_upstream_errors_total",
                                       "requests that got no answer from a backend",
                                       ["backend", "kind"], registry=self.registry)
        self.latency = Histogram("lightdome_gateway_upstream_seconds",
                                 "time to the backend's response headers", ["backend"],
                                 registry=self.registry)
        self.render_seconds = Histogram("lightdome_gateway_render_seconds",
                                        "render requests (POST /api/render/v1/objects/{id}/renders) to the "
                                        "image's headers", ["status"], registry=self.registry,
                                        buckets=(0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30))
        self.truth_seconds = Histogram("lightdome_gateway_truth_seconds", "ground-truth render time",
                                       registry=self.registry)


def _error(status_code: int, detail: str, backend: str | None = None) -> JSONResponse:
    body = {"detail": detail}
    if backend:
        body["service"] = backend
    return JSONResponse(body, status_code=status_code)


def create_app(settings: GatewaySettings | None = None) -> FastAPI:
    """Build the gateway app. Backends are reached lazily, so it starts even when they are down."""
    settings = settings or GatewaySettings()
    metrics = _Metrics()
    truth_lock = asyncio.Semaphore(1)  # one truth render at a time; the dashboard coalesces anyway

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Pool limits generous enough for several long-lived SSE streams plus ordinary calls.
        app.state.client = httpx.AsyncClient(
            timeout=httpx.Timeout(settings.read_timeout_s, connect=settings.connect_timeout_s),
            # idle connections are dropped after 15 s, before the backends' keep-alive (KEEP_ALIVE_S, 30 s) ends
            limits=httpx.Limits(max_connections=200, max_keepalive_connections=20, keepalive_expiry=15.0),
            follow_redirects=False)
        try:
            yield
        finally:
            await app.state.client.aclose()

    app = FastAPI(title="lightdome web gateway", version="1", lifespan=lifespan,
                  description=__doc__.split("\n\n")[0])
    install_guard(app, settings)  # Host, token, Origin and body size, before any body is read
    document_errors(app, 502, 503, 504)  # every status a route can answer, in the OpenAPI
    app.state.settings = settings

    # ----------------------------------------------------------------- health, metrics, config
    async def _probe(client: httpx.AsyncClient, name: str, base: str | None) -> BackendHealth:
        if base is None:
            return BackendHealth(url=None, ok=False, detail=f"{name} service is not configured")
        t0 = time.perf_counter()
        try:
            r = await client.get(base + "/healthz", timeout=settings.health_timeout_s)
        except httpx.HTTPError as exc:
            return BackendHealth(url=base, ok=False, detail=f"{name} service unreachable: {exc!r}")
        ms = (time.perf_counter() - t0) * 1000
        ok = r.status_code == 200
        if ok:  # services answer 200 with {"ok": false, ...} while they cannot work (e.g. no servo bus)
            try:
                body = r.json()
                ok = not (isinstance(body, dict) and (body.get("ok") is False or body.get("status") == "error"))
            except ValueError:
                pass
        return BackendHealth(url=base, ok=ok, status_code=r.status_code, latency_ms=round(ms, 1),
                             detail=None if ok else r.text[:300])

    @app.get("/healthz", response_model=GatewayHealth, tags=["ops"])
    async def healthz(request: Request, require: str | None = None):
        """This gateway is up; with every backend's health. ``?require=all``: 503 unless all are ok."""
        client: httpx.AsyncClient = request.app.state.client
        urls = settings.backend_urls()
        if settings.mode == "sim" and settings.dome_url:  # the simulated dome: not proxied, but watched
            urls["dome"] = settings.dome_url
        results = await asyncio.gather(*(_probe(client, n, u) for n, u in urls.items()))
        backends = dict(zip(urls, results, strict=True))
        ok = all(b.ok for b in backends.values())
        body = GatewayHealth(status="ok" if ok else "degraded", mode=settings.mode, backends=backends)
        code = 503 if (require == "all" and not ok) else 200
        return JSONResponse(body.model_dump(), status_code=code)

    mount_metrics(app, metrics.registry,
                  "Prometheus text format: proxied requests, upstream errors and latency, truth renders.")

    @app.get("/api/config", response_model=GatewayConfig, tags=["dashboard"])
    async def config():
        """Mode, scene and which backends exist; the dashboard reads it once at start."""
        return GatewayConfig(mode=settings.mode, scene=settings.scene,
                             token_required=settings.token is not None,
                             backends={k: v is not None for k, v in settings.backend_urls().items()},
                             truth_available=settings.mode == "sim")

    def _check_token(request: Request) -> None:
        """HTTPException 401 unless the bearer token is right (or none is needed)."""
        if settings.token is None:
            return
        auth = request.headers.get("authorization", "")
        scheme, _, cred = auth.partition(" ")
        if scheme.lower() != "bearer" or not cred:
            raise HTTPException(401, "this action needs a bearer token", headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(cred.encode(), settings.token.encode()):
            raise HTTPException(401, "wrong token", headers={"WWW-Authenticate": "Bearer"})

    @app.get("/api/auth/check", tags=["dashboard"], response_model=AuthCheck, responses=error_responses(401))
    async def auth_check(request: Request):
        """200 when the bearer token is right (or none is needed), 401 otherwise. Used by the prompt."""
        _check_token(request)
        return {"ok": True, "token_required": settings.token is not None}

    # ----------------------------------------------------------------- ground truth (sim mode)
    @app.post("/api/truth", tags=["dashboard"], response_class=Response, openapi_extra=json_body(TruthRequest),
              responses={200: {"content": {"image/png": {}}},
                         **error_responses(404, 422, 503, e404="the gateway is in hardware mode",
                                           e503="a ground-truth render is already running (Retry-After)")})
    async def truth(request: Request, alpha: bool = False):
        """The simulator's exact image for a render request (``lightdome sim truth``), PNG; ``?alpha=true``:
        RGBA with alpha 255 on the object's pixels and 0 elsewhere (``--alpha``), as the render service's."""
        if settings.mode != "sim":
            return _error(404, "ground truth exists only on the simulated dome (gateway mode is hardware)")
        try:
            body = TruthRequest.model_validate_json(await request.body())
        except ValidationError as exc:
            return JSONResponse({"detail": validation_detail(exc)}, status_code=422)
        scene = body.scene or settings.scene
        if scene is None:
            return _error(422, "no scene given and the gateway has no default scene (--scene)")
        scene_arg = truth_scenes(settings.scene).get(scene)
        if scene_arg is None:  # never a path: the answer must not tell which files the gateway can see
            return _error(422, f"unknown scene {scene!r}: use one of "
                               f"{', '.join(sorted(truth_scenes(settings.scene)))}")
        if truth_lock.locked():
            return JSONResponse({"detail": "a ground-truth render is already running; retry shortly"},
                                status_code=503, headers={"Retry-After": "1"})
        async with truth_lock:
            t0 = time.perf_counter()
            result = await _run_truth(settings, scene_arg, body.request, alpha)
            metrics.truth_seconds.observe(time.perf_counter() - t0)
        return result

    # ----------------------------------------------------------------- capture -> job
    @app.post("/api/process", tags=["dashboard"], openapi_extra=json_body(ProcessRequest))
    async def process(request: Request):
        """Submit a processing job for a capture session: the gateway knows where stores live, so the
        dashboard names only the session and the object. Needs the token (forwarded to the job API).

        Nothing is written before the token, the body, the session and the object are checked: the scan
        files are written only when no job is writing that object and, where the object exists, only with
        ``replace``; if the job API then refuses the job, the object's earlier scan files are put back."""
        _check_token(request)
        try:
            body = ProcessRequest.model_validate_json(await request.body())
            validate_name(body.session, "session name")
            obj = validate_name(body.object or body.session, "object name")
        except ValidationError as exc:
            return JSONResponse({"detail": validation_detail(exc)}, status_code=422)
        except ValueError as exc:
            return _error(422, str(exc))
        urls = settings.backend_urls()
        if urls["rig"] is None or urls["jobs"] is None:
            return _error(503, "processing needs both the rig service and the job API configured")
        if settings.objects_dir is None:
            return _error(503, "the gateway has no --objects-dir, so it cannot name the BTF store")
        client: httpx.AsyncClient = request.app.state.client
        auth = {"authorization": request.headers["authorization"]} if "authorization" in request.headers else {}
        try:
            r = await client.get(f"{urls['rig']}/v1/sessions/{body.session}")
        except httpx.HTTPError as exc:
            return _error(502, f"the rig service is not reachable: {exc!r}", "rig")
        if r.status_code != 200:
            return JSONResponse(r.json() if "json" in r.headers.get("content-type", "") else
                                {"detail": r.text}, status_code=r.status_code)
        info = r.json()
        if info.get("exit_status") not in (None, "success") or info.get("state") != "finished":
            return _error(409, f"session {body.session!r} is {info.get('state')}"
                               f"{' (' + str(info.get('exit_status')) + ')' if info.get('exit_status') else ''}; "
                               "only a session that finished with success can be processed")
        objects_dir = Path(settings.objects_dir)
        out = objects_dir / f"{obj}.zarr"
        if (out.exists() or out.is_symlink()) and not body.replace:
            return _error(409, f"object {obj!r} already exists; process with replace to replace it (the old "
                               "store stays until the new one is complete)")
        try:
            jl = await client.get(f"{urls['jobs']}/v1/jobs")
            jobs = jl.json().get("jobs", []) if jl.status_code == 200 else None
        except (httpx.HTTPError, ValueError) as exc:
            return _error(502, f"the job API is not reachable: {exc!r}", "jobs")
        if jobs is None:
            return _error(502, f"the job API answered {jl.status_code} to the job list", "jobs")
        for j in jobs:
            if j.get("state") not in ("succeeded", "failed", "cancelled") and \
                    str(Path((j.get("request") or {}).get("out", "")).resolve()) == str(out.resolve()):
                return _error(409, f"job {j.get('id')} ({j.get('state')}) is writing object {obj!r}; wait "
                                   "for it or cancel it first")
        scan_path = objects_dir / f"{obj}.scan.ply"
        truth_path = scan_truth_path(scan_path)
        kept = await asyncio.to_thread(_set_aside, [scan_path, truth_path])
        try:
            has_scan = await asyncio.to_thread(extract_scan, info["store"], scan_path)
        except Exception as exc:  # the store is unreadable from here: say so, not 500
            await asyncio.to_thread(_put_back, kept)
            return _error(502, f"cannot read the capture store {info['store']!r} of session "
                               f"{body.session!r} from the gateway: {exc}")
        if not has_scan:
            await asyncio.to_thread(_put_back, kept)
            return _error(409, f"session {body.session!r} has no range scan in its capture store")
        if settings.mode == "sim" and settings.dome_url:
            await _write_scan_truth(client, settings.dome_url, scan_path)
        job = job_request_for(info, str(out), str(scan_path), body.params)
        if body.replace:
            job["replace"] = True
        try:
            jr = await client.post(f"{urls['jobs']}/v1/jobs", json=job, headers=auth)
        except httpx.HTTPError as exc:
            await asyncio.to_thread(_put_back, kept)
            return _error(502, f"the job API is not reachable: {exc!r}", "jobs")
        await asyncio.to_thread(_put_back if jr.status_code >= 300 else _drop, kept)
        return Response(jr.content, status_code=jr.status_code,
                        media_type=jr.headers.get("content-type", "application/json"))

    # ----------------------------------------------------------------- quality pictures
    @app.get("/api/quality/{object_id}", tags=["dashboard"], response_model=QualityPictures,
             response_model_exclude_unset=True,
             responses=error_responses(404, 409, 422, 503, e404="no BTF store of that name",
                                       e409="the store cannot be read (being written, or damaged)",
                                       e503="the gateway has no --objects-dir"))
    async def quality(object_id: str):
        """Per-patch data for the quality pictures (residual histogram, rank per patch on the texture
        layout, hemisphere coverage), read from the object's BTF store in --objects-dir."""
        try:
            validate_name(object_id, "object name")
        except ValueError as exc:
            return _error(422, str(exc))
        if settings.objects_dir is None:
            return _error(503, "the gateway has no --objects-dir, so it cannot read BTF stores")
        path = Path(settings.objects_dir) / f"{object_id}.zarr"
        if not path.exists():
            return _error(404, f"no BTF store for object {object_id!r} in {settings.objects_dir}")
        from lightdome.web.quality import quality_pictures

        try:
            return await asyncio.to_thread(quality_pictures, str(path))
        except Exception as exc:  # a store being written or damaged: say which and why
            return _error(409, f"cannot read the BTF store of {object_id!r}: {exc}")

    # ----------------------------------------------------------------- the reverse proxy
    @app.api_route("/api/{backend}/{path:path}",
                   methods=["GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "HEAD"],
                   tags=["proxy"], include_in_schema=False)
    async def proxy(backend: str, path: str, request: Request):
        if backend not in BACKENDS:
            return _error(404, f"unknown service {backend!r}; the gateway fronts {', '.join(BACKENDS)}")
        base = settings.backend_urls()[backend]
        if base is None:
            metrics.upstream_errors.labels(backend, "not_configured").inc()
            return _error(503, f"the {backend} service is not configured on this gateway", backend)
        client: httpx.AsyncClient = request.app.state.client
        headers = [(k, v) for k, v in request.headers.items() if k.lower() not in _HOP_BY_HOP]
        forwarded_for = request.client.host if request.client else ""
        headers.append(("x-forwarded-for", forwarded_for))
        headers.append(("x-forwarded-prefix", f"/api/{backend}"))
        streaming = "text/event-stream" in request.headers.get("accept", "")
        # SSE streams stay open as long as the browser listens: no read timeout for them.
        timeout = httpx.Timeout(None if streaming else settings.read_timeout_s,
                                connect=settings.connect_timeout_s)
        body = await request.body()
        try:
            upstream = client.build_request(request.method, f"{base}/{path}", params=request.query_params,
                                            headers=headers, content=body, timeout=timeout)
        except httpx.InvalidURL as exc:  # e.g. a NUL (%00) in the path
            return _error(400, f"invalid path /api/{backend}/{path!r}: {exc}", backend)
        t0 = time.perf_counter()
        # A kept-alive connection the backend closed as we sent on it: an idempotent request goes again once.
        attempts = 2 if request.method in ("GET", "HEAD") else 1
        for attempt in range(1, attempts + 1):
            try:
                resp = await client.send(upstream, stream=True)
                break
            except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
                kind = "protocol"
                err = exc
            except httpx.ConnectError as exc:
                kind, err = "unreachable", exc
            except httpx.TimeoutException as exc:
                kind, err = "timeout", exc
            except httpx.HTTPError as exc:
                kind, err = "protocol", exc
            retry = kind == "protocol" and attempt < attempts
            log.warning("upstream error", extra={"fields": {
                "backend": backend, "method": request.method, "path": f"/{path}", "kind": kind,
                "error": repr(err), "attempt": attempt, "retrying": retry}})
            metrics.upstream_errors.labels(backend, kind).inc()
            if retry:
                continue
            if kind == "unreachable":
                return _error(502, f"the {backend} service is not reachable at {base} "
                                   f"({err.__class__.__name__}); is it running?", backend)
            if kind == "timeout":
                return _error(504, f"the {backend} service at {base} did not answer in time", backend)
            return _error(502, f"the {backend} service at {base} failed: {err!r}", backend)
        elapsed = time.perf_counter() - t0
        metrics.latency.labels(backend).observe(elapsed)
        metrics.requests.labels(backend, str(resp.status_code)).inc()
        if backend == "render" and request.method == "POST" and path.endswith("/renders"):
            metrics.render_seconds.labels(str(resp.status_code)).observe(elapsed)
        # one structured line per proxied request (the uvicorn access log is off)
        log.info("proxy", extra={"fields": {"backend": backend, "method": request.method, "path": f"/{path}",
                                            "status": resp.status_code, "ms": round(elapsed * 1000, 1)}})
        out_headers = {k: v for k, v in resp.headers.items() if k.lower() not in _HOP_BY_HOP}
        if resp.headers.get("content-type", "").startswith("text/event-stream"):
            out_headers["cache-control"] = "no-cache"
            out_headers["x-accel-buffering"] = "no"  # tell any proxy in front not to buffer SSE
        return StreamingResponse(_relay(resp, backend), status_code=resp.status_code, headers=out_headers,
                                 background=BackgroundTask(resp.aclose))

    async def _relay(resp: httpx.Response, backend: str):
        try:
            async for chunk in resp.aiter_raw():
                yield chunk
        except httpx.HTTPError as exc:  # the backend died mid-stream: end the stream, the client reconnects
            metrics.upstream_errors.labels(backend, "stream_broken").inc()
            log.warning("upstream error", extra={"fields": {"backend": backend, "kind": "stream_broken",
                                                            "error": repr(exc)}})

    @app.api_route("/api/{rest:path}", methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
                   include_in_schema=False)
    async def api_not_found(rest: str):
        return _error(404, f"no such API path /api/{rest}; services: {', '.join(BACKENDS)}")

    # ----------------------------------------------------------------- the dashboard's files
    static_dir = Path(settings.static_dir)
    if (static_dir / "index.html").is_file():
        @app.get("/", include_in_schema=False)
        async def index():
            return FileResponse(static_dir / "index.html", headers={"cache-control": "no-cache"})

        app.mount("/", StaticFiles(directory=static_dir, html=True), name="dashboard")
    else:
        log.warning("dashboard files not found at %s; serving the API only", static_dir)

    return app


def truth_scenes(configured: str | None) -> dict[str, str]:
    """Scenes ``/api/truth`` renders: name -> the ``--scene`` argument. The truth plug-in's (the simulator's
    built-ins and shipped scene files, by their absolute path) and the gateway's own ``--scene``; nothing
    else. Without a truth plug-in, only the gateway's own."""
    from lightdome.models.truth import truth_plugin

    plugin = truth_plugin()
    if plugin is not None:
        return plugin.scenes(configured)
    return {configured: configured} if configured else {}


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


async def _run_truth(settings: GatewaySettings, scene: str, req: RenderRequest, alpha: bool = False) -> Response:
    """Run the simulator's truth renderer in a subprocess (it needs Open3D; keep it out of this process);
    ``alpha``: an RGBA PNG with the object's coverage (``lightdome sim truth --alpha``)."""
    with tempfile.TemporaryDirectory(prefix="lightdome-truth-") as tmp:
        req_path, out_path = Path(tmp) / "request.json", Path(tmp) / "truth.png"
        req_path.write_text(req.model_dump_json())
        argv = [*settings.truth_command, "--scene", scene, "--request", str(req_path), "-o", str(out_path),
                *(["--alpha"] if alpha else [])]
        try:
            proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE,
                                                        stderr=asyncio.subprocess.PIPE)
        except OSError as exc:
            return _error(503, f"cannot start the ground-truth renderer {argv[0]!r}: {exc}")
        try:
            _, err = await asyncio.wait_for(proc.communicate(), settings.truth_timeout_s)
        except TimeoutError:
            proc.kill()
            await proc.wait()
            return _error(504, f"the ground-truth render took longer than {settings.truth_timeout_s} s")
        if proc.returncode != 0 or not out_path.is_file():
            msg = err.decode(errors="replace").strip().splitlines()
            reason = msg[-1] if msg else f"exit status {proc.returncode}"
            code = 422 if proc.returncode == 2 else 502  # typer's usage errors exit 2
            return _error(code, f"ground-truth render failed: {reason}")
        return Response(out_path.read_bytes(), media_type="image/png")
