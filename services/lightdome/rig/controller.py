"""The rig controller: sole owner of the servo bus, camera and scanner; runs capture sessions.

The FastAPI app (``rig/app.py``) is a thin shell over this class, so tests and the ``capture`` command can
use it in-process too. Everything that changes is published on its :class:`~lightdome.rig.feed.ChangeFeed`.
It is the :class:`~lightdome.rig.host.SessionHost` of its sessions.

Jogs are relative to the commanded pose, kept in degrees (``_commanded``), not to the present position:
a relative step is added in degrees and converted to ticks once, so steps do not accumulate rounding.
An emergency stop latches: jog, home, start and resume answer 409 until torque is turned on again.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

import numpy as np

from lightdome.common.security import validate_name
from lightdome.hardware.errors import SoftLimitError
from lightdome.hardware.protocols import HardwareError
from lightdome.hardware.servo_driver import ServoDriver
from lightdome.models.plan import BUILTIN_PLANS, CapturePlan, builtin_plan
from lightdome.models.rig_config import RigConfig
from lightdome.models.session import Progress, RigState, ServoInfo, SessionInfo, SessionState
from lightdome.rig import devices
from lightdome.rig.feed import ChangeFeed
from lightdome.rig.images import THUMB_WIDTH, encode_png
from lightdome.rig.metrics import RigMetrics
from lightdome.rig.session import CaptureSession
from lightdome.stores.capture import CaptureStore

log = logging.getLogger(__name__)

ESTOP_IN_EFFECT = ("the emergency stop is in effect: clear it first with Torque on (POST /v1/torque "
                   '{"on": true}), then try again')


class Conflict(RuntimeError):
    """The request does not fit the rig's current state (HTTP 409)."""


class Unavailable(RuntimeError):
    """A device the request needs did not answer (HTTP 503)."""


