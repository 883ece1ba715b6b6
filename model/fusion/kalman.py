"""One Kalman filter for the platform force: servo currents at the control rate, vision at
camera rate with its latency (pure: arrays in, frozen dataclasses out; no clock, no threads).

State (9): ``f`` the external force on the platform [N] (3, world frame); ``r`` the friction
residual of each servo's current channel [N m] (3: friction about the inverse model's
compensation); ``m`` each current channel's slow bias [N m] (3: sensor offset and torque
constant left after calibration, and the mismatch between the model's unloaded torques and
the real rods').

Measurements:

- currents (each servo reading, the servos in motion): ``z = tau_meas - tau_eq + J f_eq =
  J f + r + m + v``, ``v ~ N(0, R)``, ``R`` the inverse servo model's white variance (noise,
  quantisation, inertia term). A servo at rest is not used: its current is set by the
  stiction band's history, not by the present load (its information on the force is the
  band, 1 to 2 N, nothing beside vision), and its friction absorbs the force's changes
  (below) until it moves again;
- vision (one per frame set, at its capture time): ``z = f + w`` (or ``fz`` alone),
  ``w ~ N(0, C + floor^2 I)``, ``C`` the estimate's covariance and ``floor`` the model error an
  image-noise covariance does not contain (tared or untared).

Process between two readings ``dt`` apart (joints moved by ``dq = |speed| dt``):

- ``f`` random walk, ``Q_f = force_rate_sd^2 dt I``, or ``step_rate_sd^2 dt I`` while the
  currents' whitened innovations, averaged over ``step_window_s``, stand out of their noise
  (test statistic above ``step_nis`` per degree of freedom): the currents say the force is
  changing (a load hung while the servos slide);
- a servo at rest: its gear train absorbs the force change, ``r_i -= J_i w_f`` (the same
  noise: correlated), plus ``stuck_walk_sd^2 dt`` -- the current of a stuck servo does not
  see a load change inside its stiction band;
- a sliding servo: ``r_i`` drifts by ``friction_walk_sd^2 |dq_i|`` (gear-mesh ripple);
- a servo that starts moving or reverses: ``r_i`` is replaced by a fresh draw of the sliding
  friction's scatter (the friction starts afresh at the kinetic level the model compensates);
- ``m_i`` drifts by ``mismatch_walk_sd^2 |dq_i| + mismatch_time_sd^2 dt``.

Latency: every update is kept for ``history_s`` seconds; a vision estimate whose frames were
captured at ``t_c`` is fused at ``t_c`` (the state is restored to just before ``t_c``,
predicted to ``t_c``, updated, and the later current readings are replayed). A vision
estimate that is unreliable, too old, or outside the innovation gate is not fused (a gated
one is kept as a candidate: when the next reliable estimate agrees with it, both say the
force changed, and the filter opens its force covariance by the step and takes it).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidRequest

NF, NR, NM, NB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
N_STATE = 12
_DIAG = np.arange(N_STATE)
_I3 = np.eye(3)


@dataclass(frozen=True)
class FusionOptions:
    """Noise models of the filter (SI units)."""

    force_rate_sd: float = 0.02
    """Random walk of the force [N / sqrt(s)] while nothing says it changes."""
    step_rate_sd: float = 3.0
    """Random walk of the force while the currents' innovations say it changes [N / sqrt(s)]."""
    step_nis: float = 6.0
    """Test statistic (per degree of freedom, 1 on average while the models hold) of the
    currents' whitened innovations averaged over ``step_window_s``, above which the force is
    taken to be changing."""
    step_release: float = 1.5
    """Once detected, the change lasts until the statistic falls below this."""
    step_window_s: float = 0.05
    """Time constant of that average [s]."""
    initial_force_sd: float = 2.0
    """Prior sd of each force component [N]."""
    stuck_walk_sd: float = 2e-4
    """Drift of a resting servo's friction besides the absorbed force changes [N m / sqrt(s)]."""
    friction_walk_sd: float = 0.004
    """Drift of a sliding servo's friction residual per sqrt(rad) of motion [N m / sqrt(rad)]."""
    mismatch_walk_sd: float = 0.004
    """Drift of a current channel's bias per sqrt(rad) of motion [N m / sqrt(rad)]."""
    mismatch_time_sd: float = 5e-5
    """Drift of a current channel's bias with time (temperature) [N m / sqrt(s)]."""
    vision_floor_tared: float = 0.002
    """Sd added to each component of a tared vision estimate [N] (compliance error left)."""
    vision_floor_untared: float = 0.30
    """Sd of an untared vision estimate's bias [N] (the model's static mismatch): a state of
    the filter (``b``), the same from frame to frame at one pose, so that averaging untared
    estimates never narrows the band below it."""
    vision_map_scale_sd: float = 0.03
    """Relative sd of a force tared by the tare map [-]: the map knows the unloaded robot's
    mismatch only; what grows with the load (the rods' stiffness, the model's geometry under
    deflection) stays (on the perturbed twin 2 % at the spring wall's 1 N, up to 5 % below 0.6 N)."""
    vision_bias_length: float = 0.3
    """Joint motion [rad] over which an untared estimate's bias decorrelates (a Gauss-Markov
    process in the joints' path length, stationary sd ``vision_floor_untared``)."""
    vision_gate: float = 25.0
    """Normalised innovation squared above which a vision estimate is held back (3 dof: p ~ 1e-5)."""
    history_s: float = 2.0
    """How far back a vision estimate's capture time may lie [s]."""
    unobserved_after_s: float = 1.0
    """Without a fused measurement (vision, or currents of a moving servo) for this long [s],
    nothing says what the force is now: a load may be hung at any moment."""
    unobserved_rate_sd: float = 1.0
    """The force's random walk once unobserved that long [N / sqrt(s)], until its variance is
    back at the prior's (``initial_force_sd``): a held estimate does not keep a narrow band."""
    observing_sd: float = 1.0
    """Currents of moving servos count as observing the force only where they alone would
    give it within this sd [N] in every direction: a streamed motion's currents (each goal's
    acceleration burst in them, sd of tens of newtons) say nothing of a load hung meanwhile,
    and must not keep a vision estimate of seconds ago narrow."""
    use_currents: bool = True
    """False: the servo readings only advance time (a vision-only filter, for comparison)."""

    def __post_init__(self) -> None:
        for name, v in self.__dict__.items():
            if name == "use_currents":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InvalidRequest(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.initial_force_sd <= 0 or self.history_s <= 0:
            raise InvalidRequest("initial_force_sd and history_s: must be > 0")


@dataclass(frozen=True, eq=False)
class CurrentsMeasurement:
    """One servo reading as the filter takes it."""

    time: float
    """Time of the servo reading [s]."""
    z: np.ndarray
    """(3,) ``tau_meas - tau_eq + J f_eq`` [N m] (NaN: this reading is not fused, time only advances)."""
    J: np.ndarray
    """(3, 3) d(servo torques)/d(force) at the reading's equilibrium [m]."""
    white_var: np.ndarray
    """(3,) [N^2 m^2]."""
    friction_var: np.ndarray
    """(3,) the friction's variance about its compensation [N^2 m^2] (initial and reset prior of ``r``)."""
    bias_var: np.ndarray
    """(3,) [N^2 m^2] (initial prior of ``m``)."""
    moving: np.ndarray
    """(3,) bool."""
    reset: np.ndarray
    """(3,) bool: the friction starts afresh."""
    speed: np.ndarray
    """(3,) |joint speed| [rad/s] (the motion since the previous reading is ``speed * dt``)."""

    def __post_init__(self) -> None:
        for name in ("z", "white_var", "friction_var", "bias_var", "speed"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float).reshape(3))
        object.__setattr__(self, "J", np.asarray(self.J, dtype=float).reshape(3, 3))
        object.__setattr__(self, "speed", np.abs(self.speed))
        for name in ("moving", "reset"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=bool).reshape(3))


