"""The web gateway: one origin for the dashboard and every backend.

``/api/rig/*``, ``/api/jobs/*`` and ``/api/render/*`` are reverse-proxied to the rig service, the job API
and the render service, and in simulated mode ``/api/dome/*`` to the simulated dome (its ground truth,
``POST /api/dome/v1/truth``; 404 in hardware mode) (:mod:`lightdome.web.proxy`: streaming, hop-by-hop
headers, retries, the JSON errors 502/503/504 that say which service and why). The browser only ever talks
to this origin, so no CORS is needed.

Besides the proxy: ``/healthz`` (this gateway plus every backend's ``/healthz``), ``/metrics``
(Prometheus), ``/api/config`` (what the dashboard needs to know), ``/api/auth/check`` (is this token
right?) and ``POST /api/process`` (:mod:`lightdome.web.process`). Everything else is the dashboard's static files from ``web/``. This module builds the app
(:func:`create_app`) and holds the health, config and auth routes and the static files.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from contextlib import asynccontextmanager
from pathlib import Path

import httpx
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from lightdome.common.observability import JsonFormatter, mount_metrics  # noqa: F401 (web/cli.py)
from lightdome.common.security import install_guard
from lightdome.models.api import document_errors, error_responses
from lightdome.models.gateway import AuthCheck
from lightdome.web.process import ProcessRequest, add_process_route, job_request_for  # noqa: F401
from lightdome.web.proxy import GatewayMetrics, add_proxy_routes, make_client
from lightdome.web.settings import GatewaySettings

log = logging.getLogger("lightdome.web")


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
    truth_available: bool = Field(..., description="simulated mode with a dome: POST /api/dome/v1/truth")


def create_app(settings: GatewaySettings | None = None) -> FastAPI:
    """Build the gateway app. Backends are reached lazily, so it starts even when they are down."""
    settings = settings or GatewaySettings()
    metrics = GatewayMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.client = make_client(settings)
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
        if urls.get("dome", "") is None:  # the simulated dome is watched only where it is configured
            del urls["dome"]
        results = await asyncio.gather(*(_probe(client, n, u) for n, u in urls.items()))
        backends = dict(zip(urls, results, strict=True))
        ok = all(b.ok for b in backends.values())
        body = GatewayHealth(status="ok" if ok else "degraded", mode=settings.mode, backends=backends)
        code = 503 if (require == "all" and not ok) else 200
        return JSONResponse(body.model_dump(), status_code=code)

    mount_metrics(app, metrics.registry,
                  "Prometheus text format: proxied requests, upstream errors and latency, render times.")

    @app.get("/api/config", response_model=GatewayConfig, tags=["dashboard"])
    async def config():
        """Mode, scene and which backends exist; the dashboard reads it once at start."""
        return GatewayConfig(mode=settings.mode, scene=settings.scene,
                             token_required=settings.token is not None,
                             backends={k: v is not None for k, v in settings.backend_urls().items()},
                             truth_available=settings.mode == "sim" and settings.dome_url is not None)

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

    # ----------------------------------------------------------------- capture -> job
    add_process_route(app, settings, _check_token)

    # ----------------------------------------------------------------- the reverse proxy
    add_proxy_routes(app, settings, metrics)  # after the gateway's own /api/... routes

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
