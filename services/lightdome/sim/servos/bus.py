"""The servo bus's logic, without any I/O: several XM430-W350 answering Protocol 2.0 instruction packets.

``ServoBus`` owns the servos and a virtual clock (``VirtualClock``); ``handle(packet)`` is the whole bus
logic (which servo answers what, in which order, with which error byte, after which delay), the
instructions themselves are ``lightdome.sim.servos.instructions``. ``ServoEmulator``
(``lightdome.sim.servos.emulator``) puts it on a pseudo-terminal. Every public method is thread-safe.

Bus faults (applied to each status packet a servo sends): ``drop_rate`` (the reply is lost),
``corrupt_rate`` (one byte of the reply is flipped), ``latency_ms`` (extra delay before replying).
Servo faults: ``inject(id, "overload" | "overheat" | ..., at_time=, at_position=)`` latches a hardware
error (alert bit, torque off, only REBOOT clears it); ``set_stuck(id)`` freezes a servo's shaft.
"""

from __future__ import annotations

import random
import threading
import time

from lightdome.sim.servos import control_table as ct
from lightdome.sim.servos import packet as pk
from lightdome.sim.servos.instructions import HANDLERS, Instructions
from lightdome.sim.servos.servo import FAULT_BITS, FaultTrigger, Servo


class VirtualClock:
    """Monotonic time multiplied by ``time_scale`` (0 means: moves complete instantly, time runs 1:1)."""

    def __init__(self, time_scale: float = 1.0) -> None:
        self._real0 = time.monotonic()
        self._virt0 = 0.0
        self.time_scale = float(time_scale)

    @property
    def rate(self) -> float:
        return self.time_scale if self.time_scale > 0 else 1.0

    def now(self) -> float:
        return self._virt0 + (time.monotonic() - self._real0) * self.rate

    def set_scale(self, time_scale: float) -> None:
        v = self.now()
        self._real0, self._virt0 = time.monotonic(), v
        self.time_scale = float(time_scale)


