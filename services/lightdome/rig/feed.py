"""The rig's change feed: every change gets a token, readers wait on a condition, not a timer.

A token is ``"<epoch>-<counter>"``. The epoch is random per process start, so a token kept by a client
across a restart of the rig service is recognised as foreign and answered with everything (the counter of
the new process starts again at 1 and could otherwise look older or newer than it is). ``"0"`` (or any
foreign token) means "I have nothing". Per-section counters answer ``GET /v1/status?since=``; a bounded
event log feeds the SSE stream.

Writers are threads (the servo monitor, sessions, request handlers); readers are the service's asyncio
tasks (long polls, event streams), each woken by ``publish`` through its own event, not by a timer.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import secrets
import threading

SECTIONS = ("servos", "session", "sessions", "estop")
TOKEN_PATTERN = r"^[0-9A-Za-z-]{1,64}$"  # what /v1/status and /v1/events accept as a token


class ChangeFeed:
    def __init__(self, maxlen: int = 2000, epoch: str | None = None):
        self.epoch = epoch or secrets.token_hex(4)
        self._lock = threading.Lock()
        self._counter = 1  # counter 0 is "nothing seen", so a fresh feed already has news for it
        self._sections = {s: 0 for s in SECTIONS}
        self._events: collections.deque[tuple[int, str, dict]] = collections.deque(maxlen=maxlen)
        self._async_waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()

    # ---- tokens ---------------------------------------------------------------------------------------------
    @property
    def counter(self) -> int:
        return self._counter

    @property
    def token(self) -> str:
        return self.token_of(self._counter)

    def token_of(self, counter: int) -> str:
        return f"{self.epoch}-{counter}"

    def counter_of(self, token: str | None) -> int:
        """The counter a client's token stands for: 0 (everything) unless it is of this epoch and not
        from the future."""
        epoch, _, n = (token or "").rpartition("-")
        if epoch != self.epoch or not n.isdigit():
            return 0
        n = int(n)
        return n if n <= self._counter else 0

    # ---- writing ----------------------------------------------------------------------------------------------
    def publish(self, section: str, event_type: str, data: dict) -> str:
        with self._lock:
            self._counter += 1
            self._sections[section] = self._counter
            if section == "session":
                self._sections["sessions"] = self._counter  # the list shows the session too
            self._events.append((self._counter, event_type, data))
            for loop, event in self._async_waiters:
                with contextlib.suppress(RuntimeError):  # that loop has closed; its waiter is gone
                    loop.call_soon_threadsafe(event.set)
            return self.token_of(self._counter)

    # ---- reading ----------------------------------------------------------------------------------------------
    def changed_since(self, since: int) -> list[str]:
        if since == 0:
            return list(SECTIONS)
        with self._lock:
            return [s for s, c in self._sections.items() if c > since]

    def events_since(self, since: int) -> list[tuple[int, str, dict]]:
        with self._lock:
            return [e for e in self._events if e[0] > since]

    async def wait_async(self, since: int, timeout: float) -> bool:
        """Wait until something changed after counter ``since`` (True) or ``timeout`` passed (False).
        No thread is held while waiting."""
        waiter = (asyncio.get_running_loop(), asyncio.Event())
        with self._lock:
            if self._counter > since:
                return True
            self._async_waiters.add(waiter)
        try:
            async with asyncio.timeout(timeout):
                await waiter[1].wait()
            return True
        except TimeoutError:
            return self._counter > since
        finally:
            with self._lock:
                self._async_waiters.discard(waiter)
