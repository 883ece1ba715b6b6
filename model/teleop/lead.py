"""The handle led over the position channel's lag (pure): a velocity feed-forward.

A target that follows the handle's newest sample reaches the sphere a delay later: the
sample's age when the control period uses it (5 ms on average at 100 Hz), then the servos'
profile towards each goal. At a 1 Hz, 10 mm sinusoid's peak speed (63 mm/s) every 10 ms of
it is 0.63 mm of tracking error. The handle's velocity, fitted by least squares over its
last samples on the master's own clock (:func:`handle_velocity`), carries the handle's
position ahead by the lead (:func:`led`): the sample's age (up to 20 ms: a silent master is
not dead-reckoned) plus the mapping's ``lead_s``, the servos' lag. A velocity feed-forward
of the position command, as a predictor of a known delay is (Smith's, with the delay's
model a pure lead); the force channel keeps its passivity controller.

Bounded so that a fast or jerky hand cannot throw the target: the lead is at most
:data:`MAX_LEAD_M` of the handle's motion, and a velocity needs at least
:data:`MIN_VELOCITY_SAMPLES` samples within :data:`VELOCITY_WINDOW_S`, or spanning at most
:data:`MAX_VELOCITY_SPAN_S` for a slower master (a master that resumes after a silence
starts unled). The target still moves at most the mapping's ``max_speed`` and every step
of it is checked by the safety rule.
"""

from __future__ import annotations

import numpy as np

VELOCITY_WINDOW_S = 0.02
"""The handle's velocity is fitted over its samples of the last this long [s] (20 at 1 kHz:
a quantised position's noise averaged, the sinusoid's curvature within 0.1 % of its speed)."""
MIN_VELOCITY_SAMPLES = 3
"""Fewer samples than this give no velocity (zero: no lead)."""
MAX_VELOCITY_SPAN_S = 0.05
"""A slower master's last :data:`MIN_VELOCITY_SAMPLES` samples count when the window holds
fewer, if they span at most this [s] (a 100 Hz master's three span 20 ms; a master that
resumes after a silence has none)."""
DEFAULT_LEAD_S = 0.02
"""The servos' lag behind a goal stream at 100 Hz on the twin [s] (the pure delay that fits
the sphere's motion best, less the sample's age: ``trirod bench teleop``, docs/teleop.md)."""
MAX_LEAD_S = 0.1
"""Largest ``lead_s`` a mapping may ask for [s]."""
MAX_SAMPLE_AGE_S = 0.02
"""A sample's age counts in its lead up to this [s]: a master that falls silent is not
dead-reckoned further (it holds after 0.1 s of silence)."""
MAX_LEAD_M = 2e-3
"""Largest lead of the handle's position [m, the master's frame]: a step of the hand is
followed, not overshot by more than this."""


def handle_velocity(t: np.ndarray, x: np.ndarray, *, window_s: float = VELOCITY_WINDOW_S) -> np.ndarray:
    """The handle's velocity [m/s] (3,): the least-squares slope of its positions ``x`` (n, 3)
    [m] against their times ``t`` (n,) [s, ascending] within ``window_s`` of the newest (at
    least the last :data:`MIN_VELOCITY_SAMPLES`, if they span at most
    :data:`MAX_VELOCITY_SPAN_S`); zero with fewer samples or no spread of times."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    if t.size < MIN_VELOCITY_SAMPLES:
        return np.zeros(3)
    first = min(int(np.searchsorted(t, t[-1] - window_s)), t.size - MIN_VELOCITY_SAMPLES)
    t, x = t[first:], x[first:]
    if t[-1] - t[0] > max(window_s, MAX_VELOCITY_SPAN_S):
        return np.zeros(3)
    dt = t - t.mean()
    den = float(dt @ dt)
    if den <= 1e-12:
        return np.zeros(3)
    return (dt @ (x - x.mean(axis=0))) / den


def led(x: np.ndarray, v: np.ndarray, lead_s: float, age_s: float = 0.0, *,
        max_lead_m: float = MAX_LEAD_M) -> np.ndarray:
    """The handle's position ``x`` [m] carried ahead by its velocity ``v`` [m/s] over
    ``lead_s`` plus the sample's age ``age_s`` (at most :data:`MAX_SAMPLE_AGE_S`) [s], the
    lead's length at most ``max_lead_m``."""
    d = np.asarray(v, dtype=float) * (max(0.0, float(lead_s)) + min(max(0.0, float(age_s)), MAX_SAMPLE_AGE_S))
    n = float(np.linalg.norm(d))
    if n > max_lead_m:
        d *= max_lead_m / n
    return np.asarray(x, dtype=float) + d
