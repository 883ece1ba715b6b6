"""The rod materials a design may choose from: moduli, density and the stress limit.

Nominal handbook values for drawn wire and pultruded rod of about 1 mm (the manufacturer's
sheet of the batch bought decides; a calibration then fits the stiffness scale). The model
is linear elastic, so each material's ``yield_stress`` is the stress up to which that holds:
the yield (0.2 % offset) of the metals, the start of the stress plateau of superelastic NiTi,
and the flexural strength of CFRP, which breaks without yielding. The safety factor of the
base configuration applies on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InvalidRequest
from ..mechanics.config import RobotConfig


@dataclass(frozen=True)
class Material:
    """One rod material (SI units)."""

    name: str
    youngs_modulus: float
    """E [Pa]."""
    shear_modulus: float
    """G [Pa]."""
    density: float
    """[kg/m^3]."""
    yield_stress: float
    """Stress limit of the linear-elastic model [Pa] (see the module docstring)."""
    note: str


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("spring-steel", 210e9, 80e9, 7850.0, 3.6e9,
                 "music wire (EN 10270-1 / ASTM A228), the default robot's rods"),
        Material("stainless", 193e9, 74e9, 7920.0, 1.4e9, "302/304 stainless spring-temper wire"),
        Material("niti", 75e9, 28.8e9, 6450.0, 0.55e9,
                 "superelastic NiTi, austenite modulus; limit: the loading plateau's start"),
        Material("cfrp", 130e9, 5.0e9, 1550.0, 1.6e9,
                 "pultruded carbon-fibre rod, axial modulus, low shear modulus; limit: flexural strength"),
    )
}
"""The table a design spec names materials from."""


def material(name: str) -> Material:
    """The material called ``name``, else :class:`InvalidRequest` listing the known ones."""
    try:
        return MATERIALS[name]
    except KeyError:
        raise InvalidRequest(f"material: unknown {name!r} (known: {', '.join(MATERIALS)})") from None


def with_material(config: RobotConfig, m: Material) -> RobotConfig:
    """``config`` with its rods made of ``m`` (moduli, density, stress limit)."""
    return config.replace(youngs_modulus=m.youngs_modulus, shear_modulus=m.shear_modulus,
                          rod_density=m.density, yield_stress=m.yield_stress)
