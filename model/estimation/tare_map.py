"""The tare at every pose: a map of the model's static mismatch over the joint box.

A tared force (against an unloaded reference at the same joints) cancels the model's static
mismatch, but only at the reference's joints. An untared force at joints ``q`` reads
``f + b(q)``, where ``b(q)`` is what the same estimate reads of the unloaded robot there: a
smooth function of the joints (joint offsets, stiffness, attachment points), 31 to 62 mN sd
over the joint box on top of a mean of up to 0.15 N on the perturbed twin.

:func:`fit_tare_map` takes untared estimates of the unloaded robot at surveyed joints
(:func:`survey_joints`) and fits ``b`` with Gaussian-process regression, one process per
component over the joints (squared-exponential kernel, the survey's mean as the prior mean, its
spread as the prior sd), the kernel's length and the estimates' noise chosen by the marginal
likelihood. The noise is the survey's, not the estimates' stated sd: that sd holds the model's
mismatch itself (68 to 124 mN where repeated frames agree to a few mN), the very thing the map
measures. :meth:`TareMap.predict` gives ``b(q)`` and its variance, which grows back to the
prior's away from the survey. Hand-written (a few lines of SciPy's Cholesky) because the
project's libraries have no Gaussian-process regression and the map needs its variance: a force
tared by the map carries it (``docs/teleop.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from ..errors import InvalidRequest

FORMAT = "trirod-tare-map"
VERSION = 1
LENGTHS_RAD = (0.3, 0.5, 0.8, 1.2)
"""The kernel lengths over the joints [rad] the marginal likelihood chooses from (on the perturbed
twin a 4 x 4 x 4 survey over 10 to 80 deg predicted untared forces at 15 loaded poses off the
grid to 4 / 7 / 17 mN mean with 0.5 rad)."""
NOISES_N = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05)
"""The survey estimates' noise sds [N] it chooses from."""
SIGNAL_FLOOR_N = 0.005
"""Least prior sd of the mismatch about its mean [N] (a survey of a few poses that happen to agree
must not claim the mismatch is constant)."""


