"""The job API: submit, list, status, cancel, retry and an SSE stream of progress events.

Paths: ``POST /v1/jobs`` (token), ``GET /v1/jobs``, ``GET /v1/jobs/{id}``, ``POST /v1/jobs/{id}/cancel``
(token), ``POST /v1/jobs/{id}/retry`` (token), ``GET /v1/jobs/{id}/events`` (SSE), ``GET /healthz``.
"""

from __future__ import annotations

import asyncio
import uuid
from pathlib import Path
from typing import get_args

from fastapi import Depends, FastAPI, HTTPException, Request
from sse_starlette.sse import EventSourceResponse

from lightdome.common.observability import instrument
from lightdome.common.security import install_guard, token_dependency
from lightdome.models.api import document_errors
from lightdome.models.jobs import STAGES, JobList, JobRequest, JobState, JobStatus
from lightdome.pipeline.board import TERMINAL, NotRetryable, OutBusy, open_board
from lightdome.pipeline.settings import PipelineSettings


def _inside(p: Path, root: str) -> bool:
    return p.is_relative_to(Path(root).resolve())


def _check_paths(req: JobRequest, settings: PipelineSettings) -> None:
    """400 with a reason for inputs that cannot work or would write where no job may (so the job never
    starts); 409 when out already holds a store and the request does not say ``replace``."""
    from lightdome.pipeline.stages import is_capture_store

    for field in ("capture", "scan", "out"):
        value = getattr(req, field)
        if value is None or "://" in value:  # scan None: the capture's own
            continue  # fsspec URL: checked by the worker
        if not Path(value).is_absolute():
            raise HTTPException(400, f"{field} {value!r} is a relative path; the job API takes absolute paths "
                                     "(the workers do not share its working directory)")
        p = Path(value).resolve()
        if settings.data_root and not _inside(p, settings.data_root):
            raise HTTPException(400, f"{field} {value!r} is outside the data root {settings.data_root!r}")
    if "://" not in req.capture and not (Path(req.capture) / "zarr.json").is_file():
        raise HTTPException(400, f"capture {req.capture!r} is not a zarr store (no zarr.json)")
    if req.scan is None:
        _check_capture_scan(req.capture)
    elif "://" not in req.scan and not Path(req.scan).is_file():
        raise HTTPException(400, f"scan {req.scan!r} does not exist")
    if "://" in req.out:  # object storage: the same refusals where they can be read there
        from lightdome.stores.capture import store_kind

        kind = store_kind(req.out)
        if kind == "capture":
            raise HTTPException(400, f"out {req.out!r} is a capture store; captures are never overwritten")
        if kind == "store" and not req.replace:
            raise HTTPException(409, f"out {req.out!r} already holds a store; submit with \"replace\": true "
                                     "to replace it (the old store stays until the new one is complete)")
        return
    out = Path(req.out).resolve()
    if settings.captures_dir and _inside(out, settings.captures_dir):
        raise HTTPException(400, f"out {req.out!r} lies in the captures folder {settings.captures_dir!r}; "
                                 "a job never writes there")
    if settings.objects_dir and not (_inside(out, settings.objects_dir) and out != Path(settings.objects_dir).resolve()):
        raise HTTPException(400, f"out {req.out!r} is outside the objects folder {settings.objects_dir!r}")
    if "://" not in req.capture:
        cap = Path(req.capture).resolve()
        if out == cap or out.is_relative_to(cap) or cap.is_relative_to(out):
            raise HTTPException(400, "out must not be the capture store, lie inside it or contain it")
    if req.scan is not None and "://" not in req.scan and Path(req.scan).resolve().is_relative_to(out):
        raise HTTPException(400, "out must not contain the scan")
    if is_capture_store(out):
        raise HTTPException(400, f"out {req.out!r} is (or lies inside) a capture store; captures are never "
                                 "overwritten")
    for parent in out.parents:
        if (parent / "zarr.json").is_file():
            raise HTTPException(400, f"out {req.out!r} lies inside the zarr store {str(parent)!r}")
    if out.exists() or out.is_symlink():
        if not (out / "zarr.json").is_file():
            raise HTTPException(409, f"out {req.out!r} exists and is not a zarr store; it is never replaced")
        if not req.replace:
            raise HTTPException(409, f"out {req.out!r} already holds a store; submit with \"replace\": true "
                                     "to replace it (the old store stays until the new one is complete)")


