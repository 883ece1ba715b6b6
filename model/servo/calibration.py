"""The servo calibration: what the force-from-currents estimator needs per servo (JSON, SI).

A file holds one :class:`ServoConstants` per joint (joint order, the sense of growing q) and
where they came from::

    {"format": "trirod-servo-calibration", "version": 1,
     "source": "simulated" | "serial:/dev/ttyUSB0" | "nominal", "created": "...",
     "servos": [{"current_offset_a": ..., "torque_constant_nm_per_a": ..., ...}, x3],
     "fit": {...}}

Keys carry their unit (``_a``, ``_nm``, ``_nm_s_per_rad``, ``_kg_m2``, ``_per_k``, ``_rad_s``,
``_ratio``; ``torque_constant_sd_rel`` is relative).
:func:`nominal_calibration` gives the uncalibrated values (datasheet and estimates of
:data:`~model.servo.params.XM430_W210`, with their uncertainty); ``trirod calibrate servos``
measures them (:func:`fit_servo`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from .params import CURRENT_LSB, XM430_W210, ServoParams

FORMAT = "trirod-servo-calibration"
VERSION = 1

_UNITS = {
    "current_offset": "a", "current_offset_sd": "a", "current_noise": "a", "current_noise_moving": "a",
    "torque_constant": "nm_per_a", "torque_constant_sd_rel": "", "torque_constant_tempco": "per_k",
    "coulomb": "nm", "stiction": "nm", "stribeck_velocity": "rad_s", "viscous": "nm_s_per_rad",
    "load_friction": "ratio", "rotor_inertia": "kg_m2", "friction_sd": "nm", "model_torque_sd": "nm",
}


def _key(name: str) -> str:
    """JSON key of a field: its name and unit (``torque_constant_sd_rel`` is a ratio already)."""
    return f"{name}_{_UNITS[name]}" if _UNITS[name] else name


@dataclass(frozen=True)
class ServoConstants:
    """One servo's inverse model, in the sense of growing q (SI)."""

    current_offset: float = 0.0
    """Present Current with no motor torque [A] (subtracted from readings)."""
    current_offset_sd: float = 3.0 * CURRENT_LSB
    """Uncertainty of ``current_offset`` [A]."""
    current_noise: float = XM430_W210.current_noise_rest
    """Sd of one reading at rest [A]."""
    current_noise_moving: float = XM430_W210.current_noise_moving
    """Sd of one reading while moving (white, reading to reading) [A]."""
    torque_constant: float = XM430_W210.torque_constant
    """[N m/A] at 25 degC."""
    torque_constant_sd_rel: float = 0.05
    """Relative uncertainty of ``torque_constant``."""
    torque_constant_tempco: float = XM430_W210.torque_constant_tempco
    coulomb: float = XM430_W210.coulomb
    stiction: float = XM430_W210.stiction
    stribeck_velocity: float = XM430_W210.stribeck_velocity
    viscous: float = XM430_W210.viscous
    load_friction: float = XM430_W210.load_friction
    rotor_inertia: float = XM430_W210.rotor_inertia
    friction_sd: float = 0.3 * XM430_W210.coulomb
    """Sd of the sliding friction about the fitted law [N m] (unit spread, ripple)."""
    model_torque_sd: float = 0.005
    """Sd of the unloaded rods' torque the model predicts, after the offset [N m]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{f.name}: must be a finite number, got {v!r}")
            if f.name != "current_offset" and f.name != "torque_constant_tempco" and v < 0:
                raise ConfigError(f"{f.name}: must be >= 0, got {v!r}")
        if self.torque_constant <= 0 or self.stribeck_velocity <= 0:
            raise ConfigError("torque_constant and stribeck_velocity: must be > 0")
        if self.stiction < self.coulomb:
            raise ConfigError(f"stiction: must be >= coulomb ({self.coulomb}), got {self.stiction}")

    def kt(self, temperature: float | np.ndarray) -> float | np.ndarray:
        """Torque constant at ``temperature`` [degC]."""
        return self.torque_constant * (1.0 + self.torque_constant_tempco * (np.asarray(temperature) - 25.0))

    @classmethod
    def from_params(cls, p: ServoParams, **changes: float) -> ServoConstants:
        """The nominal constants of a parameter set (uncertainties at their defaults)."""
        base = {k: getattr(p, k) for k in ("torque_constant", "torque_constant_tempco", "coulomb", "stiction",
                                           "stribeck_velocity", "viscous", "load_friction", "rotor_inertia")}
        base["current_noise"] = p.current_noise_rest
        base["current_noise_moving"] = p.current_noise_moving
        base.update(changes)
        return cls(**base)

    def to_dict(self) -> dict[str, float]:
        return {_key(k): float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "servo") -> ServoConstants:
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected an object")
        known = {_key(k): k for k in _UNITS}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}: unknown key")
        try:
            return cls(**{known[k]: float(v) for k, v in d.items()})
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise ConfigError(f"{where}.{exc}") from None
            raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class ServoCalibration:
    """The three servos' constants (joint order) and where they came from."""

    servos: tuple[ServoConstants, ServoConstants, ServoConstants]
    source: str = "nominal"
    created: str = ""
    fit: dict[str, Any] = field(default_factory=dict, compare=False)
    """Figures of the calibration run (residuals, poses, masses); free-form, JSON-ready."""

    def __post_init__(self) -> None:
        if len(self.servos) != 3 or not all(isinstance(s, ServoConstants) for s in self.servos):
            raise ConfigError("servos: expected three servo entries (joints 1-3)")
        object.__setattr__(self, "_vectors", {})  # vector()'s arrays: the inverse model reads 14 a reading

    @property
    def calibrated(self) -> bool:
        """Measured on these servos (``trirod calibrate servos``), not the datasheet's constants:
        only then do the currents carry force information at the paper's loads (the units'
        spread of friction, torque constant and offset is larger than the torques they cause)."""
        return self.source not in ("nominal", "")

    def vector(self, name: str) -> np.ndarray:
        """One constant of the three servos as a read-only array (3,)."""
        cached = self._vectors.get(name)  # type: ignore[attr-defined]
        if cached is None:
            cached = np.array([getattr(s, name) for s in self.servos], dtype=float)
            cached.setflags(write=False)
            self._vectors[name] = cached  # type: ignore[attr-defined]
        return cached

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "source": self.source, "created": self.created,
                "servos": [s.to_dict() for s in self.servos], "fit": self.fit}

    @classmethod
    def from_dict(cls, d: Any) -> ServoCalibration:
        if not isinstance(d, dict):
            raise ConfigError("servo calibration: expected a JSON object")
        if d.get("format") != FORMAT:
            raise ConfigError(f"format: expected {FORMAT!r}, got {d.get('format')!r}")
        if d.get("version") != VERSION:
            raise ConfigError(f"version: expected {VERSION}, got {d.get('version')!r}")
        servos = d.get("servos")
        if not isinstance(servos, list) or len(servos) != 3:
            raise ConfigError("servos: expected a list of three objects")
        fit = d.get("fit", {})
        return cls(tuple(ServoConstants.from_dict(s, f"servos[{i}]") for i, s in enumerate(servos)),  # type: ignore[arg-type]
                   source=str(d.get("source", "")), created=str(d.get("created", "")),
                   fit=fit if isinstance(fit, dict) else {})


def nominal_calibration(params: ServoParams = XM430_W210) -> ServoCalibration:
    """Uncalibrated constants: the datasheet and the estimates, with their uncertainty."""
    s = ServoConstants.from_params(params)
    return ServoCalibration((s, s, s), source="nominal")


def save_servo_calibration(cal: ServoCalibration, path: str | Path) -> None:
    Path(path).write_text(json.dumps(cal.to_dict(), indent=2) + "\n", encoding="utf-8")


def load_servo_calibration(path: str | Path) -> ServoCalibration:
    """Read a calibration file; :class:`ConfigError` naming the field when it is invalid."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"servo calibration {p}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"servo calibration {p}: not JSON ({exc.msg}, line {exc.lineno})") from None
    return ServoCalibration.from_dict(data)
