"""The simulated robot in one call: servo simulator, driver, safety, synthetic cameras.

:func:`make_simulated_robot` builds the same :class:`~hardware.robot.Robot` the real
hardware gives, on a :class:`~hardware.sim_bus.ServoSimulator` reached in-process (the
default: no thread, no process), over a pseudo-terminal or over TCP (simulator in its own
process). The simulated robot is the twin of design.md section 8: its servos carry the
loads of the twin's true rods, its cameras render the twin's images; the driver and the
safe region use the nominal configuration, as with the real robot.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .bus import DynamixelBus
from .camera import CameraRig
from .camera_sources import SyntheticCameraSource
from .joint_map import ServoSetup
from .loads import ModelLoad, ModelSafeRegion, SafeRegion
from .robot import Robot
from .safety import SafetyLimits
from .servos import ServoArray
from .sim_bus import LoadModel, ServoSimulator
from .sim_port import SimulatorPort
from .sim_server import SimulatorProcess


class SimulatedWorld:
    """What only a simulation has: the twin, the true joints and the external force.

    ``force`` [N] / ``moment`` [N m] act on the platform of the simulated robot (a hanging
    mass, a push); a spring wall (:meth:`set_wall`, :class:`model.mechanics.contact.SpringWall`)
    adds a force that depends on where the true platform is. The servo loads and the synthetic
    images follow :meth:`external_force`, the sum of both at the true joints.
    """

    def __init__(self, twin: Any, simulator: ServoSimulator | None, *, seed: int = 0, lab: Any = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.twin = twin
        self.simulator = simulator
        self.lab = lab
        """A :class:`model.imaging.lab.LabScene` the cameras see the robot in (None: the clean twin)."""
        self._lab_layers = None
        self._clock = clock
        self._t0 = clock()
        self._lock = threading.Lock()
        self.force = np.zeros(3)
        self.moment = np.zeros(3)
        self._rng = np.random.default_rng(seed)
        self.q_source: Callable[[], np.ndarray] = (
            simulator.joint_angles if simulator is not None else (lambda: np.zeros(3)))
        self._board: tuple[Any, np.ndarray, np.ndarray] | None = None
        self._still = _StillScene()
        self._wall = None
        self._contact_lock = threading.Lock()
        self._contact: tuple[tuple, Any] | None = None
        """(key, Contact) of the last wall contact solved (its equilibrium warm-starts the next)."""
        self._exposed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def last_exposure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(true joints [rad], force [N], moment [N m]) of the latest render: what the last
        frames show (a recording keeps it as the truth of a capture); None before any."""
        return self._exposed

    def set_load(self, force: Sequence[float] = (0.0, 0.0, 0.0), moment: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Change the external load on the simulated platform."""
        f, m = np.asarray(force, dtype=float).reshape(3), np.asarray(moment, dtype=float).reshape(3)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(m))):
            from model.errors import InvalidRequest

            raise InvalidRequest("force and moment must be finite")
        with self._lock:
            self.force, self.moment = f, m
        if self.simulator is not None:
            self.simulator.refresh_load(force=True)

    def set_wall(self, wall: Any = None) -> None:
        """Put a spring wall (:class:`model.mechanics.contact.SpringWall`) in the simulated
        world, or take it away (None): from now on the true platform feels its force."""
        with self._lock:
            self._wall = wall
        if self.simulator is not None:
            self.simulator.refresh_load(force=True)

    @property
    def wall(self) -> Any:
        """The spring wall in the world (None: none)."""
        return self._wall

    def external_force(self, q: np.ndarray | None = None) -> np.ndarray:
        """The true external force on the platform [N] at the true joints (or ``q``): the load
        set by :meth:`set_load` plus the spring wall's force where the true platform comes to
        rest against it (:func:`model.mechanics.contact.wall_contact` on the twin's rods)."""
        with self._lock:
            force, moment, wall = self.force.copy(), self.moment.copy(), self._wall
        if wall is None:
            return force
        q = np.clip(self.true_q() if q is None else np.asarray(q, dtype=float),
                    self.twin.config.joint_min, self.twin.config.joint_max)
        from model.mechanics.contact import wall_contact

        key = (q.tobytes(), force.tobytes(), moment.tobytes(), id(wall))
        with self._contact_lock:
            last = self._contact
            if last is not None and last[0] == key:
                return last[1].force.copy()
            warm = None if last is None else last[1]
            try:
                contact = wall_contact(self.twin.config, q, wall, force, moment,
                                       initial=None if warm is None else warm.equilibrium,
                                       guess=0.0 if warm is None else float(np.linalg.norm(warm.wall_force)))
            except Exception:  # noqa: BLE001 - no equilibrium against the wall here: the last good answer
                return force if warm is None else warm.force.copy()
            self._contact = (key, contact)
            return contact.force.copy()

    def true_q(self) -> np.ndarray:
        """The simulated robot's true joint angles [rad]."""
        return np.asarray(self.q_source(), dtype=float)

    def render(self) -> list[np.ndarray]:
        """The twin's camera images of the present true state (with the board, while one is held).

        While the true state stands still (the servos holding, the load unchanged) the
        scene's mean images are kept and each frame draws only its sensor noise: the same
        images as casting the scene again (:func:`model.imaging.twin.expose_expected`), for about
        a third of the work."""
        from model.imaging.twin import expose_expected, twin_expected_images, twin_images

        with self._lock:
            moment = self.moment.copy()
            board = self._board
        q = np.clip(self.true_q(), self.twin.config.joint_min, self.twin.config.joint_max)
        force = self.external_force(q)
        self._exposed = (q, force, moment)
        if board is not None:
            return self._render_with_board(q, force, moment, *board)
        state = (q.tobytes(), force.tobytes(), moment.tobytes())
        means, compute = self._still.lookup(state)
        if self.lab is not None:
            return self._render_lab(q, force, moment, state, means, compute)
        if compute:
            means = twin_expected_images(self.twin, q, force, moment)
            self._still.keep(state, means)
        if means is None:
            return twin_images(self.twin, q, force, moment, rng=self._rng)
        return expose_expected(self.twin, means, self._rng)

    LAB_LIGHT_PERIOD_S = 120.0
    """The lab's light drifts from its first illumination to its second and back in this time."""

    def lab_light(self):
        """The lab scene's light now: its two illuminations mixed by a slow cosine in time."""
        from model.imaging.lab import mix_lights

        phase = (self._clock() - self._t0) / self.LAB_LIGHT_PERIOD_S
        return mix_lights(self.lab.lights[0], self.lab.lights[1], 0.5 - 0.5 * math.cos(2 * math.pi * phase))

    def _render_lab(self, q, force, moment, state, means, compute) -> list[np.ndarray]:
        """The lab scene's images: its composited mean images kept while the state stands still
        (as the clean twin's), each frame exposed under the drifting light."""
        from model.imaging.lab import expose_lab, lab_layers, lab_mean_images

        if self._lab_layers is None:
            self._lab_layers = lab_layers(self.twin, self.lab)
        if means is None:
            means = lab_mean_images(self.twin, self.lab, q, force, moment, layers=self._lab_layers)
            if compute:
                self._still.keep(state, means)
        return expose_lab(self.twin, self.lab, means, self.lab_light(), self._rng)

    # --- a printed calibration board held in the workspace (camera calibration) ------------
    def hold_board(self, board: Any, R_world_board: np.ndarray, t_world_board: np.ndarray) -> None:
        """A person holds the printed ``board`` (:mod:`model.imaging.boards`) at the pose
        (R_world_board, t_world_board) [m]: every render shows it (in front of the robot,
        through the twin's true cameras) until :meth:`release_board`."""
        R = np.array(R_world_board, dtype=float).reshape(3, 3)
        t = np.array(t_world_board, dtype=float).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            from model.errors import InvalidRequest

            raise InvalidRequest("board pose: must be finite")
        with self._lock:
            self._board = (board, R, t)

    def release_board(self) -> None:
        """The board is taken away: the cameras see the robot alone again."""
        with self._lock:
            self._board = None

    @property
    def board_held(self) -> bool:
        return self._board is not None

    def _render_with_board(self, q, force, moment, board, R, t) -> list[np.ndarray]:
        """The robot's radiance with the board's paper painted over it (the board is between
        the robot and the cameras), then the twin's exposure (blur, vignetting, noise)."""
        from model.errors import InvalidRequest
        from model.imaging import board_render
        from model.imaging.render import scene_from_equilibrium
        from model.imaging.twin import expose, render_radiance, twin_equilibrium

        eq = twin_equilibrium(self.twin, q, force, moment)
        scene = scene_from_equilibrium(eq)
        twin = self.twin
        materials = dict(twin.materials) or None
        out = []
        for cam, opt, grid, vig in zip(twin.cameras, twin.optics, twin.ray_grids, twin.vignettes):
            radiance = render_radiance(cam, scene, opt, grid=grid, materials=materials, background=opt.background)
            try:
                paper = board_render.board_radiance(cam, board, R, t)
            except InvalidRequest:  # part of the board behind this camera: it does not see it
                paper = None
            if paper is not None:
                on = paper != np.float32(board_render.BACKGROUND)
                radiance[on] = paper[on]
            out.append(expose(radiance, cam, opt, self._rng, vignette=vig))
        return out

    def load_model(self) -> LoadModel:
        """Shaft loads of the twin's true rods under the present external load."""
        inner = ModelLoad(self.twin.config)

        def load(q: np.ndarray) -> np.ndarray:
            inner.force = self.external_force(q)
            return inner(q)

        return load


class _StillScene:
    """The twin's mean images of one true state, kept while that state repeats.

    A state that two renders in a row show stands still: its means are computed once and kept
    until another state comes (a moving robot never pays for them)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: tuple | None = None
        self._kept: tuple[tuple, list[np.ndarray] | None] | None = None

    def lookup(self, state: tuple) -> tuple[list[np.ndarray] | None, bool]:
        """(the kept means of ``state`` or None, whether they should be computed now: the
        render before showed ``state`` too and none are kept)."""
        with self._lock:
            if self._kept is not None and self._kept[0] == state:
                return self._kept[1], False  # (None kept: this twin has no mean images)
            standing, self._last = self._last == state, state
            if not standing:
                self._kept = None
            return None, standing

    def keep(self, state: tuple, means: list[np.ndarray] | None) -> None:
        with self._lock:
            self._kept = (state, means)


def make_simulated_robot(config: Any = None, *, transport: str = "inprocess", cameras: bool = True,
                         load: str | LoadModel | None = "model", twin_seed: int = 0, perturb: bool = True,
                         setup: ServoSetup | None = None, limits: SafetyLimits | None = None,
                         safe_region: SafeRegion | str | None = "model", q0: Sequence[float] = (0.0, 0.0, 0.0),
                         emulate_timing: bool = True, start: bool = True,
                         bus_timeout: float = 0.02, clock: Callable[[], float] | None = None,
                         scene: str = "clean") -> Robot:
    """A working simulated robot; ``robot.simulator`` is its :class:`SimulatedWorld`.

    - ``config``: the nominal robot configuration (default ``model.DEFAULT_CONFIG``).
    - ``transport``: ``"inprocess"`` (default), ``"pty"`` or ``"tcp"`` (simulator process).
    - ``cameras``: synthetic cameras rendering the twin (each grab renders both views at
      2560 x 1920: about 25 ms, 7 ms while the robot stands still, :meth:`SimulatedWorld.render`).
    - ``load``: ``"model"`` (twin's rods), None (no load), or a callable ``q -> torques``
      (in-process only).
    - ``safe_region``: ``"model"`` (stress below yield / safety factor, and stable), None,
      or a callable ``q -> (ok, reason)``.
    - ``perturb``: the twin's true robot differs from ``config`` (design.md section 8) and the
      servos are units drawn with the spread of :data:`model.servo.params.UNIT_SPREAD` (their
      friction, torque constant, current offset); False: all nominal.
    - ``start``: run the safe start (limits written, torque on holding ``q0``).
    - ``clock``: in-process only, a time source for the simulator and the driver instead of
      ``time.monotonic`` (e.g. a :class:`~hardware.virtual_clock.VirtualClock` that a benchmark advances; with it, answers come
      at once, as with ``emulate_timing=False``).
    - ``scene``: what the cameras see: ``"clean"`` (the twin on black velvet) or ``"lab"`` (a
      lab's room: :mod:`model.imaging.lab`, drawn from ``twin_seed``, its light drifting).
    """
    from model import DEFAULT_CONFIG
    from model.imaging.twin import make_twin

    config = config if config is not None else DEFAULT_CONFIG
    setup = setup or ServoSetup()
    limits = limits or SafetyLimits.from_config(config)
    twin = make_twin(twin_seed, nominal_config=config, perturb=perturb)
    lab = None
    if scene == "lab":
        from model.imaging.lab import draw_lab_scene

        lab = draw_lab_scene(twin_seed, twin.config)
    elif scene != "clean":
        raise ValueError(f"scene must be 'clean' or 'lab', got {scene!r}")
    closers: list[Callable[[], None]] = []

    if clock is not None and transport != "inprocess":
        raise ValueError("a clock needs transport='inprocess'")
    if transport == "inprocess":
        sim = ServoSimulator(setup, q0=q0, emulate_timing=emulate_timing and clock is None, seed=twin_seed,
                             unit_spread=perturb, **({"clock": clock} if clock is not None else {}))
        world = SimulatedWorld(twin, sim, seed=twin_seed, lab=lab, **({"clock": clock} if clock is not None else {}))
        if load == "model":
            sim.load = world.load_model()
        elif callable(load):
            sim.load = load
        elif load is not None:
            raise ValueError(f"load must be 'model', None or a callable, got {load!r}")
        sim.refresh_load(force=True)
        bus = DynamixelBus(SimulatorPort(sim), baud=setup.baud, timeout=bus_timeout, name="simulator")
    elif transport in ("pty", "tcp"):
        if callable(load):
            raise ValueError("a load callable needs transport='inprocess'")
        options = ["--ids", *map(str, setup.ids), "--baud", str(setup.baud),
                   "--zero-ticks", *(str(j.zero_tick) for j in setup.joints),
                   "--directions", *(str(j.direction) for j in setup.joints),
                   "--q0-deg", *(str(float(np.degrees(x))) for x in q0),
                   "--load", "model" if load == "model" else "none"]
        if not emulate_timing:
            options.append("--no-timing")
        process = SimulatorProcess(transport, options)
        url = process.start()
        closers.append(process.stop)
        try:
            bus = DynamixelBus.open(url, setup.baud, timeout=bus_timeout)
        except Exception:
            process.stop()
            raise
        world = SimulatedWorld(twin, None, seed=twin_seed, lab=lab)
    else:
        raise ValueError(f"transport must be 'inprocess', 'pty' or 'tcp', got {transport!r}")

    region: SafeRegion | None
    if safe_region == "model":
        region = ModelSafeRegion(config)
    elif safe_region is None or callable(safe_region):
        region = safe_region  # type: ignore[assignment]
    else:
        raise ValueError(f"safe_region must be 'model', None or a callable, got {safe_region!r}")
    servos = ServoArray(bus, setup, limits, safe_region=region, **({"clock": clock} if clock is not None else {}))
    if world.simulator is None:  # out of process: the cameras follow the driver's readings
        world.q_source = lambda: (servos.last_state.q if servos.last_state is not None else np.asarray(q0, float))
    rig = None
    if cameras:
        names = [c.name for c in twin.cameras]
        sources = SyntheticCameraSource.make_set(world.render, names)
        for s in sources:
            s.default_timeout = 30.0
        rig = CameraRig(sources, timeout=30.0)
    robot = Robot(servos, rig, config, closers=closers, simulator=world)
    if start:
        try:
            robot.start()
        except Exception:
            robot.close()
            raise
    return robot