def _check_capture_scan(capture: str) -> None:
    """400 unless a local capture holds a range scan (a job without a scan file takes the capture's own);
    a capture on object storage is checked by the worker (and by the sizing where it opens the capture)."""
    from lightdome.pipeline.stages import JobInputError, open_capture

    if "://" in capture:
        return
    try:
        has_scan = open_capture(capture).has_scan()
    except JobInputError as exc:
        raise HTTPException(400, str(exc)) from exc
    if not has_scan:
        raise HTTPException(400, f"capture {capture!r} holds no range scan (its session took none) and the "
                                 "job names no scan file; submit with \"scan\": a PLY file")


def stage_durations(events: list[dict]) -> list[tuple[str, float]]:
    """(stage, seconds) of every stage that ended, from a job's events: a stage runs from its first
    ``stage`` event to the next stage's, or to the job's end (succeeded, failed, cancelled). A retry starts
    over; the stage running now is not counted yet."""
    out: list[tuple[str, float]] = []
    current: tuple[str, float] | None = None
    for ev in events:
        kind, stage, t = ev.get("kind"), ev.get("stage"), ev.get("time")
        if kind == "stage" and stage and (current is None or current[0] != stage):
            if current is not None:
                out.append((current[0], t - current[1]))
            current = (stage, t)
        elif kind == "error" or (kind == "state" and ev.get("message") in TERMINAL):
            if current is not None:
                out.append((current[0], t - current[1]))
            current = None
        elif kind == "state" and str(ev.get("message", "")).startswith("retry"):
            current = None
    return out


class JobBoardCollector:
    """Reads the job board at scrape time: jobs by state and the stage durations of their events.
    Durations of finished jobs are cached (their events no longer change)."""

    BUCKETS = (0.1, 0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, float("inf"))

    def __init__(self, board) -> None:
        self.board = board  # callable returning the JobBoard
        self._done: dict[tuple[str, int], list[tuple[str, float]]] = {}

    def describe(self):
        return []

    def collect(self):
        from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily

        up = GaugeMetricFamily("lightdome_job_board_up", "1 if the job board answered this scrape")
        try:
            board = self.board()
            jobs = board.list()
        except Exception:  # Redis down: say so instead of failing the whole scrape
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        by_state = GaugeMetricFamily("lightdome_jobs", "jobs on the board by state", labels=["state"])
        for st in get_args(JobState):
            by_state.add_metric([st], sum(1 for r in jobs if r["state"] == st))
        per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
        for rec in jobs:
            key = (rec["id"], rec.get("attempt", 1))
            durations = self._done.get(key)
            if durations is None:
                durations = stage_durations(board.events(rec["id"]))
                if rec["state"] in TERMINAL:
                    self._done[key] = durations
            for stage, sec in durations:
                per_stage.setdefault(stage, []).append(sec)
        hist = HistogramMetricFamily("lightdome_job_stage_seconds", "time spent in each pipeline stage "
                                     "(jobs on the board)", labels=["stage"])
        for stage, secs in per_stage.items():
            buckets = [("+Inf" if b == float("inf") else str(b), sum(1 for x in secs if x <= b))
                       for b in self.BUCKETS]
            hist.add_metric([stage], buckets, sum(secs))
        yield by_state
        yield hist


