"""The real services' OpenAPI documents, built in process with their ``create_app`` factories (the ones
``lightdome schemas`` uses: building an app touches no hardware), and path matching against them."""

from __future__ import annotations

import functools
import re

from lightdome import schemagen

# The dashboard's and the stand-ins' names for the services -> (contract module, app name in APPS).
SERVICES = {
    "rig": ("lightdome.rig.contract", "rig"),
    "jobs": ("lightdome.pipeline.contract", "pipeline"),
    "render": ("lightdome.render.contract", "render"),
    "dome": ("lightdome.sim.contract", "sim-dome"),  # /api/dome/ on a gateway in simulated mode
    "gateway": ("lightdome.web.contract", "web"),
}
METHODS = ("get", "post", "put", "patch", "delete")


@functools.cache
def app(service: str):
    import importlib

    module, name = SERVICES[service]
    return schemagen._load(importlib.import_module(module).APPS[name])()


@functools.cache
def openapi(service: str) -> dict:
    return app(service).openapi()


def operations(service: str) -> dict[str, set[str]]:
    """Path template -> upper-case methods, from the service's OpenAPI document."""
    return {path: {m.upper() for m in item if m in METHODS} for path, item in openapi(service)["paths"].items()}


def template_regex(template: str) -> re.Pattern:
    """``/v1/sessions/{name}`` -> a regex matching concrete paths (one segment per parameter)."""
    parts = re.split(r"(\{[^}]+\})", template)
    return re.compile("^" + "".join("[^/]+" if p.startswith("{") else re.escape(p) for p in parts) + "$")


def match(service: str, path: str) -> tuple[str, set[str]] | None:
    """The service's path template that ``path`` (concrete) falls under, and its methods; None if none.
    A literal template wins over one with parameters (``/v1/plans/estimate`` over ``/v1/plans/{name}``)."""
    hits = [(t, ms) for t, ms in operations(service).items() if template_regex(t).match(path)]
    hits.sort(key=lambda h: h[0].count("{"))
    return hits[0] if hits else None


def normalise(template: str) -> str:
    """``/v1/jobs/{jid}`` and ``/v1/jobs/{job_id}`` are the same route."""
    return re.sub(r"\{[^}]+\}", "{}", template)


def response_schema(service: str, path: str, method: str) -> dict:
    """The 2xx JSON schema of an operation (with $refs), as the OpenAPI document states it."""
    op = openapi(service)["paths"][path][method.lower()]
    for code, resp in op["responses"].items():
        if code.startswith("2"):
            return resp.get("content", {}).get("application/json", {}).get("schema", {})
    return {}
