"""Adapters from ``hardware.Robot`` (real or simulated) to the services' protocols (:mod:`.interfaces`).

- :class:`HardwareRobot`: the servos (every goal is checked again by the hardware layer:
  joint box, step, speed, safe region);
- :class:`RigCameras`: full frames from the robot's camera rig, for the estimators;
  live previews either resized from the rig's frames (real cameras) or rendered by
  :class:`TwinPreview` at low resolution (simulated robot: a full twin frame costs about
  a second, a 480 px preview some tens of milliseconds), by default in a child process
  of lower priority (:class:`PreviewSource`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable

import logging

import cv2
import numpy as np

from model import RobotConfig

from .interfaces import ServoReading

log = logging.getLogger("trirod.devices")


class HardwareRobot:
    """:class:`~app.dashboard.interfaces.RobotDriver` over a ``hardware.Robot``."""

    replayed = False

    def __init__(self, robot, name: str) -> None:
        self.robot = robot
        self.name = name
        self.simulated = robot.simulator is not None

    def read(self) -> ServoReading:
        st = self.robot.read_state()
        j = st.joints
        return ServoReading(q=np.asarray(j.q, dtype=float), velocity=np.asarray(j.velocity, dtype=float),
                            current=np.asarray(j.current, dtype=float),
                            temperature=np.asarray(j.temperature, dtype=float), timestamp=float(j.timestamp),
                            stopped=bool(st.stopped), stop_reason=st.stop_reason,
                            profile_acceleration=float(self.robot.servos.profile_acceleration))

    def send_goal(self, q: np.ndarray) -> None:
        self.robot.set_goal(np.asarray(q, dtype=float))

    def command_lattice(self) -> tuple[float, np.ndarray] | None:
        return self.robot.servos.setup.command_lattice()

    def set_external_load(self, force: np.ndarray) -> None:
        """The force on the simulated robot's sphere [N] (a hanging mass, a push)."""
        if not self.simulated:
            raise ValueError("only a simulated robot takes its load from the API")
        self.robot.simulator.set_load(np.asarray(force, dtype=float))

    def external_load(self) -> np.ndarray | None:
        """The true force on the simulated sphere [N]: the load set plus a spring wall's push."""
        return np.array(self.robot.simulator.external_force(), dtype=float) if self.simulated else None

    def hung_load(self) -> np.ndarray | None:
        """The load set by :meth:`set_external_load` alone [N] (None on a real robot)."""
        return np.array(self.robot.simulator.force, dtype=float) if self.simulated else None

    def set_spring_wall(self, wall) -> None:
        """A spring wall (:class:`model.mechanics.contact.SpringWall`) in the simulated world, or None."""
        if not self.simulated:
            raise ValueError("only a simulated robot has a simulated wall")
        self.robot.simulator.set_wall(wall)

    def spring_wall(self):
        return self.robot.simulator.wall if self.simulated else None

    def set_streaming(self, on: bool) -> None:
        self.robot.set_streaming(on)

    def emergency_stop(self, reason: str) -> None:
        try:
            self.robot.emergency_stop(reason)
        except Exception:  # noqa: BLE001 - a stop never fails; the servo layer latched it regardless
            log.exception("emergency stop on the servo layer")

    def reset(self) -> None:
        self.robot.reset()

    def close(self) -> None:
        self.robot.close()


class TwinPreview:
    """Low-resolution images of the twin of ``seed``: the same true robot, smaller cameras."""

    def __init__(self, seed: int, config: RobotConfig, *, lab: bool = False) -> None:
        self.seed = int(seed)
        self.config = config
        self.lab = bool(lab)
        """Draw the lab scene of the seed (its room at preview size, under the light given)."""
        self._twins: dict[int, object] = {}
        self._labs: dict[int, tuple] = {}
        self._eq = None
        self._frame = 0

    def _twin(self, width: int):
        from model.imaging.camera import default_cameras
        from model.imaging.twin import make_twin

        if width not in self._twins:
            cams = default_cameras()
            factor = min(1.0, width / cams[0].width)
            # same seed, same draw of the perturbations: the same true robot, smaller images
            self._twins[width] = make_twin(
                self.seed, nominal_config=self.config, nominal_cameras=[c.scaled(factor) for c in cams]
            )
        return self._twins[width]

    def render(self, q: np.ndarray, force: np.ndarray, width: int, light=None) -> list[np.ndarray]:
        """The preview images; ``light``: the lab scene's light now (lab previews only)."""
        from model.imaging.twin import twin_equilibrium, twin_images

        twin = self._twin(width)
        q = np.clip(np.asarray(q, dtype=float), twin.config.joint_min, twin.config.joint_max)
        eq = twin_equilibrium(twin, q, force, initial=self._eq)
        self._eq = eq
        self._frame += 1
        if not self.lab:
            return twin_images(twin, q, force, rng=self._frame, equilibrium=eq)
        from model.imaging.lab import draw_lab_scene, lab_images, lab_layers

        if width not in self._labs:
            scene = draw_lab_scene(self.seed, twin.config)
            self._labs[width] = (scene, lab_layers(twin, scene))
        scene, layers = self._labs[width]
        return lab_images(twin, scene, q, force, rng=self._frame, layers=layers, equilibrium=eq,
                          light=light if light is not None else 0)


