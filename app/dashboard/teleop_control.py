"""Teleoperation's control-thread half: the holder's handle into joint setpoints, the force back.

:class:`TeleopController` is the :class:`~app.dashboard.motion.SetpointSource` of the holder's
stream (the motion service calls :meth:`~TeleopController.plan`, then
:meth:`~TeleopController.step` each period, before it sends) and, after the servo reading,
turns the force stream's message into the force the handle renders
(:meth:`~TeleopController.on_force`). Both run in the control thread; the event
loop only swaps the session's latest sample and mapping (single references, read as a whole).

Each period, while the master commands (deadman held, no clutch, a sample within
:data:`SILENT_AFTER_S`): the handle's position maps onto a target (``model.teleop``), moved
towards it at most ``max_speed``; the straight line from the last target to it is checked by
``model.plan_line`` (warm inverse kinematics every 0.5 mm, the safety rule at every step); its
joints join a short queue of checked waypoints, and the setpoint walks along them as far as
the stream's joint step allows. Otherwise the robot holds (no setpoint), the queue is
dropped, and the next engagement re-anchors the mapping where the robot is (no jump).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.contracts.teleop import Echo, InformationPublic, PassivityPublic, TeleopForce
from model import Equilibrium, IKOptions, IKResult, RobotConfig, plan_line, solve
from model.errors import TriRodError
from model.teleop import (
    PassivityOptions,
    PassivityState,
    TeleopMapping,
    active as channel_active,
    fade,
    force_to_master,
    generated,
    guard_gain,
    led,
    observe,
    offset_for,
    saturate,
    target_of,
    toward,
)

SILENT_AFTER_S = 0.1
"""A master without a sample for longer than this is silent: the robot holds, the force fades [s]."""
LINE_STEP_M = 0.5e-3
"""Spacing of the checked steps of the target's path [m] (as ``PUT /api/platform``'s lines)."""
MIN_TARGET_STEP_M = 1e-6
"""A target that moved less than this is not planned again [m]."""
MAX_TARGET_DT_S = 0.05
"""The target's speed bound counts at most this much time since the last period [s]."""
STABILITY_STEP = math.radians(1.0)
"""The stability part of the safety rule (slow to change, twice a solve's cost) is assessed
again once the joints moved this far from where it last held (convergence and stress at every
0.5 mm step); as the servo layer's own check (``hardware.ModelSafeRegion``)."""


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_WITH_STABILITY = IKOptions()
_WITHOUT_STABILITY = IKOptions(check_stability=False)
_kernels_loaded = threading.Event()


def load_line_kernels(config: RobotConfig) -> None:
    """Run the line check once, off the control thread, before a master's first stream: its
    compiled kernels (inverse kinematics, stability) load from numba's cache on first use, about
    0.1 s that would stall the control loop's first engaged period (the master then looks silent
    and is anchored again off its hand's path). Once per process; errors are the stream's to meet."""
    if _kernels_loaded.is_set():
        return
    q = np.full(3, 0.5 * (config.joint_min + config.joint_max))
    try:
        eq = solve(config, q)
        if eq.converged:
            p = np.asarray(eq.platform_position)
            plan_line(config, eq, p + np.array([0.0, 0.0, 1e-4]), max_step=LINE_STEP_M, options=_WITH_STABILITY)
    except TriRodError:
        return
    _kernels_loaded.set()


@dataclass(frozen=True, eq=False)
class Sample:
    """The master's handle at one instant, as received."""

    seq: int
    t: float
    """The master's clock [s]."""
    x: np.ndarray
    """Handle position, master frame (3,) [m]."""
    enable: bool
    clutch: bool
    t_recv: float
    """Server monotonic time of its receipt [s]."""
    v: np.ndarray = field(default_factory=lambda: _ZERO3)
    """The handle's velocity then, master frame [m/s] (``model.teleop.handle_velocity``)."""


