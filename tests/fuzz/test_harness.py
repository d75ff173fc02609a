"""The fuzz harness itself: a route that fails on some input and one with an undocumented status are found
(so a clean run of tests/fuzz means something)."""

from __future__ import annotations

from fastapi import FastAPI, Query
from fastapi.responses import JSONResponse

from tests.fuzz.harness import fuzz


def test_the_harness_finds_a_server_error_and_an_undocumented_status():
    app = FastAPI()

    @app.get("/half")
    def half(n: int = Query(..., ge=0, le=10)) -> dict:
        if n > 5:
            raise RuntimeError("too big")
        return {"n": n}

    @app.get("/teapot")
    def teapot():
        return JSONResponse({"detail": "short and stout"}, status_code=418)

    found = fuzz(app, headers={}, max_examples=20)
    assert any(op == "GET /half" and what.startswith("500") for op, what in found.failures), found.report()
    assert any(op == "GET /teapot" and "418" in what for op, what in found.failures), found.report()
