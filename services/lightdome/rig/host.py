"""What a capture session needs from the rig that runs it (the controller is the one implementation).

The session depends on this protocol, not on :mod:`lightdome.rig.controller`, so the two do not import
each other and a session can be driven by a small test host.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from lightdome.models.rig_config import RigConfig
from lightdome.rig.feed import ChangeFeed
from lightdome.rig.metrics import RigMetrics


@runtime_checkable
class SessionHost(Protocol):
    config: RigConfig
    feed: ChangeFeed
    metrics: RigMetrics
    world: Any  # the simulated dome's world controls (object removal), None on hardware

    @property
    def camera(self) -> Any: ...

    @property
    def scanner(self) -> Any: ...

    def ensure_camera(self) -> None:
        """Open the camera (and the sim world) if not open yet."""

    def positions(self) -> dict[str, float]:
        """Present position of every axis, degrees (read from the servos)."""

    def move(self, pose: dict[str, float]) -> dict[str, float]:
        """Move to ``pose`` (degrees), blocking until settled; returns the measured pose."""

    def set_thumbnail(self, name: str, index: int, image: np.ndarray) -> None:
        """The session's latest frame, for ``GET /v1/sessions/{name}/thumbnail``."""

    def session_finished(self, session: Any) -> None:
        """Called once by the session's thread when it has finished."""
