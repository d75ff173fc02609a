"""The Celery app and the job canvas.

A job is ``chain(prepare, silhouettes, carve, align, patches, chord([block 0..n-1], fill), finalise)``.
Every task is idempotent (it rewrites the same chunks of the BTF store), acknowledged late (a worker that
dies mid-task leaves its message to be redelivered a visibility timeout later; :mod:`.leases`), retried on transient errors and time-limited. Bad
input raises :class:`~lightdome.pipeline.stages.JobInputError`: the job fails with that message and is
not retried. Progress goes to the job board (:mod:`lightdome.pipeline.board`).
"""

from __future__ import annotations

import uuid

from celery import Celery, chain, chord
from celery.exceptions import Ignore, Retry, SoftTimeLimitExceeded

from lightdome.models.jobs import STAGES
from lightdome.pipeline import stages
from lightdome.pipeline.board import TERMINAL, JobBoard, open_board
from lightdome.pipeline.leases import LeaseStep
from lightdome.pipeline.settings import PipelineSettings
from lightdome.stores.damage import UNREACHABLE, DamagedStore

# transient: storage or network hiccups, an unreachable object store included (stores.damage.UNREACHABLE):
# retried; anything else is a bug or bad input and fails the job
TRANSIENT = UNREACHABLE
MAX_RETRIES = 3
REQUEST_KEYS = ("capture", "scan", "out", "replace", "params")  # JobRequest's fields: what the board records
SQL_POLL_S = 0.2  # seconds between the embedded broker's polls for new tasks
FILL_WAIT_RETRIES = 300  # × 2 s: how long fill waits for the last duplicate-counted block


def make_celery(settings: PipelineSettings) -> Celery:
    """A Celery app for these settings, with the pipeline's tasks registered."""
    app = Celery(f"lightdome-{settings.prefix}", broker=settings.broker, backend=settings.result_backend)
    if settings.redis_url is None or settings.broker.startswith("sqla+"):
        from pathlib import Path

        Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    # a dead worker's unacknowledged task comes back after visibility_timeout; sweep for such tasks often
    # enough that the timeout, not kombu's default ~100 s sweep period, decides how soon. A live worker
    # renews its own tasks (leases.LeaseStep), so the timeout need not outlast the longest task.
    transport = {}
    if settings.broker.startswith(("redis://", "rediss://")):
        transport = {"visibility_timeout": settings.visibility_timeout_s,
                     "unacked_restore_interval": max(1, min(10, int(settings.visibility_timeout_s / 4))),
                     "unacked_restore_throttle": 1,
                     # the sweep holds a Redis lock for milliseconds; kombu's default expiry (300 s) means a
                     # worker killed inside a sweep blocks every redelivery for five minutes
                     "unacked_mutex_expire": max(5, min(60, int(settings.visibility_timeout_s / 2))),
                     "global_keyprefix": f"{settings.prefix}:"}
    elif settings.broker.startswith("sqla+"):
        # the embedded SQLite broker is polled: kombu's default of 1 s between polls put a second between
        # every two tasks of a job (a paper-scale job is ~70 tasks); a poll is one indexed SELECT. The
        # transport option would be the place, but kombu's SQLAlchemy transport hands every option it does
        # not know to create_engine(), which rejects it; so the transport's class default is set.
        from kombu.transport import sqlalchemy as kombu_sql

        kombu_sql.Transport.polling_interval = SQL_POLL_S
    backend_opts = {"global_keyprefix": f"{settings.prefix}:"} if settings.result_backend.startswith("redis") else {}
    app.conf.update(
        task_default_queue=settings.queue,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.task_time_limit_s,
        task_soft_time_limit=settings.task_soft_time_limit_s,
        task_serializer="json", result_serializer="json", accept_content=["json"],
        broker_transport_options=transport,
        result_backend_transport_options=backend_opts,
        broker_connection_retry_on_startup=True,
        result_expires=7 * 24 * 3600,
        worker_hijack_root_logger=False,
        # Ride out a broker/back-end restart (issue 8): a running task keeps running, and publishing the
        # chain's next task or storing a result waits for Redis to come back instead of failing the job.
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_connection_retry=True,
        broker_connection_max_retries=None,
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 60, "interval_start": 0.2, "interval_step": 0.5,
                                   "interval_max": 2.0},
        result_backend_always_retry=True,
        result_backend_max_retries=60,
    )
    _register(app)
    app.steps["worker"].add(LeaseStep)
    app.lightdome_settings = settings
    return app


