"""``POST /api/truth`` (simulated mode only): the simulator's ground-truth image for a render request.

The truth renderer (``lightdome sim truth``, which needs Open3D) runs in a subprocess, one at a time
(a second request meanwhile gets 503 with ``Retry-After``); the scenes it may render are the truth
plug-in's and the gateway's own ``--scene`` (:func:`truth_scenes`), never a path the caller names.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lightdome.models.api import error_responses, json_body, validation_detail
from lightdome.models.render_request import RenderRequest
from lightdome.web.proxy import GatewayMetrics, error
from lightdome.web.settings import GatewaySettings


class TruthRequest(BaseModel):
    """Body of ``POST /api/truth``: a render request and the scene to render it from."""

    model_config = ConfigDict(extra="forbid")
    scene: str | None = Field(None, description="built-in scene name; default: the dome's scene")
    request: RenderRequest


def add_truth_route(app: FastAPI, settings: GatewaySettings, metrics: GatewayMetrics) -> None:
    """Add ``POST /api/truth``; its render times go to ``metrics.truth_seconds``."""
    truth_lock = asyncio.Semaphore(1)  # one truth render at a time; the dashboard coalesces anyway

    @app.post("/api/truth", tags=["dashboard"], response_class=Response, openapi_extra=json_body(TruthRequest),
              responses={200: {"content": {"image/png": {}}},
                         **error_responses(404, 422, 503, e404="the gateway is in hardware mode",
                                           e503="a ground-truth render is already running (Retry-After)")})
    async def truth(request: Request, alpha: bool = False):
        """The simulator's exact image for a render request (``lightdome sim truth``), PNG; ``?alpha=true``:
        RGBA with alpha 255 on the object's pixels and 0 elsewhere (``--alpha``), as the render service's."""
        if settings.mode != "sim":
            return error(404, "ground truth exists only on the simulated dome (gateway mode is hardware)")
        try:
            body = TruthRequest.model_validate_json(await request.body())
        except ValidationError as exc:
            return JSONResponse({"detail": validation_detail(exc)}, status_code=422)
        scene = body.scene or settings.scene
        if scene is None:
            return error(422, "no scene given and the gateway has no default scene (--scene)")
        scene_arg = truth_scenes(settings.scene).get(scene)
        if scene_arg is None:  # never a path: the answer must not tell which files the gateway can see
            return error(422, f"unknown scene {scene!r}: use one of "
                              f"{', '.join(sorted(truth_scenes(settings.scene)))}")
        if truth_lock.locked():
            return JSONResponse({"detail": "a ground-truth render is already running; retry shortly"},
                                status_code=503, headers={"Retry-After": "1"})
        async with truth_lock:
            t0 = time.perf_counter()
            result = await _run_truth(settings, scene_arg, body.request, alpha)
            metrics.truth_seconds.observe(time.perf_counter() - t0)
        return result


def truth_scenes(configured: str | None) -> dict[str, str]:
    """Scenes ``/api/truth`` renders: name -> the ``--scene`` argument. The truth plug-in's (the simulator's
    built-ins and shipped scene files, by their absolute path) and the gateway's own ``--scene``; nothing
    else. Without a truth plug-in, only the gateway's own."""
    from lightdome.models.truth import truth_plugin

    plugin = truth_plugin()
    if plugin is not None:
        return plugin.scenes(configured)
    return {configured: configured} if configured else {}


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
            return error(503, f"cannot start the ground-truth renderer {argv[0]!r}: {exc}")
        try:
            _, err = await asyncio.wait_for(proc.communicate(), settings.truth_timeout_s)
        except TimeoutError:
            proc.kill()
            await proc.wait()
            return error(504, f"the ground-truth render took longer than {settings.truth_timeout_s} s")
        if proc.returncode != 0 or not out_path.is_file():
            msg = err.decode(errors="replace").strip().splitlines()
            reason = msg[-1] if msg else f"exit status {proc.returncode}"
            code = 422 if proc.returncode == 2 else 502  # typer's usage errors exit 2
            return error(code, f"ground-truth render failed: {reason}")
        return Response(out_path.read_bytes(), media_type="image/png")
