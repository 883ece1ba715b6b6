"""Strict building blocks of every contract: numbers that are numbers, vectors of three."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
"""Three finite numbers (strict: no strings, no booleans, no NaN or infinity)."""


class Strict(BaseModel):
    """Inputs: strict types (``"6"`` is not a number, ``1`` is not ``true``), no unknown fields."""

    model_config = ConfigDict(strict=True, extra="forbid")


class Public(BaseModel):
    """Outputs: what the server sends (validated when built, so it matches the schema)."""

    model_config = ConfigDict(extra="forbid")


def integral(v: Any) -> Any:
    """JSON Schema counts 210.0 as an integer: so does this API (strings and booleans stay refused)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


def vec(a: Sequence[float] | np.ndarray | None, nd: int = 9) -> list[float] | None:
    """A plain list of finite floats, rounded to ``nd`` decimals (None stays None)."""
    if a is None:
        return None
    out = [round(float(x), nd) for x in np.asarray(a, dtype=float).ravel()]
    return [x if math.isfinite(x) else 0.0 for x in out]


def deg(a: Sequence[float] | np.ndarray | None) -> list[float] | None:
    """Radians to degrees for people (4 decimals)."""
    return None if a is None else [round(math.degrees(float(x)), 4) for x in np.asarray(a, dtype=float).ravel()]


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)
