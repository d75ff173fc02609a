"""``POST /v1/truth`` of the simulated dome: the simulator's ground-truth image for a render request.

The dashboard's "compare with truth" (through the gateway's proxy, ``/api/dome/v1/truth``). The truth
renderer (``lightdome sim truth``, Open3D) runs in a subprocess, so the dome's camera keeps its timing, one
at a time (a second request meanwhile gets 503 with ``Retry-After``) and for at most
``truth_timeout_s`` (504 beyond). The scenes it may render are the simulator's built-ins, its shipped scene
files and the dome's own ``--scene`` (:func:`truth_scenes`), by name: never a path the caller names.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException, Query
from fastapi.responses import JSONResponse, Response
from prometheus_client import CollectorRegistry, Histogram
from pydantic import BaseModel, ConfigDict, Field

from lightdome.models.api import error_responses
from lightdome.models.render_request import RenderRequest


class TruthRequest(BaseModel):
    """Body of ``POST /v1/truth`` (the dome; ``/api/dome/v1/truth`` through the gateway): a render request
    and the scene to render it from."""

    model_config = ConfigDict(extra="forbid")
    scene: str | None = Field(None, description="built-in scene name; default: the dome's scene")
    request: RenderRequest


def truth_scenes(configured: str | None) -> dict[str, str]:
    """Scenes ``POST /v1/truth`` renders: name -> the ``--scene`` argument. The built-ins, the shipped scene
    files (by their absolute path) and the dome's own ``--scene``; nothing else."""
    from lightdome.sim.scoring import SimTruth

    return SimTruth().scenes(configured)


def add_truth_route(app: FastAPI, settings, auth, registry: CollectorRegistry) -> None:
    """Add ``POST /v1/truth`` to the dome's ``app`` (``settings``: its DomeSettings, ``auth``: its token
    dependency); render times go to ``lightdome_dome_truth_seconds`` in ``registry``."""
    lock = asyncio.Semaphore(1)  # one truth render at a time; the dashboard coalesces anyway
    seconds = Histogram("lightdome_dome_truth_seconds", "ground-truth renders (POST /v1/truth), subprocess "
                        "start to PNG", registry=registry, buckets=(0.5, 1, 2, 5, 10, 30, 60, 120))

    @app.post("/v1/truth", tags=["truth"], dependencies=[Depends(auth)], response_class=Response,
              responses={200: {"content": {"image/png": {}}, "description": "the ground-truth image"},
                         **error_responses(401, 422, 502, 503, 504,
                                           e422="invalid request, or a scene that is not one of the names "
                                                "offered (never a path)",
                                           e502="the ground-truth renderer failed",
                                           e503="a ground-truth render is already running (Retry-After)",
                                           e504="the ground-truth render took longer than truth_timeout_s")})
    async def truth(body: TruthRequest,
                    alpha: bool = Query(False, description="RGBA PNG: alpha 255 on the object's pixels, 0 "
                                                           "elsewhere (the render service's ?alpha=true)")):
        """The simulator's exact image for a render request (``lightdome sim truth``), PNG; ``?alpha=true``:
        RGBA with alpha 255 on the object's pixels and 0 elsewhere (``--alpha``), as the render service's."""
        scenes = truth_scenes(settings.scene)
        scene = body.scene or settings.scene
        scene_arg = scenes.get(scene)
        if scene_arg is None:  # never a path: the answer must not tell which files the dome can see
            raise HTTPException(422, f"unknown scene {scene!r}: use one of {', '.join(sorted(scenes))}")
        if lock.locked():
            return JSONResponse({"detail": "a ground-truth render is already running; retry shortly"},
                                status_code=503, headers={"Retry-After": "1"})
        async with lock:
            t0 = time.perf_counter()
            result = await _run_truth(settings, scene_arg, body.request, alpha)
            seconds.observe(time.perf_counter() - t0)
        return result


def _error(status_code: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status_code)


async def _run_truth(settings, scene: str, req: RenderRequest, alpha: bool = False) -> Response:
    """Run the truth renderer (``settings.truth_command``) in a subprocess, at most
    ``settings.truth_timeout_s``; ``alpha``: an RGBA PNG with the object's coverage (``--alpha``)."""
    with tempfile.TemporaryDirectory(prefix="lightdome-truth-") as tmp:
        req_path, out_path = Path(tmp) / "request.json", Path(tmp) / "truth.png"
        req_path.write_text(req.model_dump_json())
        argv = [*settings.truth_command, "--scene", scene, "--request", str(req_path), "-o", str(out_path),
                *(["--alpha"] if alpha else [])]
        try:
            proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE,
                                                        stderr=asyncio.subprocess.PIPE)
        except OSError as exc:
            return _error(502, f"cannot start the ground-truth renderer {argv[0]!r}: {exc}")
        try:
            _, err = await asyncio.wait_for(proc.communicate(), settings.truth_timeout_s)
        except TimeoutError:
            proc.kill()
            await proc.wait()
            return _error(504, f"the ground-truth render took longer than {settings.truth_timeout_s} s")
        except asyncio.CancelledError:  # the client went away: never leave the renderer running
            proc.kill()
            await proc.wait()
            raise
        if proc.returncode != 0 or not out_path.is_file():
            msg = err.decode(errors="replace").strip().splitlines()
            reason = msg[-1] if msg else f"exit status {proc.returncode}"
            code = 422 if proc.returncode == 2 else 502  # typer's usage errors exit 2
            return _error(code, f"ground-truth render failed: {reason}")
        return Response(out_path.read_bytes(), media_type="image/png")
