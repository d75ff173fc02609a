"""The gateway's reverse proxy: ``/api/{rig,jobs,render}/*`` (and ``/api/dome/*`` in simulated mode)
forwarded with httpx to the backends.

Responses (SSE streams included) are streamed through unbuffered; hop-by-hop headers (RFC 9110 §7.6.1)
are dropped both ways, every other header reaches the page. A kept-alive connection that the backend
closed as the gateway sent on it makes an idempotent request (GET, HEAD) go again once. When a backend is
unset the answer is 503, when it cannot be reached 502, when it is too slow 504 -- always JSON with a
``detail`` (:func:`error`) that says which service and why; each upstream error is logged and counted.

Here too: the gateway's Prometheus metrics (:class:`GatewayMetrics`) and its shared httpx client
(:func:`make_client`).
"""

from __future__ import annotations

import logging
import time

import httpx
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, StreamingResponse
from prometheus_client import CollectorRegistry, Counter, Histogram
from starlette.background import BackgroundTask

from lightdome.web.settings import BACKENDS, SIM_ONLY_BACKENDS, GatewaySettings

log = logging.getLogger("lightdome.web")

# Hop-by-hop headers (RFC 9110 §7.6.1) are never forwarded; host is set by httpx for the backend.
HOP_BY_HOP = {"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
              "transfer-encoding", "upgrade", "host"}


class GatewayMetrics:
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


def error(status_code: int, detail: str, backend: str | None = None) -> JSONResponse:
    """The gateway's error answer: ``{"detail": ..., "service": backend}`` (``service`` only when given)."""
    body = {"detail": detail}
    if backend:
        body["service"] = backend
    return JSONResponse(body, status_code=status_code)


def make_client(settings: GatewaySettings) -> httpx.AsyncClient:
    """The one httpx client of a gateway app, for the proxy and the gateway's own calls to the backends."""
    # Pool limits generous enough for several long-lived SSE streams plus ordinary calls.
    return httpx.AsyncClient(
        timeout=httpx.Timeout(settings.read_timeout_s, connect=settings.connect_timeout_s),
        # idle connections are dropped after 15 s, before the backends' keep-alive (KEEP_ALIVE_S, 30 s) ends
        limits=httpx.Limits(max_connections=200, max_keepalive_connections=20, keepalive_expiry=15.0),
        follow_redirects=False)


def add_proxy_routes(app: FastAPI, settings: GatewaySettings, metrics: GatewayMetrics) -> None:
    """Route ``/api/{backend}/{path}`` to the backend, and answer 404 for any other ``/api/...`` path.

    Added after the gateway's own ``/api/...`` routes, which thus take precedence."""

    @app.api_route("/api/{backend}/{path:path}",
                   methods=["GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "HEAD"],
                   tags=["proxy"], include_in_schema=False)
    async def proxy(backend: str, path: str, request: Request):
        urls = settings.backend_urls()
        if backend in SIM_ONLY_BACKENDS and backend not in urls:
            return error(404, f"the {backend} service exists only on the simulated dome (gateway mode is "
                              f"{settings.mode}): no /api/{backend}/ here", backend)
        if backend not in BACKENDS:
            return error(404, f"unknown service {backend!r}; the gateway fronts {', '.join(urls)}")
        base = urls[backend]
        if base is None:
            metrics.upstream_errors.labels(backend, "not_configured").inc()
            return error(503, f"the {backend} service is not configured on this gateway", backend)
        client: httpx.AsyncClient = request.app.state.client
        headers = [(k, v) for k, v in request.headers.items() if k.lower() not in HOP_BY_HOP]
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
            return error(400, f"invalid path /api/{backend}/{path!r}: {exc}", backend)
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
                return error(502, f"the {backend} service is not reachable at {base} "
                                  f"({err.__class__.__name__}); is it running?", backend)
            if kind == "timeout":
                return error(504, f"the {backend} service at {base} did not answer in time", backend)
            return error(502, f"the {backend} service at {base} failed: {err!r}", backend)
        elapsed = time.perf_counter() - t0
        metrics.latency.labels(backend).observe(elapsed)
        metrics.requests.labels(backend, str(resp.status_code)).inc()
        if backend == "render" and request.method == "POST" and path.endswith("/renders"):
            metrics.render_seconds.labels(str(resp.status_code)).observe(elapsed)
        # one structured line per proxied request (the uvicorn access log is off)
        log.info("proxy", extra={"fields": {"backend": backend, "method": request.method, "path": f"/{path}",
                                            "status": resp.status_code, "ms": round(elapsed * 1000, 1)}})
        out_headers = {k: v for k, v in resp.headers.items() if k.lower() not in HOP_BY_HOP}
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
        return error(404, f"no such API path /api/{rest}; services: {', '.join(settings.backend_urls())}")
