"""The three joint servos: safe start, checked goals, state in SI units, protections.

:class:`ServoArray` owns a bus and the joint mapping. :meth:`ServoArray.start` turns
torque off, writes the limits (position limits from the joint box, velocity and current
limits) and the motion profile, then holds the present position. Every goal goes
through :func:`hardware.safety.check_goal`. Torque is turned off (and the array latched
in a stopped state until :meth:`ServoArray.reset`) after a streak of communication
failures, on a servo's alert bit, on out-of-range temperature or voltage, by
:meth:`ServoArray.emergency_stop` (which pre-empts a busy bus), at interpreter exit and
on SIGINT/SIGTERM/SIGHUP.
"""

from __future__ import annotations

import atexit
import math
import signal
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from .bus import DynamixelBus
from .control_table import (
    ACCELERATION_SCALE,
    CURRENT_SCALE,
    VELOCITY_SCALE,
    VOLTAGE_SCALE,
    XM430_W210,
    block_layout,
    describe_hardware_error,
)
from .errors import CommError, EmergencyStopped, SafetyRefusal, ServoAlert
from .joint_map import ServoSetup
from .loads import SafeRegion
from .safety import SafetyLimits, check_goal, check_readings

T = XM430_W210
_STATE = block_layout("moving", "present_temperature")
_STATE_ADDRESS, _STATE_SIZE = _STATE.address, _STATE.size
_R = TypeVar("_R")


@dataclass(frozen=True)
class JointState:
    """One reading of the three servos (SI units; index i is joint i)."""

    timestamp: float
    """``time.monotonic()`` (or the array's clock) when the reading arrived [s]."""
    q: np.ndarray
    """Present joint angles [rad]."""
    velocity: np.ndarray
    """Joint speeds [rad/s]."""
    current: np.ndarray
    """Present motor currents in the sense of growing q [A]."""
    motor_torque: np.ndarray
    """Motor torques in the sense of growing q from the currents [N m] (linear motor model)."""
    temperature: np.ndarray
    """[degC]"""
    voltage: np.ndarray
    """Supply voltage at each servo [V]."""
    moving: np.ndarray
    """Whether each servo reports it is moving."""
    ticks: np.ndarray
    """Raw present positions (for diagnostics)."""


def decode_state(setup: ServoSetup, blocks: dict[int, bytes], timestamp: float) -> JointState:
    """A :class:`JointState` from the sync-read blocks (Moving .. Present Temperature) by id."""
    q, vel, cur, tor, temp, volt, mov, ticks = ([] for _ in range(8))
    for joint in setup.joints:
        item = _STATE.decode(blocks[joint.servo_id])
        p = item["present_position"]
        c = item["present_current"]
        ticks.append(p)
        q.append(joint.to_angle(p))
        vel.append(joint.to_velocity(item["present_velocity"]))
        cur.append(joint.direction * c * CURRENT_SCALE)
        tor.append(joint.to_torque(c, setup.torque_constant))
        temp.append(float(item["present_temperature"]))
        volt.append(item["present_input_voltage"] * VOLTAGE_SCALE)
        mov.append(bool(item["moving"]))
    arr = lambda xs, dt=float: np.array(xs, dtype=dt)  # noqa: E731
    return JointState(timestamp, arr(q), arr(vel), arr(cur), arr(tor), arr(temp), arr(volt), arr(mov, bool),
                      arr(ticks, int))


