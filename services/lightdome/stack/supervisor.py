"""The one process supervisor: start in order, wait for health, stop in reverse, a log per process.

Each child runs in its own process group, so a Ctrl-C in the terminal reaches only the supervisor,
which then stops the children in reverse start order (SIGTERM, then SIGKILL after a grace period) and
never leaves one behind. A child's output is either relayed line by line, prefixed with its name
(``lightdome up``), or written to ``<log_dir>/<name>.log`` (``lightdome capture``); a child that exits
while starting, or later when :meth:`Supervisor.check` is called, fails with its name, exit status and,
with log files, the end of its log.

Two ways to use it: :meth:`Supervisor.run` for a long-lived stack (waits for a signal, restarts a crashed
child a few times), or ``with Supervisor(...) as sup: sup.launch(spec)`` for processes one run needs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx


@dataclass
class ProcessSpec:
    """One process: its argv, extra environment, and what says it is ready (all that are set must hold)."""

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    health_url: str | None = None  # ready when this answers 200
    require_ok: bool = False  # ... and its JSON body does not say {"ok": false}
    ready_files: tuple[str, ...] = ()  # ready when these paths exist (e.g. the servo pty link)
    ready: Callable[[], bool] | None = None  # ready when this returns true (exceptions count as not yet)
    ready_timeout_s: float = 90.0
    wave: int = 0  # processes of one wave start together; a wave starts when the previous one is ready


class StartupError(RuntimeError):
    pass


class ProcessExited(RuntimeError):
    pass


class Supervisor:
    """Runs a list of :class:`ProcessSpec` as one unit."""

    def __init__(self, specs: list[ProcessSpec] | None = None, *, out=None, log_dir: Path | None = None,
                 label: str = "up", grace_s: float = 10.0, max_restarts: int = 3, restart_window_s: float = 60.0):
        self.specs = list(specs or [])
        self.out = out or sys.stdout
        self.log_dir = Path(log_dir) if log_dir else None
        self.label = label
        self.grace_s = grace_s
        self.max_restarts = max_restarts
        self.restart_window_s = restart_window_s
        self._restarts: dict[str, list[float]] = {}
        self.procs: list[tuple[ProcessSpec, subprocess.Popen]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *_exc) -> None:
        self.stop_all()

    # ---------------------------------------------------------------- output
    def log(self, name: str, line: str) -> None:
        with self._lock:
            self.out.write(f"[{name}] {line.rstrip()}\n")
            self.out.flush()

    def _relay(self, name: str, stream) -> None:
        for raw in iter(stream.readline, b""):
            self.log(name, raw.decode(errors="replace"))
        stream.close()

    def log_path(self, name: str) -> Path | None:
        return self.log_dir / f"{name}.log" if self.log_dir else None

    def _describe_exit(self, spec: ProcessSpec, proc: subprocess.Popen, when: str) -> str:
        msg = f"{spec.name} exited with status {proc.returncode}{when}"
        path = self.log_path(spec.name)
        if path and path.exists():
            tail = path.read_text(errors="replace").splitlines()[-15:]
            msg += f"; the end of its log ({path}):\n" + "\n".join("  " + line for line in tail)
        return msg

    # ---------------------------------------------------------------- start
    def start(self, spec: ProcessSpec) -> subprocess.Popen:
        env = {**os.environ, **spec.env, "PYTHONUNBUFFERED": "1"}
        self.log(self.label, f"starting {spec.name}: {' '.join(spec.argv)}")
        path = self.log_path(spec.name)
        if path:
            with open(path, "ab") as fh:  # a restarted child appends to the same log
                proc = subprocess.Popen(spec.argv, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
        else:
            proc = subprocess.Popen(spec.argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
            threading.Thread(target=self._relay, args=(spec.name, proc.stdout), daemon=True).start()
        self.log(self.label, f"{spec.name} has pid {proc.pid}")
        self.procs.append((spec, proc))
        return proc

    def is_ready(self, spec: ProcessSpec) -> bool:
        if not all(os.path.exists(p) for p in spec.ready_files):
            return False
        if spec.health_url:
            try:
                r = httpx.get(spec.health_url, timeout=1.0)
                if r.status_code != 200:
                    return False
                if spec.require_ok and _says_not_ok(r):
                    return False
            except httpx.HTTPError:
                return False
        if spec.ready:
            try:
                return bool(spec.ready())
            except Exception:  # noqa: BLE001 - e.g. a ready file half written: not ready yet
                return False
        return True

    def wait_ready(self, spec: ProcessSpec, proc: subprocess.Popen) -> None:
        deadline = time.monotonic() + spec.ready_timeout_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if proc.poll() is not None:
                raise StartupError(self._describe_exit(spec, proc, " while starting"))
            if self.is_ready(spec):
                return
            time.sleep(0.1)
        if self._stop.is_set():
            raise StartupError("stopped while starting")
        what = spec.health_url or ", ".join(spec.ready_files) or "its ready check"
        raise StartupError(f"{spec.name} was not ready after {spec.ready_timeout_s:.0f} s ({what})"
                           + (f"; its log is {self.log_path(spec.name)}" if self.log_dir else ""))

    def launch(self, spec: ProcessSpec) -> subprocess.Popen:
        """Start one process and wait until it is ready (raises :class:`StartupError` if it is not)."""
        proc = self.start(spec)
        self.wait_ready(spec, proc)
        self.log(self.label, f"{spec.name} is ready")
        return proc

    def start_all(self) -> None:
        for wave in sorted({s.wave for s in self.specs}):
            started = [(spec, self.start(spec)) for spec in self.specs if spec.wave == wave]
            for spec, proc in started:
                self.wait_ready(spec, proc)
                self.log(self.label, f"{spec.name} is ready")

    def check(self) -> None:
        """Raise :class:`ProcessExited` if a started child has exited."""
        for spec, proc in self.procs:
            if proc.poll() is not None:
                raise ProcessExited(self._describe_exit(spec, proc, ""))

    # ---------------------------------------------------------------- stop
    def stop_all(self) -> None:
        """Stop every child, newest first: SIGTERM to its process group, SIGKILL after the grace period."""
        for spec, proc in reversed(self.procs):
            if proc.poll() is not None:
                continue
            self.log(self.label, f"stopping {spec.name}")
            _signal_group(proc, signal.SIGTERM)
            try:
                proc.wait(self.grace_s)
            except subprocess.TimeoutExpired:
                self.log(self.label, f"{spec.name} did not stop in {self.grace_s:.0f} s; killing it")
                _signal_group(proc, signal.SIGKILL)
                proc.wait()
        self.procs.clear()

    def _may_restart(self, name: str) -> bool:
        now = time.monotonic()
        recent = [t for t in self._restarts.get(name, []) if now - t < self.restart_window_s]
        recent.append(now)
        self._restarts[name] = recent
        return len(recent) <= self.max_restarts

    def request_stop(self, *_args) -> None:
        self._stop.set()

    # ---------------------------------------------------------------- run
    def run(self, on_ready=None) -> int:
        """Start everything, call ``on_ready()``, then wait for a signal or a child's death. Exit code."""
        # Signal handlers can only be set from the main thread (tests run the supervisor in another).
        main = threading.current_thread() is threading.main_thread()
        previous = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        code = 0
        try:
            try:
                self.start_all()
            except StartupError as exc:
                if not self._stop.is_set():
                    self.log(self.label, f"start-up failed: {exc}")
                    code = 1
                return code
            if on_ready:
                on_ready()
            while not self._stop.wait(0.5):
                for i, (spec, proc) in enumerate(self.procs):
                    if proc.poll() is None:
                        continue
                    if self._may_restart(spec.name):
                        # A crashed service comes back by itself (its state is in its stores).
                        self.log(self.label, f"{spec.name} exited with status {proc.returncode}; restarting it")
                        self.procs.pop(i)
                        self.start(spec)
                    else:
                        self.log(self.label, f"{spec.name} exited with status {proc.returncode} "
                                             f"{self.max_restarts + 1} times in {self.restart_window_s:.0f} s; "
                                             "stopping everything")
                        code = 1
                        self._stop.set()
                    break
            return code
        finally:
            self.stop_all()
            for s, h in previous.items():
                signal.signal(s, h)
            self.log(self.label, "all processes stopped")


def _says_not_ok(r: httpx.Response) -> bool:
    try:
        body = r.json()
    except (ValueError, json.JSONDecodeError):
        return False
    return isinstance(body, dict) and body.get("ok") is False


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass
