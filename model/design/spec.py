"""A design study: which parameters vary over which ranges, the loads and cameras a design is
scored under, and the task it must fulfil (``trirod design SPEC.toml``; docs/design.md).

Pure: a mapping (the parsed TOML) and the base configuration in, frozen dataclasses out. SI
units throughout, as in a configuration TOML. Bad input raises :class:`InvalidRequest` naming
the key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError, InvalidRequest
from ..mechanics.config import RobotConfig
from .materials import MATERIALS, material, with_material

_FLOAT_FIELDS = tuple(f.name for f in dataclasses.fields(RobotConfig)
                      if f.type in ("float", float) and f.name not in ("joint_direction",))
"""Configuration fields a design may vary (every scalar one)."""


@dataclass(frozen=True)
class Parameter:
    """One varied quantity: a configuration field over [lo, hi], or a list of values."""

    name: str
    lo: float = math.nan
    hi: float = math.nan
    values: tuple[Any, ...] = ()

    @property
    def continuous(self) -> bool:
        return not self.values

    def pick(self, u: float) -> Any:
        """The value at ``u`` in [0, 1): linear over the range, or the list's entry."""
        if self.continuous:
            return self.lo + u * (self.hi - self.lo)
        return self.values[min(int(u * len(self.values)), len(self.values) - 1)]


@dataclass(frozen=True)
class CameraSetup:
    """Cameras on a ring around the robot (:func:`model.imaging.camera.ring_cameras`)."""

    azimuths: tuple[float, ...] = (-math.pi / 4, math.pi / 4)
    """[rad] from +x towards +y."""
    distance: float = 0.46
    """From the target point (0, 0, 0.056) m [m]."""
    elevation: float = math.radians(12.0)
    """[rad] above the target."""
    focal_px: float = 3500.0
    width: int = 2560
    height: int = 1920
    edge_noise_px: float = 0.2
    """Standard deviation of one sub-pixel edge sample (the rods' centreline, one sample per
    pixel of projected length) [px]."""


@dataclass(frozen=True)
class Task:
    """What the robot must do; a design fulfils it when every requirement holds."""

    min_lateral_reach: float = 0.0
    """Largest horizontal distance of the sphere from the axis over the free workspace [m]."""
    min_load: float = 0.0
    """The load the design must carry [N]: the spec's loads are of this size (``load``), and the
    design must stay safe under them (``min_safe_fraction``), with critical load and servo
    torque above it."""
    max_force_resolution: float = math.inf
    """Worst-direction standard deviation (Cramer-Rao bound) of a tared force [N]."""
    min_safe_fraction: float = 0.9
    """Share of the joint box inside the safe region, free and under every load."""
    min_servo_margin: float = 1.0
    """Stall torque over the largest servo torque."""
    min_stiffness: float = 0.0
    """Smallest principal translational stiffness over the poses [N/m]."""
    prefer: str = "-force_resolution"
    """The score that ranks the designs that fulfil the task ('-' smaller is better, '+' larger)."""


@dataclass(frozen=True)
class DesignSpec:
    """A whole design study (hashable: it travels to the workers and keys the store)."""

    base: RobotConfig
    parameters: tuple[Parameter, ...]
    samples: int | None = None
    """Latin-hypercube samples; None: the full grid of ``levels`` values per range."""
    seed: int = 0
    levels: int = 3
    resolution: int = 8
    """Free-workspace grid per joint."""
    loaded_resolution: int = 4
    """Grid per joint of the workspaces under the loads (0: none)."""
    poses: int = 5
    """Poses for stiffness, critical load and force resolution (1 to 5)."""
    load: float = 1.0
    """Size of the loads along +-x, +-y, +-z [N] (0: none)."""
    critical_max: float = 30.0
    critical_step: float = 2.0
    cameras: CameraSetup = CameraSetup()
    task: Task = Task()
    objectives: tuple[str, ...] = ("+lateral_reach", "-force_resolution", "+critical_load")
    """Scores of the Pareto front, each signed like ``Task.prefer``."""


