"""The motion service: the only owner of the robot's servos.

One control thread (``trirod-control``, ``rate_hz``) takes joint, stop and load commands
from a queue, checks goals along their path against the model's safety rule, moves the
setpoint towards the goal at bounded speed, sends it, reads the servos, solves the model
at the present joints (warm start, about 0.3 ms) and publishes a :class:`MotionPart` on the
hub when something changed; a command is answered after the part that shows its effect.

A *stream* (:meth:`MotionService.open_stream`, a teleoperation master) replaces goals: while
it is open, each period the control thread asks its :class:`SetpointSource` for this
period's setpoint (already checked against the safety rule by the source, within the step
the stream's speed bound allows), sends it as it is (no approach filter: the source is the
trajectory) and holds where it is when the source has none. Goals and paths are refused
while a stream is open; a stop, a lost bus or a refusal by the servo layer ends it.
A second thread (``trirod-band``) computes, while the robot rests, how far each joint can
go safely with the others where they are (the sliders' bands).

Faults are state, not log spam: a servo stop, a bus that stops answering, a refused
setpoint each show in the part (``fault``, ``stale``, a latched stop with its source) and
are logged once when they begin and once when they end.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from hardware.errors import SafetyRefusal, ServoAlert
from model import Equilibrium, arm_geometry, assess_safety, solve, workspace_box
from model.errors import InvalidRequest, TriRodError
from model.mechanics.safety import unsolved
from model.mechanics.solver import validate_joints
from model.mechanics.stability import assess_stability

from .hub import Hub
from .interfaces import RobotDriver, ServoReading
from .parts import GOAL_TOLERANCE, ModelView, MotionPart, ro
from .path_check import PathChecker, fmt_deg

log = logging.getLogger("trirod.motion")

SETPOINT_TAU_S = 0.08
"""Time constant of the setpoint's approach to the goal [s]."""
SETPOINT_SNAP = math.radians(0.05)
"""The setpoint jumps to the goal once every joint is this close [rad]."""
SETTLED_SPEED = math.radians(0.5)
"""Joints slower than this [rad/s], at the goal, count as settled."""
STALE_AFTER_S = 0.1
"""The present joints are stale when the latest reading failed, or none succeeded for this long [s]."""
BUS_LOST_AFTER_S = 0.3
"""A bus that has not answered for this long is lost: the stop is latched [s]."""
RETRY_PERIOD_S = 0.5
IDLE_RATE_HZ = 20.0
"""Servo reads per second while the robot rests and nobody wants every reading (a fault is
still seen within 0.05 s, a lost bus latched within 0.35 s); a command wakes the loop at once."""
"""How often a lost bus is tried while it does not answer [s]."""
WAYPOINT_REACHED = math.radians(0.3)
"""A path's setpoint moves on to the next waypoint once this close to the present one [rad]."""
BAND_REFRESH = math.radians(0.5)
"""The safe band is worked out again once the resting joints differ from its joints by this [rad]."""


STREAM_MOVING_S = 0.1
"""A stream's robot counts as moving until this long after its last setpoint change [s]."""
STREAM_MAX_DT_S = 0.05
"""The longest time a stream's step may cover [s]: after a late period (a loaded machine) the
stream catches up by at most this much motion at its speed bound (the servo layer bounds the
speed between goals as well)."""


class SetpointSource(Protocol):
    """What feeds a stream (:meth:`MotionService.open_stream`); called in the control thread."""

    name: str
    """Who streams (shown in refusals)."""

    def plan(self, now: float, q_present: np.ndarray, q_setpoint: np.ndarray) -> bool:
        """This period's work before the step (the source's own checks, however long they take);
        False: hold where it is this period."""

    def step(self, q_setpoint: np.ndarray, max_step: float) -> np.ndarray | None:
        """This period's setpoint [rad] (3,), checked by the source against the safety rule and
        within ``max_step`` [rad] of ``q_setpoint`` in every joint; None: hold where it is.
        Called right after :meth:`plan`, and cheap: the step bound is the time since the last
        setpoint was sent, measured now (a slow plan does not shorten the next step)."""

    def stream_ended(self, reason: str) -> None:
        """The motion service ended the stream (a stop, a lost bus, a refusal): ``reason`` says why."""