def _guarded(task, spec: dict, job_id: str, board_url: str, prefix: str, stage: str, fn):
    """Run one stage for a job: cancellation, progress, failure bookkeeping, retries. A job that fails or
    is cancelled marks its own partial store so (``stages.mark_work``); the store at ``out`` is untouched."""
    board = open_board(board_url, prefix)
    if not _same_attempt(board, job_id, spec):
        # a task of an earlier attempt (say the chord body of a cancelled run, fired after the retry reset
        # the board): it must neither wait for nor count the new attempt's blocks
        raise Ignore()
    if board.is_cancelled(job_id):
        stages.mark_work(spec, "cancelled", "the job was cancelled")
        raise Ignore()
    rec = board.get(job_id)
    if rec and rec["state"] == "succeeded":
        # a stale copy of a finished job's task (redelivered, or retried once a worker cut off from the
        # network got it back): its store is installed at out and the partial store is gone; nothing to do
        return {"stage": stage, "skipped": True}

    def fail(message: str) -> None:
        rec = board.get(job_id)
        if rec and rec["state"] in TERMINAL:
            # a stale copy (say of a worker cut off from the network, whose task was redelivered and the job
            # finished meanwhile): the job's store is complete (on object storage it is ``out`` itself)
            return
        board.failed(job_id, message)
        stages.mark_work(spec, "failed", message)

    try:
        return fn(board)
    except Retry:
        raise
    except (stages.JobInputError, DamagedStore) as exc:
        fail(f"{stage}: {exc}")
        raise Ignore() from exc
    except SoftTimeLimitExceeded as exc:
        fail(f"{stage}: time limit exceeded")
        raise Ignore() from exc
    except TRANSIENT as exc:
        if task.request.retries >= MAX_RETRIES:
            fail(f"{stage}: {type(exc).__name__}: {exc} (after {MAX_RETRIES} retries)")
            raise
        raise task.retry(exc=exc, countdown=1 + task.request.retries) from exc
    except Exception as exc:
        fail(f"{stage}: {type(exc).__name__}: {exc}")
        raise


def _same_attempt(board, job_id: str, spec: dict) -> bool:
    """Whether ``spec`` belongs to the job's current attempt (a retry starts a new one)."""
    rec = board.get(job_id)
    return not rec or rec.get("attempt", 1) == spec.get("attempt", 1)


def _already_past(rec: dict | None, stage: str) -> bool:
    """Whether the job record shows the job over or at a later stage than ``stage``."""
    if not rec:
        return False
    if rec.get("state") in ("succeeded", "failed", "cancelled"):
        return True
    current = rec.get("stage")
    return current in STAGES and STAGES.index(current) > STAGES.index(stage)


def _may_write_block(rec: dict | None, spec: dict) -> bool:
    """Whether a block of ``spec``'s attempt may still be written: the board (read just before the write; a
    worker that cannot reach Redis raises instead, and writes nothing) shows that attempt still running and
    not past its blocks."""
    return (bool(rec) and rec.get("attempt", 1) == spec.get("attempt", 1)
            and rec.get("state") not in TERMINAL and not _already_past(rec, "blocks"))


def _progress(board: JobBoard, job_id: str):
    def cb(stage: str, fraction: float, message: str = "") -> None:
        if stage != "blocks" and message:
            board.event(job_id, "stage", stage, message=message)
    return cb


