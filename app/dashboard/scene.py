"""The viser scene: a view of the hub's snapshots, nothing that moves the robot.

A scene thread (``trirod-scene``) waits for new snapshots and assigns the handles'
properties inside ``with server.atomic():``; viser sends only what changed. The only GUI
is view options (what to draw), so a client that reaches viser's loopback port directly
can change nothing but its own picture: the page and its token-checked API are the one
control surface.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import viser

from model.imaging.camera import Camera

from .hub import Hub, Snapshot
from .parts import FramesPart

log = logging.getLogger("trirod.scene")



def _rgb(r: int, g: int, b: int) -> np.ndarray:
    """An RGB colour as viser's property setters take it (a uint8 array; a tuple is refused)."""
    c = np.array([r, g, b], dtype=np.uint8)
    c.flags.writeable = False
    return c


ROD_RGB = _rgb(200, 205, 215)
ARM_RGB = _rgb(90, 100, 120)
GHOST_RGB = _rgb(70, 150, 255)
STALE_RGB = _rgb(130, 130, 140)
FORCE_RGB = _rgb(235, 60, 40)
TELEOP_RGB = _rgb(60, 200, 160)
_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
"""The 12 edges of a box whose corners are numbered by the binary digits (x, y, z)."""
MEASURED_RGB = _rgb(60, 220, 120)
"""The sphere as the cameras measured it: a green wireframe of the sphere's size."""
LABEL_GAP_M = 0.004
"""The sphere's labels sit this far above (measured) and below (model) its surface [m]."""
FORCE_SCALE_M_PER_N = 0.20
"""Arrow length per newton of estimated force [m/N] (0.3 N draws a 60 mm arrow)."""
FORCE_ARROW_MAX_M = 0.10
"""Longest arrow drawn [m] (0.5 N and more); the label gives the value."""
FRUSTUM_IMAGE_PERIOD_S = 1.0
"""While the robot moves or a run tracks, the frustums' images change at most this often (each
is a new texture and a new render for the browser, which on a tablet or beside the server
shares the CPU with everything else; the camera panels of the page stay live)."""


def _segments(polylines: np.ndarray) -> np.ndarray:
    """(R, M, 3) polylines -> (R*(M-1), 2, 3) segments."""
    p = np.asarray(polylines, dtype=np.float32)
    return np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(-1, 2, 3)


def _wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    return viser.transforms.SO3.from_matrix(np.asarray(R, dtype=float)).wxyz


def force_label(force: np.ndarray, std: np.ndarray | None, *, stale: bool, reliable: bool) -> str:
    """'F = 0.301 +- 0.004 N' (2 sigma), marked when stale or unreliable."""
    norm = float(np.linalg.norm(force))
    text = f"F = {norm:.3f}"
    if std is not None and np.all(np.isfinite(std)) and norm > 0:
        # 2 sigma of |F| along the force's direction (first order)
        u = force / norm
        text += f" +- {2.0 * float(np.sqrt(np.sum((u * std) ** 2))):.3f}"
    text += " N"
    if not reliable:
        text += " (unreliable)"
    if stale:
        text += " (stale: the robot moved)"
    return text


MODEL_LABEL = "model at the present joints"


def measured_label(measured) -> str:
    """What the measured sphere's label says: whose position it is and how far the model's is."""
    if measured.stale:
        return "measured by the cameras (stale: the robot moved)"
    if measured.model_distance_m is None:
        return "measured by the cameras"
    return f"measured by the cameras: the model is {measured.model_distance_m * 1e3:.2f} mm off"


