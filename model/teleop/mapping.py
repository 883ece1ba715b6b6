"""The master-to-robot mapping of teleoperation (pure): positions in, targets and forces out.

A master reports its handle's position ``x`` in its own frame (metres). The sphere's target
is ``p = offset + scale R_world_master x``: ``scale`` shrinks (or grows) the hand's motion,
``R_world_master`` turns the master's axes into the robot's, and ``offset`` is set when the
master engages (and again at every clutch release) so that the target starts where the
sphere is: engaging never moves the robot (:func:`offset_for`). The force on the sphere goes
back the other way, ``F_master = force_scale R_world_master^T F_world``, saturated at
``force_limit`` (the device's), its covariance transformed with it.

Frames in names: ``x_master`` (master frame), ``p_world`` / ``F_world`` (robot world frame,
design.md section 1), ``F_master`` (master frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InvalidRequest
from .lead import DEFAULT_LEAD_S, MAX_LEAD_S

MAX_SCALE = 10.0
"""Largest position scale accepted (robot metres per master metre)."""
MAX_FORCE_SCALE = 100.0
"""Largest force scale accepted (master newtons per robot newton)."""
MAX_FORCE_LIMIT_N = 20.0
"""Largest force a master may ask to be rendered [N]."""
MAX_TARGET_SPEED = 0.2
"""Fastest target speed a mapping may allow [m/s]."""


def _finite3(name: str, value: object) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidRequest(f"{name}: expected 3 numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidRequest(f"{name}: expected 3 finite numbers, got {value!r}")
    return arr


def _ro(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class TeleopMapping:
    """How a master's handle maps onto the sphere, and its force back (SI units)."""

    scale: float = 1.0
    """Sphere metres per handle metre (0.2: 10 mm of hand motion moves the sphere 2 mm)."""
    R_world_master: np.ndarray = field(default_factory=lambda: _ro(np.eye(3)))
    """The master's axes in the robot's world frame (3, 3)."""
    force_scale: float = 1.0
    """Newtons rendered at the handle per newton on the sphere."""
    force_limit: float = 3.0
    """Largest force rendered at the handle [N] (the device's continuous limit)."""
    workspace_lo: np.ndarray = field(default_factory=lambda: _ro(np.full(3, -0.05)))
    """The master's reachable box, lower corner, master frame [m] (drawn in the 3-D view)."""
    workspace_hi: np.ndarray = field(default_factory=lambda: _ro(np.full(3, 0.05)))
    max_speed: float = 0.08
    """The sphere's target moves at most this fast [m/s] (a faster hand is followed late)."""
    lead_s: float = DEFAULT_LEAD_S
    """The handle is led by its velocity over this long plus its sample's age [s] (the servos'
    lag: :mod:`.lead`); 0: the newest sample as it is, aged."""

    @classmethod
    def make(cls, *, scale: float = 1.0, rotation_vector: object = (0.0, 0.0, 0.0), force_scale: float = 1.0,
             force_limit: float = 3.0, workspace_lo: object = (-0.05, -0.05, -0.05),
             workspace_hi: object = (0.05, 0.05, 0.05), max_speed: float = 0.08,
             lead_s: float = DEFAULT_LEAD_S) -> TeleopMapping:
        """A checked mapping; ``rotation_vector`` [rad] turns the master's frame into the world's.
        :class:`InvalidRequest` names the first bad field."""
        for name, value, lo, hi in (("scale", scale, 0.0, MAX_SCALE), ("force_scale", force_scale, 0.0, MAX_FORCE_SCALE),
                                    ("force_limit", force_limit, 0.0, MAX_FORCE_LIMIT_N),
                                    ("max_speed", max_speed, 0.0, MAX_TARGET_SPEED),
                                    ("lead_s", lead_s, 0.0, MAX_LEAD_S)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InvalidRequest(f"{name}: expected a number, got {value!r}")
            strict_lo = name not in ("force_scale", "lead_s")  # 0: no force rendered (position only); no lead
            if (value <= lo if strict_lo else value < lo) or value > hi:
                raise InvalidRequest(f"{name}: expected a number in {'(' if strict_lo else '['}{lo:g}, {hi:g}], "
                                     f"got {value!r}")
        rv = _finite3("rotation_vector", rotation_vector)
        lo3, hi3 = _finite3("workspace_lo", workspace_lo), _finite3("workspace_hi", workspace_hi)
        if np.any(hi3 <= lo3):
            raise InvalidRequest("workspace_hi: every component must exceed workspace_lo's")
        if np.any(hi3 - lo3 > 2.0):
            raise InvalidRequest("workspace_hi: the master's box is at most 2 m along each axis")
        R = Rotation.from_rotvec(rv).as_matrix()
        return cls(float(scale), _ro(R), float(force_scale), float(force_limit), _ro(lo3), _ro(hi3), float(max_speed),
                   float(lead_s))

    @property
    def rotation_vector(self) -> np.ndarray:
        """``R_world_master`` as a rotation vector [rad]."""
        return Rotation.from_matrix(self.R_world_master).as_rotvec()


def target_of(mapping: TeleopMapping, offset_world: np.ndarray, x_master: np.ndarray) -> np.ndarray:
    """The sphere's target [m] (world) for the handle at ``x_master`` [m] (master frame)."""
    return np.asarray(offset_world, dtype=float) + mapping.scale * (mapping.R_world_master @ np.asarray(x_master, float))


def offset_for(mapping: TeleopMapping, x_master: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """The offset [m] that maps the handle at ``x_master`` onto ``p_world`` (engage, clutch release)."""
    return np.asarray(p_world, dtype=float) - mapping.scale * (mapping.R_world_master @ np.asarray(x_master, float))


def toward(p_from: np.ndarray, p_to: np.ndarray, max_distance: float) -> np.ndarray:
    """``p_to``, or the point ``max_distance`` [m] from ``p_from`` on the way to it."""
    d = np.asarray(p_to, dtype=float) - np.asarray(p_from, dtype=float)
    n = float(np.linalg.norm(d))
    if n <= max_distance or n == 0.0:
        return np.asarray(p_to, dtype=float).copy()
    return np.asarray(p_from, dtype=float) + d * (max_distance / n)


def force_to_master(mapping: TeleopMapping, F_world: np.ndarray,
                    covariance_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """(F_master [N], its covariance [N^2], saturated): the sphere's force as the handle renders
    it, scaled and turned into the master's frame, its norm at most ``force_limit``."""
    R, k = mapping.R_world_master, mapping.force_scale
    F = k * (R.T @ np.asarray(F_world, dtype=float))
    C = (k * k) * (R.T @ np.asarray(covariance_world, dtype=float) @ R)
    F_out, cut = saturate(F, mapping.force_limit)
    return F_out, C, cut


def saturate(F: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    """(``F`` with its norm cut to ``limit``, whether it was cut)."""
    n = float(np.linalg.norm(F))
    if n <= limit:
        return np.asarray(F, dtype=float).copy(), False
    return np.asarray(F, dtype=float) * (limit / n), True


def workspace_corners(mapping: TeleopMapping, offset_world: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) [m] of the master's box mapped into the world (what the sphere can
    be sent to without a clutch), in the order of the binary digits (x, y, z) of 0..7."""
    lo, hi = mapping.workspace_lo, mapping.workspace_hi
    corners = np.array([[(hi if (k >> i) & 1 else lo)[i] for i in range(3)] for k in range(8)])
    return np.stack([target_of(mapping, offset_world, c) for c in corners])
