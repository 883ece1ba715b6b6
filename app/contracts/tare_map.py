"""The tare map's contracts: a survey's points in (``PUT /api/tare-map``), the map's summary out.

The map itself is :class:`model.estimation.tare_map.TareMap`; the server fits it from the points
(one definition of the fit) and keeps it in its data directory.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from .common import Public, Strict, Vec3

MAX_POINTS = 512


class TareMapPoint(Strict):
    """One surveyed pose: the untared force estimate of the unloaded robot there."""

    q_rad: Vec3 = Field(..., description="joints the untared force was estimated at [rad]")
    force_n: Vec3 = Field(..., description="the untared force estimate of the unloaded robot [N]")


class TareMapCreate(Strict):
    """A survey (``trirod tare-map survey`` makes one): at least 4 poses, at most 512."""

    points: Annotated[list[TareMapPoint], Field(min_length=4, max_length=MAX_POINTS)]
    source: str = Field("", max_length=200, description="what made the survey (free text)")


class TareMapPublic(Public):
    """The map in use: where it was surveyed and what it learned."""

    points: int
    q_min_deg: list[float] = Field(description="the surveyed joints' lowest [deg]")
    q_max_deg: list[float] = Field(description="the surveyed joints' highest [deg]")
    mean_n: list[float] = Field(description="the untared force of the unloaded robot, mean over the survey [N]")
    signal_sd_n: list[float] = Field(description="its spread over the survey [N]")
    noise_sd_n: list[float] = Field(description="a survey estimate's noise, by the marginal likelihood [N]")
    length_rad: list[float] = Field(description="the kernel's length over the joints [rad]")
    created_at: float = Field(description="Unix time it was fitted")
    source: str = ""


__all__ = ["MAX_POINTS", "TareMapCreate", "TareMapPoint", "TareMapPublic"]
