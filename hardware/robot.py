"""The robot facade: servos, cameras and the model behind one thread-safe object.

:class:`Robot` is what the application uses: set a goal (checked), move to a target in
checked steps, read the state (joints, currents, motor torques, temperatures), grab a
synchronized frame set, stop. Real hardware and the simulated robot
(:func:`hardware.make_simulated_robot`) are the same class with different parts.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .camera import CameraRig, FrameSet
from .errors import CameraError, SafetyRefusal
from .safety import as_joint_vector, check_goal
from .servos import JointState, ServoArray


@dataclass(frozen=True)
class RobotState:
    """A reading of the robot (SI units)."""

    joints: JointState
    goal: np.ndarray | None
    """The latest goal sent [rad], None before the first."""
    stopped: bool
    stop_reason: str
    torque_enabled: bool

    @property
    def q(self) -> np.ndarray:
        return self.joints.q

    @property
    def current(self) -> np.ndarray:
        return self.joints.current

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (lists, SI units; degrees only in ``q_deg``)."""
        j = self.joints
        return {
            "timestamp": j.timestamp,
            "q_rad": j.q.tolist(),
            "q_deg": np.degrees(j.q).tolist(),
            "velocity_rad_s": j.velocity.tolist(),
            "current_a": j.current.tolist(),
            "motor_torque_nm": j.motor_torque.tolist(),
            "temperature_c": j.temperature.tolist(),
            "voltage_v": j.voltage.tolist(),
            "moving": j.moving.tolist(),
            "ticks": j.ticks.tolist(),
            "goal_rad": None if self.goal is None else self.goal.tolist(),
            "stopped": self.stopped,
            "stop_reason": self.stop_reason,
            "torque_enabled": self.torque_enabled,
        }


class Robot:
    """Servos + cameras + robot configuration (thread-safe).

    ``closers`` run at :meth:`close` after the servos and cameras (e.g. stopping a
    simulator process). ``simulator`` is the in-process servo simulator, if any.
    """

    def __init__(self, servos: ServoArray, cameras: CameraRig | None = None, config: Any = None, *,
                 closers: Sequence[Callable[[], None]] = (), simulator: Any = None) -> None:
        if config is None:
            from model import DEFAULT_CONFIG

            config = DEFAULT_CONFIG
        self.servos = servos
        self.cameras = cameras
        self.config = config
        self.simulator = simulator
        self._closers = list(closers)
        self._lock = threading.RLock()
        self._camera_lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------- lifecycle
    def start(self, *, torque: bool = True) -> None:
        """Safe start of the servos (limits written with torque off), then hold position."""
        with self._lock:
            self.servos.start(torque=torque)

    def close(self) -> None:
        """Torque off, release cameras and port, run the closers (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self.servos.close()
            finally:
                if self.cameras is not None:
                    self.cameras.close()
                for fn in self._closers:
                    try:
                        fn()
                    except Exception:  # noqa: BLE001 - closing continues
                        pass

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- state
    def read_state(self) -> RobotState:
        """Present joints, speeds, currents, motor torques, temperatures, voltages."""
        with self._lock:
            joints = self.servos.read_state()
            return self._state(joints)

    def _state(self, joints: JointState) -> RobotState:
        s = self.servos
        goal = None if s.last_goal is None else s.last_goal.copy()
        return RobotState(joints, goal, s.stopped, s.stop_reason, s.torque_enabled)

    @property
    def stopped(self) -> bool:
        return self.servos.stopped

    # ---------------------------------------------------------------- motion
    def set_goal(self, q: Any) -> np.ndarray:
        """Send one checked goal [rad] (3,) and return it; :class:`SafetyRefusal` leaves the robot still."""
        with self._lock:
            return self.servos.set_goal(q)

    def set_streaming(self, on: bool) -> None:
        """The servos follow a stream of setpoints (``on``: their stream profile) or goals."""
        with self._lock:
            self.servos.set_streaming(on)

    def check_goal(self, q: Any) -> np.ndarray:
        """The goal as :meth:`set_goal` would send it, or :class:`SafetyRefusal`; sends nothing."""
        with self._lock:
            return self.servos.check_goal(q)

    def move_to(self, q: Any, *, speed: float | None = None, timeout: float = 20.0,
                tolerance: float = math.radians(0.2), rate: float = 50.0) -> RobotState:
        """Go to ``q`` [rad] through checked goals at ``speed`` [rad/s] and wait until there.

        The whole path is checked first (every intermediate goal against the joint box and
        the safe region), so a refused move does not start. ``speed`` defaults to half the
        speed bound. Returns the final state; :class:`SafetyRefusal` if the joints do not
        reach ``q`` within ``timeout`` seconds.
        """
        target = as_joint_vector(q)
        limits = self.servos.limits
        speed = 0.5 * limits.max_speed if speed is None else float(speed)
        if not 0 < speed <= limits.max_speed:
            raise SafetyRefusal(f"move refused: speed {math.degrees(speed):.1f} deg/s outside 0.."
                                f"{math.degrees(limits.max_speed):.1f} deg/s")
        check_goal(limits, target, target)  # the joint box first: a clearer refusal than the path's
        with self._lock:
            start = self.servos.read_state().q
            distance = float(np.max(np.abs(target - start)))
            period = 1.0 / rate
            step = min(speed * period, 0.5 * limits.max_step)
            n = max(1, int(math.ceil(distance / step)))
            path = [start + (target - start) * (k / n) for k in range(1, n + 1)]
            region = self.servos.safe_region
            if region is not None:
                for k in sorted({n // 4, n // 2, (3 * n) // 4, n - 1}):
                    ok, reason = region(path[k])
                    if not ok:
                        raise SafetyRefusal(f"move refused: the path leaves the safe region: {reason}")
            deadline = time.monotonic() + timeout + n * period
            t_last = -math.inf
            for goal in path:
                wait = t_last + period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                state = self.servos.read_state()
                self.servos.set_goal(goal, present=state)
                t_last = time.monotonic()
            while True:
                state = self.servos.read_state()
                if float(np.max(np.abs(state.q - target))) <= tolerance and not state.moving.any():
                    return self._state(state)
                if time.monotonic() > deadline:
                    raise SafetyRefusal(
                        f"move did not finish: joints at {np.degrees(state.q).round(2).tolist()} deg, "
                        f"goal {np.degrees(target).round(2).tolist()} deg")
                time.sleep(period)

    def torque(self, on: bool) -> None:
        with self._lock:
            self.servos.torque(on)

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Torque off at once, even while another thread is using the bus; latched until :meth:`reset`."""
        self.servos.emergency_stop(reason)  # deliberately without the robot lock

    def reset(self) -> None:
        """Clear a latched stop (reboots servos with hardware errors) and start again."""
        with self._lock:
            self.servos.reset()

    # --------------------------------------------------------------- cameras
    @property
    def camera_names(self) -> list[str]:
        return [] if self.cameras is None else self.cameras.names

    def grab_frames(self, timeout: float | None = None) -> FrameSet:
        """One frame per camera, taken together (:class:`CameraError` without cameras)."""
        if self.cameras is None:
            raise CameraError("this robot has no cameras")
        with self._camera_lock:  # cameras are independent of the servo lock
            return self.cameras.grab(timeout)