@dataclass(frozen=True, eq=False)
class VisionMeasurement:
    """One vision force estimate as the filter takes it."""

    time: float
    """Capture time of its frames [s]."""
    force: np.ndarray
    """(3,) [N]."""
    covariance: np.ndarray
    """(3, 3) [N^2], a tared estimate's floor already added (see :func:`vision_measurement`)."""
    components: tuple[int, ...] = (0, 1, 2)
    """Which components it measures (``(2,)`` for an fz-only estimate)."""
    reliable: bool = True
    message: str = ""
    tared: bool = True
    """Measured against an unloaded reference (or the tare map): ``z = f + w``; untared:
    ``z = f + b + w``, ``b`` the model's static mismatch (a state)."""
    tare: str = ""
    """``"reference"``, ``"map"`` or ``"none"`` ('' from ``tared``)."""

    def __post_init__(self) -> None:
        if not self.tare:
            object.__setattr__(self, "tare", "reference" if self.tared else "none")


def vision_measurement(estimate, time: float, options: FusionOptions | None = None, *,
                       tare_map=None) -> VisionMeasurement:
    """A :class:`VisionMeasurement` from a ``model.estimation.ForceEstimate`` captured at ``time``.

    Components with zero variance (held fixed, e.g. fx, fy of an fz-only estimate) are not
    measured. A tared estimate's floor is added to its covariance; an untared one's mismatch
    is the filter's bias state, unless ``tare_map`` (:class:`model.estimation.tare_map.TareMap`)
    covers its joints: then the map's ``b(q)`` is taken off, and its covariance is the map's
    variance there, a survey estimate's noise (the estimate's own covariance holds the mismatch
    the map has measured) and ``vision_map_scale_sd`` of the force, with the tared floor.
    """
    o = options or FusionOptions()
    f = np.asarray(estimate.force, dtype=float).reshape(3)
    cov = estimate.covariance
    cov = np.zeros((3, 3)) if cov is None else np.asarray(cov, dtype=float).reshape(3, 3)
    comps = tuple(int(i) for i in range(3) if cov[i, i] > 0) if estimate.covariance is not None else (0, 1, 2)
    if not comps:
        comps = (0, 1, 2)
    tare = "reference" if estimate.tared else "none"
    q = getattr(estimate, "q", None)
    if (not estimate.tared and tare_map is not None and q is not None and np.all(np.isfinite(q))
            and tare_map.covers(q)):
        b, var = tare_map.predict(q)
        measured = np.zeros(3, bool)
        measured[list(comps)] = True
        f = np.where(measured, f - b, f)
        scale = o.vision_map_scale_sd * float(np.linalg.norm(f[measured]))
        cov = np.diag(np.where(measured, var + tare_map.noise_sd**2 + scale**2, 0.0))
        tare = "map"
    if tare != "none":
        cov = cov + o.vision_floor_tared**2 * np.eye(3)
    ok = bool(estimate.converged and estimate.reliable and np.all(np.isfinite(f[list(comps)]))
              and np.all(np.isfinite(cov)))
    return VisionMeasurement(float(time), f, cov, comps, ok, "" if ok else (estimate.message or "unreliable"),
                             tare != "none", tare)