@dataclass(frozen=True, eq=False)
class TareMap:
    """``b(q)``: the untared force of the unloaded robot at joints ``q``, with its variance."""

    q: np.ndarray
    """(n, 3) surveyed joints [rad]."""
    bias: np.ndarray
    """(n, 3) untared force of the unloaded robot there [N]."""
    mean: np.ndarray
    """(3,) the prior mean of ``b`` (the survey's mean) [N]."""
    signal_sd: np.ndarray
    """(3,) the prior sd of ``b`` about it [N]."""
    noise_sd: np.ndarray
    """(3,) a survey estimate's noise [N]."""
    length_rad: np.ndarray
    """(3,) the kernel's length over the joints [rad]."""

    def __post_init__(self) -> None:
        q, b = np.asarray(self.q, dtype=float), np.asarray(self.bias, dtype=float)
        if q.ndim != 2 or q.shape[1] != 3 or len(q) < 2:
            raise InvalidRequest(f"tare map: q must be (n, 3) joints with n >= 2, got shape {q.shape}")
        if b.shape != q.shape:
            raise InvalidRequest(f"tare map: bias must be {q.shape}, got {b.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(b))):
            raise InvalidRequest("tare map: every joint and force must be finite")
        vecs = {}
        for name in ("mean", "signal_sd", "noise_sd", "length_rad"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.size == 1:
                a = np.full(3, float(a.reshape(-1)[0]))
            a = a.reshape(3)
            if not np.all(np.isfinite(a)) or (name != "mean" and not np.all(a > 0)):
                raise InvalidRequest(f"tare map: {name} must be finite" + ("" if name == "mean" else " and > 0"))
            vecs[name] = a
        for name, a in (("q", q), ("bias", b), *vecs.items()):
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        factors, weights = [], []
        for c in range(3):
            f, w, _ = _factor(self.q, self.bias[:, c] - self.mean[c], self.signal_sd[c], self.noise_sd[c],
                              self.length_rad[c])
            factors.append(f)
            weights.append(w)
        object.__setattr__(self, "_factors", tuple(factors))
        object.__setattr__(self, "_weights", np.array(weights))

    def predict(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """(``b(q)`` (3,) [N], its variance (3,) [N^2]) at joints ``q`` [rad]."""
        q = np.asarray(q, dtype=float).reshape(1, 3)
        if not np.all(np.isfinite(q)):
            raise InvalidRequest("tare map: the joints must be finite")
        b, var = np.empty(3), np.empty(3)
        for c in range(3):
            ks = _kernel(q, self.q, self.signal_sd[c], self.length_rad[c])[0]
            b[c] = self.mean[c] + ks @ self._weights[c]
            var[c] = max(self.signal_sd[c] ** 2 - ks @ cho_solve(self._factors[c], ks), 0.0)
        return b, var

    def covers(self, q: Any, *, within_sd: float = 0.5) -> bool:
        """Whether the survey constrains ``b`` at ``q``: every component's sd there is below
        ``within_sd`` of its prior's (about within a kernel length of surveyed joints)."""
        _, var = self.predict(q)
        return bool(np.all(np.sqrt(var) <= within_sd * self.signal_sd))

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "mean_n": self.mean.tolist(),
                "signal_sd_n": self.signal_sd.tolist(), "noise_sd_n": self.noise_sd.tolist(),
                "length_rad": self.length_rad.tolist(),
                "points": [{"q_rad": q.tolist(), "force_n": b.tolist()} for q, b in zip(self.q, self.bias)]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TareMap:
        """Back from :meth:`to_dict`; :class:`InvalidRequest` for anything else."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise InvalidRequest(f"not a tare map (expected format {FORMAT!r})")
        if d.get("version") != VERSION:
            raise InvalidRequest(f"tare map version {d.get('version')!r}: this version reads {VERSION}")
        try:
            pts = d["points"]
            return cls(np.array([p["q_rad"] for p in pts], float), np.array([p["force_n"] for p in pts], float),
                       np.asarray(d["mean_n"], float), np.asarray(d["signal_sd_n"], float),
                       np.asarray(d["noise_sd_n"], float), np.asarray(d["length_rad"], float))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidRequest(f"tare map: {exc}") from None


def _kernel(a: np.ndarray, b: np.ndarray, signal_sd: float, length: float) -> np.ndarray:
    d = (a[:, None, :] - b[None, :, :]) / length
    return signal_sd**2 * np.exp(-0.5 * np.sum(d * d, axis=-1))


def _factor(q: np.ndarray, y: np.ndarray, signal_sd: float, noise_sd: float, length: float):
    """(Cholesky factor, weights, log marginal likelihood) of one component's process."""
    K = _kernel(q, q, signal_sd, length) + noise_sd**2 * np.eye(len(q))
    f = cho_factor(K, lower=True)
    w = cho_solve(f, y)
    log_ml = -0.5 * float(y @ w) - float(np.sum(np.log(np.diag(f[0])))) - 0.5 * len(q) * np.log(2 * np.pi)
    return f, w, log_ml


def fit_tare_map(q: Any, force: Any) -> TareMap:
    """The map from untared force estimates of the unloaded robot: joints ``q`` (n, 3) [rad] and
    forces (n, 3) [N]; each component's kernel length and noise are those of
    :data:`LENGTHS_RAD` x :data:`NOISES_N` the survey makes most likely."""
    q = np.asarray(q, dtype=float)
    f = np.asarray(force, dtype=float)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 2 or q.shape != f.shape:
        raise InvalidRequest(f"tare map: q and force must both be (n, 3) with n >= 2, got {q.shape} and {f.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(f))):
        raise InvalidRequest("tare map: every joint and force must be finite")
    mean = f.mean(axis=0)
    signal = np.maximum(f.std(axis=0), SIGNAL_FLOOR_N)
    noise, length = np.empty(3), np.empty(3)
    for c in range(3):
        best = max(((_factor(q, f[:, c] - mean[c], signal[c], s, ell)[2], s, ell)
                    for s in NOISES_N for ell in LENGTHS_RAD), key=lambda t: t[0])
        noise[c], length[c] = best[1], best[2]
    return TareMap(q, f, mean, signal, noise, length)


def survey_joints(q_min: Any, q_max: Any, per_axis: int) -> np.ndarray:
    """A ``per_axis``^3 grid of joints over the box ``q_min`` .. ``q_max`` [rad] (n, 3), in an order
    that moves one joint at a time (each row reverses the last's direction: short moves)."""
    lo, hi = np.asarray(q_min, dtype=float).reshape(3), np.asarray(q_max, dtype=float).reshape(3)
    n = int(per_axis)
    if n < 2 or n > 8:
        raise InvalidRequest(f"survey: per_axis must be 2 to 8, got {per_axis!r}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise InvalidRequest("survey: the box must be finite with q_max > q_min")
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    out, row = [], 0
    for i in range(n):
        for j in (range(n) if i % 2 == 0 else range(n - 1, -1, -1)):
            ks = range(n) if row % 2 == 0 else range(n - 1, -1, -1)
            out.extend([axes[0][i], axes[1][j], axes[2][k]] for k in ks)
            row += 1
    return np.array(out)
