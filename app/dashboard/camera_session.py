"""Camera calibration from the dashboard: a session with a printed board (issue 17).

A person opens a session (board, fixture pose), captures views from the live cameras (each
capture is one full-resolution image per camera, taken together by the previews service),
sees the corners each camera found, removes bad views, runs the calibration
(:func:`model.imaging.calibration.calibrate_from_detections`), reads the report and saves
the cameras (through :meth:`CalibrationService.set_cameras`, which checks them against the
live cameras and saves them atomically) or discards the session. The first capture, and the
next one after the reference view is removed, is the *reference view*: the board on its
fixture, which places the world.

On the simulated robot a :class:`~app.dashboard.board_holder.SimulatedBoardHolder` holds the
board up for each capture (the reference on the fixture); on a real robot a person holds it
and a capture just grabs.

The session owns its state; work (capture and detection, about a second at full
resolution; the calibration, about a second) runs in the service's own thread, so no request
blocks the event loop. Discarding a session while it works drops that work's result.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import math
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from app.contracts.calibration import (
    CameraCalibrationReport,
    CameraChangePublic,
    CameraSessionCreate,
    CameraSessionPublic,
    CharucoSpec,
)
from app.contracts.commands import CameraCalibration
from model.errors import InvalidRequest, TriRodError
from model.imaging.boards import (
    Board,
    BoardDetection,
    CharucoBoard,
    Chessboard,
    detect_board,
    draw_detection,
)
from model.imaging.calibration import (
    CalibrationError,
    CalibrationOptions,
    FixturePose,
    calibrate_from_detections,
)
from model.imaging.camera import Camera, camera_to_dict, cameras_to_dict

from .calibration import CalibrationService
from .hub import Hub
from .motion import Refused
from .overlay import encode_jpeg
from .previews import PreviewService

log = logging.getLogger("trirod.camera-session")

PREVIEW_WIDTH = 640
"""Width of the detection previews [px]."""
MIN_VIEWS = 3
"""Fewest views (each camera needs three usable ones)."""
LIVE_PERIOD_S = 0.3
"""While a session is open on real cameras, the live previews are refreshed this often [s]: the
person places the board by them (the previews service otherwise renews them only when the
robot's state changes)."""


class NotFound(Refused):
    """No such session, view or camera (the routes answer 404)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason, kind="not_found")


@dataclass
class _View:
    id: int
    reference: bool
    captured_at: float
    detections: tuple[BoardDetection, ...]
    jpegs: tuple[bytes, ...] = field(repr=False)


@dataclass
class _Session:
    id: str
    spec: CameraSessionCreate
    board: Board
    fixture: FixturePose
    options: CalibrationOptions
    names: tuple[str, ...]
    in_use: tuple[Camera, ...]
    created_at: float
    views: list[_View] = field(default_factory=list)
    next_id: int = 0
    busy: str = ""
    result: tuple[tuple[Camera, ...], Any] | None = None
    error: str = ""
    status: str = "open"
    closed: bool = False


def board_of(spec) -> Board:
    """The library's board from the contract's spec (already valid by its schema)."""
    try:
        if isinstance(spec, CharucoSpec):
            return CharucoBoard(spec.cols, spec.rows, spec.square_m, spec.marker_ratio * spec.square_m,
                                spec.dictionary)
        return Chessboard(spec.cols, spec.rows, spec.square_m)
    except InvalidRequest as exc:
        raise Refused(str(exc), kind="invalid") from None


def _finite(x: Any) -> Any:
    """The report's data with every non-finite number as None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def report_public(report) -> CameraCalibrationReport:
    data = _finite(report.to_dict())
    return CameraCalibrationReport.model_validate(data)


def _board_public(board: Board) -> dict:
    return {**board.to_dict(), "label": board.label()}


def _changes(new: tuple[Camera, ...], old: tuple[Camera, ...]) -> list[CameraChangePublic]:
    out = []
    for a, b in zip(new, old):
        rv, _ = cv2.Rodrigues(a.R_cam_world @ b.R_cam_world.T)
        out.append(CameraChangePublic(camera=a.name, focal_change_percent=100.0 * (a.fx / b.fx - 1.0),
                                      centre_moved_mm=1e3 * float(np.linalg.norm(a.center_world - b.center_world)),
                                      rotation_deg=math.degrees(float(np.linalg.norm(rv)))))
    return out


def detection_preview(image: np.ndarray, det: BoardDetection, width: int = PREVIEW_WIDTH) -> bytes:
    """JPEG of ``image`` about ``width`` px wide with the corners found drawn."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    f = min(1.0, width / w)
    small = cv2.resize(img, (round(w * f), round(h * f)), interpolation=cv2.INTER_AREA) if f < 1 else img
    scaled = BoardDetection(det.ids, (det.points + 0.5) * f - 0.5, (small.shape[1], small.shape[0]), det.message)
    return encode_jpeg(draw_detection(small, scaled))


class CameraCalibrationService:
    """One camera calibration session at a time; its work runs in the thread ``trirod-camcal``."""

    def __init__(self, hub: Hub, previews: PreviewService, calibration: CalibrationService, *,
                 report_path: Path, holder=None, busy_elsewhere=lambda: "") -> None:
        """``holder``: the simulated board holder (simulated robot), None on a real robot;
        ``busy_elsewhere()``: why a session cannot open now ('' if it can), e.g. a model calibration runs."""
        self.hub = hub
        self.previews = previews
        self.calibration = calibration
        self.report_path = Path(report_path)
        self.holder = holder
        self.busy_elsewhere = busy_elsewhere
        self._lock = threading.Lock()
        self._session: _Session | None = None
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="trirod-camcal")

    def close(self) -> None:
        with self._lock:
            if self._session is not None:
                self._session.closed = True
                self._session = None
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self.holder is not None:
            self.holder.end()

    def busy(self) -> str:
        """Why other calibration work must wait ('' if it need not)."""
        s = self._session
        return "" if s is None else f"a camera calibration session ({s.id}) is open: save or discard it first"

    # ------------------------------------------------------------------ commands (any thread)
    def create(self, spec: CameraSessionCreate) -> CameraSessionPublic:
        if self.previews.source is None:
            raise Refused(self.previews.unavailable or "cameras not available", kind="unavailable")
        board = board_of(spec.board)
        f = spec.fixture
        try:
            fixture = FixturePose.facing(tuple(f.center_m), f.azimuth_rad, f.tilt_rad, f.roll_rad)
        except (InvalidRequest, TriRodError) as exc:
            raise Refused(str(exc), kind="invalid") from None
        options = CalibrationOptions(fix_k3=not spec.free_k3, require_reference=not spec.allow_unseen_reference)
        setup = self.hub.setup
        if len(setup.cameras) != self.previews.count:
            raise Refused(f"the calibration in use has {len(setup.cameras)} cameras, the setup {self.previews.count}")
        with self._lock:
            if self._session is not None:
                raise Refused(self.busy())
            other = self.busy_elsewhere()
            if other:
                raise Refused(other)
            s = _Session(uuid.uuid4().hex[:12], spec, board, fixture, options, tuple(c.name for c in setup.cameras),
                         tuple(setup.cameras), time.time())
            self._session = s
            if self.holder is not None:
                self.holder.begin(board, fixture)
            else:
                threading.Thread(target=self._live, args=(s,), name="trirod-camcal-live", daemon=True).start()
            log.info("camera calibration session %s opened (%s)", s.id, board.label())
            return self._public(s)

    def current(self) -> CameraSessionPublic:
        with self._lock:
            return self._public(self._open())

    def capture(self) -> cf.Future:
        """Capture a view now (in the service's thread); the future gives the session."""
        with self._lock:
            s = self._idle()
            s.busy = "capturing"
            view_id = s.next_id
            s.next_id += 1
            reference = not any(v.reference for v in s.views)
        return self._pool.submit(self._capture_job, s, view_id, reference)

    def remove_view(self, view_id: int) -> CameraSessionPublic:
        with self._lock:
            s = self._idle()
            for k, v in enumerate(s.views):
                if v.id == view_id:
                    del s.views[k]
                    self._invalidate(s)
                    return self._public(s)
            raise NotFound(f"no view {view_id} in the session")

    def calibrate(self) -> cf.Future:
        """Run the calibration on the views (in the service's thread); the future gives the session
        or raises :class:`Refused` with the calibration's reason (too few views, a camera that
        does not see the reference board, ...)."""
        with self._lock:
            s = self._idle()
            if len(s.views) < MIN_VIEWS:
                raise Refused(f"{len(s.views)} views: capture at least {MIN_VIEWS} (15 to 25 recommended)")
            ref = [k for k, v in enumerate(s.views) if v.reference]
            if not ref:
                raise Refused("no reference view: capture the board on its fixture first")
            s.busy = "calibrating"
            views = list(s.views)
        return self._pool.submit(self._calibrate_job, s, views, ref[0])

    def save(self) -> CameraSessionPublic:
        """Save the calibrated cameras (checked against the live ones) and close the session."""
        with self._lock:
            s = self._idle()
            if s.result is None:
                raise Refused("nothing to save: run the calibration first")
            cameras, report = s.result
            s.busy = "saving"
        try:
            # Refused: nothing changed. The entry names the fixture: the poses are the robot frame's own
            entry = _finite(report.file_entry(self.report_path.name, made_at=time.time()))
            self.calibration.set_cameras(cameras_to_dict(list(cameras), calibration=entry))
        finally:
            with self._lock:
                s.busy = ""
        try:
            self._write_report(report)
        except OSError as exc:  # the cameras are saved and in use; the report is a convenience
            log.warning("calibration report not written: %s", exc)
        with self._lock:
            s.status, s.closed = "saved", True
            if self._session is s:
                self._session = None
            public = self._public(s)
        if self.holder is not None:
            self.holder.end()
        log.info("camera calibration session %s saved", s.id)
        return public

    def discard(self) -> CameraSessionPublic:
        """Close the session; nothing it found is kept (work under way is dropped)."""
        with self._lock:
            s = self._open()
            s.status, s.closed = "discarded", True
            self._session = None
            public = self._public(s)
        if self.holder is not None:
            self.holder.end()
        log.info("camera calibration session %s discarded", s.id)
        return public

    def preview(self, view_id: int, camera: int) -> bytes:
        with self._lock:
            s = self._open()
            for v in s.views:
                if v.id == view_id:
                    if not 0 <= camera < len(v.jpegs):
                        raise NotFound(f"camera {camera} does not exist (there are {len(v.jpegs)})")
                    return v.jpegs[camera]
        raise NotFound(f"no view {view_id} in the session")

    # ------------------------------------------------------------------ work (the service's thread)
    def _live(self, s: _Session) -> None:
        """Fresh live previews while the session is open (real cameras: the board moves, the robot does not)."""
        while not s.closed:
            self.previews.refresh()
            time.sleep(LIVE_PERIOD_S)

    def _capture_job(self, s: _Session, view_id: int, reference: bool) -> CameraSessionPublic:
        try:
            if s.closed:
                raise Refused("the session was closed")
            if self.holder is not None:
                self.holder.hold(reference)
            try:
                q_before = np.array(self.hub.motion.q_present)
                cap = self.previews.capture()
            finally:
                if self.holder is not None:
                    self.holder.release()
            self.previews.offer(cap, q_before)  # the live panels show what was captured
            dets = tuple(detect_board(img, s.board) for img in cap.images)
            jpegs = tuple(detection_preview(img, d) for img, d in zip(cap.images, dets))
        except Exception as exc:  # the capture failed: say why, keep the session
            with self._lock:
                s.busy = ""
                if not isinstance(exc, Refused):
                    s.error = f"capture failed: {exc}"
            if isinstance(exc, Refused):
                raise
            if not isinstance(exc, TriRodError):
                log.exception("calibration capture")
            raise Refused(f"capture failed: {exc}", kind="unavailable") from None
        with self._lock:
            s.busy = ""
            if s.closed:
                raise Refused("the session was closed during the capture")
            s.views.append(_View(view_id, reference, cap.time, dets, jpegs))
            self._invalidate(s)
            return self._public(s)

    def _calibrate_job(self, s: _Session, views: list[_View], reference: int) -> CameraSessionPublic:
        dets = [[v.detections[k] for v in views] for k in range(len(s.names))]
        try:
            cameras, report = calibrate_from_detections(
                dets, s.board, s.fixture, names=list(s.names), reference=reference,
                view_names=[f"{v.id:03d}" for v in views], options=s.options)
        except (CalibrationError, InvalidRequest) as exc:
            with self._lock:
                s.busy = ""
                s.error = str(exc)
            raise Refused(str(exc)) from None
        except Exception as exc:
            with self._lock:
                s.busy = ""
                s.error = f"the calibration failed: {type(exc).__name__}: {exc}"
            raise
        with self._lock:
            s.busy = ""
            if s.closed:
                raise Refused("the session was closed during the calibration")
            s.result = (tuple(cameras), report)
            s.error = ""
            return self._public(s)

    # ------------------------------------------------------------------ helpers (with the lock)
    def _open(self) -> _Session:
        if self._session is None:
            raise NotFound("no camera calibration session: open one with POST /api/calibration/camera")
        return self._session

    def _idle(self) -> _Session:
        s = self._open()
        if s.busy:
            raise Refused(f"the session is {s.busy}; wait until it is done")
        return s

    @staticmethod
    def _invalidate(s: _Session) -> None:
        s.result = None
        s.error = ""

    def _write_report(self, report) -> None:
        self.report_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.report_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(_finite(report.to_dict()), indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.report_path)

    def _status(self, s: _Session) -> str:
        if s.closed:
            return s.status
        if s.busy:
            return s.busy
        return "calibrated" if s.result is not None else "open"

    def _message(self, s: _Session) -> str:
        status = self._status(s)
        held = " (a simulated person holds it)" if self.holder is not None else ""
        if status == "saved":
            return "saved: the new calibration is in use"
        if status == "discarded":
            return "discarded: nothing changed"
        if status == "capturing":
            return "capturing: hold the board still" + held
        if status == "calibrating":
            return "calibrating ..."
        if status == "saving":
            return "saving ..."
        if status == "calibrated":
            return "check the report, then save the calibration or discard it"
        if not any(v.reference for v in s.views):
            c = np.asarray(s.fixture.center) * 1e3
            return (f"capture the reference view: the board on its fixture, centre ({c[0]:.0f}, {c[1]:.0f}, "
                    f"{c[2]:.0f}) mm" + held)
        if len(s.views) < MIN_VIEWS:
            return (f"capture views: the board held still, tilted 20 to 50 deg, near the images' edges too "
                    f"({MIN_VIEWS - len(s.views)} more needed)" + held)
        return f"{len(s.views)} views: run the calibration (15 to 25 views are recommended)" + held

    def _public(self, s: _Session) -> CameraSessionPublic:
        views = []
        for v in s.views:
            views.append({
                "id": v.id, "name": f"{v.id:03d}", "reference": v.reference, "captured_at": v.captured_at,
                "cameras": [{"camera": name, "found": d.found, "corners": d.count, "message": d.message,
                             "preview_url": f"/api/calibration/camera/views/{v.id}/cameras/{k}.jpg"}
                            for k, (name, d) in enumerate(zip(s.names, v.detections))]})
        report = result = changes = None
        if s.result is not None:
            cameras, rep = s.result
            report = report_public(rep)
            result = [CameraCalibration.model_validate(camera_to_dict(c), strict=False) for c in cameras]
            changes = _changes(cameras, s.in_use)
        return CameraSessionPublic.model_validate({
            "id": s.id, "status": self._status(s), "created_at": s.created_at, "board": _board_public(s.board),
            "fixture": s.fixture.to_dict(), "free_k3": s.spec.free_k3,
            "allow_unseen_reference": s.spec.allow_unseen_reference, "simulated_holder": self.holder is not None,
            "cameras": list(s.names), "views": views, "min_views": MIN_VIEWS,
            "needs_reference": not any(v.reference for v in s.views), "report": report, "result": result,
            "changes": changes, "error": s.error, "message": self._message(s)})