class NotFound(KeyError):
    """No such session, frame or plate (HTTP 404)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "not found"


class RigController:
    def __init__(self, config: RigConfig, data_dir: str | Path, *, bus=None, camera=None, scanner=None,
                 monitor_interval_s: float = 0.5):
        self.config = config
        self.data_dir = Path(data_dir).absolute()
        self.bus = bus if bus is not None else devices.make_bus(config)
        self.driver = ServoDriver(self.bus, config)
        self.driver.on_states = self._on_states
        self._camera = camera
        self.world = None  # the simulated dome's world controls (sim camera only)
        self._scanner = scanner
        self._scanner_given = scanner is not None
        self.feed = ChangeFeed()
        self.metrics = RigMetrics()
        self.sessions: dict[str, CaptureSession] = {}
        self.active: CaptureSession | None = None
        self._lock = threading.RLock()
        self._thumbs: dict[str, tuple[int, bytes]] = {}
        self._servo_flags: list | None = None
        self._servo_values: list | None = None
        self._servo_published = 0.0
        self._monitor_interval_s = monitor_interval_s
        self._stop = threading.Event()
        self._monitor: threading.Thread | None = None
        self.fault: str | None = None
        self._commanded: dict[str, float] = {}  # degrees per axis, see the module docstring

    # ---- lifetime ---------------------------------------------------------------------------------------
    def start(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.bus.open()
        try:
            self.driver.setup(torque_on=True)
        except Exception as exc:  # a servo in fault at start: serve anyway so a person can reboot it
            self.fault = str(exc)
            log.warning("servo setup: %s", exc)
        self._mark_interrupted()
        with contextlib.suppress(Exception):
            self.driver.read_states()  # publishes the first servo snapshot
        self._monitor = threading.Thread(target=self._monitor_loop, name="servo-monitor", daemon=True)
        self._monitor.start()

    def stop(self) -> None:
        self._stop.set()
        if self.active is not None:
            self.active.request_abort()
            self.active.join(30)
        if self._monitor is not None:
            self._monitor.join(5)
        for dev in (self._camera, self._scanner, self.world):
            if dev is not None:
                with contextlib.suppress(Exception):
                    dev.close()
        self.bus.close()

    # ---- devices ----------------------------------------------------------------------------------------
    @property
    def camera(self):
        return self._camera

    @property
    def scanner(self):
        if self._scanner is None and not self._scanner_given:
            self._scanner = devices.make_scanner(self.config)
            self._scanner_given = True
        return self._scanner

    def ensure_camera(self) -> None:
        if self._camera is None:
            self._camera = devices.make_camera(self.config, pose_source=self._measured_pose)
            if self.world is None:
                self.world = devices.make_world(self.config)

    # ---- the simulated dome's time scale ------------------------------------------------------------------
    def set_time_scale(self, time_scale: float) -> None:
        """Virtual seconds per real second of the simulated dome (its exposures and its servo emulator's
        moves) and of this rig's configuration (settle sleeps, move timeouts, ETAs), together.

        Refused (:class:`Conflict`) while a session is active, paused included: its timing and its store's
        ``time_scale`` were fixed when it started; and on a rig without the simulated dome (``camera.kind``
        other than ``sim``), where there is no time scale to set. The dome first: if it refuses or does not
        answer (:class:`Unavailable`), nothing changes here.
        """
        with self._lock:
            s = self.active
            if s is not None:
                raise Conflict(f"cannot change the time scale while session {s.name!r} is {s.state}: a "
                               "running plan's timing must not change under it; let it finish or abort it "
                               "first")
            if self.config.camera.kind != "sim":
                raise Conflict("the time scale exists only on the simulated dome; this rig's camera is "
                               f"{self.config.camera.kind!r} (camera.kind: sim has one)")
            if self.world is None:
                self.world = devices.make_world(self.config)
            try:
                self.world.set_time_scale(time_scale)
            except HardwareError as exc:
                raise Unavailable(f"the simulated dome did not take the time scale: {exc}") from exc
            self.config.time_scale = float(time_scale)
            log.info("time scale %s (rig configuration, dome and servo emulator)", time_scale)

    def _measured_pose(self) -> dict[str, float]:
        return {n: s.present_position_deg for n, s in self.driver.last_states().items()}

    # ---- servo state ------------------------------------------------------------------------------------
    def _monitor_loop(self) -> None:
        while not self._stop.wait(self._monitor_interval_s):
            if self.driver.moving:
                continue  # a move polls the servos anyway
            with contextlib.suppress(Exception):
                self.driver.read_states()

    SERVO_PUBLISH_INTERVAL_S = 0.1  # positions during a move: at most 10 updates a second

    def _on_states(self, states) -> None:
        infos = self._servo_infos(states)
        # Publish only what a person would see change: 0.1° resolution, flags, whole degrees of temperature.
        flags = [(i.axis, i.moving, i.torque_enabled, i.hardware_error) for i in infos]
        values = [(round(i.present_position_deg, 1), round(i.goal_position_deg, 1), round(i.temperature_c),
                   round(i.voltage_v, 1)) for i in infos]
        now = time.monotonic()
        if flags == self._servo_flags and (values == self._servo_values or
                                           now - self._servo_published < self.SERVO_PUBLISH_INTERVAL_S):
            return
        self._servo_flags, self._servo_values, self._servo_published = flags, values, now
        self.feed.publish("servos", "servos", {"servos": [i.model_dump(mode="json") for i in infos]})
        faults = [i for i in infos if i.hardware_error]
        if faults:
            self.feed.publish("servos", "fault", {"servos": [i.model_dump(mode="json") for i in faults]})

    def _servo_infos(self, states) -> list[ServoInfo]:
        out = []
        for name, st in states.items():
            ax = self.config.axes[name]
            out.append(ServoInfo(axis=name, id=st.id, present_position_deg=st.present_position_deg,
                                 goal_position_deg=st.goal_position_deg, moving=st.moving,
                                 torque_enabled=st.torque_enabled, present_velocity_dps=st.present_velocity_dps,
                                 present_current_ma=st.present_current_ma, temperature_c=st.temperature_c,
                                 voltage_v=st.voltage_v, hardware_error=st.hardware_error,
                                 hardware_error_names=st.hardware_error_names, min_deg=ax.min_deg,
                                 max_deg=ax.max_deg))
        return out

    def servos(self, fresh: bool = True) -> list[ServoInfo]:
        states = self.driver.read_states() if fresh or not self.driver.last_states() else \
            self.driver.last_states()
        return self._servo_infos(states)

    # ---- manual control -----------------------------------------------------------------------------------
    def rig_state(self) -> RigState:
        if self.driver.estopped:
            return RigState.ESTOPPED
        if self.fault or any(st.hardware_error for st in self.driver.last_states().values()):
            return RigState.FAULT  # (the monitor's latest read; no bus traffic for a status)
        return RigState.CAPTURING if self.active is not None else RigState.READY

    def _refuse_while_capturing(self, what: str) -> None:
        s = self.active
        if s is not None and s.state != SessionState.PAUSED:
            raise Conflict(f"cannot {what} while session {s.name!r} is {s.state}; pause or abort it first")

    def _refuse_while_estopped(self, what: str) -> None:
        if self.driver.estopped:
            raise Conflict(f"cannot {what}: {ESTOP_IN_EFFECT}")

    def positions(self) -> dict[str, float]:
        return self.driver.positions()

    def _jog_base(self) -> dict[str, float]:
        """Where relative jogs start: the commanded pose while the servo still holds it as its goal, else
        the present position (after torque off, a reboot or a failed move the arm may be elsewhere)."""
        states = self.driver.read_states()
        base = {}
        for name, st in states.items():
            cmd = self._commanded.get(name)
            ax = self.config.axes[name]
            held = cmd is not None and ax.deg_to_ticks(cmd) == ax.deg_to_ticks(st.goal_position_deg)
            base[name] = cmd if held else st.present_position_deg
        return base

    def jog(self, pose: dict[str, float], relative: bool = False) -> dict[str, float]:
        with self._lock:
            self._refuse_while_capturing("jog")
            self._refuse_while_estopped("jog")
            if relative:
                base = self._jog_base()
                pose = {k: base[k] + v for k, v in pose.items()}
            self.driver.check_limits(pose)  # before anything is sent
            return self.move(pose)

    def home(self) -> dict[str, float]:
        with self._lock:
            self._refuse_while_capturing("home")
            self._refuse_while_estopped("home")
            return self.move(dict(self.config.home))

    def move(self, pose: dict[str, float]) -> dict[str, float]:
        """``driver.move`` (blocking until settled), timed into ``lightdome_rig_move_seconds``; the pose
        becomes the commanded one."""
        t0 = time.monotonic()
        try:
            measured = self.driver.move(pose)
        except Exception:
            for name in pose:  # stopped somewhere on the way: no longer a known commanded angle
                self._commanded.pop(name, None)
            raise
        self._commanded.update({k: float(v) for k, v in pose.items()})
        self.metrics.move_seconds.observe(time.monotonic() - t0)
        return measured

    def emergency_stop(self) -> None:
        """Torque off on every servo at once, latched until torque on; a running session fails."""
        self.driver.emergency_stop()
        self._commanded.clear()
        self.feed.publish("estop", "estop", {"estop": True})
        # A running session's next move raises EmergencyStopped, so it fails with that reason.

    def set_torque(self, on: bool) -> None:
        """Torque on (this is how an emergency stop is cleared) or off on every servo."""
        with self._lock:
            self._commanded.clear()  # with torque off the arm can be moved by hand
            if on:
                was_estopped = self.driver.estopped
                self.driver.enable()
                if was_estopped:
                    self.feed.publish("estop", "estop", {"estop": False})
            else:
                self._refuse_while_capturing("turn torque off")
                self.driver.torque_off()
            self.driver.read_states()

    def reboot(self, axes: list[str] | None = None) -> list[str]:
        with self._lock:
            self._refuse_while_capturing("reboot servos")
            names = axes or [f.axis for f in self.driver.faults()] or list(self.driver.ids)
            self._commanded.clear()
            self.driver.reboot(names, torque_on=True)
            self.fault = None
            self.driver.read_states()
            return names

    # ---- plans --------------------------------------------------------------------------------------------
    def resolve_plan(self, plan: str | CapturePlan) -> CapturePlan:
        if isinstance(plan, str):
            try:
                plan = builtin_plan(plan)
            except KeyError as exc:
                raise NotFound(f"unknown plan {plan!r}; built-in plans: {', '.join(BUILTIN_PLANS)}") from exc
        plan.check_limits(self.config)  # ValueError -> 422
        return plan

    # ---- sessions -----------------------------------------------------------------------------------------
    def store_path(self, name: str) -> Path:
        return self.data_dir / f"{validate_name(name, 'session name')}.zarr"

    def start_session(self, name: str, plan: str | CapturePlan, exposure_ms: float | None = None) -> SessionInfo:
        plan = self.resolve_plan(plan)
        with self._lock:
            if self.active is not None:
                raise Conflict(f"session {self.active.name!r} is {self.active.state}; one session per rig")
            path = self.store_path(name)
            if path.exists():
                raise Conflict(f"session {name!r} already exists ({path}); resume it or choose another name")
            self._refuse_while_estopped("start a session")
            self.ensure_camera()
            s = CaptureSession(self, name, plan, path, exposure_ms=exposure_ms)
            self._begin(s)
            return s.info()

    def resume_session(self, name: str) -> SessionInfo:
        """Resume a paused session, or continue a failed, aborted or interrupted one from its store."""
        with self._lock:
            s = self.active
            if s is not None and s.name == name and s.state in (SessionState.PAUSING, SessionState.PAUSED):
                s.request_resume()
                return s.info()
            if s is not None:
                raise Conflict(f"session {s.name!r} is {s.state}; one session per rig")
            path = self.store_path(name)
            if not path.exists():
                raise NotFound(f"unknown session {name!r}")
            store = CaptureStore.open(str(path), mode="r")
            attrs = store.attrs
            if attrs.get("status") == "success":  # (a failed scan after the last frame can be resumed)
                raise Conflict(f"session {name!r} is complete; nothing to resume")
            self._refuse_while_estopped("resume")
            faults = self.driver.faults()
            if faults:
                raise Conflict(f"cannot resume: {faults[0]}")
            plan = CapturePlan.model_validate(attrs["plan"])
            self.ensure_camera()
            s = CaptureSession(self, name, plan, path, resume=True)
            self._begin(s)
            return s.info()

    def _begin(self, s: CaptureSession) -> None:
        self.sessions[s.name] = s
        self.active = s
        self._thumbs.pop(s.name, None)
        s.start()

    def session_finished(self, s: CaptureSession) -> None:
        with self._lock:
            if self.active is s:
                self.active = None

    def pause(self, name: str) -> SessionInfo:
        s = self._active_named(name)
        if s.state not in (SessionState.RUNNING, SessionState.PAUSING):
            raise Conflict(f"session {name!r} is {s.state}; only a running session can pause")
        s.request_pause()
        return s.info()

    def abort(self, name: str) -> SessionInfo:
        s = self._active_named(name)
        s.request_abort()
        return s.info()

    def _active_named(self, name: str) -> CaptureSession:
        s = self.active
        if s is None or s.name != name:
            if name in self.sessions or self.store_path(name).exists():
                raise Conflict(f"session {name!r} is not running")
            raise NotFound(f"unknown session {name!r}")
        return s

    def session_info(self, name: str) -> SessionInfo:
        if name in self.sessions:
            return self.sessions[name].info()
        path = self.store_path(name)
        if not path.exists():
            raise NotFound(f"unknown session {name!r}")
        return self._info_from_store(name, path)

    def list_sessions(self) -> list[SessionInfo]:
        out = {}
        for p in sorted(self.data_dir.glob("*.zarr")):
            name = p.name[:-5]
            if name in self.sessions:
                out[name] = self.sessions[name].info()
            else:
                with contextlib.suppress(Exception):
                    out[name] = self._info_from_store(name, p)
        for name, s in self.sessions.items():
            out.setdefault(name, s.info())
        return list(out.values())

    def _info_from_store(self, name: str, path: Path) -> SessionInfo:
        store = CaptureStore.open(str(path), mode="r")
        a = store.attrs
        written = store.written_mask()
        status = a.get("status")
        return SessionInfo(
            name=name, state=SessionState.FINISHED, exit_status=status if status in ("success", "abort", "fail") else "fail",
            reason=a.get("reason"), plan=(a.get("plan") or {}).get("name", "?"), store=str(path),
            progress=Progress(frame=int(written.sum()), total=len(written),
                              backgrounds_done=int(store.backgrounds_written().sum()),
                              backgrounds_total=len(store.backgrounds_written())))

    def _mark_interrupted(self) -> None:
        """Stores left 'running' by a rig process that died are marked failed, so they can be resumed."""
        for p in self.data_dir.glob("*.zarr"):
            with contextlib.suppress(Exception):
                store = CaptureStore.open(str(p))
                if store.attrs.get("status") == "running":
                    store.set_status("fail", "interrupted: the rig process stopped during the session; "
                                             "resume continues from the first frame not written")

    # ---- images -------------------------------------------------------------------------------------------
    def set_thumbnail(self, name: str, index: int, image: np.ndarray) -> None:
        self._thumbs[name] = (index, encode_png(image, THUMB_WIDTH))

    def latest_thumbnail(self, name: str) -> tuple[int, bytes]:
        if name in self._thumbs:
            return self._thumbs[name]
        store = self._open_store(name)
        idx = np.flatnonzero(store.written_mask())
        if not idx.size:
            raise NotFound(f"session {name!r} has no frames yet")
        i = int(idx[-1])
        return i, encode_png(store.image(i), THUMB_WIDTH)

    def _open_store(self, name: str) -> CaptureStore:
        path = self.store_path(name)
        if not path.exists():
            raise NotFound(f"unknown session {name!r}")
        return CaptureStore.open(str(path), mode="r")

    def frame_png(self, name: str, index: int, thumbnail: bool = False) -> bytes:
        store = self._open_store(name)
        if not 0 <= index < store.n_frames:
            raise NotFound(f"session {name!r} has frames 0..{store.n_frames - 1}, not {index}")
        if not store.written_mask()[index]:
            raise NotFound(f"frame {index} of session {name!r} is not written yet")
        return encode_png(store.image(index), THUMB_WIDTH if thumbnail else None)

    def background_png(self, name: str, index: int) -> bytes:
        store = self._open_store(name)
        ok = store.backgrounds_written()
        if not 0 <= index < len(ok) or not ok[index]:
            raise NotFound(f"session {name!r} has no background plate {index}")
        return encode_png(np.asarray(store.background(index)))


__all__ = ["RigController", "Conflict", "NotFound", "Unavailable", "SoftLimitError"]
