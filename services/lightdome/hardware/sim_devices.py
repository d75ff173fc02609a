"""Clients of the simulated dome (``lightdome sim dome``): its camera, range scanner and world controls.

``SimDomeCamera`` and ``SimDomeScanner`` implement the :class:`~lightdome.hardware.protocols.Camera` and
:class:`~lightdome.hardware.protocols.RangeScanner` protocols over HTTP, so the rig service drives the
simulated dome exactly as it drives hardware. ``SimDomeWorld`` reaches what only a simulation has:
removing the object (for background plates), injecting camera faults and the time scale.

    cam = SimDomeCamera("http://127.0.0.1:8310")
    frame = cam.capture()            # Frame; frame.meta["angles_deg"] = present α, β, γ, λ
    exp = cam.trigger()              # returns at exposure end; the dome renders in the background
    frame = cam.fetch(exp)           # ... and this waits for the image
    SimDomeWorld(url, token).remove_object()

``EmulatorClient`` speaks to the servo emulator's control socket (``<link>.ctl``; the server side is
:mod:`lightdome.sim.servos.control`): ``lightdome capture --drop-rate`` sets its bus faults with it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from lightdome.hardware.protocols import CameraError, CameraInfo, Exposure, Frame, HardwareError


def _headers(token: str | None) -> dict:
    return {"Authorization": f"Bearer {token}"} if token else {}


def _detail(resp: httpx.Response) -> str:
    try:
        return str(resp.json().get("detail", resp.text))
    except (ValueError, AttributeError):
        return resp.text


class _Client:
    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0):
        import os

        self.url = url.rstrip("/")
        self.token = token if token is not None else os.environ.get("LIGHTDOME_TOKEN")
        self._http = httpx.Client(base_url=self.url, timeout=timeout, headers=_headers(self.token))

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, path: str, error=HardwareError, **kw) -> httpx.Response:
        try:
            resp = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise error(f"simulated dome at {self.url} did not answer {method} {path}: {exc}") from exc
        if resp.status_code >= 400:
            raise error(f"simulated dome: {method} {path} -> {resp.status_code}: {_detail(resp)}")
        return resp


class SimDomeCamera(_Client):
    """The dome's camera, a :class:`~lightdome.hardware.protocols.TriggeredCamera`.

    ``capture()`` exposes and reads out in one call; ``trigger()`` returns at exposure end and ``fetch()``
    gets the image later, so the rig can move while the dome renders. Each raises :class:`CameraError` on a
    dropped frame or lost readout (expose again).
    """

    def info(self) -> CameraInfo:
        d = self._call("GET", "/v1/camera/info", CameraError).json()
        return CameraInfo(width=d["width"], height=d["height"], fx=d["fx"], fy=d["fy"], cx=d["cx"],
                          cy=d["cy"], R_wc=d["R_wc"], t_wc=d["t_wc"], model=d.get("model", "lightdome-sim"))

    def details(self) -> dict:
        """Everything the dome says about its camera: intrinsics, exposure, lamp, scene (JSON)."""
        return self._call("GET", "/v1/camera/info", CameraError).json()

    def set_exposure(self, exposure_ms: float) -> None:
        self._call("PUT", "/v1/camera/exposure", CameraError, json={"exposure_ms": float(exposure_ms)})

    def capture(self) -> Frame:
        """Expose and read out one frame in one call."""
        return self._frame(self._call("POST", "/v1/camera/capture", CameraError, params={"format": "npy"}))

    def trigger(self) -> Exposure:
        """Expose one frame; returns when the exposure ends (the image is still being read out).

        ``Exposure.meta`` holds the dome's frame metadata (``angles_deg`` at exposure start, ``ticks``...).
        """
        meta = self._call("POST", "/v1/camera/trigger", CameraError).json()
        return Exposure(index=int(meta["index"]), timestamp=float(meta["timestamp"]),
                        exposure_ms=float(meta["exposure_ms"]), meta=meta)

    def fetch(self, exposure: Exposure | int, timeout_s: float = 30.0) -> Frame:
        """The image of a triggered exposure, once read out (waits up to ``timeout_s``)."""
        index = exposure.index if isinstance(exposure, Exposure) else int(exposure)
        return self._frame(self._call("GET", f"/v1/camera/frames/{index}", CameraError,
                                      params={"format": "npy", "timeout_s": timeout_s}))

    @staticmethod
    def _frame(resp: httpx.Response) -> Frame:
        meta = json.loads(resp.headers.get("X-Lightdome-Frame", "{}"))
        image = np.load(io.BytesIO(resp.content), allow_pickle=False)
        return Frame(image=image, timestamp=float(meta.get("timestamp", time.time())),
                     exposure_ms=float(meta.get("exposure_ms", 0.0)), meta=meta)


class SimDomeScanner(_Client):
    """The dome's range scanner: ``scan()`` gives PLY bytes in the scanner's (misaligned) frame."""

    def scan(self) -> bytes:
        return self._call("POST", "/v1/scanner/scan").content

    def scan_truth(self) -> dict:
        """The scan's true transform, ``object_from_scan`` and ``scan_from_object`` (for scoring alignment
        only; :class:`~lightdome.hardware.protocols.KnowsScanTruth`)."""
        return self._call("GET", "/v1/scanner/truth").json()


class SimDomeWorld(_Client):
    """World controls of the simulated dome (need the dome's token when it has one)."""

    def healthz(self) -> dict:
        return self._call("GET", "/healthz").json()

    def wait_ready(self, timeout: float = 30.0) -> dict:
        """Poll ``/healthz`` until the dome answers; raises :class:`HardwareError` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.healthz()
            except HardwareError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def status(self) -> dict:
        return self._call("GET", "/v1/world").json()

    def set_object_present(self, present: bool) -> dict:
        return self._call("PUT", "/v1/world/object", json={"present": bool(present)}).json()

    def remove_object(self) -> dict:
        return self.set_object_present(False)

    def restore_object(self) -> dict:
        return self.set_object_present(True)

    def set_lamp(self, on: bool) -> dict:
        """Switch the dome's lamp on or off."""
        return self._call("PUT", "/v1/world/lamp", json={"on": bool(on)}).json()

    def set_time_scale(self, time_scale: float) -> dict:
        """The dome's time scale: its camera's exposures and its servo emulator's moves (0 = instant)."""
        return self._call("PUT", "/v1/world/time_scale", json={"time_scale": float(time_scale)}).json()

    def set_camera_faults(self, drop_next: int = 0, drop_probability: float = 0.0,
                          lose_frames: list[int] | tuple[int, ...] = ()) -> dict:
        """Drop the next ``drop_next`` frames (and each later one with ``drop_probability``): the trigger
        fails; lose the readout of the dome's frames numbered ``lose_frames``: the trigger succeeds, the
        fetch fails."""
        return self._call("PUT", "/v1/faults/camera",
                          json={"drop_next": int(drop_next), "drop_probability": float(drop_probability),
                                "lose_frames": [int(i) for i in lose_frames]}).json()

    def clear_faults(self) -> dict:
        return self._call("DELETE", "/v1/faults").json()


# ---- the servo emulator's control socket (lightdome.sim.servos.control serves it) --------------------
def default_control_path(link: str | os.PathLike) -> Path:
    """``<link>.ctl``: where the emulator listens unless told otherwise."""
    return Path(f"{os.fspath(link)}.ctl")


class ControlError(RuntimeError):
    """The emulator refused a control command."""


class EmulatorClient:
    """Client of the control socket. ``EmulatorClient("/tmp/dxl.ctl").state()["servos"]["1"]``."""

    def __init__(self, path: str | os.PathLike, timeout: float = 5.0) -> None:
        self.path = Path(path)
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._file = None
        self._lock = threading.Lock()

    def _connect(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout)
        sock.connect(os.fspath(self.path))
        self._sock = sock
        self._file = sock.makefile("rwb")

    def request(self, cmd: str, **params: Any) -> dict:
        """Send one command, return the reply; raises ControlError if the emulator refused it."""
        with self._lock:
            if self._sock is None:
                self._connect()
            assert self._file is not None
            try:
                self._file.write(json.dumps({"cmd": cmd, **params}).encode() + b"\n")
                self._file.flush()
                line = self._file.readline()
            except OSError:
                self.close_unlocked()
                raise
            if not line:
                self.close_unlocked()
                raise ConnectionError("emulator closed the control connection")
        reply = json.loads(line)
        if not reply.get("ok"):
            raise ControlError(reply.get("error", "unknown error"))
        return reply

    def ping(self) -> bool:
        return bool(self.request("ping")["ok"])

    def state(self) -> dict:
        """Every servo's registers of interest (keyed by str(id)), the faults and counters."""
        return self.request("state")

    def servo(self, servo_id: int) -> dict:
        return self.state()["servos"][str(servo_id)]

    def set_faults(self, **faults: Any) -> dict:
        """drop_rate, corrupt_rate, latency_ms, stuck={id: bool}, load={id: current units}."""
        if isinstance(faults.get("stuck"), dict):
            faults["stuck"] = {str(k): v for k, v in faults["stuck"].items()}
        if isinstance(faults.get("load"), dict):
            faults["load"] = {str(k): v for k, v in faults["load"].items()}
        return self.request("set_faults", **faults)["faults"]

    def clear_faults(self) -> dict:
        return self.request("clear_faults")["faults"]

    def inject(self, servo_id: int, fault: str, at_time: float | None = None,
               at_position: int | None = None) -> None:
        params: dict[str, Any] = {"id": servo_id, "fault": fault}
        if at_time is not None:
            params["at_time"] = at_time
        if at_position is not None:
            params["at_position"] = at_position
        self.request("inject", **params)

    def set_time_scale(self, time_scale: float) -> None:
        self.request("set_time_scale", time_scale=time_scale)

    def close_unlocked(self) -> None:
        for f in (self._file, self._sock):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()
        self._file = self._sock = None

    def close(self) -> None:
        with self._lock:
            self.close_unlocked()

    def __enter__(self) -> EmulatorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