@dataclass(frozen=True)
class Design:
    """One point of the study: its number and the value of each parameter."""

    index: int
    values: tuple[tuple[str, Any], ...]

    def config(self, base: RobotConfig) -> RobotConfig:
        """The configuration of this design (:class:`ConfigError` if it is not a valid robot)."""
        fields = {k: float(v) for k, v in self.values if k != "material"}
        cfg = base
        mat = dict(self.values).get("material")
        if mat is not None:
            cfg = with_material(cfg, material(str(mat)))
        return cfg.replace(**fields) if fields else cfg


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InvalidRequest(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _parameter(name: str, raw: Any) -> Parameter:
    where = f"parameters.{name}"
    if name == "material":
        names = [raw] if isinstance(raw, str) else raw
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise InvalidRequest(f"{where}: expected a list of material names ({', '.join(MATERIALS)})")
        for n in names:
            material(n)
        return Parameter(name, values=tuple(names))
    if name not in _FLOAT_FIELDS:
        raise InvalidRequest(f"{where}: not a configuration field a design can vary "
                             f"(material or one of {', '.join(_FLOAT_FIELDS)})")
    if isinstance(raw, dict):
        vals = raw.get("values")
        if set(raw) != {"values"} or not isinstance(vals, list) or not vals:
            raise InvalidRequest(f"{where}: expected {{values = [...]}}")
        return Parameter(name, values=tuple(_number(f"{where}.values", v) for v in vals))
    if isinstance(raw, list):
        if len(raw) != 2:
            raise InvalidRequest(f"{where}: a range is [min, max], got {len(raw)} numbers")
        lo, hi = (_number(where, v) for v in raw)
        if not hi > lo:
            raise InvalidRequest(f"{where}: a range needs min < max, got [{lo}, {hi}]")
        return Parameter(name, lo=lo, hi=hi)
    return Parameter(name, values=(_number(where, raw),))


def _table(data: dict, key: str) -> dict:
    t = data.get(key, {})
    if not isinstance(t, dict):
        raise InvalidRequest(f"[{key}]: must be a table")
    return t


def _build(cls: type, table: dict, where: str, convert: dict[str, Any], **fixed: Any) -> Any:
    known = {f.name for f in dataclasses.fields(cls)} - set(fixed)
    unknown = sorted(set(table) - known)
    if unknown:
        raise InvalidRequest(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    values = {}
    for k, v in table.items():
        try:
            values[k] = convert.get(k, lambda x, k=k: _number(f"{where}.{k}", x))(v)
        except (TypeError, ValueError):
            raise InvalidRequest(f"{where}.{k}: invalid value {v!r}") from None
    return cls(**values, **fixed)


def _signed(where: str, s: Any) -> str:
    from .scoring import SCORE_NAMES

    if not (isinstance(s, str) and s[:1] in "+-" and s[1:] in SCORE_NAMES):
        raise InvalidRequest(f"{where}: expected '+NAME' or '-NAME' with NAME one of {', '.join(SCORE_NAMES)}, got {s!r}")
    return s


def spec_from_dict(data: dict[str, Any], base: RobotConfig) -> DesignSpec:
    """The study a parsed SPEC.toml describes, on ``base`` (the configuration it names)."""
    if not isinstance(data, dict):
        raise InvalidRequest("the spec must be a TOML table")
    unknown = sorted(set(data) - {"design", "parameters", "cameras", "task"})
    if unknown:
        raise InvalidRequest(f"[{unknown[0]}]: unknown table (known: design, parameters, cameras, task)")
    params = tuple(_parameter(k, v) for k, v in _table(data, "parameters").items())
    if not params:
        raise InvalidRequest("[parameters]: name at least one parameter to vary")
    cams = _build(CameraSetup, _table(data, "cameras"), "cameras", {
        "azimuths": lambda v: tuple(_number("cameras.azimuths", a) for a in v),
        "width": int, "height": int,
    })
    if not cams.azimuths:
        raise InvalidRequest("cameras.azimuths: at least one camera")
    if not (cams.edge_noise_px > 0 and cams.distance > 0 and cams.focal_px > 0):
        raise InvalidRequest("cameras: edge_noise_px, distance and focal_px must be positive")
    task = _build(Task, _table(data, "task"), "task", {"prefer": lambda v: _signed("task.prefer", v)})
    design = dict(_table(data, "design"))
    design.pop("base", None)  # resolved by the caller
    def count(lo: int, hi: int):
        def conv(v: Any) -> int:
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise InvalidRequest(f"design: expected an integer in [{lo}, {hi}], got {v!r}")
            return v
        return conv
    spec = _build(DesignSpec, design, "design", {
        "samples": count(1, 100_000), "seed": count(0, 2**31), "levels": count(2, 20),
        "resolution": count(2, 32), "loaded_resolution": count(0, 16), "poses": count(1, 5),
        "objectives": lambda v: tuple(_signed("design.objectives", s) for s in v),
    }, base=base, parameters=params, cameras=cams, task=task)
    if spec.load < 0 or spec.critical_max <= 0 or spec.critical_step <= 0:
        raise InvalidRequest("design: load must be >= 0, critical_max and critical_step > 0")
    if not spec.objectives:
        raise InvalidRequest("design.objectives: name at least one score")
    return spec


def designs(spec: DesignSpec) -> list[Design]:
    """Every design of the study, numbered from 0 (a fixed order: the seed decides a sample)."""
    d = len(spec.parameters)
    if spec.samples is not None:
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=d, seed=spec.seed).random(spec.samples)
    else:
        axes = [np.arange(spec.levels) / (spec.levels - 1) if p.continuous else
                (np.arange(len(p.values)) + 0.5) / len(p.values) for p in spec.parameters]
        mesh = np.meshgrid(*axes, indexing="ij")
        u = np.stack([m.ravel() for m in mesh], axis=1)
    out = []
    for i, row in enumerate(u):
        vals = tuple((p.name, _plain(p.pick(float(x)))) for p, x in zip(spec.parameters, row))
        out.append(Design(i, vals))
    return out


def _plain(v: Any) -> Any:
    return float(v) if isinstance(v, (float, np.floating)) else v


def check_design(spec: DesignSpec, design: Design) -> str:
    """Why ``design`` is not a valid robot ('' when it is)."""
    try:
        design.config(spec.base)
    except (ConfigError, InvalidRequest) as exc:
        return str(exc)
    return ""
