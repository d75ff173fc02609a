"""What every HTTP service answers on an error, and the ``responses=`` entries that put it in OpenAPI.

Errors are JSON ``{"detail": "..."}`` (the gateway adds ``"service"``: which backend). FastAPI's own
request validation answers 422 with ``detail`` a list of pydantic errors; a service's checks (a soft
limit, a bad name) answer 422 with a sentence, so ``detail`` is either.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class ErrorResponse(BaseModel):
    """The body of every 4xx/5xx answer."""

    detail: str | list[dict[str, Any]] = Field(
        ..., description="what went wrong: a sentence, or FastAPI's list of validation errors")
    service: str | None = Field(None, description="gateway only: the backend the error is about")


# What each status code means across the services (docs/rig.md, docs/dashboard.md).
STATUS_MEANING = {
    401: "no or a wrong bearer token",
    404: "no such thing",
    409: "conflicts with the current state",
    413: "request body too large",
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


__all__ = ["ErrorResponse", "error_responses", "STATUS_MEANING"]