class ServoArray:
    """The robot's three servos behind safety checks (thread-safe).

    ``safe_region`` judges each goal with the model (see :mod:`hardware.loads`); None
    checks only the joint box, step and speed. ``return_delay_us`` is written to the
    servos' Return Delay Time at start (0 makes the bus fastest; the factory value is 500).
    ``clock`` times the readings and the speed check (default ``time.monotonic``; a simulation
    on a virtual clock passes its own).
    """

    def __init__(self, bus: DynamixelBus, setup: ServoSetup | None = None, limits: SafetyLimits | None = None,
                 *, safe_region: SafeRegion | None = None, return_delay_us: int = 0,
                 handle_signals: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.clock = clock
        self.setup = setup or ServoSetup()
        self.limits = limits or SafetyLimits()
        self.safe_region = safe_region
        self.return_delay_us = return_delay_us
        self.handle_signals = handle_signals
        self._lock = threading.RLock()
        self._stopped = threading.Event()
        self.stop_reason = "not started"
        self._stopped.set()
        self._failures = 0
        self._alert: tuple[int, int] | None = None
        self.last_state: JointState | None = None
        self.last_goal: np.ndarray | None = None
        self._last_goal_time: float | None = None
        self.torque_enabled = False
        self.streaming = False
        """The servos' profile is the stream's (:meth:`set_streaming`); :meth:`start` restores the goals'."""
        self.last_check_s = 0.0
        """Seconds the latest goal check took (safe region included)."""
        self.bus.on_alert = self._note_alert
        self.setup.tick_limits(self.limits.joint_min, self.limits.joint_max)  # fail early on a bad mapping
        _register(self)

    # ----------------------------------------------------------- bus wrapper
    def _note_alert(self, servo_id: int, error: int) -> None:
        self._alert = (servo_id, error)

    def _io(self, fn: Callable[[], _R]) -> _R:
        """Run one bus operation; count failure streaks and handle alerts."""
        try:
            result = fn()
        except CommError as exc:
            self._failures += 1
            if self._failures >= self.limits.max_comm_failures:
                self._trip(f"{self._failures} failed bus transactions in a row (last: {exc})")
            raise
        self._failures = 0
        if self._alert is not None:
            servo_id, _ = self._alert
            self._alert = None
            if self._stopped.is_set():
                return result  # already stopped and torque off: the latched stop says why, readings go on
            try:
                hw = self.bus.read_item(servo_id, "hardware_error_status")
            except CommError:
                hw = 0
            text = describe_hardware_error(hw) if hw else "alert bit set"
            self._trip(f"servo {servo_id} reports {text}")
            raise ServoAlert(servo_id, f"reports {text}; torque turned off", hw)
        return result

    def _trip(self, reason: str) -> None:
        """Latch the stop and turn torque off everywhere (best effort)."""
        self.stop_reason = reason
        self._stopped.set()
        self.torque_enabled = False
        try:
            self.bus.emergency_torque_off()
        except Exception:  # noqa: BLE001 - the stop must not fail
            pass

    # -------------------------------------------------------------- lifecycle
    def start(self, *, torque: bool = True) -> None:
        """Ping the servos, write limits and profile with torque off, then hold position.

        Raises :class:`~hardware.errors.CommTimeout` naming a servo that does not answer.
        """
        with self._lock:
            ids = self.setup.ids
            for i in ids:
                model, _ = self._io(lambda i=i: self.bus.ping(i))
                if model != T["model_number"].default:
                    raise SafetyRefusal(f"servo {i} is model {model}, expected XM430-W210 (1030)")
            self._io(lambda: self.bus.sync_write_item("torque_enable", {i: 0 for i in ids}))
            for i in ids:  # a write with status: confirms torque is off before EEPROM writes
                self._io(lambda i=i: self.bus.write_item(i, "torque_enable", 0))
            lim = self.limits
            v_counts = max(1, math.ceil(lim.max_speed / VELOCITY_SCALE))
            a_counts = max(1, math.ceil(lim.max_acceleration / ACCELERATION_SCALE))
            c_counts = max(1, min(1193, int(lim.current_limit / CURRENT_SCALE)))
            for joint, (lo, hi) in zip(self.setup.joints, self.setup.tick_limits(lim.joint_min, lim.joint_max)):
                i = joint.servo_id
                writes = [("operating_mode", 3), ("return_delay_time", self.return_delay_us // 2),
                          ("min_position_limit", lo), ("max_position_limit", hi),
                          ("velocity_limit", min(1023, v_counts)), ("current_limit", c_counts),
                          ("profile_acceleration", a_counts), ("profile_velocity", v_counts)]
                for name, value in writes:
                    self._io(lambda i=i, name=name, value=value: self.bus.write_item(i, name, value))
                for name, value in writes:
                    got = self._io(lambda i=i, name=name: self.bus.read_item(i, name))
                    if got != value:
                        raise SafetyRefusal(f"servo {i}: {name} reads back {got}, wrote {value}")
            self._failures = 0
            self.streaming = False
            self._stopped.clear()
            self.stop_reason = ""
            state = self.read_state()
            if torque:
                self._enable_torque(state)

    def _enable_torque(self, state: JointState) -> None:
        ids = self.setup.ids
        goal = {j.servo_id: int(t) for j, t in zip(self.setup.joints, state.ticks)}
        self._io(lambda: self.bus.sync_write_item("goal_position", goal))
        for i in ids:
            self._io(lambda i=i: self.bus.write_item(i, "torque_enable", 1))
        self.torque_enabled = True
        self.last_goal = state.q.copy()
        self._last_goal_time = None

    @property
    def profile_acceleration(self) -> float:
        """The Profile Acceleration the servos follow [rad/s^2]: the stream's or the goals'."""
        return self._profile_acceleration(self.streaming)

    def _profile_acceleration(self, streaming: bool) -> float:
        return self.limits.stream_acceleration if streaming else self.limits.max_acceleration

    def set_streaming(self, on: bool) -> None:
        """Profile Acceleration for a stream of setpoints (``SafetyLimits.stream_acceleration``)
        or back to the goals' (``max_acceleration``); a RAM item, written with torque on."""
        a = self._profile_acceleration(bool(on))
        counts = max(1, math.ceil(a / ACCELERATION_SCALE))
        with self._lock:
            self._require_running()
            for i in self.setup.ids:
                self._io(lambda i=i: self.bus.write_item(i, "profile_acceleration", counts))
            self.streaming = bool(on)

    def torque(self, on: bool) -> None:
        """Torque on (holding the present position) or off."""
        with self._lock:
            if on:
                self._require_running()
                self._enable_torque(self.read_state())
            else:
                self._io(lambda: self.bus.sync_write_item("torque_enable", {i: 0 for i in self.setup.ids}))
                self.torque_enabled = False

    def reset(self) -> None:
        """Clear a latched stop: reopen a lost port, reboot servos that report a hardware error,
        then :meth:`start`."""
        with self._lock:
            if self.bus.port_lost:
                self.bus.reopen()  # PortError when it is not back: the stop stays latched
            self._stopped.clear()  # allow I/O for the checks below; start() re-latches on failure
            try:
                for i in self.setup.ids:
                    if self._io_quiet(lambda i=i: self.bus.read_item(i, "hardware_error_status")):
                        self.bus.reboot(i)
                        time.sleep(0.05)
                self.start()
            except Exception:
                self._stopped.set()
                raise

    def _io_quiet(self, fn: Callable[[], _R]) -> _R:
        self._alert = None
        result = fn()
        self._alert = None
        return result

    def close(self, *, torque_off: bool = True) -> None:
        """Torque off (unless asked not to) and close the bus."""
        with self._lock:
            if torque_off and not self.bus.closed:
                try:
                    self.bus.emergency_torque_off()
                except Exception:  # noqa: BLE001
                    pass
            self.torque_enabled = False
            self._stopped.set()
            self.stop_reason = "closed"
            self.bus.close()
        _unregister(self)

    # -------------------------------------------------------------- stopping
    @property
    def stopped(self) -> bool:
        return self._stopped.is_set()

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Latch the stop and turn torque off now, even while another thread uses the bus."""
        self._trip(reason)

    def _require_running(self) -> None:
        if self._stopped.is_set():
            raise EmergencyStopped(f"robot is stopped ({self.stop_reason}); reset it first")

    # ----------------------------------------------------------- operations
    def read_state(self) -> JointState:
        """Positions, speeds, currents, temperatures and voltages of the three servos."""
        with self._lock:
            blocks = self._io(lambda: self.bus.sync_read(_STATE_ADDRESS, _STATE_SIZE, self.setup.ids))
            state = decode_state(self.setup, blocks, self.clock())
            self.last_state = state
            problem = check_readings(self.limits, state.temperature, state.voltage)
            if problem and not self._stopped.is_set():
                self._trip(problem)
                joint = int(problem.split(":")[0].split()[1]) - 1
                raise ServoAlert(self.setup.joints[joint].servo_id, problem + "; torque turned off")
            return state

    def check_goal(self, q: Any, *, present: JointState | None = None) -> np.ndarray:
        """The goal as it would be sent, or :class:`SafetyRefusal` (nothing is sent)."""
        state = present or self.last_state
        q_present = state.q if state is not None else np.full(3, np.nan)
        now = self.clock()
        dt = None if self._last_goal_time is None else now - self._last_goal_time
        return check_goal(self.limits, q, q_present, q_previous=self.last_goal, dt=dt,
                          safe_region=self.safe_region)

    def set_goal(self, q: Any, *, present: JointState | None = None) -> np.ndarray:
        """Check and send a goal [rad] (3,); return it. On refusal nothing moves.

        ``present`` is a fresh reading to check the step against (default: read now,
        unless the latest reading is under 50 ms old).
        """
        with self._lock:
            self._require_running()
            if not self.torque_enabled:
                raise SafetyRefusal("goal refused: torque is off")
            if present is None:
                last = self.last_state
                present = last if last is not None and self.clock() - last.timestamp < 0.05 else self.read_state()
            t0 = time.perf_counter()
            goal = self.check_goal(q, present=present)
            self.last_check_s = time.perf_counter() - t0
            ticks = self.setup.to_ticks(goal)
            data = {j.servo_id: t for j, t in zip(self.setup.joints, ticks)}
            self._require_running()
            self._io(lambda: self.bus.sync_write_item("goal_position", data))
            self.last_goal = goal
            self._last_goal_time = self.clock()
            return goal


# -------------------------------------------------- exit and signal handlers
_ARRAYS: weakref.WeakSet[ServoArray] = weakref.WeakSet()
_HOOKS_INSTALLED = False
_PREVIOUS: dict[int, Any] = {}


def _torque_off_all() -> None:
    for arr in list(_ARRAYS):
        try:
            if not arr.bus.closed:
                arr.emergency_stop("process exit")
        except Exception:  # noqa: BLE001
            pass


def _on_signal(signum: int, frame: Any) -> None:
    _torque_off_all()
    previous = _PREVIOUS.get(signum)
    if callable(previous):
        previous(signum, frame)
    elif previous == signal.SIG_IGN:
        return
    elif signum == signal.SIGINT:
        raise KeyboardInterrupt
    else:
        raise SystemExit(128 + signum)


def _register(arr: ServoArray) -> None:
    global _HOOKS_INSTALLED
    _ARRAYS.add(arr)
    if _HOOKS_INSTALLED:
        return
    _HOOKS_INSTALLED = True
    atexit.register(_torque_off_all)
    if arr.handle_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            try:
                _PREVIOUS[sig] = signal.getsignal(sig)
                signal.signal(sig, _on_signal)
            except (ValueError, OSError):
                pass


def _unregister(arr: ServoArray) -> None:
    _ARRAYS.discard(arr)
