"""Robot configuration: every geometric and material choice of the TriRod as a field.

Defaults are those of ``design.md`` section 1, in SI units. A configuration is a frozen,
hashable dataclass (tuples, not arrays) so solvers can cache work per configuration.
It is read from and written to TOML; :func:`validate` names the first bad field.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ..errors import ConfigError

Vec3 = tuple[float, float, float]
Triple = tuple[float, float, float]
ThreeVec3 = tuple[Vec3, Vec3, Vec3]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_EQUILATERAL: Triple = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
_SPHERE_RADIUS = 0.010
_HOLE_POLAR = math.radians(120.0)
"""Polar angle of the platform's radial holes from its +z axis: 30 deg below the equator
(design.md revision 2)."""


@dataclass(frozen=True)
class RobotConfig:
    """Geometry, materials and loads of a TriRod (SI units, radians).

    Frames follow design.md section 1: world origin O at the centre of the actuator
    circle, z up, x towards actuator 1. Per-rod tuples are ordered like the actuators.
    """

    # --- actuators and arms -------------------------------------------------------
    actuator_radius: float = 0.040
    """r: distance from O to each servo axis point A_i [m]."""
    actuator_angles: Triple = _EQUILATERAL
    """phi_i: azimuth of actuator i about z [rad]."""
    arm_length: float = 0.050
    """d: distance from A_i to the rod clamp B_i [m]."""
    joint_direction: float = 1.0
    """+1: growing q turns the arm tip downward (a = cos q e_r - sin q e_z); -1: upward."""
    joint_offsets: Triple = _ZERO3
    """Arm angle at q = 0 below horizontal, per joint [rad] (calibrated assembly offsets)."""
    joint_min: float = 0.0
    """Lower end of the joint box [rad]."""
    joint_max: float = math.pi / 2.0
    """Upper end of the joint box [rad]."""
    base_clamp_angle: float = math.pi / 2.0
    """Angle from the arm direction to the rod's base tangent, turned upward about e_t [rad]."""
    base_offsets: ThreeVec3 = (_ZERO3, _ZERO3, _ZERO3)
    """Offset of each clamp point B_i in its arm frame (a, e_t, t0) [m]."""

    # --- rods -----------------------------------------------------------------------
    rod_length: float = 0.185
    """L: free length of each rod between the clamps [m]."""
    rod_length_offsets: Triple = _ZERO3
    """Per-rod deviation from ``rod_length`` [m]."""
    rod_diameter: float = 0.001
    """Diameter of the round rods [m]."""
    youngs_modulus: float = 210e9
    """E [Pa]."""
    shear_modulus: float = 80e9
    """G [Pa]."""
    rod_density: float = 7850.0
    """Mass density of the rods [kg/m^3]; their weight is modelled."""
    stiffness_scale: float = 1.0
    """Calibrated factor on the bending and torsion stiffness (EI, GJ) of the rods."""
    yield_stress: float = 3.6e9
    """Flexural yield stress of the rods [Pa]."""
    safety_factor: float = 1.2
    """Safe region: max bending stress below yield_stress / safety_factor (3.0 GPa by default)."""

    # --- platform -------------------------------------------------------------------
    platform_radius: float = _SPHERE_RADIUS
    """Radius of the end-effector sphere [m] (drawing, rendering)."""
    platform_mass: float = 0.005
    """Mass of the end-effector sphere [kg], acting at its centre C."""
    attachment_radius: float = _SPHERE_RADIUS * math.sin(_HOLE_POLAR)
    """rho_a: radius of the rods' attachment circle in the platform frame [m]; by default the
    holes' exits on the sphere, 30 deg below its equator (8.66 mm)."""
    attachment_height: float = _SPHERE_RADIUS * math.cos(_HOLE_POLAR)
    """Height of the attachment circle above the platform centre C, along its z axis [m]
    (-5 mm by default: 30 deg below the equator of the 10 mm sphere)."""
    attachment_angles: Triple = _EQUILATERAL
    """Azimuth of rod i's attachment point in the platform frame [rad]."""
    attachment_offsets: ThreeVec3 = (_ZERO3, _ZERO3, _ZERO3)
    """Offset of each attachment point in the platform frame [m]."""
    platform_clamp_tilt: float = -(math.pi - _HOLE_POLAR)
    """Tilt of the rods' clamp direction (their tip tangent) from the platform z axis, outward
    positive [rad]. Default -60 deg: radial holes, the tangent points at the centre C."""

    # --- environment ----------------------------------------------------------------
    gravity: Vec3 = (0.0, 0.0, -9.81)
    """Gravitational acceleration in the world frame [m/s^2]."""

    # --- derived quantities ---------------------------------------------------------
    @property
    def rod_lengths(self) -> np.ndarray:
        """Per-rod free lengths [m], shape (3,)."""
        return self.rod_length + np.asarray(self.rod_length_offsets, dtype=float)

    @property
    def area(self) -> float:
        """Cross-section area A [m^2]."""
        return math.pi * self.rod_diameter**2 / 4.0

    @property
    def second_moment(self) -> float:
        """Second moment of area I of the round section [m^4]."""
        return math.pi * self.rod_diameter**4 / 64.0

    @property
    def bending_stiffness(self) -> float:
        """EI including the calibrated stiffness scale [N m^2]."""
        return self.stiffness_scale * self.youngs_modulus * self.second_moment

    @property
    def torsion_stiffness(self) -> float:
        """GJ with J = 2I, including the calibrated stiffness scale [N m^2]."""
        return self.stiffness_scale * self.shear_modulus * 2.0 * self.second_moment

    @property
    def weight_per_length(self) -> float:
        """Rod mass per unit length [kg/m]."""
        return self.rod_density * self.area

    @property
    def safe_stress(self) -> float:
        """Stress limit of the safe region [Pa]."""
        return self.yield_stress / self.safety_factor

    @property
    def calibrated(self) -> bool:
        """Joint offsets or the stiffness scale differ from nominal (what a model calibration fits)."""
        return any(x != 0.0 for x in self.joint_offsets) or self.stiffness_scale != 1.0

    def replace(self, **changes: Any) -> RobotConfig:
        """A copy with some fields changed, validated."""
        return validate(dataclasses.replace(self, **changes))