class SceneView:
    """All viser handles of the dashboard, and the thread that keeps them current."""

    def __init__(self, server: viser.ViserServer, hub: Hub) -> None:
        self.server = server
        self.hub = hub
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None
        self._drawn: tuple = ()
        self._last_frame_seq = -1
        self._t_frustum = 0.0
        self._calibration: tuple[Camera, ...] = ()
        snap = hub.snapshot()
        cfg = snap.setup.config
        n_seg = snap.motion.model.rod_points.shape[0] * (snap.motion.model.rod_points.shape[1] - 1)

        server.scene.set_up_direction("+z")
        # no shadow maps or environment map: the tablet's GPU (or a headless browser's software
        # renderer) spends its frames on the rods instead
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.scene.configure_environment_map(None)
        server.gui.configure_theme(control_width="small", show_logo=False, show_share_button=False)

        sc = server.scene
        sc.add_grid("/grid", width=0.4, height=0.4, cell_size=0.01, section_size=0.05, plane="xy",
                    position=(0.0, 0.0, -0.0405), shadow_opacity=0.0)
        sc.add_cylinder("/base", radius=cfg.actuator_radius, height=0.04, color=(40, 44, 52),
                        position=(0.0, 0.0, -0.02), cast_shadow=False, receive_shadow=False)
        self.arms = sc.add_line_segments("/robot/arms", points=np.zeros((3, 2, 3), np.float32),
                                         colors=ARM_RGB, thickness=0.006)
        self.rods = sc.add_line_segments("/robot/rods", points=np.zeros((n_seg, 2, 3), np.float32),
                                         colors=ROD_RGB, thickness=0.002)
        self.sphere = sc.add_icosphere("/robot/sphere", radius=cfg.platform_radius, color=(225, 170, 60),
                                       cast_shadow=False, receive_shadow=False)
        # the two positions of the sphere, named: the model's (the solid sphere) and the cameras'
        self.radius = float(cfg.platform_radius)
        self.measured = sc.add_icosphere("/measured/sphere", radius=cfg.platform_radius * 1.02, color=MEASURED_RGB,
                                         wireframe=True, subdivisions=2, cast_shadow=False, receive_shadow=False,
                                         visible=False)
        self.measured_label = sc.add_label("/measured/label", "", visible=False, anchor="bottom-center")
        self.model_label = sc.add_label("/robot/sphere_label", MODEL_LABEL, visible=False, anchor="top-center")
        self.ghost = sc.add_line_segments("/estimate/rods", points=np.zeros((n_seg, 2, 3), np.float32),
                                          colors=GHOST_RGB, thickness=0.0009, visible=False)
        self.force_arrow = sc.add_arrows("/estimate/force", points=np.zeros((1, 2, 3), np.float32),
                                         colors=FORCE_RGB, shaft_radius=0.0012, head_radius=0.003,
                                         head_length=0.006, visible=False)
        self.force_label = sc.add_label("/estimate/force_label", "", visible=False, anchor="center-left")
        self.frustums: list = []
        # teleoperation: the master's reach mapped into the world, and the sphere's target
        self.teleop_box = sc.add_line_segments("/teleop/workspace", points=np.zeros((12, 2, 3), np.float32),
                                               colors=TELEOP_RGB, thickness=0.0012, visible=False)
        self.teleop_target = sc.add_icosphere("/teleop/target", radius=0.0015, color=(60, 200, 160),
                                              cast_shadow=False, receive_shadow=False, visible=False)

        gui = server.gui
        with gui.add_folder("View", expand_by_default=False):
            self.show_ghost = gui.add_checkbox("Estimated shape", initial_value=True)
            self.show_force = gui.add_checkbox("Force arrow", initial_value=True)
            self.show_cameras = gui.add_checkbox("Cameras", initial_value=True)
            self.show_measured = gui.add_checkbox("Measured sphere", initial_value=True)
            self.force_source = gui.add_dropdown("Arrow shows", options=("vision", "fused", "currents"),
                                                 initial_value="vision")
        for box in (self.show_ghost, self.show_force, self.show_cameras, self.show_measured, self.force_source):
            box.on_update(lambda _e: self._redraw())

        server.initial_camera.position = (-0.30, -0.28, 0.24)
        server.initial_camera.look_at = (0.0, 0.0, 0.09)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        self._sync_cameras(snap.setup.cameras)
        self._update(snap)

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="trirod-scene", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _redraw(self) -> None:
        self._drawn = ()

    def _loop(self) -> None:
        seq = -1
        while not self._closed.is_set():
            snap = self.hub.wait(seq, timeout=0.2)
            try:
                if snap.seq != seq or not self._drawn:  # news, or a view option changed (a redraw asked for)
                    seq = snap.seq
                    if snap.setup.cameras is not self._calibration:
                        self._sync_cameras(snap.setup.cameras)
                    self._update(snap)
                frames = snap.frames
                busy = snap.motion.moving or (snap.runs.active is not None and snap.runs.active.track)
                if frames is not None and frames.seq != self._last_frame_seq and (
                    not busy or time.monotonic() - self._t_frustum >= FRUSTUM_IMAGE_PERIOD_S
                ):
                    self._update_frames(frames)
            except Exception:  # noqa: BLE001 - keep the scene alive, say what broke
                log.exception("scene update")
                time.sleep(0.1)

    def _sync_cameras(self, calibration: tuple[Camera, ...]) -> None:
        with self.server.atomic():
            for h in self.frustums:
                h.remove()
            self.frustums = []
            for cam in calibration:
                fov = 2.0 * math.atan2(cam.height / 2.0, cam.fy)
                h = self.server.scene.add_camera_frustum(
                    f"/cameras/{cam.name}", fov=fov, aspect=cam.width / cam.height, scale=0.04,
                    thickness=0.003, color=(60, 60, 70), cast_shadow=False,
                    wxyz=_wxyz(np.asarray(cam.R_cam_world).T), position=np.asarray(cam.center_world),
                )
                self.frustums.append(h)
            self._calibration = calibration
            self._last_frame_seq = -1

    def _update_frames(self, frames: FramesPart) -> None:
        with self.server.atomic():
            for h, img in zip(self.frustums, frames.thumbnails):
                h.image = img
        self._last_frame_seq = frames.seq
        self._t_frustum = time.monotonic()

    def _update_measured(self, model_position: np.ndarray, measured) -> None:
        """The cameras' sphere (a wireframe, its label above) beside the model's (the solid sphere,
        its label below); both labels only while there is a measurement to tell them apart."""
        show = measured is not None and self.show_measured.value
        if show:
            c = np.asarray(measured.position_m, dtype=float)
            self.measured.position = tuple(float(x) for x in c)
            self.measured.color = STALE_RGB if measured.stale else MEASURED_RGB
            self.measured_label.text = measured_label(measured)
            self.measured_label.position = tuple(float(x) for x in c + (0.0, 0.0, self.radius + LABEL_GAP_M))
            below = np.asarray(model_position, dtype=float) - (0.0, 0.0, self.radius + LABEL_GAP_M)
            self.model_label.position = tuple(float(x) for x in below)
        self.measured.visible = show
        self.measured_label.visible = show
        self.model_label.visible = show

    @staticmethod
    def _arrow_force(snap: Snapshot, public, source: str):
        """(force, std, stale, reliable) the arrow shows: the latest vision estimate, or the force
        stream's fused or currents value (never stale: it follows the present reading)."""
        if source == "vision":
            rec = None if snap.runs.force is None else snap.runs.force.record
            if rec is None or rec.force_n is None:
                return None, None, False, True
            std = None if rec.force_std_n is None else np.asarray(rec.force_std_n, dtype=float)
            return np.asarray(rec.force_n, dtype=float), std, public.estimates.force_stale, rec.reliable
        msg = None if snap.fusion is None else snap.fusion.message
        band = None if msg is None else (msg.fused if source == "fused" else msg.currents)
        if band is None:
            return None, None, False, True
        return np.asarray(band.force, dtype=float), np.asarray(band.sd, dtype=float), False, True

    def _update(self, snap: Snapshot) -> None:
        m = snap.motion.model
        public = snap.public
        runs = snap.runs
        est = runs.force if runs.latest == "force" else runs.joints
        stale = public.estimates.force_stale if runs.latest == "force" else public.estimates.joints_stale
        source = self.force_source.value
        fusion = snap.fusion if source != "vision" else None
        teleop = snap.teleop
        measured = public.platform.measured
        key = (id(m), id(est), stale, self.show_ghost.value, self.show_force.value, self.show_cameras.value, source,
               None if fusion is None else fusion.seq, id(runs.sphere), measured is not None and measured.stale,
               self.show_measured.value, None if teleop is None else teleop.seq)
        if key == self._drawn:
            return
        with self.server.atomic():
            self.rods.points = _segments(m.rod_points)
            self.arms.points = np.stack([m.arm_A, m.arm_B], axis=1).astype(np.float32)
            self.sphere.position = tuple(float(x) for x in m.platform_position)
            show_ghost = est is not None and est.rod_points is not None and self.show_ghost.value
            if show_ghost:
                self.ghost.points = _segments(est.rod_points)
                self.ghost.colors = STALE_RGB if stale else GHOST_RGB
            self.ghost.visible = show_ghost
            f, std, f_stale, reliable = self._arrow_force(snap, public, source)
            show_force = f is not None and self.show_force.value
            if show_force:
                c = np.asarray(m.platform_position, dtype=float)
                norm = float(np.linalg.norm(f))
                length = min(FORCE_SCALE_M_PER_N * norm, FORCE_ARROW_MAX_M)
                tip = c + (f / max(norm, 1e-12)) * length
                self.force_arrow.points = np.array([[c, tip]], dtype=np.float32)
                self.force_arrow.colors = STALE_RGB if f_stale or not reliable else FORCE_RGB
                label = force_label(f, std, stale=f_stale, reliable=reliable)
                self.force_label.text = label if source == "vision" else f"{source}: {label}"
                self.force_label.position = tuple(float(x) for x in tip + np.array([0.004, 0.0, 0.0]))
            self.force_arrow.visible = show_force
            self.force_label.visible = show_force
            for h in self.frustums:
                h.visible = self.show_cameras.value
            corners = None if teleop is None else teleop.workspace_corners
            if corners is not None:
                self.teleop_box.points = np.asarray([[corners[a], corners[b]] for a, b in _BOX_EDGES], np.float32)
            self.teleop_box.visible = corners is not None
            target = None if teleop is None else teleop.target
            if target is not None:
                self.teleop_target.position = tuple(float(x) for x in target)
            self.teleop_target.visible = target is not None and teleop.holder is not None
            self._update_measured(m.platform_position, measured)
        self._drawn = key
        self.server.flush()  # the rods go out now, not at the end of viser's 1/60 s window