class ServoBus(Instructions):
    """Emulated Dynamixel bus, without I/O. See the module docstring."""

    def __init__(self, ids=(1, 2, 3, 4), time_scale: float = 1.0, seed: int = 0, baud: int = 1_000_000,
                 drop_rate: float = 0.0, corrupt_rate: float = 0.0, latency_ms: float = 0.0,
                 initial_positions: dict[int, int] | None = None, wire_timing: bool = True) -> None:
        if baud not in ct.BAUD_CODES:
            raise ValueError(f"baud {baud} is not a Dynamixel baud rate ({sorted(ct.BAUD_CODES)})")
        ids = [int(i) for i in ids]
        if len(set(ids)) != len(ids) or not all(0 <= i <= pk.MAX_ID for i in ids):
            raise ValueError(f"servo IDs must be unique and within 0..{pk.MAX_ID}: {ids}")
        self._lock = threading.RLock()
        self.clock = VirtualClock(time_scale)
        self.rng = random.Random(seed)
        self.wire_timing = wire_timing
        self.drop_rate = 0.0
        self.corrupt_rate = 0.0
        self.latency_ms = 0.0
        self.set_faults(drop_rate=drop_rate, corrupt_rate=corrupt_rate, latency_ms=latency_ms)
        now = self.clock.now()
        positions = initial_positions or {}
        self.servos = [Servo(i, baud_code=ct.BAUD_CODES[baud], position=positions.get(i, 2048), now=now,
                             instant=self.clock.time_scale == 0) for i in ids]
        self.stats = {"packets": 0, "crc_errors": 0, "replies": 0, "dropped": 0, "corrupted": 0,
                      "not_heard": 0, "garbage_bytes": 0}
        self.bus_baud: int | None = None  # what the client set on the pty; None: unknown

    # -- faults and state (thread-safe) ---------------------------------------------------------
    def set_faults(self, drop_rate: float | None = None, corrupt_rate: float | None = None,
                   latency_ms: float | None = None, stuck: dict[int, bool] | list[int] | None = None,
                   load: dict[int, float] | None = None) -> None:
        """Change bus faults (probabilities per status packet) and, optionally, stuck servos / loads."""
        with self._lock:
            for name, value in (("drop_rate", drop_rate), ("corrupt_rate", corrupt_rate)):
                if value is not None:
                    if not 0.0 <= float(value) <= 1.0:
                        raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
                    setattr(self, name, float(value))
            if latency_ms is not None:
                if float(latency_ms) < 0:
                    raise ValueError(f"latency_ms must be >= 0, got {latency_ms}")
                self.latency_ms = float(latency_ms)
            if stuck is not None:
                items = stuck.items() if isinstance(stuck, dict) else ((i, True) for i in stuck)
                for sid, on in items:
                    self.set_stuck(int(sid), bool(on))
            if load is not None:
                for sid, units in load.items():
                    self._servo(int(sid)).extra_load_units = float(units)

    def clear_faults(self) -> None:
        """Bus faults off, no stuck servo, no load, pending injections cancelled. Latched hardware
        errors stay: only REBOOT clears them, as on hardware."""
        with self._lock:
            self.drop_rate = self.corrupt_rate = self.latency_ms = 0.0
            for s in self.servos:
                self.set_stuck(s.id, False)
                s.extra_load_units = 0.0
                s.triggers.clear()

    def faults(self) -> dict:
        with self._lock:
            return {"drop_rate": self.drop_rate, "corrupt_rate": self.corrupt_rate,
                    "latency_ms": self.latency_ms,
                    "stuck": [s.id for s in self.servos if s.stuck]}

    def set_stuck(self, servo_id: int, stuck: bool = True) -> None:
        with self._lock:
            s = self._servo(servo_id)
            now = self.clock.now()
            s.update(now)
            if s.stuck and not stuck and s.profile is not None:
                s.stuck = False
                s._start_move(now)  # the trajectory restarts from where the shaft was held
            s.stuck = stuck

    def inject(self, servo_id: int, fault: str, at_time: float | None = None,
               at_position: int | None = None) -> None:
        """Latch hardware error ``fault`` (overload, overheat, voltage, encoder, shock; or "stuck")
        now, ``at_time`` virtual seconds from now, and/or when the shaft reaches ``at_position``."""
        with self._lock:
            s = self._servo(servo_id)
            now = self.clock.now()
            s.update(now)
            if fault == "stuck":
                s.stuck = True
                return
            if fault not in FAULT_BITS:
                raise ValueError(f"unknown fault {fault!r}; one of {sorted(FAULT_BITS) + ['stuck']}")
            if at_time is not None and float(at_time) < 0:
                raise ValueError("at_time must be >= 0 (seconds from now)")
            s.triggers.append(FaultTrigger(FAULT_BITS[fault],
                                           None if at_time is None else now + float(at_time),
                                           None if at_position is None else int(at_position)))
            s.update(now)

    def set_time_scale(self, time_scale: float) -> None:
        if time_scale < 0:
            raise ValueError("time_scale must be >= 0")
        with self._lock:
            now = self.clock.now()
            for s in self.servos:
                s.update(now)
                s.instant = time_scale == 0
            self.clock.set_scale(time_scale)

    def now(self) -> float:
        """Virtual time, seconds."""
        return self.clock.now()

    def present_positions(self) -> dict[int, int]:
        """Present position (ticks) of every servo, keyed by its current ID."""
        with self._lock:
            now = self.clock.now()
            out = {}
            for s in self.servos:
                s.update(now)
                out[s.id] = s.reg(ct.ADDR_PRESENT_POSITION)
            return out

    def state(self) -> dict:
        """Registers of interest of every servo, the bus faults and counters."""
        with self._lock:
            now = self.clock.now()
            return {"time": now, "time_scale": self.clock.time_scale, "faults": self.faults(),
                    "stats": dict(self.stats), "bus_baud": self.bus_baud,
                    "servos": {str(s.id): s.state(now) for s in self.servos}}

    def servo(self, servo_id: int) -> Servo:
        """The servo object with this current ID (for in-process inspection; hold no reference long)."""
        return self._servo(servo_id)

    def _servo(self, servo_id: int) -> Servo:
        for s in self.servos:
            if s.id == servo_id:
                return s
        raise KeyError(f"no servo with ID {servo_id}")

    # -- bus logic --------------------------------------------------------------------------------
    def handle(self, packet: pk.Packet) -> list[tuple[float, bytes]]:
        """Process one instruction packet; return the status packets as (delay before it, bytes)."""
        with self._lock:
            self.stats["packets"] += 1
            now = self.clock.now()
            # A servo hears only packets at its baud rate, and only Protocol 2.0 if Protocol Type (13) is 2.
            listening = [s for s in self.servos if (self.bus_baud is None or s.baud == self.bus_baud)
                         and s.table[ct.ADDR_PROTOCOL_TYPE] == 2]
            if len(listening) < len(self.servos):
                self.stats["not_heard"] += 1
            secondary: list[Servo] = []
            if packet.id == pk.BROADCAST_ID:
                targets = listening
            else:
                targets = [s for s in listening if s.id == packet.id]
                # Secondary ID (12): obeyed by every servo that has it, answered by none of them.
                secondary = [s for s in listening if s.table[ct.ADDR_SECONDARY_ID] == packet.id
                             and s.id != packet.id]
            if not packet.crc_ok:
                self.stats["crc_errors"] += 1
                if packet.id == pk.BROADCAST_ID:
                    return []
                return self._apply_bus_faults([self._status(s, pk.ERR_CRC) for s in targets])
            if not targets and not secondary:
                return []
            handler = HANDLERS.get(packet.instruction)
            if handler is None:
                if packet.id == pk.BROADCAST_ID:
                    return []
                return self._apply_bus_faults([self._status(s, pk.ERR_INSTRUCTION) for s in targets])
            replies = handler(self, packet, targets + secondary, now)
            if secondary:
                replies = [r for r in replies if r is None or r[0] not in secondary]
            return self._apply_bus_faults(replies)

    def _status(self, s: Servo, error: int, data: bytes = b"", read: bool = False,
                ping: bool = False, reply_id: int | None = None,
                level: int | None = None) -> tuple[Servo, bytes] | None:
        """The status packet of servo ``s``, or None where its Status Return Level says to stay silent.
        ``reply_id``/``level``: the values from before the instruction changed them (a servo answers
        a WRITE to its ID with its old ID)."""
        level = s.status_return_level if level is None else level
        if not ping and (level == 0 or (level == 1 and not read)):
            return None
        return s, pk.build_status(s.id if reply_id is None else reply_id, error | s.alert, data)

    def _apply_bus_faults(self, replies) -> list[tuple[float, bytes]]:
        out = []
        carry = self.latency_ms / 1000.0  # time that passes before the next reply that gets through
        for item in replies:
            if item is None:
                continue
            s, raw = item
            delay, carry = carry, 0.0
            if self.wire_timing:  # the servo's Return Delay Time, then the bytes at the bus baud rate
                delay += s.return_delay_s + len(raw) * 10.0 / (self.bus_baud or s.baud or 1_000_000)
            if self.drop_rate and self.rng.random() < self.drop_rate:
                self.stats["dropped"] += 1
                carry = delay  # a lost reply still took its time on the wire
                continue
            if self.corrupt_rate and self.rng.random() < self.corrupt_rate:
                raw = bytearray(raw)
                i = self.rng.randrange(len(raw))
                raw[i] ^= self.rng.randrange(1, 256)
                raw = bytes(raw)
                self.stats["corrupted"] += 1
            self.stats["replies"] += 1
            out.append((delay, raw))
        return out