def create_app(settings: PipelineSettings | None = None) -> FastAPI:
    settings = settings or PipelineSettings()
    app = FastAPI(title="lightdome pipeline jobs", version="1",
                  description="Processing jobs: capture store + range scan -> BTF store.")
    install_guard(app, settings)  # Host, token, Origin and body size, before any body is read
    document_errors(app, 409)  # every status a route can answer, in the OpenAPI
    auth = token_dependency(settings.token)
    state: dict = {}

    def board():
        if "board" not in state:
            state["board"] = open_board(settings.board_url, settings.prefix)
        return state["board"]

    def celery():
        if "celery" not in state:
            from lightdome.pipeline.tasks import make_celery

            state["celery"] = make_celery(settings)
        return state["celery"]

    def status_of(job_id: str) -> JobStatus:
        rec = board().get(job_id)
        if rec is None:
            raise HTTPException(404, f"no job {job_id!r}")
        return JobStatus(**rec)

    def _same_out(out: str):
        """record -> whether that job writes ``out`` (paths compared resolved)."""
        def key(o: str) -> str:
            return o if "://" in o else str(Path(o).resolve())

        target = key(out)
        return lambda rec: key((rec.get("request") or {}).get("out", "")) == target

    def _busy(exc: OutBusy) -> HTTPException:
        return HTTPException(409, f"{exc}; wait for it or cancel it first")

    registry = instrument(app, "pipeline")
    registry.register(JobBoardCollector(board))

    @app.get("/healthz")
    def healthz() -> dict:
        return {"ok": True, "queue": settings.queue}

    @app.post("/v1/jobs", status_code=202, response_model=JobStatus, dependencies=[Depends(auth)])
    def submit_job(req: JobRequest) -> JobStatus:
        """Queue a job; 400 if the inputs cannot work."""
        from lightdome.pipeline import sizing, stages
        from lightdome.pipeline.tasks import REQUEST_KEYS, submit

        _check_paths(req, settings)
        try:  # parameters chosen from the capture (the patch count) are fixed before the job is queued
            spec = sizing.resolve(req.model_dump())
        except stages.JobInputError as exc:
            raise HTTPException(400, str(exc)) from exc
        job_id = uuid.uuid4().hex[:12]
        request = {k: spec[k] for k in REQUEST_KEYS if k in spec}
        try:  # one job per out: the check and the record are one step, so of two racing requests one wins
            board().create(job_id, request, stages.n_blocks_of(spec["params"]), writes_same_out=_same_out(req.out))
        except OutBusy as exc:
            raise _busy(exc) from exc
        submit(celery(), board(), spec, job_id)
        return status_of(job_id)

    @app.get("/v1/jobs", response_model=JobList)
    def list_jobs() -> JobList:
        return JobList(jobs=[JobStatus(**r) for r in board().list()])

    @app.get("/v1/jobs/{job_id}", response_model=JobStatus)
    def get_job(job_id: str) -> JobStatus:
        return status_of(job_id)

    @app.post("/v1/jobs/{job_id}/cancel", response_model=JobStatus, dependencies=[Depends(auth)])
    def cancel_job(job_id: str) -> JobStatus:
        st = status_of(job_id)
        if st.state in TERMINAL:
            raise HTTPException(409, f"job {job_id} is already {st.state}")
        board().cancel(job_id)
        from lightdome.pipeline import stages

        # the job's own partial store says so at once (a task that starts later marks it again)
        stages.mark_work(stages.with_work_path(st.request.model_dump(), job_id), "cancelled",
                         "the job was cancelled")
        return status_of(job_id)

    @app.post("/v1/jobs/{job_id}/retry", status_code=202, response_model=JobStatus,
              dependencies=[Depends(auth)])
    def retry_job(job_id: str) -> JobStatus:
        """Run a failed or cancelled job again (same id, same store; tasks rewrite their chunks)."""
        from lightdome.pipeline.tasks import submit

        st = status_of(job_id)
        try:
            board().reset_for_retry(job_id, writes_same_out=_same_out(st.request.out))
        except NotRetryable as exc:
            raise HTTPException(409, str(exc)) from exc
        except OutBusy as exc:
            raise _busy(exc) from exc
        submit(celery(), board(), st.request.model_dump(), job_id)
        return status_of(job_id)

    @app.get("/v1/jobs/{job_id}/events", response_class=EventSourceResponse,
             responses={200: {"content": {"text/event-stream": {}},
                              "description": "server-sent events, each data a JobEvent"}})
    async def job_events(job_id: str, request: Request):
        """Server-sent events: ``state``, ``stage``, ``block``, ``error``; data = JobEvent JSON.

        Resumes after ``Last-Event-ID``; ends once the job is finished and every event was sent.
        """
        import json

        status_of(job_id)
        try:
            after = int(request.headers.get("last-event-id", "0"))
        except ValueError:
            after = 0

        async def gen():
            nonlocal after
            while True:
                evs = await asyncio.to_thread(board().events, job_id, after)
                for ev in evs:
                    after = ev["seq"]
                    yield {"event": ev["kind"], "id": str(ev["seq"]), "data": json.dumps(ev)}
                rec = board().get(job_id)
                if (rec is None or rec["state"] in TERMINAL) and not evs:
                    return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(0.2)

        return EventSourceResponse(gen())

    return app
