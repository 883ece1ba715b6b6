"""The recorder service: an experiment kept as one MCAP file, and the same messages live.

It owns nothing of the robot: it subscribes to what the services already announce, the hub's
parts (the model at the present joints, estimates, the reference, stops and faults, the
calibration), the motion service's readings (the control rate), the previews service's
full-resolution captures and the force stream's messages. Each hook only hands a closure over
immutable data to the writer thread (:class:`app.recording.writer.RecordingWriter`): it never
waits, and when the writer falls behind the item is dropped and counted.

One recording at a time, in ``DATA_DIR/recordings/ID.mcap``, with ``ID.json`` beside it (its
:class:`RecordingPublic`; one left saying "recording" by a server that died is reported as
interrupted). With a live sink (``trirod serve --foxglove-port``) the same messages also go to
Foxglove while nothing is recorded.
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.contracts.recordings import DEFAULT_JPEG_QUALITY, RecordingCreate, RecordingPublic
from app.recording import messages as M
from app.recording import topics as T
from app.recording.container import McapFile
from app.recording.writer import Limits, LiveSink, RecordingWriter
from app.version import package_version

from .hub import Hub
from .interfaces import Capture
from .motion import Refused
from .parts import MotionPart, Reference, RunsPart, SetupPart

log = logging.getLogger("trirod.recorder")

SCENE_PERIOD_S = 1.0 / 30.0
"""The 3-D scene (transforms, rods, arrow) is recorded at most this often [s]."""


@dataclass
class _Active:
    public: RecordingPublic
    path: Path
    file: McapFile
    encoding: str
    quality: int
    t0_mono: float
    captures: int = 0


@dataclass
class _Seen:
    """What the hooks compare a new part with (the writer thread never reads it)."""

    motion: MotionPart | None = None
    runs: RunsPart | None = None
    setup_version: int = -1
    scene_t: float = 0.0
    estimate_rods: Any = None
    force: Any = None
    force_label: str = ""


class RecorderService:
    """Recordings through the API, fed by the services' hooks; ``live``: Foxglove's live stream."""

    def __init__(self, hub: Hub, folder: Path, *, motion, previews, force, truth=None, live: LiveSink | None = None,
                 replay: bool = False) -> None:
        self.hub = hub
        self.folder = Path(folder)
        self.truth = truth
        self.previews = previews
        self.replay = bool(replay)
        self._last_capture = 0.0
        self.writer = RecordingWriter(live=live)
        self._lock = threading.Lock()
        self._active: _Active | None = None
        self._records: dict[str, RecordingPublic] = {}
        self._seen = _Seen()
        self._offset = time.time() - time.monotonic()
        self._capture_n = 0
        self._load_sidecars()
        if live is not None:
            live.advertise(T.topics_of([c.name for c in hub.setup.cameras]))
        hub.subscribe(self._on_part)
        motion.on_reading.append(self._on_reading)
        previews.on_capture.append(self._on_capture)
        if force is not None:
            force.on_message.append(self._on_force)

    # ------------------------------------------------------------------ the API's calls
    def start(self, body: RecordingCreate) -> RecordingPublic:
        """Open a new recording; :class:`Refused` (409) while one runs or in a replay."""
        if self.replay:
            raise Refused("a replay is not recorded again: the recording is already the file")
        with self._lock:
            if self._active is not None:
                raise Refused(f"recording {self._active.public.id} is running: stop it first "
                              f"(DELETE /api/recordings/{self._active.public.id})")
            self.folder.mkdir(parents=True, exist_ok=True)
            rec_id = time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(2)
            path = self.folder / f"{rec_id}.mcap"
            f = McapFile(path)
            now = time.time()
            public = RecordingPublic(id=rec_id, status="recording", file=path.name,
                                     download_url=f"/api/recordings/{rec_id}/file", started_at=now, elapsed_s=0.0,
                                     duration_s=body.duration_s, max_bytes=body.max_bytes, bytes=0,
                                     image_encoding=body.image_encoding, frame_rate_hz=body.frame_rate_hz)
            self._offset = now - time.monotonic()
            active = _Active(public, path, f, body.image_encoding, body.jpeg_quality, time.monotonic())
            try:
                self._write_header(f, now, body)
            except Exception:
                f.close()
                path.unlink(missing_ok=True)
                raise
            self._active = active
            self._capture_n = 0
            self._records[rec_id] = public
            self._save_sidecar(public)
            self.writer.open(f, Limits(time.monotonic() + body.duration_s, body.max_bytes),
                             lambda reason: self._finished(rec_id, reason))
        self._offer_start(now)
        if body.frame_rate_hz > 0 and self.previews.source is not None:
            threading.Thread(target=self._take_frames, args=(rec_id, 1.0 / body.frame_rate_hz),
                             name="trirod-recorder-frames", daemon=True).start()
        log.info("recording %s started (%s s at most, %s)", rec_id, body.duration_s, body.image_encoding)
        return self.get(rec_id)  # type: ignore[return-value]

    def recording(self) -> bool:
        """Whether a recording is running (the servos are then read at the control rate, not
        the resting robot's 20 a second: a recording keeps every reading)."""
        return self._active is not None

    def get(self, rec_id: str) -> RecordingPublic | None:
        with self._lock:
            rec = self._records.get(rec_id)
            active = self._active
        if rec is None:
            return None
        if active is not None and active.public.id == rec_id:
            return self._live_public(active)
        return rec

    def list(self) -> list[RecordingPublic]:
        """Newest first."""
        with self._lock:
            ids = sorted(self._records, key=lambda k: self._records[k].started_at, reverse=True)
        return [r for r in (self.get(i) for i in ids) if r is not None]

    def stop(self, rec_id: str, reason: str = "stopped (DELETE /api/recordings)", timeout: float = 30.0) -> RecordingPublic:
        """End the running recording ``rec_id`` (what is queued is written first)."""
        with self._lock:
            active = self._active
        if active is None or active.public.id != rec_id:
            raise KeyError(rec_id)
        self.writer.finish(reason)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self._active is None or self._active.public.id != rec_id:
                    break
            time.sleep(0.02)
        return self.get(rec_id)  # type: ignore[return-value]

    def remove(self, rec_id: str) -> RecordingPublic:
        """Delete a finished recording's file; KeyError if unknown, :class:`Refused` if running."""
        with self._lock:
            rec = self._records.get(rec_id)
            if rec is None:
                raise KeyError(rec_id)
            if self._active is not None and self._active.public.id == rec_id:
                raise Refused("the recording is running: a first DELETE stops it, a second removes it")
            (self.folder / rec.file).unlink(missing_ok=True)
            (self.folder / f"{rec_id}.json").unlink(missing_ok=True)
            del self._records[rec_id]
        return rec.model_copy(update={"status": "removed"})

    def path_of(self, rec_id: str) -> Path | None:
        rec = self.get(rec_id)
        return None if rec is None else self.folder / rec.file

    def close(self) -> None:
        self.writer.close()

    # ------------------------------------------------------------------ bookkeeping
    def _live_public(self, active: _Active) -> RecordingPublic:
        return active.public.model_copy(update={
            "elapsed_s": time.monotonic() - active.t0_mono, "bytes": active.file.size,
            "messages": active.file.message_counts(), "dropped": dict(self.writer.dropped),
            "writer_cpu_s": round(self.writer.cpu_s, 3)})

    def _finished(self, rec_id: str, reason: str) -> None:
        """The writer closed the file (its limit, a stop, the shutdown, a write error)."""
        with self._lock:
            active = self._active
            if active is None or active.public.id != rec_id:
                return
            public = self._live_public(active).model_copy(update={
                "status": "done", "finished_at": time.time(), "stop_reason": reason,
                "bytes": active.path.stat().st_size if active.path.exists() else active.file.size})
            self._active = None
            self._records[rec_id] = public
        self._save_sidecar(public)
        log.info("recording %s ended: %s (%d bytes)", rec_id, reason, public.bytes)

    def _save_sidecar(self, public: RecordingPublic) -> None:
        try:
            (self.folder / f"{public.id}.json").write_text(public.model_dump_json(indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            log.warning("recording %s: its record could not be saved (%s)", public.id, exc)

    def _load_sidecars(self) -> None:
        if not self.folder.is_dir():
            return
        for side in self.folder.glob("*.json"):
            try:
                rec = RecordingPublic.model_validate_json(side.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            path = self.folder / rec.file
            if not path.is_file():
                continue
            if rec.status == "recording":  # its server died while it was written
                rec = rec.model_copy(update={"status": "interrupted", "bytes": path.stat().st_size,
                                             "stop_reason": "the server stopped while recording (the file reads "
                                                            "back to its last chunk)"})
                self._save_sidecar(rec)
            self._records[rec.id] = rec

    # ------------------------------------------------------------------ what a file starts with
    def _write_header(self, f: McapFile, now: float, body: RecordingCreate) -> None:
        from model.imaging.camera import cameras_to_dict
        from model.mechanics.config import config_to_toml

        snap = self.hub.snapshot()
        setup = snap.setup
        t = M.ns(now)
        f.attach(T.ATTACH_CONFIG, "application/toml", config_to_toml(setup.config).encode(), t)
        extra = {} if setup.calibration_entry is None else {"calibration": setup.calibration_entry}
        f.attach(T.ATTACH_CALIBRATION, "application/json",
                 json.dumps(cameras_to_dict(list(setup.cameras), **extra), indent=1).encode(), t)
        m = snap.motion
        f.metadata(T.METADATA_NAME, {
            "format_version": T.FORMAT_VERSION, "trirod_version": package_version(), "robot": m.robot_name,
            "simulated": m.simulated, "config_source": setup.config_source,
            "calibration_source": setup.calibration_source, "cameras": ",".join(c.name for c in setup.cameras),
            "image_encoding": body.image_encoding, "jpeg_quality": body.jpeg_quality,
            "truth": self.truth is not None, "started_at": now})

    def _offer_start(self, now: float) -> None:
        snap = self.hub.snapshot()
        seen = self._seen  # changes are told from now on, against the state at the start
        seen.motion, seen.runs, seen.setup_version = snap.motion, snap.runs, snap.setup.version
        force = snap.runs.force
        if force is not None and force.record.force_n is not None:
            seen.force = np.asarray(force.record.force_n, dtype=float)
            seen.force_label = f"F = {force.record.force_norm_n:.3f} N"
        latest = force if snap.runs.latest == "force" else snap.runs.joints
        seen.estimate_rods = None if latest is None else latest.rod_points
        self._offer_calibration(snap.setup, now)
        self._offer_event("recording", "recording started", now)
        if snap.runs.reference is not None:
            self._offer_reference(snap.runs.reference)
        self._offer_scene(snap.motion, now, force=True)

    # ------------------------------------------------------------------ hooks (other threads)
    def _wants(self, topic: str) -> bool:
        if self.writer.recording:
            return True
        live = self.writer.live
        return live is not None and live.wants(topic)

    def _unix(self, t_mono: float) -> float:
        return t_mono + self._offset

    def _on_reading(self, reading, part) -> None:
        if not self._wants(T.SERVOS):
            return
        goal, setpoint = part.q_goal, part.q_setpoint
        t = M.ns(self._unix(reading.timestamp))
        self.writer.offer("servos", lambda: [(T.SERVOS, t, T.json_bytes(M.servo_record(reading, goal, setpoint)))])

    def _on_force(self, msg) -> None:
        if not self._wants(T.FORCE):
            return
        t = M.ns(msg.wall_time if msg.wall_time is not None else self._unix(msg.t))
        self.writer.offer("force", lambda: [(T.FORCE, t, msg.to_json().encode())])

    def _take_frames(self, rec_id: str, period: float) -> None:
        """While ``rec_id`` records: full frames whenever no run is under way and no one took any
        for ``period`` (its own thread; a run's captures are never waited for by this one)."""
        while True:
            active = self._active
            if active is None or active.public.id != rec_id or not self.writer.recording:
                return
            wait = self._last_capture + period - time.monotonic()
            if self.hub.runs.active is not None:  # a run takes the frames it needs: those are recorded
                wait = period
            if wait > 0:
                time.sleep(min(wait, 0.1))
                continue
            try:
                self.previews.capture()
            except Exception as exc:  # noqa: BLE001 - the cameras fail: the recording goes on without frames
                log.warning("recording %s: taking frames failed (%s); it goes on without them", rec_id, exc)
                return

    def _on_capture(self, capture: Capture) -> None:
        self._last_capture = time.monotonic()
        cams = self.hub.setup.cameras
        names = [c.name for c in cams]
        if not any(self._wants(T.image_topic(n)) for n in names):
            return
        truth = self.truth() if self.truth is not None else None
        active = self._active
        encoding, quality = (active.encoding, active.quality) if active is not None else ("jpeg", DEFAULT_JPEG_QUALITY)
        n = self._capture_n
        self._capture_n += 1
        t = M.ns(capture.time)

        def build() -> list[tuple[str, int, bytes]]:
            out = [(T.CAPTURES, t, T.json_bytes(M.capture_record(n, capture.time, capture.monotonic, names,
                                                                  capture.q_measured, encoding)))]
            if truth is not None:
                out.append((T.TRUTH, t, T.json_bytes(M.truth_record(n, *truth))))
            for name, img in zip(names, capture.images):
                data = M.encode_image(img, encoding, quality)
                out.append((T.image_topic(name), t, M.image_message(name, data, capture.time, encoding)))
            return out

        self.writer.offer("frames", build, frame=True)

    def _on_part(self, part) -> None:
        if not self.writer.active:
            return
        if isinstance(part, MotionPart):
            self._motion_changed(part)
        elif isinstance(part, RunsPart):
            self._runs_changed(part)
        elif isinstance(part, SetupPart):
            if part.version != self._seen.setup_version:
                self._seen.setup_version = part.version
                now = time.time()
                self._offer_calibration(part, now)
                self._offer_event("calibration", f"calibration in use: {part.calibration_source}", now)

    def _motion_changed(self, m: MotionPart) -> None:
        prev, self._seen.motion = self._seen.motion, m
        now = m.time
        if prev is not None:
            if m.stopped != prev.stopped:
                self._offer_event("stop" if m.stopped else "release",
                                  f"stopped ({m.stop_source}): {m.stop_reason}" if m.stopped else "stop released",
                                  now, source=m.stop_source)
            if m.fault != prev.fault:
                self._offer_event("fault" if m.fault else "fault_cleared", m.fault or f"cleared: {prev.fault}", now)
            if m.connected != prev.connected:
                self._offer_event("bus_back" if m.connected else "bus_lost",
                                  "the servo bus answers again" if m.connected else "the servo bus was lost", now)
            if m.message != prev.message and m.message:
                self._offer_event("message", m.message, now)
        if prev is None or m.model is not prev.model:
            self._offer_scene(m, now)

    def _runs_changed(self, r: RunsPart) -> None:
        prev, self._seen.runs = self._seen.runs, r
        now = time.time()
        for kind in ("joints", "force"):
            view = getattr(r, kind)
            if view is not None and (prev is None or view is not getattr(prev, kind)):
                record = view.record
                self.writer.offer("estimates", lambda rec=record, k=kind: [
                    (T.estimate_topic(k), M.ns(now), rec.model_dump_json().encode())])
                if kind == "force" and record.force_n is not None:
                    self._seen.force = np.asarray(record.force_n, dtype=float)
                    self._seen.force_label = f"F = {record.force_norm_n:.3f} N" + ("" if record.reliable else " (unreliable)")
                if view.rod_points is not None:
                    self._seen.estimate_rods = view.rod_points
                if self._seen.motion is not None:
                    self._offer_scene(self._seen.motion, now, force=True)
        if r.reference is not None and (prev is None or r.reference is not prev.reference):
            self._offer_reference(r.reference)
            self._offer_event("reference", f"unloaded reference {r.reference.run_id}", now)
        if prev is not None and r.message != prev.message and r.message:
            self._offer_event("run", r.message, now)

    # ------------------------------------------------------------------ offers
    def _offer_event(self, kind: str, text: str, t_unix: float, **extra: Any) -> None:
        if not self._wants(T.EVENTS):
            return
        doc = M.event_record(kind, text, **extra)
        self.writer.offer("events", lambda: [(T.EVENTS, M.ns(t_unix), T.json_bytes(doc))])

    def _offer_calibration(self, setup: SetupPart, t_unix: float) -> None:
        cams = setup.cameras
        if not any(self._wants(T.calibration_topic(c.name)) for c in cams):
            return
        self.writer.offer("calibration", lambda: [(T.calibration_topic(c.name), M.ns(t_unix),
                                                   M.calibration_message(c, t_unix)) for c in cams])

    def _offer_scene(self, m: MotionPart, t_unix: float, *, force: bool = False) -> None:
        seen = self._seen
        if not force and t_unix - seen.scene_t < SCENE_PERIOD_S:
            return
        if not (self._wants(T.SCENE) or self._wants(T.TF)):
            return
        seen.scene_t = t_unix
        model, cams = m.model, self.hub.setup.cameras
        radius = float(self.hub.setup.config.platform_radius)
        rods, f, label = seen.estimate_rods, seen.force, seen.force_label
        t = M.ns(t_unix)
        self.writer.offer("scene", lambda: [
            (T.TF, t, M.transforms_message(model, cams, t_unix)),
            (T.SCENE, t, M.scene_message(model, t_unix, platform_radius=radius, estimate_rods=rods, force=f,
                                         force_label=label))])

    def _offer_reference(self, ref: Reference) -> None:
        if not self._wants(T.REFERENCE):
            return
        cap = ref.capture
        names = [c.name for c in self.hub.setup.cameras] if cap is not None else []
        t_unix = cap.time if cap is not None else ref.captured_at
        # lossless whatever the recording's frames: the reference is the other half of every tared
        # force, and as one JPEG set its compression noise entered every force estimated again
        # offline (0.06 to 0.10 sd from the live ones; 0.02 from a PNG set, which costs about
        # 0.3 s of the writer's time, once)
        doc = {"run_id": ref.run_id, "captured_at": float(ref.captured_at), "q_rad": [float(x) for x in ref.q],
               "q_at_capture_rad": [float(x) for x in ref.q_at_capture], "method": ref.method or "geom-lm",
               "cameras": names, "load_warning": ref.load_warning}
        t = M.ns(t_unix)

        def build() -> list[tuple[str, int, bytes]]:
            out = [(T.REFERENCE, t, T.json_bytes(doc))]
            for name, img in zip(names, cap.images if cap is not None else ()):
                data = M.encode_image(img, "png")
                out.append((T.reference_image_topic(name), t, M.image_message(name, data, t_unix, "png")))
            return out

        self.writer.offer("reference", build, frame=True)

