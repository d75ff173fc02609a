"""The small protocols every piece of rig hardware sits behind.

Each has a real implementation (Dynamixel servos through dynamixel-sdk, an OpenCV camera, a scanner),
a *sim* implementation talking to the simulated dome (realistic timing, noise and faults), and for unit
tests an instant *mock*. The rig service only ever sees these protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class ServoState:
    """One servo's state as read from its control table, in engineering units."""

    id: int
    present_position_deg: float
    goal_position_deg: float
    moving: bool
    torque_enabled: bool
    present_velocity_dps: float = 0.0
    present_current_ma: float = 0.0
    temperature_c: float = 0.0
    voltage_v: float = 0.0
    hardware_error: int = 0
    hardware_error_names: list[str] = field(default_factory=list)


@runtime_checkable
class ServoBus(Protocol):
    """Raw access to the servos on one bus, in ticks. Exactly one owner per port."""

    def open(self) -> None: ...
    def close(self) -> None: ...
    def ping(self, servo_id: int) -> int: ...  # model number
    def read(self, servo_id: int, address: int, size: int) -> int: ...
    def write(self, servo_id: int, address: int, size: int, value: int) -> None: ...
    def sync_write(self, address: int, size: int, values: dict[int, int]) -> None: ...
    def sync_read(self, address: int, size: int, ids: list[int]) -> dict[int, int]: ...
    def reboot(self, servo_id: int) -> None: ...
    # Block reads used by the servo driver (lightdome.hardware.servo_driver): raw bytes per servo, and the
    # alert bit of each servo's latest status packet (set while its Hardware Error Status is non-zero).
    def sync_read_bytes(self, address: int, size: int, ids: list[int]) -> dict[int, bytes]: ...
    def fast_sync_read_bytes(self, address: int, size: int, ids: list[int]) -> dict[int, bytes]: ...
    alerts: dict[int, bool]


@dataclass
class CameraInfo:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_wc: list[list[float]]
    t_wc: list[float]
    model: str = "unknown"


@dataclass
class Frame:
    image: np.ndarray  # (H, W, 3) uint8, RGB
    timestamp: float  # unix seconds at exposure start
    exposure_ms: float
    meta: dict = field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    def info(self) -> CameraInfo: ...
    def set_exposure(self, exposure_ms: float) -> None: ...
    def capture(self) -> Frame: ...  # raises CameraError on a dropped frame
    def close(self) -> None: ...


@dataclass
class Exposure:
    """A triggered exposure whose image is read out and fetched later (see :class:`TriggeredCamera`)."""

    index: int  # the camera's frame number, to fetch it by
    timestamp: float  # unix seconds at exposure start
    exposure_ms: float
    meta: dict = field(default_factory=dict)


@runtime_checkable
class TriggeredCamera(Camera, Protocol):
    """Optional extension of :class:`Camera` for cameras that expose and read out separately.

    ``trigger()`` returns when the exposure *ends* (the scene may change from then on), ``fetch()`` gives the
    image once it is read out. A rig may therefore start the next move between the two. Cameras without it
    (OpenCV, synthetic) are driven through ``capture()``; see :func:`supports_trigger`.
    """

    def trigger(self) -> Exposure: ...  # raises CameraError when the frame was not taken
    def fetch(self, exposure: Exposure) -> Frame: ...  # raises CameraError when the image was lost


def supports_trigger(camera) -> bool:
    """Whether ``camera`` has the optional ``trigger()`` / ``fetch()`` pair of :class:`TriggeredCamera`."""
    return callable(getattr(camera, "trigger", None)) and callable(getattr(camera, "fetch", None))


@runtime_checkable
class DescribesScene(Protocol):
    """Optional: a camera of a simulated world that says what it shows (the dome's camera): ``details()``
    gives ``scene`` (name), ``scene_json``, ``lamp``, ``platform`` and ``exposure_ms``, each optional. A
    session records them in its capture store."""

    def details(self) -> dict: ...


@runtime_checkable
class HoldsObject(Protocol):
    """Optional: a camera that can show the platform without the object (the synthetic camera), so a
    session takes its background plates without asking an operator to lift the object."""

    object_present: bool


@runtime_checkable
class RangeScanner(Protocol):
    def scan(self) -> bytes: ...  # a PLY file (mesh or point cloud), object frame of the scanner, mm
    def close(self) -> None: ...


@runtime_checkable
class KnowsScanTruth(Protocol):
    """Optional: a range scanner of a simulated world that knows where its scan really lies (the dome's):
    ``scan_truth()`` gives the JSON of ``<scan>.truth.json`` (``object_from_scan``, 4×4 mm, and the other
    keys of ``GET /v1/scanner/truth``). A session records it with the scan, in the capture's attribute
    ``scan_truth``, for scoring the alignment only."""

    def scan_truth(self) -> dict: ...


class HardwareError(RuntimeError):
    """A device reported a fault that needs a person or a reboot (not retried automatically)."""


class CameraError(RuntimeError):
    """A frame was dropped or the camera stopped answering (safe to retry the exposure)."""