_TRIPLE_FIELDS = ("actuator_angles", "joint_offsets", "rod_length_offsets", "attachment_angles", "gravity")
_THREE_VEC3_FIELDS = ("base_offsets", "attachment_offsets")
_POSITIVE_FIELDS = (
    "actuator_radius",
    "arm_length",
    "rod_length",
    "rod_diameter",
    "youngs_modulus",
    "shear_modulus",
    "stiffness_scale",
    "yield_stress",
    "platform_radius",
)
_NONNEGATIVE_FIELDS = ("rod_density", "platform_mass", "attachment_radius")


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    return x


def _as_triple(name: str, value: Any) -> Triple:
    try:
        items = list(value)
    except TypeError:
        raise ConfigError(f"{name}: expected 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ConfigError(f"{name}: expected 3 numbers, got {len(items)}")
    return tuple(_as_float(f"{name}[{i}]", v) for i, v in enumerate(items))  # type: ignore[return-value]


def validate(config: RobotConfig) -> RobotConfig:
    """Check every field and return the config with canonical (float tuple) values.

    Raises :class:`ConfigError` naming the first invalid field.
    """
    values: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        raw = getattr(config, f.name)
        if f.name in _TRIPLE_FIELDS:
            values[f.name] = _as_triple(f.name, raw)
        elif f.name in _THREE_VEC3_FIELDS:
            rows = list(raw) if not isinstance(raw, (str, bytes)) else []
            if len(rows) != 3:
                raise ConfigError(f"{f.name}: expected 3 rows of 3 numbers")
            values[f.name] = tuple(_as_triple(f"{f.name}[{i}]", r) for i, r in enumerate(rows))
        else:
            values[f.name] = _as_float(f.name, raw)
    for name in _POSITIVE_FIELDS:
        if values[name] <= 0.0:
            raise ConfigError(f"{name}: must be > 0, got {values[name]!r}")
    for name in _NONNEGATIVE_FIELDS:
        if values[name] < 0.0:
            raise ConfigError(f"{name}: must be >= 0, got {values[name]!r}")
    if values["joint_direction"] not in (1.0, -1.0):
        raise ConfigError(f"joint_direction: must be +1 or -1, got {values['joint_direction']!r}")
    if values["joint_max"] <= values["joint_min"]:
        raise ConfigError("joint_max: must be greater than joint_min")
    if values["safety_factor"] < 1.0:
        raise ConfigError(f"safety_factor: must be >= 1, got {values['safety_factor']!r}")
    if values["rod_diameter"] >= 0.1 * values["rod_length"]:
        raise ConfigError("rod_diameter: a slender rod needs diameter < rod_length / 10")
    lengths = values["rod_length"] + np.asarray(values["rod_length_offsets"])
    if np.any(lengths <= 10 * values["rod_diameter"]):
        raise ConfigError("rod_length_offsets: a rod would be shorter than 10 diameters")
    if abs(values["platform_clamp_tilt"]) >= math.pi / 2:
        raise ConfigError("platform_clamp_tilt: must be within (-pi/2, pi/2)")
    return RobotConfig(**values)


def to_dict(config: RobotConfig) -> dict[str, Any]:
    """Plain-Python mapping of the fields (lists for tuples), for TOML and JSON."""

    def plain(v: Any) -> Any:
        return [plain(x) for x in v] if isinstance(v, tuple) else v

    return {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def from_dict(data: dict[str, Any]) -> RobotConfig:
    """Build and validate a config from a mapping; unknown keys are an error."""
    known = {f.name for f in dataclasses.fields(RobotConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown field (known: {', '.join(sorted(known))})")
    return validate(RobotConfig(**data))


SHIPPED_CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
"""Named configurations shipped with the package (``model/configs/NAME.toml``)."""


def shipped_configs() -> tuple[str, ...]:
    """Names of the configurations shipped with the package (e.g. ``parallel-clamps``)."""
    return tuple(sorted(p.stem for p in SHIPPED_CONFIG_DIR.glob("*.toml")))


def load_config(path: str | Path | None) -> RobotConfig:
    """Read a robot configuration from TOML: a ``[robot]`` table or top-level keys.

    ``path`` is a file, or the name of a shipped configuration (:func:`shipped_configs`);
    None gives :data:`DEFAULT_CONFIG`. Fields the file leaves out keep their defaults.
    """
    if path is None:
        return DEFAULT_CONFIG
    path = Path(path)
    if not path.exists() and path.suffix == "" and len(path.parts) == 1:
        shipped = SHIPPED_CONFIG_DIR / f"{path.name}.toml"
        if shipped.exists():
            path = shipped
        else:
            raise ConfigError(f"config file not found: {path} (shipped configurations: "
                              f"{', '.join(shipped_configs()) or 'none'})")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"config file is a directory: {path}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (TOML) file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    table = data.get("robot", data)
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [robot] must be a table")
    return from_dict(table)


def config_to_toml(config: RobotConfig) -> str:
    """A configuration as the TOML text (a ``[robot]`` table) that :func:`load_config` reads."""
    return tomli_w.dumps({"robot": to_dict(validate(config))})


def save_config(config: RobotConfig, path: str | Path) -> None:
    """Write a configuration as TOML (a ``[robot]`` table) that :func:`load_config` reads."""
    Path(path).write_text(config_to_toml(config), encoding="utf-8")


DEFAULT_CONFIG = RobotConfig()