class Refused(Exception):
    """A command the service would not carry out; ``kind`` maps to an HTTP status class."""

    def __init__(self, reason: str, *, kind: str = "conflict", nearest_m=None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = kind  # 'invalid' (bad input), 'conflict' (refused in this state), 'unavailable'
        self.nearest_m = None if nearest_m is None else [float(v) for v in nearest_m]
        """A point out of reach: the nearest the sphere can reach [m] (the error body's ``nearest_m``)."""


@dataclass
class _Joints:
    q: np.ndarray
    future: cf.Future


@dataclass
class _Path:
    waypoints: np.ndarray
    """(n, 3) [rad], followed in order; the last is the goal."""
    future: cf.Future


@dataclass
class _Stop:
    reason: str
    future: cf.Future


@dataclass
class _Release:
    future: cf.Future


@dataclass
class _Load:
    force: np.ndarray
    future: cf.Future


@dataclass
class _Wall:
    wall: Any
    future: cf.Future


@dataclass
class _Config:
    config: Any
    future: cf.Future


@dataclass
class _OpenStream:
    source: SetpointSource
    future: cf.Future


@dataclass
class _CloseStream:
    source: SetpointSource
    future: cf.Future


class MotionService:
    """Owns the robot; publishes :class:`MotionPart`; commands return futures at once."""

    def __init__(self, hub: Hub, robot: RobotDriver, *, rate_hz: float = 100.0,
                 max_joint_speed: float = math.radians(60.0), path_step: float = math.radians(1.0),
                 stream_joint_speed: float = math.radians(80.0)) -> None:
        self.hub = hub
        self.robot = robot
        self.period = 1.0 / float(rate_hz)
        self.idle_period = max(self.period, 1.0 / IDLE_RATE_HZ)
        self.full_rate_wanted: Callable[[], bool] = lambda: False
        """True while someone wants every reading at the control rate (a force stream subscriber):
        then the loop reads at ``rate_hz`` even at rest (set before :meth:`start`)."""
        self.max_joint_speed = float(max_joint_speed)
        self.stream_joint_speed = float(stream_joint_speed)
        """A stream's joints move at most this fast [rad/s] (below the servo layer's bound)."""
        self._path_step = float(path_step)
        self._commands: queue.Queue = queue.Queue()
        self._replies: list[tuple[cf.Future, Any]] = []
        self._shutdown = threading.Event()
        self._threads: list[threading.Thread] = []
        self.on_reading: list = []
        """Callables ``f(reading, part)`` run in the control thread after each good reading
        (e.g. the force-from-currents estimator); they must be quick and must not raise."""
        # control-thread state
        self._config = hub.setup.config
        self._checker = PathChecker(self._config, step=self._path_step)
        self._eq: Equilibrium | None = None
        self._stability: tuple[np.ndarray, Any] | None = None
        self._seq = 0
        self._stopped = False
        self._stop_reason = ""
        self._stop_source = ""
        self._stop_since: float | None = None
        self._message = ""
        self._fault = ""
        self._read_failed = False
        """The latest reading attempt failed (the state shows the last good one: stale)."""
        self._connected = True
        self._last_attempt = 0.0
        self._t_setpoint = time.monotonic()
        self._band_q: np.ndarray | None = None
        self._band = self._full_box()
        self._band_request = threading.Event()
        self._path: list[np.ndarray] = []
        """The waypoints still to come of a path being followed."""
        self._stream: SetpointSource | None = None
        """The open stream's source (None: goals and paths)."""
        self._stream_moved_at = -1e9
        """``time.monotonic()`` of the stream's latest setpoint change."""
        reading = self._first_reading()  # the robot must answer at start: no server without it
        self._reading = reading
        self._q_goal = reading.q.copy()
        self._q_set = reading.q.copy()
        self._model = self._model_at(reading.q, moving=False, prev=None)
        self._part: MotionPart | None = None
        self._part = self._make_part(reading)

    START_ATTEMPTS = 5
    """Readings tried at start before the robot counts as not answering (a lossy bus can fail
    one transaction, with all its retries, now and then: a server should not fail to start on it)."""

    def _first_reading(self):
        for attempt in range(self.START_ATTEMPTS - 1):
            try:
                return self.robot.read()
            except TriRodError:  # the driver's "no answer" (RobotDriver.read)
                time.sleep(0.05)
        return self.robot.read()

    def command_lattice(self) -> tuple[float, np.ndarray] | None:
        """The joint angles the robot's goals reach exactly (:meth:`RobotDriver.command_lattice`)."""
        get = getattr(self.robot, "command_lattice", None)  # a driver without servo ticks has none
        return None if get is None else get()

    def initial_part(self) -> MotionPart:
        """The part before the control thread runs (the hub starts with it)."""
        return self._part

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for name, target in (("trirod-control", self._loop), ("trirod-band", self._band_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self, timeout: float = 5.0) -> None:
        self._shutdown.set()
        self._band_request.set()
        self._commands.put(None)
        for t in self._threads:
            t.join(timeout)
        try:
            self.robot.close()
        except Exception:  # noqa: BLE001 - closing must not raise
            log.exception("closing the robot")

    # ------------------------------------------------------------------ commands (any thread)
    def move_joints(self, q: Any) -> cf.Future:
        """Ask for a joint goal [rad]; the future gives the accepted goal or raises :class:`Refused`."""
        fut: cf.Future = cf.Future()
        try:
            arr = self._joints_of(q)
        except Refused as exc:
            fut.set_exception(exc)
            return fut
        self._commands.put(_Joints(arr, fut))
        return fut

    def _joints_of(self, q: Any) -> np.ndarray:
        """Three finite angles (else :class:`Refused` invalid), inside this robot's joint box
        (else refused as a conflict with its limits: well-formed, but not for this robot)."""
        arr = np.asarray(q, dtype=float) if np.ndim(q) == 1 else np.full(4, np.nan)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise Refused(f"q: expected 3 finite joint angles, got {q!r}", kind="invalid")
        try:
            return validate_joints(self._config, arr)
        except InvalidRequest as exc:
            raise Refused(str(exc)) from None

    def follow_path(self, waypoints: Any) -> cf.Future:
        """Ask for a joint path (n, 3) [rad] (e.g. a checked straight line of the platform): the
        whole polyline from the present joints is checked first; the future gives the last waypoint."""
        fut: cf.Future = cf.Future()
        try:
            arr = np.atleast_2d(np.asarray(waypoints, dtype=float))
            if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
                raise Refused(f"waypoints: expected (n, 3) joint angles, got shape {arr.shape}", kind="invalid")
            arr = np.stack([self._joints_of(q) for q in arr])
        except Refused as exc:
            fut.set_exception(exc)
            return fut
        self._commands.put(_Path(arr, fut))
        return fut

    def stop(self, reason: str) -> cf.Future:
        """Emergency stop: torque off at once, latched until :meth:`release`. Never refused."""
        self.robot.emergency_stop(reason)  # at once, from this thread: the control loop may be busy
        fut: cf.Future = cf.Future()
        self._commands.put(_Stop(reason, fut))
        return fut

    def release(self) -> cf.Future:
        fut: cf.Future = cf.Future()
        self._commands.put(_Release(fut))
        return fut

    def set_sim_load(self, force: Any) -> cf.Future:
        """The force on the simulated sphere [N]; the future gives it or raises :class:`Refused`."""
        fut: cf.Future = cf.Future()
        if not self.robot.simulated:
            fut.set_exception(Refused("this robot is not simulated: its load is what hangs on it"))
            return fut
        self._commands.put(_Load(np.asarray(force, dtype=float), fut))
        return fut

    def open_stream(self, source: SetpointSource) -> cf.Future:
        """Let ``source`` set the setpoint every period from now on (a path being followed is
        dropped: the robot holds, then follows the source). Refused while the robot is stopped,
        its bus is lost or another stream is open. The future gives True."""
        fut: cf.Future = cf.Future()
        self._commands.put(_OpenStream(source, fut))
        return fut

    def close_stream(self, source: SetpointSource) -> cf.Future:
        """End ``source``'s stream (if it is the open one): the robot holds where it is. The
        future gives True if it was open."""
        fut: cf.Future = cf.Future()
        self._commands.put(_CloseStream(source, fut))
        return fut

    def set_sim_wall(self, wall: Any) -> cf.Future:
        """A spring wall in the simulated world (:class:`model.mechanics.contact.SpringWall`) or
        None; the future gives it or raises :class:`Refused`."""
        fut: cf.Future = cf.Future()
        if not self.robot.simulated:
            fut.set_exception(Refused("this robot is not simulated: its walls are the lab's"))
            return fut
        self._commands.put(_Wall(wall, fut))
        return fut

    def sim_environment(self) -> tuple[np.ndarray | None, Any]:
        """(the load set on the simulated sphere [N], the simulated spring wall); (None, None) on
        a real robot. The driver's reads are thread-safe."""
        if not self.robot.simulated:
            return None, None
        return self.robot.hung_load(), self.robot.spring_wall()

    def set_config(self, config: Any) -> cf.Future:
        """Use a new robot configuration (a confirmed model calibration) from now on: the
        control thread swaps it with its path checker and solves the model at the present
        joints again; the safe band is worked out anew. The future gives the configuration."""
        fut: cf.Future = cf.Future()
        self._commands.put(_Config(config, fut))
        return fut

    # ------------------------------------------------------------------ control thread
    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._shutdown.is_set():
            try:
                cmd = self._commands.get(timeout=max(0.0, next_tick - time.monotonic()))
            except queue.Empty:
                cmd = None
            while cmd is not None:
                self._handle_safely(cmd)
                try:
                    cmd = self._commands.get_nowait()
                except queue.Empty:
                    cmd = None
            now = time.monotonic()
            if now >= next_tick:
                next_tick = max(next_tick + self._period_now(), now)
            self._advance_setpoint()
            reading = self._read()
            self._publish_if_changed(reading)
            self._send_replies()

    def _period_now(self) -> float:
        """The control period, or the idle one while the robot rests and nobody wants every
        reading: nothing to compute when nothing changes."""
        part = self._part
        resting = (part is not None and not part.moving and not self._path
                   and bool(np.max(np.abs(part.velocity)) < SETTLED_SPEED))
        return self.idle_period if resting and not self.full_rate_wanted() else self.period

    def _handle_safely(self, cmd: Any) -> None:
        try:
            self._handle(cmd)
        except Exception as exc:  # noqa: BLE001 - answer the command, keep the loop alive
            if not isinstance(exc, TriRodError):
                log.exception("command %r", cmd)
            if not cmd.future.done():
                self._reply(cmd.future, Refused(f"the robot could not carry this out: {exc}"))

    def _handle(self, cmd: Any) -> None:
        if isinstance(cmd, _Load):
            self.robot.set_external_load(cmd.force)
            self._message = f"simulated load set to {np.round(cmd.force, 4).tolist()} N"
            self._reply(cmd.future, cmd.force.copy())
        elif isinstance(cmd, _Wall):
            self.robot.set_spring_wall(cmd.wall)
            self._message = "simulated spring wall " + ("removed" if cmd.wall is None else "set")
            self._reply(cmd.future, cmd.wall)
        elif isinstance(cmd, _Stop):
            self._latch(cmd.reason, "user")
            self._reply(cmd.future, True)
        elif isinstance(cmd, _Release):
            self._release(cmd)
        elif isinstance(cmd, _Joints):
            self._accept_goal(cmd)
        elif isinstance(cmd, _Path):
            self._accept_path(cmd)
        elif isinstance(cmd, _Config):
            self._swap_config(cmd)
        elif isinstance(cmd, _OpenStream):
            self._open_stream(cmd)
        elif isinstance(cmd, _CloseStream):
            was = self._stream is cmd.source
            if was:
                self._end_stream("", notify=False)
                self._message = f"teleoperation by {cmd.source.name} ended: the robot holds"
            self._reply(cmd.future, was)

    # ------------------------------------------------------------------ streams
    def _open_stream(self, cmd: _OpenStream) -> None:
        if self._stream is cmd.source:
            self._reply(cmd.future, True)
            return
        if why := self._why_not_moving():
            self._reply(cmd.future, Refused(why))
            return
        if self._stream is not None:
            self._reply(cmd.future, Refused(f"{self._stream.name} streams setpoints to the robot"))
            return
        try:
            self.robot.set_streaming(True)
        except TriRodError as exc:
            self._reply(cmd.future, Refused(f"the servos cannot follow a stream now: {exc}"))
            return
        self._path = []
        self._q_goal = self._q_set.copy()
        self._stream = cmd.source
        self._message = f"teleoperation: {cmd.source.name} moves the robot"
        log.info("stream opened by %s", cmd.source.name)
        self._reply(cmd.future, True)

    def _end_stream(self, reason: str, *, notify: bool = True) -> None:
        """Close the open stream (the robot holds its setpoint); tell its source why when the
        service ends it on its own."""
        source, self._stream = self._stream, None
        if source is None:
            return
        self._q_goal = self._q_set.copy()
        if not self._stopped:
            try:
                self.robot.set_streaming(False)
            except TriRodError as exc:  # the next start (a release) restores the goals' profile
                log.warning("the servos' goal profile could not be restored: %s", exc)
        log.info("stream of %s ended%s", source.name, f": {reason}" if reason else "")
        if notify:
            try:
                source.stream_ended(reason)
            except Exception:  # noqa: BLE001 - a source's bug must not stop the control loop
                log.exception("stream_ended of %s", source.name)

    def _streaming(self) -> bool:
        """A stream moved the setpoint lately (its robot is moving)."""
        return self._stream is not None and time.monotonic() - self._stream_moved_at < STREAM_MOVING_S

    def _advance_stream(self) -> None:
        """One period of a stream: the source's setpoint, checked against the joint box and the
        step bound, sent as it is; none: hold."""
        source = self._stream
        assert source is not None
        try:
            q = None
            if source.plan(time.monotonic(), self._reading.q.copy(), self._q_set.copy()):
                # the bound counts from the last send to this one, as the servo layer's speed check
                # does: measured after the plan, so the plan's own time is not taken from the step
                dt = min(max(time.monotonic() - self._t_setpoint, 0.0), STREAM_MAX_DT_S)
                max_step = self.stream_joint_speed * dt
                q = source.step(self._q_set.copy(), max_step)
        except Exception as exc:  # noqa: BLE001 - a source's bug ends its stream, not the loop
            log.exception("the setpoint source %s failed", source.name)
            self._end_stream(f"the stream's source failed: {type(exc).__name__}: {exc}")
            return
        if q is None:
            self._q_goal = self._q_set.copy()
            return
        try:
            q = self._joints_of(q)
        except Refused as exc:
            self._end_stream(f"setpoint refused: {exc.reason}")
            return
        step = float(np.max(np.abs(q - self._q_set)))
        if step > max_step * (1 + 1e-6) + 1e-12:
            self._end_stream(f"setpoint refused: a step of {math.degrees(step):.3f} deg, more than the "
                             f"{math.degrees(max_step):.3f} deg of this period")
            return
        if step == 0.0:
            return
        try:
            self.robot.send_goal(q)
        except SafetyRefusal as exc:
            self._message = f"the servo layer refused the stream's setpoint, the robot holds where it is: {exc}"
            log.warning("%s", self._message)
            self._q_goal = self._q_set = self._reading.q.copy()
            self._end_stream(f"the servo layer refused the setpoint: {exc}")
            return
        except TriRodError as exc:  # a lost transaction: the source offers a setpoint again next period
            self._note_fault(f"sending the setpoint failed: {exc}")
            return
        self._t_setpoint = self._stream_moved_at = time.monotonic()  # after the send: the servo layer's speed check counts from here
        self._q_set = q
        self._q_goal = q.copy()

    def _swap_config(self, cmd: _Config) -> None:
        config = cmd.config
        checker = PathChecker(config, step=self._path_step)
        self._config, self._checker = config, checker
        self._eq = None
        self._stability = None
        self._model = self._model_at(self._reading.q, moving=False, prev=self._model)
        self._band_q = None
        self._band_request.set()
        self._message = "new robot configuration in use (model calibration)"
        log.info("robot configuration replaced")
        self._reply(cmd.future, config)

    def _latch(self, reason: str, source: str) -> None:
        if not self._stopped:
            log.warning("stopped (%s): %s", source, reason)
            self._stop_since = time.time()
        self._stopped, self._stop_reason, self._stop_source = True, reason, source
        self._path = []
        self._q_goal = self._q_set = self._reading.q.copy()
        self._message = f"stopped: {reason}"
        self._end_stream(f"stopped: {reason}")

    def _release(self, cmd: _Release) -> None:
        if not self._stopped:
            self._reply(cmd.future, False)
            return
        try:
            self.robot.reset()
            reading = self.robot.read()
        except TriRodError as exc:
            self._reply(cmd.future, Refused(f"cannot release the stop: {exc}"))
            return
        self._note_good_reading(reading)
        self._stopped, self._stop_reason, self._stop_source, self._stop_since = False, "", "", None
        self._q_goal, self._q_set = reading.q.copy(), reading.q.copy()
        self._message = "emergency stop released"
        log.warning("stop released")
        self._reply(cmd.future, False)

    def _why_not_moving(self) -> str:
        """Why no motion can be accepted now ('' when it can)."""
        if self._stopped:
            return (f"the robot is stopped ({self._stop_reason}): release the stop first "
                    "(the Release stop button; POST /api/stop/release)")
        if not self._connected:
            return f"the servo bus does not answer ({self._fault})"
        return ""

    def _why_no_goal(self) -> str:
        """Why a goal or a path cannot be accepted now ('' when it can)."""
        if self._stream is not None:
            return (f"a teleoperation master ({self._stream.name}) holds the robot: it must release control "
                    "first (or take control on the page)")
        return self._why_not_moving()

    def _start_motion(self, goal: np.ndarray, path: list[np.ndarray]) -> None:
        if np.array_equal(self._q_set, self._q_goal):
            # at rest: start from where the robot is, with one period's step at once
            self._q_set = self._reading.q.copy()
            self._t_setpoint = time.monotonic() - self.period
        # else still moving: the setpoint keeps its bounded speed, only the goal changes
        self._path = path
        self._q_goal = goal.copy()
        self._message = ""

    def _accept_goal(self, cmd: _Joints) -> None:
        if why := self._why_no_goal():
            self._refuse(cmd, why)
            return
        q_present = self._reading.q.copy()
        verdict = self._checker.check(q_present, cmd.q)
        if not verdict.ok:
            self._refuse(cmd, verdict.reason + self._reach_hint(q_present, cmd.q, verdict))
            return
        self._start_motion(cmd.q, [])
        self._reply(cmd.future, cmd.q.copy())

    def _accept_path(self, cmd: _Path) -> None:
        if why := self._why_no_goal():
            self._refuse(cmd, why)
            return
        q = self._reading.q.copy()
        for k, w in enumerate(cmd.waypoints):
            verdict = self._checker.check(q, w)
            if not verdict.ok:
                self._refuse(cmd, f"waypoint {k + 1} of {len(cmd.waypoints)}: {verdict.reason}")
                return
            q = w
        self._start_motion(cmd.waypoints[0], [w.copy() for w in cmd.waypoints[1:]])
        self._reply(cmd.future, cmd.waypoints[-1].copy())

    def _reach_hint(self, q_present: np.ndarray, q_goal: np.ndarray, verdict) -> str:
        moved = np.flatnonzero(np.abs(q_goal - q_present) > 1e-9)
        if len(moved) == 1:
            i = int(moved[0])
            lo, hi = self._checker.band(q_present, i)
            return (f"; q{i + 1} can reach {math.degrees(lo):.1f} to {math.degrees(hi):.1f} deg here "
                    "(the other joints where they are)")
        if verdict.last_safe is not None:
            return f"; the path is safe up to q = {fmt_deg(verdict.last_safe)}"
        return ""

    def _refuse(self, cmd: _Joints | _Path, reason: str) -> None:
        self._message = f"refused: {reason}"
        self._reply(cmd.future, Refused(reason))

    def _reply(self, fut: cf.Future, outcome: Any) -> None:
        """Answer after the next part is published: a reply's effect is visible in the state."""
        self._replies.append((fut, outcome))

    def _send_replies(self) -> None:
        replies, self._replies = self._replies, []
        for fut, outcome in replies:
            if fut.done():
                continue
            if isinstance(outcome, BaseException):
                fut.set_exception(outcome)
            else:
                fut.set_result(outcome)

    def _advance_setpoint(self) -> None:
        """Move the setpoint towards the goal (first-order, capped at the speed bound) and send it.
        A failed send keeps goal and setpoint: the next period sends it again (an accepted goal
        is not dropped by one lost packet); a refusal by the servo layer stops the motion and says why."""
        if self._stream is not None and not self._stopped and self._connected:
            self._advance_stream()
            return
        if self._path and np.max(np.abs(self._q_goal - self._q_set)) <= WAYPOINT_REACHED:
            self._q_goal = self._path.pop(0)  # a path: on to its next waypoint
        if self._stopped or not self._connected or np.array_equal(self._q_set, self._q_goal):
            return
        dt = min(max(time.monotonic() - self._t_setpoint, 0.0), self.period)
        if dt <= 0.0:
            return
        error = self._q_goal - self._q_set
        velocity = np.clip(error / SETPOINT_TAU_S, -self.max_joint_speed, self.max_joint_speed)
        new = self._q_set + velocity * dt
        if np.all(np.abs(self._q_goal - new) <= SETPOINT_SNAP):
            new = self._q_goal.copy()
        try:
            self.robot.send_goal(new)
        except SafetyRefusal as exc:
            self._message = f"the servo layer refused the motion, the robot holds where it is: {exc}"
            log.warning("%s", self._message)
            self._q_goal = self._q_set = self._reading.q.copy()
            self._path = []
            return
        except TriRodError as exc:  # a lost transaction: the same goal goes out next period
            self._note_fault(f"sending the setpoint failed: {exc}")
            return
        self._t_setpoint = time.monotonic()
        self._q_set = new

    def _read(self) -> ServoReading:
        """A fresh reading, or the last good one (then stale) while the bus does not answer."""
        now = time.monotonic()
        if not self._connected and now - self._last_attempt < RETRY_PERIOD_S:
            return self._reading
        self._last_attempt = now
        try:
            reading = self.robot.read()
        except ServoAlert as exc:  # the bus answers: a servo tripped (torque off); latch it at once
            self._latch(str(exc), "servo")
            return self._reading
        except Exception as exc:  # noqa: BLE001 - a bus outage or a driver bug: the same answer, a stop
            expected = isinstance(exc, TriRodError)
            what = str(exc) if expected else f"{type(exc).__name__}: {exc}"
            if not expected and self._fault != f"the servo bus does not answer: {what}":
                log.exception("reading the servos")  # a bug: its traceback once, not every period
            self._note_fault(f"the servo bus does not answer: {what}")
            self._read_failed = True  # what the state shows is the last good reading: stale now
            if now - self._reading.timestamp > BUS_LOST_AFTER_S:
                if self._connected:
                    log.error("servo bus lost: %s", what)
                self._connected = False
                if not self._stopped or self._stop_source != "bus":
                    self.robot.emergency_stop("the servo bus was lost")
                    self._latch(f"the servo bus was lost ({what})", "bus")
            return self._reading
        self._note_good_reading(reading)
        if self.robot.replayed:  # a recording's joints: the goal and setpoint of then are the joints
            self._q_goal, self._q_set = reading.q.copy(), reading.q.copy()
        if reading.stopped and not self._stopped:  # the servo layer stopped on its own: say so, hold
            self._latch(reading.stop_reason or "stopped by the servo layer", "servo")
        for fn in self.on_reading:
            fn(reading, self._part)
        return reading

    def _note_fault(self, fault: str) -> None:
        if fault != self._fault:
            log.warning("%s", fault)
        self._fault = fault

    def _note_good_reading(self, reading: ServoReading) -> None:
        if not self._connected:
            log.warning("servo bus answers again")
        if self._fault:
            log.info("fault cleared: %s", self._fault)
        self._connected = True
        self._fault = ""
        self._read_failed = False
        self._reading = reading
        self.hub.note_reading(reading.timestamp)

    # ------------------------------------------------------------------ the model and the part
    def _model_at(self, q: np.ndarray, *, moving: bool, prev: ModelView | None) -> ModelView:
        if prev is not None and self._eq is not None and np.array_equal(self._eq.q, q):
            return prev
        try:
            eq = solve(self._config, q, initial=self._eq)
        except TriRodError as exc:
            return self._failed_model(str(exc), prev, q)
        if not eq.converged:
            return self._failed_model(eq.message, prev, q)
        self._eq = eq
        A, B = arm_geometry(self._config, q)
        return ModelView(
            converged=True, message="", platform_position=ro(eq.platform_position),
            R_world_platform=ro(eq.R_world_platform), rotation_vector=ro(eq.platform_rotation_vector),
            rod_points=ro(eq.rod_points), arm_A=ro(A), arm_B=ro(B),
            safety=assess_safety(eq, stability=self._stability_of(eq, moving)),
        )

    def _stability_of(self, eq: Equilibrium, moving: bool):
        """Assessed when the joints moved more than 0.5 deg since the last assessment, or at rest."""
        last = self._stability
        if last is not None and (np.array_equal(last[0], eq.q)
                                 or (moving and np.max(np.abs(last[0] - eq.q)) < math.radians(0.5))):
            return last[1]
        st = assess_stability(eq)
        self._stability = (np.array(eq.q), st)
        return st

    def _failed_model(self, message: str, prev: ModelView | None, q: np.ndarray) -> ModelView:
        if prev is None:
            raise TriRodError(f"the model cannot be solved at the robot's joints {fmt_deg(q)}: {message}")
        return replace(prev, converged=False, message=message, safety=unsolved(self._config, message))

    def _full_box(self) -> np.ndarray:
        return ro([[self._config.joint_min, self._config.joint_max]] * 3)

    def _make_part(self, reading: ServoReading) -> MotionPart:
        q = reading.q
        at_goal = bool(np.max(np.abs(self._q_goal - q)) <= GOAL_TOLERANCE)
        moving = bool(self._path) or not (np.array_equal(self._q_set, self._q_goal) and at_goal) or self._streaming()
        settled = not moving and bool(np.max(np.abs(reading.velocity)) < SETTLED_SPEED)
        now_mono = time.monotonic()
        self._seq += 1
        prev = self._part
        message_time = prev.message_time if prev is not None and prev.message == self._message else time.time()
        return MotionPart(
            seq=self._seq, time=time.time(), q_goal=ro(self._q_goal), q_setpoint=ro(self._q_set), q_present=ro(q),
            velocity=ro(reading.velocity), current=ro(reading.current), read_monotonic=reading.timestamp,
            stale=self._read_failed or (now_mono - reading.timestamp) > STALE_AFTER_S, connected=self._connected, fault=self._fault,
            stopped=self._stopped, stop_reason=self._stop_reason, stop_source=self._stop_source,
            stop_since=self._stop_since, model=self._model, safe_band=self._band, message=self._message,
            message_time=message_time,
            robot_name=self.robot.name, simulated=self.robot.simulated,
            sim_force=None if not self.robot.simulated else ro(self.robot.external_load()),
            moving=moving, settled=settled and not self._stopped,
        )

    def _publish_if_changed(self, reading: ServoReading) -> None:
        prev = self._part
        moving = not np.array_equal(self._q_set, self._q_goal) or self._streaming()
        self._model = self._model_at(reading.q, moving=moving, prev=self._model)
        if (not moving and self._stream is None  # a master holds the robot: the page's sliders wait
                and (self._band_q is None or np.max(np.abs(self._band_q - reading.q)) > BAND_REFRESH)):
            self._band_request.set()
        part = self._make_part(reading)
        if _differs(prev, part):
            self._part = part
            self.hub.publish(part)
        else:
            self._seq -= 1

    # ------------------------------------------------------------------ band thread
    def _band_loop(self) -> None:
        checker = PathChecker(self._config, step=self._path_step)
        try:  # the inverse kinematics' cold-start table, built once, before anyone asks for a point
            workspace_box(self._config)
        except TriRodError:
            log.exception("inverse kinematics table")
        while not self._shutdown.is_set():
            self._band_request.wait()
            self._band_request.clear()
            if self._shutdown.is_set():
                return
            if checker.config is not self._config:  # a new configuration (set_config)
                checker = PathChecker(self._config, step=self._path_step)
            part = self._part
            q = np.array(part.q_present)
            if part.moving or (self._band_q is not None and np.max(np.abs(self._band_q - q)) <= BAND_REFRESH):
                continue
            try:
                band = ro([checker.band(q, i) for i in range(3)])
            except Exception:  # noqa: BLE001 - the band is advice; the path check still guards
                log.exception("safe band")
                continue
            self._band_q = q
            self._band = band


def _differs(a: MotionPart, b: MotionPart) -> bool:
    return (
        a.stopped != b.stopped or a.message != b.message or a.fault != b.fault or a.connected != b.connected
        or a.stale != b.stale or a.moving != b.moving or a.settled != b.settled or a.model is not b.model
        or a.safe_band is not b.safe_band or a.stop_reason != b.stop_reason
        or not np.array_equal(a.q_present, b.q_present) or not np.array_equal(a.q_goal, b.q_goal)
        or not np.array_equal(a.q_setpoint, b.q_setpoint)
        or (a.sim_force is not None and b.sim_force is not None and not np.array_equal(a.sim_force, b.sim_force))
    )
