"""What every HTTP service answers on an error, and the ``responses=`` entries that put it in OpenAPI.

Errors are JSON ``{"detail": "..."}`` (the gateway adds ``"service"``: which backend). FastAPI's own
request validation answers 422 with ``detail`` a list of pydantic errors; a service's checks (a soft
limit, a bad name) answer 422 with a sentence, so ``detail`` is either.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import BaseModel, Field, ValidationError


class ErrorResponse(BaseModel):
    """The body of every 4xx/5xx answer."""

    detail: str | list[dict[str, Any]] = Field(
        ..., description="what went wrong: a sentence, or FastAPI's list of validation errors")
    service: str | None = Field(None, description="gateway only: the backend the error is about")


# What each status code means across the services (docs/rig.md, docs/dashboard.md).
STATUS_MEANING = {
    400: "bad request: a Host this service does not answer to, or input that cannot work",
    401: "no or a wrong bearer token",
    403: "cross-origin request refused",
    404: "no such thing",
    409: "conflicts with the current state",
    413: "request body too large",
    415: "a state-changing request with a form or text/plain body and no token",
    422: "invalid input",
    502: "a backend cannot be reached",
    503: "not available now",
    504: "no answer in time",
}


def error_responses(*codes: int, **meanings: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: each code with :class:`ErrorResponse` and a description; a keyword
    ``e409="a session is active"`` overrides the description of that code."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        out[code] = {"model": ErrorResponse,
                     "description": meanings.get(f"e{code}", STATUS_MEANING.get(code, "error"))}
    return out


def validation_detail(exc: ValidationError) -> list[dict[str, Any]]:
    """A pydantic error as the ``detail`` list FastAPI answers; without the inputs when they are not text
    (bytes that are not UTF-8 cannot go into JSON)."""
    try:
        return json.loads(exc.json(include_url=False))
    except ValueError:
        return json.loads(exc.json(include_url=False, include_input=False))


_BODY_MODELS: dict[str, type[BaseModel]] = {}


def json_body(model: type[BaseModel]) -> dict[str, Any]:
    """``openapi_extra=`` for a route that reads and validates its JSON body itself (so the Guard's checks
    come first): the OpenAPI still says what the body is. :func:`document_errors` adds the schema."""
    _BODY_MODELS[model.__name__] = model
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def _add_body_model(schemas: dict[str, Any], op: dict[str, Any]) -> None:
    """The component schema (and its definitions) of a body declared with :func:`json_body`."""
    body = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
    name = body.get("$ref", "").rpartition("/")[2]
    if name in _BODY_MODELS and name not in schemas:
        schema = _BODY_MODELS[name].model_json_schema(ref_template="#/components/schemas/{model}")
        for sub, sub_schema in schema.pop("$defs", {}).items():
            schemas.setdefault(sub, sub_schema)
        schemas[name] = schema


SAFE_METHODS = ("get", "head", "options")
# What the Guard in front of every service (lightdome.common.security) can answer before a route runs.
GUARD_ANY = (400,)
GUARD_WRITE = (401, 403, 413, 415)


def document_errors(app, *codes: int) -> None:
    """Make ``app``'s OpenAPI document every error a route can answer, with :class:`ErrorResponse`.

    Added to each operation where it has none of its own: the Guard's codes (400; and 401, 403, 413, 415 on
    every method but GET/HEAD/OPTIONS); 404 where the path has parameters; 422 where there is any input
    (replacing FastAPI's ``HTTPValidationError``, as a service's own 422 carries a sentence); and ``codes``
    (what the service's routes answer: 409, 503 ...) on all. Applied to the generated document,
    so every route counts, whenever it was added.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            _add_errors(build(), codes)
        return app.openapi_schema

    app.openapi = openapi


def _add_errors(doc: dict[str, Any], codes: tuple[int, ...]) -> None:
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas.setdefault("ErrorResponse", ErrorResponse.model_json_schema(ref_template="#/components/schemas/{model}"))
    ref = {"$ref": "#/components/schemas/ErrorResponse"}
    for path, item in doc.get("paths", {}).items():
        for method, op in item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            _add_body_model(schemas, op)
            write = method not in SAFE_METHODS
            wanted = [*GUARD_ANY, *(GUARD_WRITE if write else ()), *codes]
            if "{" in path:
                wanted.append(404)
            if op.get("parameters") or op.get("requestBody"):
                wanted.append(422)
            responses = op["responses"]
            for code in wanted:
                responses.setdefault(str(code), {"description": STATUS_MEANING.get(code, "error"),
                                                 "content": {"application/json": {"schema": ref}}})
            v422 = responses.get("422", {}).get("content", {}).get("application/json", {})
            if v422.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
                v422["schema"] = ref  # a service's own 422 says what is wrong in a sentence


__all__ = ["ErrorResponse", "error_responses", "document_errors", "json_body", "validation_detail",
           "STATUS_MEANING"]