def _register(app: Celery) -> None:
    # shared=False: each app (one per settings) gets its own tasks, not every app created in the process
    opts = {"bind": True, "shared": False, "acks_late": True, "reject_on_worker_lost": True, "max_retries": MAX_RETRIES}

    @app.task(name="lightdome.pipeline.stage", **opts)
    def stage_task(self, spec: dict, job_id: str, board_url: str, prefix: str, stage: str):
        def work(board):
            if _already_past(board.get(job_id), stage):
                # A redelivered copy of a stage that finished (its worker died before the late ack): its
                # successors were sent when it first returned, and rerunning it now would rewrite the
                # store under them (prepare would even recreate it). Stop here, and stop the chain.
                self.request.chain = None
                board.event(job_id, "stage", stage, message=f"{stage}: redelivered after it finished; skipped")
                return {"stage": stage, "skipped": True}
            board.stage_started(job_id, stage)
            return stages.SEQUENTIAL[stage](spec, _progress(board, job_id))
        return _guarded(self, spec, job_id, board_url, prefix, stage, work)

    @app.task(name="lightdome.pipeline.block", **opts)
    def block_task(self, spec: dict, job_id: str, board_url: str, prefix: str, block: int):
        def work(board):
            rec = board.get(job_id)
            if _already_past(rec, "blocks"):
                # a stale copy arriving once fill has begun: every block is durable, and the board must not
                # go back to "blocks"
                return {"block": block, "patches": 0, "skipped": True}
            if rec and rec["stage"] != "blocks":
                board.stage_started(job_id, "blocks")
            done = stages.open_out(spec).blocks_done()
            if block < done.size and done[block]:
                # Already durable: this is a redelivery (the broker's visibility timeout ran out while a
                # worker was still on it). Rewriting it now could undo what fill has since written.
                board.block_done(job_id, block)
                return {"block": block, "patches": 0, "skipped": True}
            out = stages.run_block(spec, block, may_write=lambda: _may_write_block(board.get(job_id), spec))
            if out.get("skipped"):
                if out["reason"] == stages.BLOCK_ALREADY_WRITTEN:  # another copy of this task wrote it meanwhile
                    board.block_done(job_id, block)
                return {"block": block, "patches": 0, "skipped": True}
            if _same_attempt(board, job_id, spec):  # a retry may have reset the board while this ran
                board.block_done(job_id, block)
            return {"block": block, "patches": out.get("patches", 0),
                    **{k: out[k] for k in ("peak_rss_mib", "worker") if k in out}}
        return _guarded(self, spec, job_id, board_url, prefix, "blocks", work)

    @app.task(name="lightdome.pipeline.fill", **opts)
    def fill_task(self, _block_results, spec: dict, job_id: str, board_url: str, prefix: str):
        def work(board):
            # The chord fires its body when its counter reaches the block count; a block redelivered after
            # a broker outage can count twice, so check the board's set of finished blocks as well.
            rec = board.get(job_id) or {}
            if rec.get("blocks_done", 0) < rec.get("n_blocks", 0):
                raise self.retry(countdown=2, max_retries=FILL_WAIT_RETRIES)
            board.stage_started(job_id, "fill")
            stages.record_blocks(spec, _block_results)  # the blocks' peak memory, from their results
            stages.mark_started(spec, "fill")
            return stages.fill(spec, _progress(board, job_id))
        return _guarded(self, spec, job_id, board_url, prefix, "fill", work)

    @app.task(name="lightdome.pipeline.finalise", **opts)
    def finalise_task(self, _fill_result, spec: dict, job_id: str, board_url: str, prefix: str):
        def work(board):
            board.stage_started(job_id, "finalise")
            rep = stages.finalise(spec, _progress(board, job_id), extra_provenance={"job": job_id})
            board.succeeded(job_id)
            return {"images_per_patch": rep["images_per_patch"]}
        return _guarded(self, spec, job_id, board_url, prefix, "finalise", work)


def job_canvas(app: Celery, spec: dict, job_id: str, board_url: str, prefix: str):
    """The canvas of one job (the block count is known up front: ceil(n_patches / block_size))."""
    t = app.tasks
    common = (job_id, board_url, prefix)
    seq = [t["lightdome.pipeline.stage"].si(spec, *common, s) for s in stages.SEQUENTIAL]
    nb = stages.n_blocks_of(spec["params"])
    header = [t["lightdome.pipeline.block"].si(spec, *common, b) for b in range(nb)]
    body = t["lightdome.pipeline.fill"].s(spec, *common)
    return chain(*seq, chord(header, body), t["lightdome.pipeline.finalise"].s(spec, *common))


def submit(app: Celery, board: JobBoard, spec: dict, job_id: str | None = None) -> str:
    """Record a job on the board and send its canvas; returns the job id."""
    from . import sizing

    settings: PipelineSettings = app.lightdome_settings
    spec = sizing.resolve(spec)  # the block count depends on the patch count: choose it now
    job_id = job_id or uuid.uuid4().hex[:12]
    request = {k: spec[k] for k in REQUEST_KEYS if k in spec}
    # every task writes the same partial store beside out (a retry too: it is named by the job id);
    # finalise installs it at out, so out only ever holds a complete store
    spec = stages.with_work_path(request, job_id)
    if board.get(job_id) is None:
        board.create(job_id, request, stages.n_blocks_of(spec["params"]))
    spec["attempt"] = board.get(job_id).get("attempt", 1)  # tasks of another attempt are dropped (_guarded)
    canvas = job_canvas(app, spec, job_id, settings.board_url, settings.prefix)
    _send_with_queue_race_retry(canvas)
    return job_id


def _send_with_queue_race_retry(canvas, attempts: int = 5) -> None:
    """Send a canvas; on the embedded SQLite broker, retry when a worker created the queue row first.

    kombu's SQLAlchemy transport creates a queue with select-then-insert, so a worker and a client starting
    together can both insert and one gets an IntegrityError before anything was sent; the retry then finds
    the row and sends the message once.
    """
    import time

    from sqlalchemy.exc import IntegrityError

    for attempt in range(attempts):
        try:
            canvas.apply_async()
            return
        except IntegrityError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
