"""Leases on a worker's unacknowledged messages, so a dead worker's task comes back in seconds.

kombu's Redis transport keeps every delivered, unacknowledged message in ``unacked`` and its delivery
time in the sorted set ``unacked_index``; every worker sweeps that index and requeues messages older
than the visibility timeout. Alone, that forces a choice: a long timeout (a dead worker's task waits
for it) or a short one (a live worker's long task is handed to a second worker while it runs).

Here the worker's main process renews its own messages' scores every ``interval`` seconds, so they
never age while it lives: the timeout only has to outlast a few missed renewals, not the longest task.
When the main process dies (its pool children die with it: Celery sets PDEATHSIG), renewals stop and
the next sweep of any live worker requeues the message one visibility timeout later.
"""

from __future__ import annotations

import logging
import threading
import time

from celery import bootsteps, signals

log = logging.getLogger(__name__)

UNACKED_INDEX = "unacked_index"  # kombu.transport.redis.Channel.unacked_index_key


def renewal_interval(visibility_timeout_s: float) -> float:
    """Six renewals per timeout: a worker must miss five in a row to lose its message."""
    return max(0.2, min(5.0, visibility_timeout_s / 6))


class LeaseKeeper:
    """Renews the ``unacked_index`` score of the messages this worker holds."""

    def __init__(self, redis_url: str, key_prefix: str, interval: float):
        import redis

        self.client = redis.Redis.from_url(redis_url, socket_timeout=max(1.0, interval),
                                           socket_connect_timeout=max(1.0, interval))
        self.index = f"{key_prefix}{UNACKED_INDEX}"
        self.interval = interval
        self._tags: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def hold(self, delivery_tag: str) -> None:
        with self._lock:
            self._tags.add(delivery_tag)

    def held(self) -> set[str]:
        with self._lock:
            return set(self._tags)

    def renew(self) -> None:
        """Move each held message's score to now; forget those acknowledged or requeued since."""
        tags = sorted(self.held())
        if not tags:
            return
        now = time.time()
        pipe = self.client.pipeline(transaction=False)
        for tag in tags:
            pipe.zscore(self.index, tag)
            pipe.zadd(self.index, {tag: now}, xx=True)  # xx: never re-adds a message kombu removed
        results = pipe.execute()
        gone = {tag for tag, score in zip(tags, results[::2], strict=True) if score is None}
        with self._lock:
            self._tags -= gone

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self.renew()
            except Exception as exc:  # Redis away: keep trying; the sweep cannot run without it either
                log.warning("lease renewal failed: %s", exc)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="lightdome-leases", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.interval + 1)
        self.client.close()


class LeaseStep(bootsteps.StartStopStep):
    """Worker bootstep: runs a :class:`LeaseKeeper` in the worker's main process."""

    def __init__(self, worker, **kwargs):
        super().__init__(worker, **kwargs)
        self.keeper: LeaseKeeper | None = None
        self._app = None

    def start(self, worker) -> None:
        self._app = worker.app
        settings = worker.app.lightdome_settings
        if not settings.broker.startswith(("redis://", "rediss://")):
            return  # the SQLite broker has no visibility timeout to beat
        self.keeper = LeaseKeeper(settings.broker, f"{settings.prefix}:",
                                  renewal_interval(settings.visibility_timeout_s))
        signals.task_received.connect(self._received, weak=False)
        self.keeper.start()

    def _received(self, sender=None, request=None, **_):
        if self.keeper is not None and getattr(sender, "app", None) is self._app:
            self.keeper.hold(request.message.delivery_tag)

    def stop(self, worker) -> None:
        if self.keeper is not None:
            signals.task_received.disconnect(self._received)
            self.keeper.stop()
            self.keeper = None
