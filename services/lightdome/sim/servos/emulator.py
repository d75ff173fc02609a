"""The servo bus emulator: several XM430-W350 on one pseudo-terminal, speaking Protocol 2.0.

``ServoEmulator`` is the bus (``lightdome.sim.servos.bus.ServoBus``: the servos, a virtual clock, bus and
servo faults, and ``handle(packet)``, the whole bus logic, usable without a pty) on a pty:
``start(link)`` opens a pty, symlinks ``link`` to its slave side and serves it from a background thread,
so other processes open ``link`` with the real dynamixel-sdk ``PortHandler``; ``start(link, control)``
also serves the control socket (``lightdome.sim.servos.control``). Every public method is thread-safe.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import termios
import threading
import time
import tty
from pathlib import Path

from lightdome.sim.servos import packet as pk
from lightdome.sim.servos.bus import ServoBus

log = logging.getLogger(__name__)

# Quiet gap after which a half-received packet is discarded (the firmware's packet timeout).
PARTIAL_PACKET_TIMEOUT_S = 0.02

_TERMIOS_SPEEDS = {getattr(termios, f"B{bps}"): bps for bps in
                   (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000,
                    1152000, 1500000, 2000000, 2500000, 3000000, 3500000, 4000000)
                   if hasattr(termios, f"B{bps}")}


class ServoEmulator(ServoBus):
    """Emulated Dynamixel bus on a pseudo-terminal. See the module docstring."""

    def __init__(self, ids=(1, 2, 3, 4), time_scale: float = 1.0, seed: int = 0, baud: int = 1_000_000,
                 drop_rate: float = 0.0, corrupt_rate: float = 0.0, latency_ms: float = 0.0,
                 initial_positions: dict[int, int] | None = None, wire_timing: bool = True) -> None:
        super().__init__(ids=ids, time_scale=time_scale, seed=seed, baud=baud, drop_rate=drop_rate,
                         corrupt_rate=corrupt_rate, latency_ms=latency_ms,
                         initial_positions=initial_positions, wire_timing=wire_timing)
        self._parser = pk.StreamParser()
        self._master: int | None = None
        self._slave: int | None = None
        self._link: Path | None = None
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._stop = threading.Event()
        self._control = None

    # -- the pty ------------------------------------------------------------------------------------
    def start(self, link_path: str | os.PathLike, control_path: str | os.PathLike | None = None) -> None:
        """Open a pty, point ``link_path`` at its slave and serve it (and, if given, the control
        socket) from background threads."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        link = Path(link_path)
        if link.exists() and not link.is_symlink():
            raise FileExistsError(f"{link} exists and is not a symlink")
        if link.is_symlink():
            link.unlink()  # a stale link from an emulator that was killed
        link.parent.mkdir(parents=True, exist_ok=True)
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline until the client sets its own mode
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        os.symlink(os.ttyname(slave), link)
        self._link = link
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="servo-emulator", daemon=True)
        self._thread.start()
        if control_path is not None:
            from lightdome.sim.servos.control import ControlServer

            control = ControlServer(self, control_path)
            try:
                control.start()
            except OSError:
                self.stop()  # leave nothing behind: no thread, no link
                raise
            self._control = control

    @property
    def link(self) -> Path | None:
        return self._link

    def stop(self) -> None:
        """Stop serving, close the pty and remove the link (if it still points at our pty)."""
        if self._control is not None:
            self._control.stop()
            self._control = None
        if self._thread is None:
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        self._thread.join(timeout=5)
        self._thread = None
        link = self._link
        if link is not None and link.is_symlink():
            with contextlib.suppress(OSError):
                if self._slave is not None and os.readlink(link) == os.ttyname(self._slave):
                    link.unlink()
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            if fd is not None and fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> ServoEmulator:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _read_bus_baud(self) -> int | None:
        try:
            attrs = termios.tcgetattr(self._master)
        except termios.error:
            return None
        return _TERMIOS_SPEEDS.get(attrs[5])

    def _serve(self) -> None:
        master = self._master
        assert master is not None
        last_rx = time.monotonic()
        while not self._stop.is_set():
            timeout = PARTIAL_PACKET_TIMEOUT_S if self._parser.pending() else 0.5
            try:
                ready, _, _ = select.select([master, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            if master not in ready:
                if self._parser.pending() and time.monotonic() - last_rx >= PARTIAL_PACKET_TIMEOUT_S:
                    with self._lock:
                        self._parser.reset()
                continue
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno == errno.EIO:  # no slave open (cannot happen while we hold it); wait
                    time.sleep(0.01)
                    continue
                raise
            last_rx = time.monotonic()
            baud = self._read_bus_baud()
            with self._lock:
                self.bus_baud = baud
                before = self._parser.discarded
                packets = self._parser.feed(data)
                self.stats["garbage_bytes"] += self._parser.discarded - before
            t_rx = last_rx
            for packet in packets:
                if packet.instruction == pk.STATUS:
                    continue  # our own kind (another servo's echo): ignore
                try:
                    replies = self.handle(packet)
                except Exception:  # a bug must not kill the bus thread
                    log.exception("error handling packet %r", packet)
                    continue
                self._send(master, replies, t_rx)
                t_rx = time.monotonic()  # a further packet in the same read is answered after this one

    def _send(self, master: int, replies: list[tuple[float, bytes]], t_rx: float) -> None:
        """Write each reply at its due time, counted from the instruction's arrival: a thread that woke
        late (GIL, a loaded machine) catches up instead of adding every delay on top."""
        due = t_rx
        for delay, raw in replies:
            due += delay
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            view = memoryview(raw)
            while view:
                try:
                    n = os.write(master, view)
                except BlockingIOError:
                    # Nobody is reading (the pty buffer is full): the bytes fall off the wire.
                    break
                except OSError:
                    return
                view = view[n:]