# --- previews in a low-priority process ------------------------------------------------
_PREVIEW: TwinPreview | None = None


def _preview_init(seed: int, config: RobotConfig, niceness: int, parent: int, lab: bool = False) -> None:
    global _PREVIEW
    try:
        os.nice(niceness)
    except OSError:
        pass

    def orphan_watch() -> None:  # the server was killed: do not linger
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=orphan_watch, name="orphan-watch", daemon=True).start()
    try:
        import numba

        numba.set_num_threads(1)
    except (ImportError, ValueError):
        pass
    _PREVIEW = TwinPreview(seed, config, lab=lab)


def _preview_render(q: np.ndarray, force: np.ndarray, width: int, light=None) -> list[np.ndarray]:
    assert _PREVIEW is not None
    return _PREVIEW.render(q, force, width, light)


class PreviewSource:
    """``width -> images`` of the simulated robot's present state, rendered by a
    :class:`TwinPreview` in this process or, with ``process=True``, in a child process at
    a lower scheduling priority (previews are the least urgent work: the control loop,
    the web server and the browser come first)."""

    def __init__(self, seed: int, config: RobotConfig, state: Callable[[], tuple[np.ndarray, np.ndarray]], *,
                 process: bool = True, niceness: int = 10, light: Callable[[], object] | None = None) -> None:
        self._state = state
        self._light = light  # the lab scene's light now (None: the clean twin)
        self._local: TwinPreview | None = None
        self._pool: cf.ProcessPoolExecutor | None = None
        if process:
            self._pool = cf.ProcessPoolExecutor(
                max_workers=1, mp_context=mp.get_context("spawn"),
                initializer=_preview_init, initargs=(int(seed), config, int(niceness), os.getpid(), light is not None),
            )
        else:
            self._local = TwinPreview(seed, config, lab=light is not None)

    def __call__(self, width: int) -> list[np.ndarray]:
        q, force = self._state()
        light = self._light() if self._light is not None else None
        if self._pool is not None:
            return self._pool.submit(_preview_render, np.asarray(q), np.asarray(force), int(width), light).result(120)
        assert self._local is not None
        return self._local.render(q, force, width, light)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)


class RigCameras:
    """:class:`~app.dashboard.interfaces.CameraSource` over a ``hardware.Robot``'s camera rig."""

    def __init__(self, robot, *, preview: Callable[[int], list[np.ndarray]] | None = None) -> None:
        self.robot = robot
        self.count = len(robot.camera_names)
        self._size: tuple[int, int] | None = None
        self._preview = preview
        self._lock = threading.Lock()  # one render at a time (the preview twin keeps a warm start)

    def grab(self) -> list[np.ndarray]:
        images = [np.asarray(img) for img in self.robot.grab_frames().images]
        if self._size is None and images:
            self._size = (int(images[0].shape[1]), int(images[0].shape[0]))
        return images

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the full frames [px] (known after the first grab; grabs one if not)."""
        if self._size is None:
            self.grab()
        assert self._size is not None
        return self._size

    def preview(self, width: int) -> list[np.ndarray]:
        with self._lock:
            if self._preview is not None:
                return self._preview(width)
        images = self.grab()
        out = []
        for img in images:
            h, w = img.shape[:2]
            f = min(1.0, width / w)
            out.append(cv2.resize(img, (int(round(w * f)), int(round(h * f))), interpolation=cv2.INTER_AREA))
        return out

    def close(self) -> None:
        """The rig closes with the robot; a preview process stops here."""
        close = getattr(self._preview, "close", None)
        if close is not None:
            close()