@dataclass(frozen=True, eq=False)
class FusedForce:
    """The filter's estimate at one time."""

    time: float
    force: np.ndarray
    """(3,) [N]."""
    covariance: np.ndarray
    """(3, 3) [N^2]."""
    used_currents: bool
    """A servo reading was fused at this time (at least one servo in motion)."""
    used_vision: bool
    """At least one vision estimate was fused since the previous output."""
    vision_time: float | None
    """Capture time of the latest fused vision estimate [s] (None: none yet)."""
    vision_rejected: str
    """Why the latest vision estimate was not fused ('' if it was)."""

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    @property
    def sources(self) -> tuple[str, ...]:
        """The measurement kinds this output rests on since the previous one."""
        return tuple(k for k, used in (("currents", self.used_currents), ("vision", self.used_vision)) if used)


@dataclass(eq=False)
class _Entry:
    time: float
    meas: CurrentsMeasurement | VisionMeasurement
    x: np.ndarray = field(repr=False)
    P: np.ndarray = field(repr=False)
    nis: np.ndarray = field(default_factory=lambda: _initial_aux(), repr=False)
    """The currents' step detector after this entry: the running mean of the whitened
    innovation (3), its test statistic (1) and whether a change is under way (1); then the
    time of the latest fused measurement (1, -inf: none)."""


@dataclass(frozen=True, eq=False)
class _Doubt:
    """A vision estimate outside the gate, held as a possible step: until the next estimate
    decides, the force's covariance covers it too (the state is not moved)."""

    time: float
    components: tuple[int, ...]
    innovation: np.ndarray


def _initial_aux() -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, 0.0, 0.0, -math.inf])


