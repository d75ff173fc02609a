"""One capture session: background plates, then every pose of the plan, into a capture store.

Durability and overlap: once frame i is exposed it is handed to a writer thread, which fetches its image
from the camera (a :class:`~lightdome.hardware.protocols.TriggeredCamera` such as the simulated dome reads
it out after the exposure; other cameras have it at hand already) and writes it (``written[i]`` last) while
the rig moves to pose i+1; before frame i+1 is exposed the session waits until frame i is durable. So at most
one frame is ever in flight, a crash loses at most that one, and a resumed session (same store, the plan's
pose order is saved in the store) starts at the first frame not written and never overwrites one. A frame
whose image is lost after its exposure (readout failed) is exposed again at its pose before the next one.

States: running → (pausing → paused → running)* → (aborting →) finished, with exit status success, abort or
fail and a reason. Pause and abort are deferred to the end of the current frame.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lightdome.core.conventions import AXES
from lightdome.hardware.protocols import (
    CameraError,
    DescribesScene,
    Frame,
    HoldsObject,
    KnowsScanTruth,
    supports_trigger,
)
from lightdome.models.plan import CapturePlan, estimate_plan, move_time
from lightdome.models.rig_config import wall_seconds
from lightdome.models.session import Progress, SessionInfo, SessionState
from lightdome.rig.host import SessionHost
from lightdome.stores.capture import CaptureStore

log = logging.getLogger(__name__)

CAMERA_RETRIES = 3


class _Aborted(Exception):
    pass


@dataclass
class _InFlight:
    """Frame ``index`` between its exposure and its durable write (fetch + write on the writer thread)."""

    store: CaptureStore
    index: int
    commanded: list[float]
    future: Future
    settled: bool = False


def camera_exposure_ms(camera, default: float) -> float:
    """The camera's current exposure time (ms), for estimates."""
    value = getattr(camera, "exposure_ms", None)  # a camera that keeps it (OpenCV, synthetic)
    if value is None and isinstance(camera, DescribesScene):
        with contextlib.suppress(Exception):
            value = camera.details().get("exposure_ms")
    try:
        value = float(value)
    except (TypeError, ValueError):
        return default
    return value if value > 0 else default


