"""Runtime control channel of the servo emulator: a unix socket speaking JSON lines.

One JSON object per line in, one per line out (``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``).
Commands:

- ``{"cmd": "ping"}``
- ``{"cmd": "state"}`` -> ``{"servos": {"1": {present_position, goal_position, moving, torque_enable,
  hardware_error, temperature, ...}}, "faults": {...}, "stats": {...}, "time": virtual s}``
- ``{"cmd": "set_faults", "drop_rate": P, "corrupt_rate": P, "latency_ms": X, "stuck": {"2": true},
  "load": {"1": 300}}`` (every key optional)
- ``{"cmd": "clear_faults"}`` (bus faults, stuck, loads, pending injections; latched errors stay)
- ``{"cmd": "inject", "id": 2, "fault": "overload", "at_time": s, "at_position": ticks}``
  (fault: overload, overheat, voltage, encoder, shock, stuck)
- ``{"cmd": "set_time_scale", "time_scale": X}``
"""

from __future__ import annotations

import contextlib
import json
import os
import socketserver
import threading
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError

# the client side lives with the other clients of the simulation, below the rig that uses it
from lightdome.hardware.sim_devices import ControlError, EmulatorClient, default_control_path

__all__ = ["ControlError", "ControlRequest", "ControlServer", "EmulatorClient", "default_control_path",
           "dispatch"]


FaultKind = Literal["overload", "overheat", "overheating", "voltage", "encoder", "shock", "stuck"]


class PingCommand(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cmd: Literal["ping"]


class StateCommand(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cmd: Literal["state"]


class SetFaultsCommand(BaseModel):
    """Change bus faults; keys left out keep their value."""

    model_config = ConfigDict(extra="forbid")
    cmd: Literal["set_faults"]
    drop_rate: float | None = Field(None, ge=0, le=1, description="probability a status packet is lost")
    corrupt_rate: float | None = Field(None, ge=0, le=1,
                                       description="probability one byte of a status packet is flipped")
    latency_ms: float | None = Field(None, ge=0, le=10_000, description="extra delay before replies")
    stuck: dict[int, bool] | list[int] | None = Field(None, description="servo id -> shaft blocked")
    load: dict[int, float] | None = Field(None, description="servo id -> external load, 2.69 mA units")


class ClearFaultsCommand(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cmd: Literal["clear_faults"]


class InjectCommand(BaseModel):
    """Latch a hardware error now, ``at_time`` virtual seconds from now and/or at a shaft position."""

    model_config = ConfigDict(extra="forbid")
    cmd: Literal["inject"]
    id: int = Field(ge=0, le=252)
    fault: FaultKind
    at_time: float | None = Field(None, ge=0)
    at_position: int | None = Field(None, ge=-1_048_575, le=1_048_575)


class SetTimeScaleCommand(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cmd: Literal["set_time_scale"]
    time_scale: float = Field(ge=0, le=10_000)


class ControlRequest(RootModel):
    """One line of the emulator's control protocol."""

    root: Annotated[
        PingCommand | StateCommand | SetFaultsCommand | ClearFaultsCommand | InjectCommand | SetTimeScaleCommand,
        Field(discriminator="cmd"),
    ]


def dispatch(emulator, request: dict) -> dict:
    """Validate one control command, run it against ``emulator`` and return the reply object."""
    try:
        command = ControlRequest.model_validate(request).root
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(x) for x in e['loc']) or 'command'}: {e['msg']}"
                             for e in exc.errors())
        raise ValueError(f"invalid control command {request.get('cmd')!r}: {problems}") from None
    if isinstance(command, PingCommand):
        return {"ok": True}
    if isinstance(command, StateCommand):
        return {"ok": True, **emulator.state()}
    if isinstance(command, SetFaultsCommand):
        emulator.set_faults(drop_rate=command.drop_rate, corrupt_rate=command.corrupt_rate,
                            latency_ms=command.latency_ms, stuck=command.stuck, load=command.load)
        return {"ok": True, "faults": emulator.faults()}
    if isinstance(command, ClearFaultsCommand):
        emulator.clear_faults()
        return {"ok": True, "faults": emulator.faults()}
    if isinstance(command, InjectCommand):
        emulator.inject(command.id, command.fault, at_time=command.at_time, at_position=command.at_position)
        return {"ok": True}
    emulator.set_time_scale(command.time_scale)
    return {"ok": True}


class _Handler(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        for line in self.rfile:
            if not line.strip():
                continue
            try:
                request = json.loads(line)
                if not isinstance(request, dict):
                    raise ValueError("a command is a JSON object like {\"cmd\": \"state\"}")
                reply = dispatch(self.server.emulator, request)  # type: ignore[attr-defined]
            except (ValueError, KeyError, TypeError) as exc:
                reply = {"ok": False, "error": str(exc)}
            self.wfile.write(json.dumps(reply).encode() + b"\n")
            self.wfile.flush()


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    allow_reuse_address = True


class ControlServer:
    """Serves the control protocol for one emulator on a unix socket (background thread)."""

    def __init__(self, emulator, path: str | os.PathLike) -> None:
        self.emulator = emulator
        self.path = Path(path)
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()
        self._server = _Server(os.fspath(self.path), _Handler)
        self._server.emulator = self.emulator  # type: ignore[attr-defined]
        os.chmod(self.path, 0o600)  # only this user may inject faults
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="servo-emulator-control", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