class ForceFusion:
    """The filter. Feed it :meth:`update_currents` at the control rate and :meth:`add_vision`
    whenever a vision estimate is ready (any order of arrival; each is fused at its time).

    Not thread-safe: call it from one thread (e.g. the control loop, which drains a queue of
    vision estimates before each reading).
    """

    def __init__(self, options: FusionOptions | None = None) -> None:
        self.options = options or FusionOptions()
        self._x = np.zeros(N_STATE)
        self._P = np.zeros((N_STATE, N_STATE))
        self._t: float | None = None
        self._history: deque[_Entry] = deque()
        self._last_motion: CurrentsMeasurement | None = None
        self._vision_since_output = False
        self._vision_time: float | None = None
        self._rejected = ""
        self._candidate: VisionMeasurement | None = None
        self._nis = _initial_aux()
        self.counts = {"currents": 0, "vision_fused": 0, "vision_rejected": 0, "vision_steps": 0}

    # ------------------------------------------------------------------ public
    @property
    def time(self) -> float | None:
        return self._t

    def estimate(self) -> FusedForce:
        """The present estimate (at the latest reading's time)."""
        return self._output(False, consume=False)

    def update_currents(self, m: CurrentsMeasurement) -> FusedForce:
        """Fuse one servo reading (times must increase) and return the estimate at its time."""
        if self._t is not None and m.time <= self._t:
            raise InvalidRequest(f"time: readings must come in order ({m.time} after {self._t})")
        dt = 0.0 if self._t is None else m.time - self._t
        if self._t is None:
            self._initialise(m)
        else:
            self._x, self._P = self._predict(self._x, self._P, dt, m, reset=True, nis=self._nis, t_end=m.time)
        self._x, self._P, self._nis = self._update_currents(self._x, self._P, m, self._nis, dt)
        self._t = m.time
        self._last_motion = m
        self._push(_Entry(m.time, m, self._x.copy(), self._P.copy(), self._nis))
        used = bool(self.options.use_currents and m.moving.any() and np.all(np.isfinite(m.z)))
        self.counts["currents"] += int(used)
        return self._output(used, consume=True)

    def add_vision(self, v: VisionMeasurement) -> bool:
        """Fuse a vision estimate at its capture time; True if it was fused.

        One outside the gate is not fused, but from its capture time on the force's covariance
        also covers it (a load may have been hung): the next estimate decides (it agrees with
        it: a step, taken; with the state: an outlier, and the band narrows again)."""
        if not v.reliable:
            return self._reject(f"unreliable: {v.message}")
        if self._t is None or not self._history:
            return self._reject("no servo reading yet")
        if v.time < self._history[0].time:
            return self._reject(f"too old ({self._t - v.time:.3f} s, history {self.options.history_s} s)")
        if v.time > self._t:  # captured after the latest reading (clocks apart): fuse it now
            v = VisionMeasurement(self._t, v.force, v.covariance, v.components, v.reliable, v.message, v.tared,
                                  v.tare)
        entries = list(self._history)
        k = max(i for i, e in enumerate(entries) if e.time <= v.time)  # fuse after entry k
        base = entries[k]
        nxt = self._next_currents(entries, k)
        nxt = nxt if nxt is not None else self._last_motion  # the motion around the capture time
        nis = base.nis
        x, P = self._predict(base.x, base.P, v.time - base.time, nxt, reset=False, nis=nis, t_end=v.time)
        vnis, innov, _ = self._innovation(x, P, v)
        if vnis > self.options.vision_gate:
            self._candidate = v
            doubt = _Doubt(v.time, tuple(v.components), innov)
            self._replay(entries, k, doubt, self._apply_doubt(x, P, doubt), nis, nxt)
            return self._reject(f"outside the gate (NIS {vnis:.1f}); held as a possible step")
        cand = self._candidate
        if cand is not None and self._agree(cand, v):
            self.counts["vision_steps"] += 1  # two estimates agree on a change the filter had not seen
        self._candidate = None
        x, P = self._update_vision(x, P, v)
        nis = nis.copy()
        nis[5] = v.time
        self._replay(entries, k, v, (x, P), nis, nxt)
        self._vision_since_output = True
        self._vision_time = v.time if self._vision_time is None else max(self._vision_time, v.time)
        self._rejected = ""
        self.counts["vision_fused"] += 1
        return True

    @staticmethod
    def _next_currents(entries: list[_Entry], k: int) -> CurrentsMeasurement | None:
        return next((e.meas for e in entries[k + 1 :] if isinstance(e.meas, CurrentsMeasurement)), None)

    def _replay(self, entries: list[_Entry], k: int, meas, xp: tuple[np.ndarray, np.ndarray], nis: np.ndarray,
                nxt: CurrentsMeasurement | None) -> None:
        """The history with ``meas`` inserted after entry ``k`` (its state ``xp``) and every later
        entry applied again from there; the filter's state becomes the last one."""
        x, P = xp
        new = entries[: k + 1] + [_Entry(meas.time, meas, x.copy(), P.copy(), nis)]
        t_prev = meas.time
        t_cur = entries[k].time if isinstance(entries[k].meas, CurrentsMeasurement) else meas.time
        for e in entries[k + 1 :]:
            if isinstance(e.meas, CurrentsMeasurement):
                x, P = self._predict(x, P, e.time - t_prev, e.meas, reset=True, nis=nis, t_end=e.time)
                x, P, nis = self._update_currents(x, P, e.meas, nis, e.time - t_cur)
                t_cur = e.time
            else:
                x, P = self._predict(x, P, e.time - t_prev, nxt, reset=False, nis=nis, t_end=e.time)
                if isinstance(e.meas, _Doubt):
                    x, P = self._apply_doubt(x, P, e.meas)
                else:
                    x, P = self._update_vision(x, P, e.meas)
                    nis = nis.copy()
                    nis[5] = e.time
            new.append(_Entry(e.time, e.meas, x.copy(), P.copy(), nis))
            t_prev = e.time
        self._history = deque(new)
        self._x, self._P, self._nis = x, P, nis

    @staticmethod
    def _apply_doubt(x: np.ndarray, P: np.ndarray, d: _Doubt) -> tuple[np.ndarray, np.ndarray]:
        P = P.copy()
        idx = list(d.components)
        P[idx, idx] += np.asarray(d.innovation) ** 2
        return x, P

    # ------------------------------------------------------------- internals
    def _reject(self, why: str) -> bool:
        self._rejected = why
        self.counts["vision_rejected"] += 1
        return False

    def _agree(self, a: VisionMeasurement, b: VisionMeasurement) -> bool:
        idx = [i for i in b.components if i in a.components]
        if not idx:
            return False
        d = a.force[idx] - b.force[idx]
        S = (a.covariance + b.covariance)[np.ix_(idx, idx)] + (self.options.force_rate_sd**2 * abs(b.time - a.time)
                                                               * np.eye(len(idx)))
        return float(d @ np.linalg.solve(S, d)) <= self.options.vision_gate

    def _initialise(self, m: CurrentsMeasurement) -> None:
        o = self.options
        self._x = np.zeros(N_STATE)
        self._P = np.zeros((N_STATE, N_STATE))
        self._P[NF, NF] = o.initial_force_sd**2 * np.eye(3)
        self._P[NR, NR] = np.diag(m.friction_var)
        self._P[NM, NM] = np.diag(m.bias_var)
        self._P[NB, NB] = o.vision_floor_untared**2 * _I3

    def _push(self, e: _Entry) -> None:
        self._history.append(e)
        horizon = e.time - self.options.history_s
        while len(self._history) > 1 and self._history[1].time <= horizon:
            self._history.popleft()

    def _predict(self, x: np.ndarray, P: np.ndarray, dt: float, m: CurrentsMeasurement | None,
                 *, reset: bool, nis: np.ndarray, t_end: float) -> tuple[np.ndarray, np.ndarray]:
        """From ``t_end - dt`` to ``t_end``. Once nothing has been fused for
        ``unobserved_after_s``, the force's random walk opens to ``unobserved_rate_sd`` until
        its variance is the prior's again."""
        o = self.options
        dt = max(0.0, float(dt))
        rate = o.step_rate_sd if (o.use_currents and nis[4] > 0) else o.force_rate_sd
        opened = max(0.0, t_end - max(t_end - dt, float(nis[5]) + o.unobserved_after_s))
        qf = rate**2 * dt
        if opened > 0.0:
            room = o.initial_force_sd**2 - float(np.max(np.diag(P)[NF]))
            qf += min(max(room, 0.0), o.unobserved_rate_sd**2 * opened)
        # the force's random walk enters f and, with the opposite sign through J, each resting
        # servo's friction (its gears absorb the change): Q = qf G G^T + diag(...)
        G = np.zeros((N_STATE, 3))
        G[NF] = np.eye(3)
        diag = np.zeros(N_STATE)
        if m is not None:
            stuck = ~m.moving
            dq = m.speed * dt
            G[3:6][stuck] = -m.J[stuck]
            diag[3:6] = np.where(stuck, o.stuck_walk_sd**2 * dt, o.friction_walk_sd**2 * dq)
            diag[6:9] = o.mismatch_walk_sd**2 * dq + o.mismatch_time_sd**2 * dt
        else:
            diag[6:9] = o.mismatch_time_sd**2 * dt
        P = P + qf * (G @ G.T)
        P[_DIAG, _DIAG] += diag
        if m is not None and o.vision_bias_length > 0:  # the untared bias decorrelates along the path
            a = math.exp(-float(np.sum(m.speed)) * dt / o.vision_bias_length)
            if a < 1.0:
                x = x.copy()
                x[NB] *= a
                P[NB, :] *= a
                P[:, NB] *= a
                P[NB, NB] += (1.0 - a * a) * o.vision_floor_untared**2 * _I3
        if m is not None and reset and m.reset.any():
            x = x.copy()
            for i in np.flatnonzero(m.reset):
                j = 3 + int(i)
                x[j] = 0.0
                P[j, :] = 0.0
                P[:, j] = 0.0
                P[j, j] = m.friction_var[i]
        return x, P

    @staticmethod
    def _kalman(x: np.ndarray, P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        PHt = P @ H.T
        S = H @ PHt + R
        K = np.linalg.solve(S, PHt.T).T
        x = x + K @ (z - H @ x)
        P = P - K @ PHt.T
        return x, 0.5 * (P + P.T)

    def _update_currents(self, x: np.ndarray, P: np.ndarray, m: CurrentsMeasurement, nis: np.ndarray,
                         dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The update, and the step detector: an exponential average of the whitened
        innovations; with unit white innovations each component of the average has variance
        ``w / (2 - w)``, so ``|mean|^2 / (3 w / (2 - w))`` is 1 on average, and a lasting offset of
        the currents (a load change the force state has not followed) makes it grow."""
        if not self.options.use_currents or not math.isfinite(float(m.z.sum())):
            return x, P, nis
        rows = np.flatnonzero(m.moving)
        w = 1.0 - math.exp(-dt / self.options.step_window_s) if dt > 0 else 1.0
        if rows.size == 0:  # every servo held by its gears: the currents say nothing of the force now
            return x, P, np.array([*(nis[:3] * (1.0 - w)), 0.0, 0.0, nis[5]])
        H = np.hstack((m.J, _I3, _I3, np.zeros((3, 3))))[rows]
        R = np.diag(m.white_var[rows])
        PHt = P @ H.T
        S = H @ PHt + R
        nu = m.z[rows] - H @ x
        K = np.linalg.solve(S, PHt.T).T
        x = x + K @ nu
        P = P - K @ PHt.T
        white = np.zeros(3)
        white[rows] = np.linalg.solve(np.linalg.cholesky(S), nu)
        mean = nis[:3] + w * (white - nis[:3])
        stat = float(mean @ mean) / (3.0 * w / (2.0 - w))
        o = self.options
        active = stat > o.step_nis or (nis[4] > 0 and stat > o.step_release)
        observed = m.time if self._currents_observe(m.J[rows], m.white_var[rows]) else nis[5]
        return x, 0.5 * (P + P.T), np.array([*mean, stat, float(active), observed])

    def _currents_observe(self, J: np.ndarray, white_var: np.ndarray) -> bool:
        """Whether these rows of the currents alone give the force within ``observing_sd``."""
        if J.shape[0] < 3:
            return False
        info = J.T @ (J / white_var[:, None])
        eig = np.linalg.eigvalsh(0.5 * (info + info.T))
        return bool(eig[0] > 0 and 1.0 / eig[0] <= self.options.observing_sd**2)

    @staticmethod
    def _vision_H(v: VisionMeasurement) -> np.ndarray:
        idx = list(v.components)
        H = np.zeros((len(idx), N_STATE))
        H[np.arange(len(idx)), idx] = 1.0
        if not v.tared:
            H[np.arange(len(idx)), [9 + i for i in idx]] = 1.0
        return H

    def _innovation(self, x: np.ndarray, P: np.ndarray, v: VisionMeasurement) -> tuple[float, np.ndarray, np.ndarray]:
        idx = list(v.components)
        H = self._vision_H(v)
        S = H @ P @ H.T + v.covariance[np.ix_(idx, idx)]
        nu = v.force[idx] - H @ x
        return float(nu @ np.linalg.solve(S, nu)), nu, S

    def _update_vision(self, x: np.ndarray, P: np.ndarray, v: VisionMeasurement) -> tuple[np.ndarray, np.ndarray]:
        idx = list(v.components)
        return self._kalman(x, P, self._vision_H(v), v.force[idx], v.covariance[np.ix_(idx, idx)])

    def _output(self, used_currents: bool, *, consume: bool) -> FusedForce:
        t = self._t if self._t is not None else math.nan
        out = FusedForce(t, self._x[NF].copy(), self._P[NF, NF].copy(), used_currents, self._vision_since_output,
                         self._vision_time, self._rejected)
        if consume:
            self._vision_since_output = False
        return out