class CaptureSession:
    def __init__(self, ctl: SessionHost, name: str, plan: CapturePlan, store_path: Path, *,
                 resume: bool = False, exposure_ms: float | None = None):
        self.ctl = ctl
        self.name = name
        self.plan = plan
        self.store_path = Path(store_path)
        self.resume = resume
        self.exposure_ms = exposure_ms or plan.exposure_ms
        self.state = SessionState.RUNNING
        self.exit_status: str | None = None
        self.reason: str | None = None
        self.started_at = time.time()
        self.finished_at: float | None = None
        self.estimate = None
        self.progress = Progress(frame=0, total=0)
        self._pause = threading.Event()
        self._abort = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"session-{name}", daemon=True)
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"writer-{name}")
        self._frame_times: list[float] = []
        self._remaining_model: list[float] = []

    # ---- control (any thread) ----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    @property
    def active(self) -> bool:
        return self.state != SessionState.FINISHED

    def request_pause(self) -> None:
        if self.state == SessionState.RUNNING:
            self._pause.set()
            self._set_state(SessionState.PAUSING)

    def request_resume(self) -> None:
        if self.state in (SessionState.PAUSING, SessionState.PAUSED):
            self._pause.clear()
            self._set_state(SessionState.RUNNING)
            self._wake.set()

    def request_abort(self) -> None:
        if self.active and self.state != SessionState.ABORTING:
            self._abort.set()
            self._wake.set()
            self._set_state(SessionState.ABORTING)

    def info(self) -> SessionInfo:
        return SessionInfo(name=self.name, state=self.state, exit_status=self.exit_status, reason=self.reason,
                           plan=self.plan.name, store=str(self.store_path), progress=self.progress.model_copy(),
                           estimate=self.estimate, started_at=self.started_at, finished_at=self.finished_at)

    # ---- internals -----------------------------------------------------------------------------------------
    def _set_state(self, state: SessionState) -> None:
        self.state = state
        self.ctl.feed.publish("session", "state", self.info().model_dump(mode="json"))

    def _publish_progress(self) -> None:
        self.ctl.feed.publish("session", "progress", self.progress.model_dump(mode="json"))

    def _checkpoint(self, pending: _InFlight | None) -> None:
        """Between frames: honour a deferred abort or pause."""
        if self._abort.is_set():
            self._settle(pending)
            raise _Aborted()
        if self._pause.is_set():
            self._settle(pending)
            self._set_state(SessionState.PAUSED)
            while self._pause.is_set() and not self._abort.is_set():
                self._wake.wait(0.5)
                self._wake.clear()
            if self._abort.is_set():
                raise _Aborted()
            if self.state != SessionState.RUNNING:
                self._set_state(SessionState.RUNNING)

    def _settle(self, pending: _InFlight | None) -> bool:
        """Wait until the frame in flight is durable. If its image was lost after the exposure, expose it
        again at its pose and write it here; returns True then (the rig has moved back to that pose)."""
        if pending is None or pending.settled:
            return False
        try:
            pending.future.result()
            return False
        except CameraError as exc:  # exposed, but the image never arrived: safe to expose again
            log.warning("frame %d: %s; exposing it again", pending.index, exc)
            self._recapture(pending)
            return True
        finally:
            pending.settled = True

    def _recapture(self, f: _InFlight) -> None:
        commanded = dict(zip(AXES, f.commanded, strict=True))
        measured = self.ctl.move(commanded)
        self._settle_time()
        frame = self._capture(self.ctl.camera)
        self._write(f.store, f.index, frame, f.commanded, [measured[a] for a in AXES])

    def _settle_time(self) -> None:
        if self.plan.settle_ms:
            time.sleep(wall_seconds(self.plan.settle_ms / 1000.0, self.ctl.config.time_scale))

    @staticmethod
    def _expose_once(camera) -> Callable[[], Frame]:
        """Expose one frame; returns the function that gives its image.

        A triggered camera returns when the exposure ends and its image is fetched later (the writer thread
        does, while the rig moves on); any other camera captures here and the image is at hand.
        """
        if supports_trigger(camera):
            exposure = camera.trigger()
            return lambda: camera.fetch(exposure)
        frame = camera.capture()
        return lambda: frame

    def _expose(self, camera) -> Callable[[], Frame]:
        """:meth:`_expose_once`, exposing again when the camera drops the frame."""
        last = None
        for _ in range(CAMERA_RETRIES):
            try:
                return self._expose_once(camera)
            except CameraError as exc:  # a dropped frame: safe to expose again
                last = exc
        raise CameraError(f"camera dropped {CAMERA_RETRIES} exposures in a row: {last}")

    def _capture(self, camera) -> Frame:
        """Expose one frame and wait for its image (plates, re-exposures); retries dropped frames."""
        last = None
        for _ in range(CAMERA_RETRIES):
            try:
                return self._expose_once(camera)()
            except CameraError as exc:  # dropped, or its image lost: safe to expose again
                last = exc
        raise CameraError(f"camera dropped {CAMERA_RETRIES} exposures in a row: {last}")

    def _open_store(self, camera, poses_fn) -> tuple[CaptureStore, list[list[float]], list[float]]:
        if self.resume:
            store = CaptureStore.open(str(self.store_path))
            attrs = store.attrs
            store.set_status("running", None)
            return store, attrs["ordered_poses"], attrs["background_lambdas"]
        info = camera.info()
        cam = {k: v for k, v in asdict(info).items() if k != "model"}
        poses = poses_fn()
        lams = self.plan.background_lambdas()
        cfg = self.ctl.config
        attrs = {
            "session": self.name,
            "camera": cam,
            "camera_model": info.model,
            "lamp": {"distance_mm": cfg.lamp_distance_mm, "intensity": cfg.lamp_intensity},
            "plan": self.plan.model_dump(mode="json", by_alias=True),
            "rig_config": cfg.model_dump(mode="json"),
            "ordered_poses": poses,
            "background_lambdas": lams,
            "time_scale": cfg.time_scale,
            "platform": cfg.platform.model_dump(mode="json") if cfg.platform is not None else None,
        }
        if isinstance(camera, DescribesScene):  # the simulated dome says what it shows
            d = camera.details()
            if d.get("scene_json") is not None:
                attrs["scene"] = d["scene_json"]
                attrs["scene_name"] = d.get("scene")
            if isinstance(d.get("lamp"), dict):
                attrs["lamp"] = d["lamp"]
            if isinstance(d.get("platform"), dict):  # the dome knows its own platform
                attrs["platform"] = d["platform"]
        store = CaptureStore.create(str(self.store_path), n_frames=len(poses), height=info.height,
                                    width=info.width, n_backgrounds=len(lams), attrs=attrs)
        return store, poses, lams

    @contextlib.contextmanager
    def _object_removed(self, camera):
        """Background plates need the object off the platform: the sim dome hides it, a person lifts it."""
        world = self.ctl.world
        if world is not None:
            world.remove_object()
            try:
                yield
            finally:
                world.restore_object()
            return
        if isinstance(camera, HoldsObject):  # the synthetic camera
            camera.object_present = False
            try:
                yield
            finally:
                camera.object_present = True
            return
        self._operator_pause("remove the object from the platform for the background plates, then resume")
        yield
        self._operator_pause("put the object back on the platform, then resume")

    def _operator_pause(self, message: str) -> None:
        self.reason = message
        self._pause.set()
        self._checkpoint(None)
        self.reason = None

    def _run(self) -> None:
        ctl = self.ctl
        camera = ctl.camera
        store = None
        try:
            ctl.ensure_camera()
            camera = ctl.camera
            if self.exposure_ms:
                camera.set_exposure(self.exposure_ms)
            start = ctl.positions()
            exposure_ms = camera_exposure_ms(camera, ctl.config.camera.exposure_ms)
            self.estimate = estimate_plan(self.plan, ctl.config, start, exposure_ms)
            store, poses, lams = self._open_store(camera, lambda: self._ordered_poses(start))
            written = store.written_mask()
            bg_done = store.backgrounds_written()
            exp_s = (self.plan.exposure_ms or exposure_ms) / 1000.0
            self.progress = Progress(frame=int(written.sum()), total=len(poses),
                                     backgrounds_done=int(bg_done.sum()), backgrounds_total=len(lams))
            self._model_remaining(poses, written, start, exp_s)
            self._publish_progress()

            # Background plates (object removed), one per λ.
            todo_bg = [j for j in range(len(lams)) if not bg_done[j]]
            if todo_bg:
                with self._object_removed(camera):
                    for j in todo_bg:
                        self._checkpoint(None)
                        tm = time.monotonic()
                        ctl.move({"lambda": lams[j]})
                        tc = time.monotonic()
                        frame = self._capture(camera)
                        self.progress.move_s += tc - tm
                        self.progress.camera_s += time.monotonic() - tc
                        store.write_background(j, frame.image, lams[j])
                        ctl.metrics.backgrounds_captured.inc()
                        self.progress.backgrounds_done += 1
                        self._publish_progress()

            pending: _InFlight | None = None
            for i in np.flatnonzero(~written).tolist():
                self._checkpoint(pending)
                t0 = time.monotonic()
                commanded = dict(zip(AXES, poses[i], strict=True))
                measured = ctl.move(commanded)
                self.progress.move_s += time.monotonic() - t0
                self._settle_time()
                if self._settle(pending):  # frame i-1 is durable before frame i is exposed
                    measured = ctl.move(commanded)  # it was exposed again at its pose: come back
                    self._settle_time()
                tc = time.monotonic()
                fetch = self._expose(camera)  # returns at exposure end; the image may still be on its way
                self.progress.camera_s += time.monotonic() - tc
                m = [measured[a] for a in AXES]  # the pose measured for this exposure
                pending = _InFlight(store, i, poses[i],
                                    self._writer.submit(self._fetch_and_write, store, i, fetch, poses[i], m))
                self._frame_times.append(time.monotonic() - t0)
            self._settle(pending)
            scanner = ctl.scanner
            if scanner is not None and not store.has_scan():
                store.write_scan(scanner.scan(), self._scan_truth(scanner))
            self._finish(store, "success", None)
        except _Aborted:
            self._finish(store, "abort", "aborted on request")
        except Exception as exc:  # every failure ends the session with its reason; frames stay
            reason = f"{type(exc).__name__}: {exc}" if not str(exc).startswith(type(exc).__name__) else str(exc)
            self._finish(store, "fail", reason)
        finally:
            self._writer.shutdown(wait=True)

    @staticmethod
    def _scan_truth(scanner) -> dict | None:
        """The scan's true transform where the scanner knows it (the simulated dome's), for the capture's
        attribute ``scan_truth``; best effort: a scan without its truth is still a scan."""
        if not isinstance(scanner, KnowsScanTruth):
            return None
        try:
            return scanner.scan_truth()
        except Exception as exc:  # the truth scores the alignment only: never fail the capture over it
            log.warning("the scanner's truth is not available: %s", exc)
            return None

    def _ordered_poses(self, start: dict[str, float]) -> list[list[float]]:
        """The plan's poses in travel order, starting where the rig is after the background plates."""
        lams = self.plan.background_lambdas()
        after_plates = dict(start, **{"lambda": lams[-1]}) if lams else dict(start)
        return [p.as_list() for p in self.plan.ordered_poses(self.ctl.config, after_plates)]

    def _fetch_and_write(self, store: CaptureStore, i: int, fetch: Callable[[], Frame], commanded: list[float],
                         measured: list[float]) -> None:
        self._write(store, i, fetch(), commanded, measured)

    def _write(self, store: CaptureStore, i: int, frame, commanded: list[float], measured: list[float]) -> None:
        store.write_frame(i, frame.image, np.asarray(commanded), np.asarray(measured), frame.timestamp,
                          frame.exposure_ms)
        self.ctl.metrics.frames_captured.inc()  # counted once durable, like the progress below
        # progress after the frame is durable
        p = self.progress
        p.frame += 1
        p.latest_frame = i
        p.thumbnail_url = f"/v1/sessions/{self.name}/frames/{i}/thumbnail"
        p.pose = dict(zip(AXES, measured, strict=True))
        p.elapsed_s = time.time() - self.started_at
        if self._remaining_model:
            self._remaining_model.pop(0)
        p.eta_s = self._eta()
        self.ctl.set_thumbnail(self.name, i, frame.image)
        self._publish_progress()

    def _model_remaining(self, poses, written, start, exp_s) -> None:
        cur = dict(start)
        rig = self.ctl.config
        out = []
        for i in np.flatnonzero(~written).tolist():
            nxt = dict(zip(AXES, poses[i], strict=True))
            out.append(wall_seconds(move_time(rig, cur, nxt) + exp_s, rig.time_scale))
            cur = nxt
        self._remaining_model = out
        self.progress.eta_s = float(sum(out))

    def _eta(self) -> float:
        remaining = len(self._remaining_model)
        if len(self._frame_times) >= 3:  # measured pace once there is one
            pace = float(np.mean(self._frame_times[-10:]))
            return remaining * pace
        return float(sum(self._remaining_model))

    def _finish(self, store: CaptureStore | None, status: str, reason: str | None) -> None:
        self._writer.shutdown(wait=True)  # the frame in flight is written (or failed) before the status
        self.exit_status = status
        self.reason = reason
        self.ctl.metrics.sessions.labels(status).inc()
        self.finished_at = time.time()
        if store is not None:
            with contextlib.suppress(Exception):
                store.set_status(status, reason)
        self._set_state(SessionState.FINISHED)
        self.ctl.session_finished(self)
