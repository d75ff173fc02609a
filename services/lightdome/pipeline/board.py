"""The job board: job records and their progress events, in Redis or (embedded mode) SQLite.

Workers write to it as they go; the job API and ``lightdome process`` read it. Every job has a record
(state, stage, percent, ETA, error, blocks done) and an append-only list of events with sequence numbers,
which the SSE stream follows. Blocks are counted as a *set* so a re-delivered block task never counts twice.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

from lightdome.models.jobs import STAGES

# share of the work of each stage, for percent and ETA
STAGE_WEIGHTS = {"prepare": 2, "silhouettes": 5, "carve": 5, "align": 13, "patches": 5, "blocks": 65,
                 "fill": 3, "finalise": 2}
TERMINAL = ("succeeded", "failed", "cancelled")
LATER_THAN_BLOCKS = STAGES[STAGES.index("blocks") + 1:]


class NotRetryable(RuntimeError):
    pass


class OutBusy(RuntimeError):
    """Another job that has not finished writes the same out; ``job`` is its record."""

    def __init__(self, job: dict):
        super().__init__(f"job {job['id']} ({job['state']}) is writing {job['request'].get('out')!r}")
        self.job = job


def percent_for(stage: str | None, blocks_done: int, n_blocks: int, state: str) -> float:
    if state == "succeeded":
        return 100.0
    if stage is None:
        return 0.0
    before = sum(STAGE_WEIGHTS[s] for s in STAGES[:STAGES.index(stage)])
    if stage == "blocks" and n_blocks:
        before += STAGE_WEIGHTS["blocks"] * blocks_done / n_blocks
    return round(min(before, 99.9), 2)


class JobBoard:
    """Common logic; subclasses store records (dicts) and events."""

    prefix: str

    # storage primitives --------------------------------------------------------------------------
    def _put(self, job_id: str, rec: dict) -> None: ...
    def _get(self, job_id: str) -> dict | None: ...
    def _ids(self) -> list[str]: ...
    def _append_event(self, job_id: str, ev: dict) -> int: ...
    def events(self, job_id: str, after: int = 0) -> list[dict]: ...
    def _add_block(self, job_id: str, block: int) -> int: ...
    def _clear_blocks(self, job_id: str) -> None: ...
    def _lock(self): ...

    # job records ---------------------------------------------------------------------------------
    def create(self, job_id: str, request: dict, n_blocks: int, writes_same_out=None) -> dict:
        """Record a new queued job. With ``writes_same_out`` (record -> bool), the check that no unfinished
        job writes the same out and the creation are one step under the board's lock (two submissions
        racing for one object: exactly one wins); otherwise raises :class:`OutBusy`."""
        rec = {"id": job_id, "state": "queued", "stage": None, "percent": 0.0, "eta_s": None, "error": None,
               "blocks_done": 0, "n_blocks": n_blocks, "created": time.time(), "started": None,
               "finished": None, "request": request, "attempt": 1}
        with self._lock():
            if writes_same_out is not None:
                self._raise_if_out_busy(writes_same_out, job_id)
            self._put(job_id, rec)
        self.event(job_id, "state", message="queued")
        return rec

    def _raise_if_out_busy(self, writes_same_out, except_id: str) -> None:
        """Call under the lock."""
        for other in self._ids():
            o = self._get(other)
            if o and other != except_id and o["state"] not in TERMINAL and writes_same_out(o):
                raise OutBusy(o)

    def get(self, job_id: str) -> dict | None:
        rec = self._get(job_id)
        if rec and rec["state"] == "running" and rec["started"] and rec["percent"] > 0:
            el = time.time() - rec["started"]
            rec["eta_s"] = round(el * (100 - rec["percent"]) / rec["percent"], 1)
        return rec

    def list(self) -> list[dict]:
        out = [self.get(i) for i in self._ids()]
        return sorted([r for r in out if r], key=lambda r: r["created"], reverse=True)

    def update(self, job_id: str, **fields) -> dict | None:
        with self._lock():
            rec = self._get(job_id)
            if rec is None:
                return None
            rec.update(fields)
            self._put(job_id, rec)
            return rec

    def event(self, job_id: str, kind: str, stage: str | None = None, block: int | None = None,
              message: str = "") -> None:
        rec = self._get(job_id) or {}
        self._append_event(job_id, {"job": job_id, "kind": kind, "stage": stage, "block": block,
                                    "percent": rec.get("percent", 0.0), "message": message,
                                    "time": time.time()})

    # transitions used by the tasks ------------------------------------------------------------------
    def stage_started(self, job_id: str, stage: str) -> None:
        with self._lock():
            rec = self._get(job_id)
            if rec is None or rec["state"] in TERMINAL:
                return
            rec["state"] = "running"
            rec["started"] = rec["started"] or time.time()
            rec["stage"] = stage
            rec["percent"] = percent_for(stage, rec["blocks_done"], rec["n_blocks"], "running")
            self._put(job_id, rec)
        self.event(job_id, "stage", stage, message=f"{stage} started")

    def block_done(self, job_id: str, block: int, message: str = "") -> None:
        n = self._add_block(job_id, block)
        with self._lock():
            rec = self._get(job_id)
            if rec is None or rec["state"] in TERMINAL:
                return
            rec["blocks_done"] = n
            if rec.get("stage") not in LATER_THAN_BLOCKS:  # a late copy of a block never moves the job back
                rec["stage"] = "blocks"
                rec["percent"] = percent_for("blocks", n, rec["n_blocks"], "running")
            self._put(job_id, rec)
        self.event(job_id, "block", "blocks", block, message or f"block {block} done ({n}/{rec['n_blocks']})")

    def succeeded(self, job_id: str) -> None:
        self.update(job_id, state="succeeded", percent=100.0, eta_s=0.0, finished=time.time(),
                    stage="finalise")
        self.event(job_id, "state", "finalise", message="succeeded")

    def failed(self, job_id: str, error: str) -> None:
        rec = self._get(job_id)
        if rec and rec["state"] in TERMINAL:
            return
        self.update(job_id, state="failed", error=error, finished=time.time(), eta_s=None)
        self.event(job_id, "error", rec.get("stage") if rec else None, message=error)

    def cancel(self, job_id: str) -> dict | None:
        rec = self.update(job_id, state="cancelled", finished=time.time(), eta_s=None)
        if rec:
            self.event(job_id, "state", rec.get("stage"), message="cancelled")
        return rec

    def is_cancelled(self, job_id: str) -> bool:
        rec = self._get(job_id)
        return bool(rec and rec["state"] == "cancelled")

    def reset_for_retry(self, job_id: str, writes_same_out=None) -> dict | None:
        """Queue a failed or cancelled job again (None: no such job). Raises :class:`NotRetryable` when
        it is not failed or cancelled (any more: two retries racing, one wins) and :class:`OutBusy` as
        :meth:`create` does."""
        with self._lock():
            rec = self._get(job_id)
            if rec is None:
                return None
            if rec["state"] not in ("failed", "cancelled"):
                raise NotRetryable(f"only failed or cancelled jobs can be retried; job {job_id} is "
                                   f"{rec['state']}")
            if writes_same_out is not None:
                self._raise_if_out_busy(writes_same_out, job_id)
            rec.update(state="queued", stage=None, percent=0.0, eta_s=None, error=None, blocks_done=0,
                       started=None, finished=None, attempt=rec.get("attempt", 1) + 1)
            self._put(job_id, rec)
        self._clear_blocks(job_id)  # tasks of the earlier attempt are dropped by their attempt number
        self.event(job_id, "state", message=f"retry (attempt {rec['attempt']})")
        return rec


class RedisJobBoard(JobBoard):
    def __init__(self, url: str, prefix: str):
        import redis
        from redis.backoff import ExponentialBackoff
        from redis.retry import Retry

        # A Redis restart must not fail a job: every board call waits out an outage of up to about a
        # minute (40 tries, backoff capped at 2 s) instead of raising ConnectionError into the task.
        self.r = redis.Redis.from_url(
            url, decode_responses=True, retry=Retry(ExponentialBackoff(cap=2.0, base=0.1), 40),
            retry_on_error=[redis.ConnectionError, redis.TimeoutError], health_check_interval=5)
        self.prefix = prefix

    def _k(self, *parts) -> str:
        return ":".join((self.prefix, "jobs") + tuple(str(p) for p in parts))

    def _lock(self):
        return self.r.lock(self._k("lock"), timeout=10, blocking_timeout=10)

    def _put(self, job_id, rec):
        self.r.set(self._k(job_id), json.dumps(rec))
        self.r.zadd(self._k("index"), {job_id: rec["created"]})

    def _get(self, job_id):
        s = self.r.get(self._k(job_id))
        return json.loads(s) if s else None

    def _ids(self):
        return list(self.r.zrange(self._k("index"), 0, -1))

    def _append_event(self, job_id, ev):
        seq = self.r.incr(self._k(job_id, "seq"))
        ev["seq"] = seq
        self.r.rpush(self._k(job_id, "events"), json.dumps(ev))
        self.r.publish(self._k(job_id, "channel"), json.dumps(ev))  # for live subscribers
        return seq

    def events(self, job_id, after=0):
        return [e for e in (json.loads(x) for x in self.r.lrange(self._k(job_id, "events"), after, -1))
                if e["seq"] > after]

    def _add_block(self, job_id, block):
        self.r.sadd(self._k(job_id, "blocks"), block)
        return int(self.r.scard(self._k(job_id, "blocks")))

    def _clear_blocks(self, job_id):
        self.r.delete(self._k(job_id, "blocks"))


class SqliteJobBoard(JobBoard):
    def __init__(self, path: str, prefix: str):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.prefix = prefix
        self._tl = threading.local()
        self._mutex = threading.RLock()
        c = self._c()
        c.executescript("""
            CREATE TABLE IF NOT EXISTS jobs (prefix TEXT, id TEXT, created REAL, rec TEXT, PRIMARY KEY(prefix, id));
            CREATE TABLE IF NOT EXISTS events (prefix TEXT, job TEXT, seq INTEGER, ev TEXT,
                                               PRIMARY KEY(prefix, job, seq));
            CREATE TABLE IF NOT EXISTS blocks (prefix TEXT, job TEXT, block INTEGER,
                                               PRIMARY KEY(prefix, job, block));
        """)
        c.commit()

    def _c(self) -> sqlite3.Connection:
        c = getattr(self._tl, "c", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            c.execute("PRAGMA journal_mode=WAL")
            self._tl.c = c
        return c

    class _Tx:
        def __init__(self, board):
            self.b = board

        def __enter__(self):
            self.b._mutex.acquire()
            self.b._c().execute("BEGIN IMMEDIATE")

        def __exit__(self, et, e, tb):
            self.b._c().execute("COMMIT" if et is None else "ROLLBACK")
            self.b._mutex.release()

    def _lock(self):
        return self._Tx(self)

    def _put(self, job_id, rec):
        self._c().execute("INSERT OR REPLACE INTO jobs VALUES (?,?,?,?)",
                          (self.prefix, job_id, rec["created"], json.dumps(rec)))

    def _get(self, job_id):
        row = self._c().execute("SELECT rec FROM jobs WHERE prefix=? AND id=?", (self.prefix, job_id)).fetchone()
        return json.loads(row[0]) if row else None

    def _ids(self):
        return [r[0] for r in self._c().execute("SELECT id FROM jobs WHERE prefix=?", (self.prefix,))]

    def _append_event(self, job_id, ev):
        with self._lock():
            row = self._c().execute("SELECT COALESCE(MAX(seq),0) FROM events WHERE prefix=? AND job=?",
                                    (self.prefix, job_id)).fetchone()
            ev["seq"] = int(row[0]) + 1
            self._c().execute("INSERT INTO events VALUES (?,?,?,?)",
                              (self.prefix, job_id, ev["seq"], json.dumps(ev)))
        return ev["seq"]

    def events(self, job_id, after=0):
        rows = self._c().execute("SELECT ev FROM events WHERE prefix=? AND job=? AND seq>? ORDER BY seq",
                                 (self.prefix, job_id, after))
        return [json.loads(r[0]) for r in rows]

    def _add_block(self, job_id, block):
        c = self._c()
        c.execute("INSERT OR IGNORE INTO blocks VALUES (?,?,?)", (self.prefix, job_id, block))
        return int(c.execute("SELECT COUNT(*) FROM blocks WHERE prefix=? AND job=?",
                             (self.prefix, job_id)).fetchone()[0])

    def _clear_blocks(self, job_id):
        self._c().execute("DELETE FROM blocks WHERE prefix=? AND job=?", (self.prefix, job_id))


def open_board(url: str, prefix: str) -> JobBoard:
    """``redis://...`` or ``sqlite:///path``."""
    if url.startswith(("redis://", "rediss://", "unix://")):
        return RedisJobBoard(url, prefix)
    if url.startswith("sqlite:///"):
        return SqliteJobBoard(url[len("sqlite:///"):], prefix)
    raise ValueError(f"unsupported job board URL {url!r} (redis://... or sqlite:///path)")
