"""The rig's Prometheus instruments, in their own registry (the app's ``/metrics`` serves it)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram


class RigMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.frames_captured = Counter("lightdome_rig_frames_captured_total",
                                       "frames written durably to a session store", registry=self.registry)
        self.backgrounds_captured = Counter("lightdome_rig_backgrounds_captured_total",
                                            "background plates written to a session store",
                                            registry=self.registry)
        self.move_seconds = Histogram("lightdome_rig_move_seconds", "servo moves, command to settled",
                                      registry=self.registry,
                                      buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30))
        self.sessions = Counter("lightdome_rig_sessions_total", "finished capture sessions by exit status",
                                ["exit_status"], registry=self.registry)
