"""The previews service: the only owner of the cameras.

Its thread (``trirod-previews``) makes the live previews while something changes (the
robot moves, a load is hung, a new estimate or calibration), draws the model and the
latest estimate over them (the paper's Fig. 10) and publishes a :class:`FramesPart`.
:meth:`PreviewService.capture` gives the runs service full-resolution frames; while a
run tracks, its captures become the previews too (one exposure, two uses).
"""

from __future__ import annotations

import logging
import threading
import time

import cv2
import numpy as np

from .hub import Hub, Snapshot
from .interfaces import Capture, CameraSource, Unavailable
from .overlay import draw_overlay, encode_jpeg
from .parts import FramesPart

log = logging.getLogger("trirod.previews")

MOVING_PERIOD_S = 0.1
"""Preview period while the robot moves or tracking runs [s] (previews at most ~0.2 s behind)."""


def shrink(image: np.ndarray, width: int) -> np.ndarray:
    """``image`` scaled to ``width`` pixels wide (aspect kept) by area averaging, fast: OpenCV's
    area resampling is about 3x quicker at an integer factor, so the bulk of the reduction is an
    integer one (a 2560 px frame: 3.2 -> 1.2 ms), the rest a small resize of the result."""
    h, w = image.shape[:2]
    size = (int(width), int(round(h * width / w)))
    k = w // int(width)
    if k >= 2:
        image = cv2.resize(image, (w // k, h // k), interpolation=cv2.INTER_AREA)
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


class PreviewService:
    """Owns the camera source; publishes :class:`FramesPart`; :meth:`capture` for the runs service."""

    def __init__(self, hub: Hub, cameras: CameraSource | Unavailable, *, rate_hz: float = 10.0,
                 preview_width: int = 480) -> None:
        self.hub = hub
        self.source = None if isinstance(cameras, Unavailable) else cameras
        self.unavailable = str(cameras) if isinstance(cameras, Unavailable) else None
        self.period = 1.0 / float(rate_hz)
        self.preview_width = int(preview_width)
        self._shutdown = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._key: tuple | None = None
        self._offered: tuple[Capture, np.ndarray] | None = None
        self._capture_lock = threading.Lock()
        self.on_capture: list = []
        """Callables ``f(capture)`` run in the capturing thread after every full-resolution
        capture (a recorder); they must be quick and must not raise."""

    @property
    def count(self) -> int:
        return 0 if self.source is None else int(self.source.count)

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of the full frames [px], None without cameras."""
        return None if self.source is None else tuple(self.source.size)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """The first previews now (so a started server has frames to show), then the thread."""
        if self.source is None:
            return
        try:
            snap = self.hub.snapshot()
            taken = time.time()
            self._publish(snap, self.source.preview(self.preview_width), np.array(snap.motion.q_present),
                          self._key_of(snap), taken)
        except Exception as exc:  # noqa: BLE001 - the thread retries and reports
            log.warning("first camera preview failed: %s", exc)
        self._thread = threading.Thread(target=self._loop, name="trirod-previews", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._shutdown.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.source is not None:
            self.source.close()

    # ------------------------------------------------------------------ for the runs service
    def capture(self) -> Capture:
        """Full-resolution frames of every camera, taken now (blocks for the exposure), with
        the joints the servos read meanwhile."""
        if self.source is None:
            raise RuntimeError(self.unavailable or "no cameras")
        with self._capture_lock:
            q_before = np.array(self.hub.motion.q_present)
            t_mono, t_unix = time.monotonic(), time.time()
            images = []
            for img in self.source.grab():
                a = np.asarray(img)
                a.flags.writeable = False
                images.append(a)
            q_after = np.array(self.hub.motion.q_present)
            q = 0.5 * (q_before + q_after)
            q.flags.writeable = False
            capture = Capture(tuple(images), t_unix, t_mono, q)
            for fn in self.on_capture:
                fn(capture)
        return capture

    def offer(self, capture: Capture, q_shown: np.ndarray) -> None:
        """A capture the runs service took (showing joints ``q_shown``): the next preview is made from it."""
        self._offered = (capture, np.asarray(q_shown, dtype=float))
        self._wake.set()

    def refresh(self) -> None:
        """Make a new preview soon (a new calibration, a new estimate)."""
        self._key = None
        self._wake.set()

    # ------------------------------------------------------------------ thread
    def _loop(self) -> None:
        try:  # previews are background work: one core for their parallel loops, the other stays free
            import numba

            numba.set_num_threads(1)
        except (ImportError, ValueError):
            pass
        failing = ""
        while not self._shutdown.is_set():
            t0 = time.monotonic()
            snap = self.hub.snapshot()
            offered, self._offered = self._offered, None
            key = self._key_of(snap)
            try:
                if offered is not None:
                    self._publish(snap, offered[0].images, offered[1], key, offered[0].time)
                elif key != self._key:
                    q = np.array(snap.motion.q_present)
                    taken = time.time()
                    self._publish(snap, self.source.preview(self.preview_width), q, key, taken)
                if failing:
                    log.info("camera previews work again")
                    failing = ""
                    self.hub.set_cameras_unavailable(None)
            except Exception as exc:  # noqa: BLE001 - report and retry
                reason = f"camera error: {exc}"
                if reason != failing:
                    log.exception("camera preview")
                    failing = reason
                    self.hub.set_cameras_unavailable(reason)
            busy = snap.motion.moving or (snap.runs.active is not None and snap.runs.active.track)
            wait = (MOVING_PERIOD_S if busy else self.period) - (time.monotonic() - t0)
            self._wake.wait(max(0.0, wait))
            self._wake.clear()

    @staticmethod
    def _key_of(snap: Snapshot) -> tuple:
        m = snap.motion
        runs = snap.runs
        est = runs.force if runs.latest == "force" else runs.joints
        return (m.q_present.tobytes(), None if m.sim_force is None else m.sim_force.tobytes(), id(est),
                snap.setup.version)

    def _publish(self, snap: Snapshot, images, q_shown: np.ndarray, key: tuple, taken: float) -> None:
        """Previews of ``images`` (taken at Unix time ``taken``, showing joints ``q_shown``)."""
        calib = snap.setup.cameras
        runs = snap.runs
        est = runs.force if runs.latest == "force" else runs.joints
        plain, over, thumbs = [], [], []
        size = (0, 0)
        for img, cam in zip(images, calib):
            img = np.asarray(img)
            h, w = img.shape[:2]
            if w > self.preview_width:
                img = shrink(img, self.preview_width)
            h, w = img.shape[:2]
            size = (w, h)
            scaled = cam.scaled(w / cam.width)
            drawn = draw_overlay(img, scaled, rods=snap.motion.model.rod_points,
                                 arms=(snap.motion.model.arm_A, snap.motion.model.arm_B),
                                 estimate_rods=None if est is None else est.rod_points)
            plain.append(encode_jpeg(img))
            over.append(encode_jpeg(drawn))
            small = drawn[::2, ::2, ::-1].copy()  # BGR -> RGB, half size for the frustum
            small.flags.writeable = False
            thumbs.append(small)
        self._seq += 1
        self.hub.publish(FramesPart(self._seq, taken, size, tuple(plain), tuple(over), tuple(thumbs),
                                    q_shown=q_shown))
        self._key = key