@dataclass(frozen=True, eq=False)
class SessionMapping:
    """A session's mapping and whether its passivity controller acts."""

    mapping: TeleopMapping
    passivity: bool = True


class TeleopController:
    """One holder's control (made when a master takes control, dropped when it lets go)."""

    def __init__(self, session, config_of: Callable[[], RobotConfig], *, options: PassivityOptions | None = None,
                 silent_after: float = SILENT_AFTER_S, on_state: Callable[[str, str], None] | None = None) -> None:
        self.session = session
        self.name = f"{session.name} ({session.address})"
        self.options = options or PassivityOptions()
        self.silent_after = float(silent_after)
        self._config_of = config_of
        self._on_state = on_state or (lambda _s, _r: None)
        # set by the service (event loop) when the robot refused the stream; cleared on a retry
        self.refusal = ""
        # ---- control thread from here on
        self.ended_reason = ""
        self._streaming = False
        self._config: RobotConfig | None = None
        self._engaged = False
        self._start: IKResult | Equilibrium | None = None
        self._target: np.ndarray | None = None
        self._offset: np.ndarray | None = None
        self._mapping_used: SessionMapping | None = None
        self._backlog: list[np.ndarray] = []
        self._stable_q: np.ndarray | None = None
        """Joints where the stability was last assessed and held."""
        self._t_target = 0.0
        self._used: Sample | None = None
        self._limited = ""
        self._fade = 0.0
        self._guard = 1.0
        self._po = PassivityState()
        self._work_seen = 0.0
        self._recent: deque = deque()
        self._F_info = np.zeros(3)
        self._t_prev: float | None = None
        self._seq = 0
        self._state, self._reason = "idle", "waiting for the robot to take the stream"
        self._engagements = 0
        self._last = (0.0, False)

    # ------------------------------------------------------------------ SetpointSource
    def plan(self, now: float, q_present: np.ndarray, q_setpoint: np.ndarray) -> bool:
        """The handle's target this period, its line checked and queued; False: hold."""
        self._streaming, self.ended_reason = True, ""
        s = self.session.latest
        config = self._config_of()
        if config is not self._config:  # a new model (calibration): anchor again on it
            self._config, self._engaged = config, False
        if not _commands(s, now, self.silent_after):
            self._engaged = False
            self._backlog.clear()
            return False
        sm: SessionMapping = self.session.mapping
        x = led(s.x, s.v, sm.mapping.lead_s, now - s.t_recv)  # the handle when the servos get there
        if not self._engaged or sm is not self._mapping_used:
            if not self._anchor(config, x, sm, q_setpoint, now):
                return False
        if s is not self._used:
            self._used = s
            self.session.stats.on_used()
        self._plan_towards(config, target_of(sm.mapping, self._offset, x), sm.mapping.max_speed, now)
        return True

    def step(self, q_setpoint: np.ndarray, max_step: float) -> np.ndarray | None:
        """The furthest point along the queued waypoints within ``max_step`` of ``q_setpoint``."""
        return self._walk(np.asarray(q_setpoint, dtype=float), max_step)

    def stream_ended(self, reason: str) -> None:
        self._streaming, self._engaged = False, False
        self._backlog.clear()
        self.ended_reason = reason

    @property
    def streaming(self) -> bool:
        """The motion service calls this controller (the stream is open)."""
        return self._streaming

    def _anchor(self, config: RobotConfig, x: np.ndarray, sm: SessionMapping, q_setpoint: np.ndarray,
                now: float) -> bool:
        """Map the handle's (led) position ``x`` onto where the robot holds (engagement, clutch
        release, a new mapping): the robot does not move when the master engages."""
        if not self._engaged or self._target is None:
            warm = self._start.equilibrium if isinstance(self._start, IKResult) else self._start
            try:
                eq = solve(config, q_setpoint, initial=warm if warm is not None and warm.config is config else None)
            except TriRodError as exc:
                self._limited = f"the model cannot be solved where the robot holds: {exc}"
                return False
            if not eq.converged:
                self._limited = f"the model cannot be solved where the robot holds: {eq.message}"
                return False
            self._start, self._target = eq, np.array(eq.platform_position)
            self._backlog.clear()
            self._engagements += 1
        self._offset = offset_for(sm.mapping, x, self._target)
        self._mapping_used, self._engaged, self._t_target = sm, True, now
        return True

    def _plan_towards(self, config: RobotConfig, goal: np.ndarray, max_speed: float, now: float) -> None:
        """The target one period closer to ``goal``, its line checked; the safe steps queued."""
        assert self._target is not None and self._start is not None
        dt = min(max(now - self._t_target, 0.0), MAX_TARGET_DT_S)
        self._t_target = now
        nxt = toward(self._target, goal, max_speed * dt)
        limited = "" if np.linalg.norm(nxt - goal) <= 1e-9 else "the target moves at the mapping's max_speed"
        if np.linalg.norm(nxt - self._target) > MIN_TARGET_STEP_M:
            q_start = np.asarray(self._start.q)
            stability = self._stable_q is None or float(np.max(np.abs(q_start - self._stable_q))) > STABILITY_STEP
            try:
                path = plan_line(config, self._start, nxt, max_step=LINE_STEP_M,
                                 options=_WITH_STABILITY if stability else _WITHOUT_STABILITY,
                                 stability_every=max(1, int(STABILITY_STEP // math.radians(0.3))))
            except TriRodError as exc:
                self._limited = f"the line to the target is refused: {exc}"
                return
            k = len(path.q)
            if k:
                self._backlog.extend(np.array(q) for q in path.q)
                self._start, self._target = path.steps[k - 1], np.array(path.points[k - 1])
                if stability and path.ok:
                    self._stable_q = np.array(path.q[-1])
            if not path.ok:
                limited = path.message
        self._limited = limited

    def _walk(self, q_set: np.ndarray, max_step: float) -> np.ndarray | None:
        """The furthest point along the queued waypoints within ``max_step`` of ``q_set`` in
        every joint (None: nothing queued, hold)."""
        q = q_set
        queue = self._backlog
        while queue and float(np.max(np.abs(queue[0] - q_set))) <= max_step:
            q = queue.pop(0)
        if queue:  # part of the way to the next waypoint, on the straight segment towards it
            d = queue[0] - q
            t = 1.0
            for i in range(3):
                if d[i] > 0:
                    t = min(t, (max_step - (q[i] - q_set[i])) / d[i])
                elif d[i] < 0:
                    t = min(t, (-max_step - (q[i] - q_set[i])) / d[i])
            q = q + max(0.0, t) * d
        return None if q is q_set else q

    # ------------------------------------------------------------------ the force channel
    def on_force(self, msg) -> tuple[TeleopForce, float | None]:
        """This period's message to the holder from the force stream's ``msg`` (a
        :class:`model.fusion.messages.ForceMessage` of this period's servo reading: its time
        ``t``, joints ``q``, the fused band and its verdict ``information``); and the receipt
        time of the sample it echoes (for the link's residence time)."""
        now = time.monotonic()
        s = self.session.latest
        sm: SessionMapping = self.session.mapping
        state, reason = self._state_now(s, now)
        if state != self._state or reason != self._reason:
            if state == "silent" and self._state in ("engaged", "clutched", "disabled"):
                self.session.stats.on_silent()
            self._state, self._reason = state, reason
            self._on_state(state, reason)
        t = float(msg.t)
        dt = 0.0 if self._t_prev is None else max(0.0, t - self._t_prev)
        self._t_prev = t
        # the observer: the work the handle's force did since the last period, as the master reports it
        work_total = self.session.work_total
        self._po = observe(self._po, work_total - self._work_seen)
        self._work_seen = work_total
        recent = self._recent
        recent.append((t, self._po.energy))
        while recent and recent[0][0] < t - self.options.window_s:
            recent.popleft()
        produced = generated((e for _, e in recent), self._po.energy)
        active = sm.passivity and channel_active(self._po.energy, self.options)  # the target's own rule
        # the guard's gain falls with the energy the channel produced, at once (the energy is
        # continuous: so is the gain), and comes back at the fade's pace
        gain = guard_gain(self._po.energy, self.options) if sm.passivity else 1.0
        self._guard = min(gain, fade(self._guard, dt, on=True))
        informative, why = bool(msg.information.force), msg.information.reason  # the force stream's one rule
        F_m, C_m, _ = force_to_master(sm.mapping, msg.fused.force, msg.fused.covariance)
        if informative:
            self._F_info = F_m
        self._fade = fade(self._fade, dt, on=informative and state == "engaged")
        F, _ = saturate(self._fade * self._guard * self._F_info, sm.mapping.force_limit)
        self.session.stats.note_passivity(self._po.minimum)
        echo = self._used if state == "engaged" and self._used is not None else s
        self._seq += 1
        out = TeleopForce(
            seq=self._seq, t=t, wall_time=time.time() - (now - t),
            echo=None if echo is None else Echo(seq=echo.seq, t=echo.t),
            state=state, reason=reason, force_n=_vec(F), sd_n=_vec(np.sqrt(np.clip(np.diag(C_m), 0.0, None))),
            fade=round(self._fade, 6), information=InformationPublic(force=informative, reason=why),
            passivity=self._passivity_public(produced, active),
            target_m=None if self._target is None else _vec(self._target), q_rad=_vec(msg.q),
            limited=self._limited if state == "engaged" else "",
        )
        self._last = (produced, active)
        return out, None if echo is None else echo.t_recv

    def _state_now(self, s: Sample | None, now: float) -> tuple[str, str]:
        if not self._streaming:
            if self.ended_reason:
                return ("stopped" if self.ended_reason.startswith("stopped") else "refused"), self.ended_reason
            if self.refusal:
                return "refused", self.refusal
            return "idle", "waiting for the robot to take the stream"
        if s is None:
            return "silent", "no sample yet"
        if now - s.t_recv > self.silent_after:
            return "silent", f"no sample for more than {self.silent_after * 1e3:.0f} ms: the robot holds"
        if not s.enable:
            return "disabled", "the deadman is released: the robot holds"
        if s.clutch:
            return "clutched", "clutched: the handle moves freely, the target re-centres on release"
        if not self._engaged:  # the sample came after this period's setpoint: anchored at the next
            return "idle", "engaging"
        return "engaged", ""

    @property
    def state(self) -> tuple[str, str]:
        return self._state, self._reason

    def passivity_public(self) -> PassivityPublic:
        """The observer and the guard now (the page's copy)."""
        return self._passivity_public(*self._last)

    def _passivity_public(self, produced: float, active: bool) -> PassivityPublic:
        return PassivityPublic(energy_j=round(self._po.energy, 9), minimum_j=round(self._po.minimum, 9),
                               generated_j=round(produced, 9), active=bool(active), guard=round(self._guard, 6),
                               threshold_j=self.options.threshold, reported=bool(self.session.work_reported))

    @property
    def offset(self) -> np.ndarray | None:
        """The mapping's offset in use [m] (None before the first engagement)."""
        return None if self._offset is None else self._offset.copy()

    @property
    def target(self) -> np.ndarray | None:
        return None if self._target is None else self._target.copy()


def _commands(s: Sample | None, now: float, silent_after: float) -> bool:
    """The master commands the robot now: a fresh sample, deadman held, no clutch."""
    return s is not None and now - s.t_recv <= silent_after and s.enable and not s.clutch


def _vec(a) -> list[float]:
    return [round(float(x), 9) for x in np.asarray(a, dtype=float).reshape(3)]
