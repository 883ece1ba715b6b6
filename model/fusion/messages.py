"""The force stream's message: one definition (dataclass, its JSON form and its JSON schema).

One message per servo reading (the control rate), for a haptic master and for the page::

    {"type": "force", "seq": 1234, "t": 5021.337, "wall_time": 1718000000.123, "frame": "world",
     "fused":    {"force_n": [fx, fy, fz], "sd_n": [...], "covariance_n2": [[...], [...], [...]]},
     "currents": {"force_n": [...], "sd_n": [...], "covariance_n2": [...], "moving": [b, b, b]} | null,
     "vision":   {"force_n": [...], "sd_n": [...], "covariance_n2": [...], "t_capture": ..., "age_s": ...,
                  "components": [0, 1, 2], "tared": b, "tare": "reference" | "map" | "none",
                  "accepted": b, "reason": "..."} | null,
     "sources": ["currents", "vision"], "vision_age_s": 0.21 | null, "q_rad": [q1, q2, q3],
     "information": {"force": true | false, "reason": "..."},
     "servo_model": {"calibrated": true | false, "source": "..."}}

``t`` is the server's monotonic clock at the servo read the message belongs to and
``wall_time`` the same instant as Unix time (for a client on another machine: latency is
receipt wall time minus ``wall_time``, clocks synchronised). ``fused`` is the Kalman
filter's estimate; ``currents`` the force from this reading's currents alone (friction band
included in its covariance); ``vision`` the latest vision estimate received (``accepted``:
fused; ``reason`` why not; ``tare``: what it was measured against, the unloaded reference at its
joints, the tare map at the present ones, or nothing). ``sources``: what the fused estimate rests on since the previous
message. Bands: ``sd_n`` (1 sd per component), or the full covariance.

``information`` is the verdict a display must follow (:func:`force_verdict`, the one rule):
``force`` false where the fused band is wider than the force (twice its largest sd, the drawn
95 % band, reaches ``|F|``),
the value then being no measurement of the force, with ``reason`` saying why (no vision
estimate lately, currents that carry none: servos at rest inside their stiction band, or an
uncalibrated servo model). ``servo_model`` says whether the servos' inverse model is
calibrated (``trirod calibrate servos``): without it the currents are not fused, and
``currents.informative`` is false.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MESSAGE_TYPE = "force"


def _vec(a) -> list[float]:
    return np.asarray(a, dtype=float).reshape(-1).tolist()


def _mat(a) -> list[list[float]]:
    return np.asarray(a, dtype=float).reshape(3, 3).tolist()


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True, eq=False)
class ForceBand:
    """A force estimate with its covariance (world frame, SI)."""

    force: np.ndarray
    """(3,) [N]."""
    covariance: np.ndarray
    """(3, 3) [N^2]."""

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def to_dict(self) -> dict[str, Any]:
        return {"force_n": _vec(self.force), "sd_n": _vec(self.sd), "covariance_n2": _mat(self.covariance)}


@dataclass(frozen=True)
class ForceVerdict:
    """Whether a force band measures the force: ``force`` false where the band is wider than
    the force itself (see :func:`force_verdict`), ``reason`` then says why."""

    force: bool
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"force": bool(self.force), "reason": self.reason}


VERDICT_SDS = 2.0
"""The band the verdict weighs, in sds: the 95 % band every display draws (``+- 2 sd_n``)."""


def force_verdict(band: ForceBand, why: str = "") -> ForceVerdict:
    """The one rule: a band measures the force only where its 2-sigma half-width (the band the
    page draws, :data:`VERDICT_SDS` times the largest sd) is below ``|F|``.

    A 1-sd rule let an estimate that is noise claim a number: a zero force estimated with sd
    ``s`` in each component has ``|F| > s`` about 80 % of the time (1.15 +- 1.09 N shown for
    no force after a move, the currents' band honest but the number not backed); with the
    drawn band, a number is shown only where its band does not reach zero.

    ``why``: what the estimate lacks (a missing source), added to the reason when it does not."""
    norm = float(np.linalg.norm(band.force))
    half = VERDICT_SDS * float(np.max(band.sd))
    if np.isfinite(norm) and np.isfinite(half) and half < norm:
        return ForceVerdict(True, "")
    reason = f"no force information: the band (+-{half:.3f} N, 2 sd) is wider than the force ({norm:.3f} N)"
    return ForceVerdict(False, reason + (f"; {why}" if why else ""))


@dataclass(frozen=True)
class ServoModel:
    """The servos' inverse model the currents go through."""

    calibrated: bool
    """From a servo calibration (``trirod calibrate servos``), not the datasheet's constants."""
    source: str

    def to_dict(self) -> dict[str, Any]:
        return {"calibrated": bool(self.calibrated), "source": self.source}


@dataclass(frozen=True, eq=False)
class VisionReport:
    """The latest vision estimate the publisher received."""

    band: ForceBand
    t_capture: float
    """Capture time of its frames [s] (server monotonic clock)."""
    components: tuple[int, ...]
    tared: bool
    accepted: bool
    """Fused by the filter."""
    reason: str
    tare: str = ""
    """What it was measured against: ``"reference"`` (the unloaded reference at its joints),
    ``"map"`` (the tare map at the present joints) or ``"none"``; '' from ``tared``."""

    def __post_init__(self) -> None:
        if not self.tare:
            object.__setattr__(self, "tare", "reference" if self.tared else "none")
    """Why it was not fused ('' when it was)."""


@dataclass(frozen=True, eq=False)
class ForceMessage:
    """One message of the force stream."""

    seq: int
    t: float
    """Server monotonic time of the servo read [s]."""
    wall_time: float | None
    """The same instant as Unix time [s] (None if the caller gave none)."""
    fused: ForceBand
    currents: ForceBand | None
    currents_moving: tuple[bool, bool, bool] | None
    vision: VisionReport | None
    sources: tuple[str, ...]
    vision_age_s: float | None
    q: np.ndarray
    """(3,) joints of the reading [rad]."""
    information: ForceVerdict = ForceVerdict(False, "no force information")
    """Whether ``fused`` measures the force (:func:`force_verdict`)."""
    servo_model: ServoModel = ServoModel(False, "nominal")
    currents_informative: bool = False
    """The currents carry force information at this reading (a calibrated servo model, a servo sliding)."""
    currents_reason: str = ""
    """Why they do not ('' when they do)."""

    def to_dict(self) -> dict[str, Any]:
        cur = None
        if self.currents is not None:
            cur = {**self.currents.to_dict(), "moving": [bool(b) for b in (self.currents_moving or (False,) * 3)],
                   "informative": bool(self.currents_informative), "reason": self.currents_reason}
        vis = None
        if self.vision is not None:
            v = self.vision
            vis = {**v.band.to_dict(), "t_capture": float(v.t_capture), "age_s": float(self.t - v.t_capture),
                   "components": [int(i) for i in v.components], "tared": bool(v.tared), "tare": v.tare,
                   "accepted": bool(v.accepted), "reason": v.reason}
        return {"type": MESSAGE_TYPE, "seq": int(self.seq), "t": float(self.t),
                "wall_time": _finite_or_none(self.wall_time), "frame": "world",
                "fused": self.fused.to_dict(), "currents": cur, "vision": vis,
                "sources": list(self.sources), "vision_age_s": _finite_or_none(self.vision_age_s),
                "q_rad": _vec(self.q), "information": self.information.to_dict(),
                "servo_model": self.servo_model.to_dict()}

    def to_json(self) -> str:
        """Compact JSON (NaN never appears: a non-finite number is an error of the producer).
        Made once: the stream's clients and a recording send the same text."""
        text = self.__dict__.get("_json")
        if text is None:
            text = json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False)
            object.__setattr__(self, "_json", text)
        return text

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ForceMessage:
        """Back from :meth:`to_dict` (for clients and tests)."""
        def band(b):
            return ForceBand(np.asarray(b["force_n"], float), np.asarray(b["covariance_n2"], float))

        vis = None
        if d.get("vision") is not None:
            v = d["vision"]
            vis = VisionReport(band(v), float(v["t_capture"]), tuple(v["components"]), bool(v["tared"]),
                               bool(v["accepted"]), str(v["reason"]), str(v.get("tare", "")))
        cur = d.get("currents")
        info, servo = d["information"], d["servo_model"]
        return cls(int(d["seq"]), float(d["t"]), d.get("wall_time"), band(d["fused"]),
                   band(cur) if cur is not None else None,
                   tuple(bool(b) for b in cur["moving"]) if cur is not None else None,  # type: ignore[arg-type]
                   vis, tuple(d["sources"]), d.get("vision_age_s"), np.asarray(d["q_rad"], float),
                   ForceVerdict(bool(info["force"]), str(info["reason"])),
                   ServoModel(bool(servo["calibrated"]), str(servo["source"])),
                   bool(cur["informative"]) if cur is not None else False,
                   str(cur["reason"]) if cur is not None else "")


_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_MAT3 = {"type": "array", "items": _VEC3, "minItems": 3, "maxItems": 3}
_BAND = {"force_n": {**_VEC3, "description": "force on the platform centre, world frame [N]"},
         "sd_n": {**_VEC3, "description": "1 sd of each component [N] (the band)"},
         "covariance_n2": {**_MAT3, "description": "covariance [N^2]"}}

FORCE_MESSAGE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://trirod.example/schemas/force-message.json",
    "title": "TriRod force stream message (WS /api/force/ws)",
    "type": "object",
    "required": ["type", "seq", "t", "wall_time", "frame", "fused", "currents", "vision", "sources",
                 "vision_age_s", "q_rad", "information", "servo_model"],
    "additionalProperties": False,
    "properties": {
        "type": {"const": MESSAGE_TYPE},
        "seq": {"type": "integer", "minimum": 0, "description": "message counter of the stream"},
        "t": {"type": "number", "description": "server monotonic time of the servo read [s]"},
        "wall_time": {"type": ["number", "null"], "description": "the servo read as Unix time [s]"},
        "frame": {"const": "world"},
        "fused": {"type": "object", "required": list(_BAND), "additionalProperties": False, "properties": _BAND},
        "currents": {"oneOf": [{"type": "null"}, {
            "type": "object", "required": [*_BAND, "moving", "informative", "reason"], "additionalProperties": False,
            "properties": {**_BAND, "moving": {"type": "array", "items": {"type": "boolean"}, "minItems": 3,
                                               "maxItems": 3},
                           "informative": {"type": "boolean", "description": "the currents carry force information "
                                           "now (a calibrated servo model and a servo sliding)"},
                           "reason": {"type": "string", "description": "why they do not ('' when they do)"}}}]},
        "vision": {"oneOf": [{"type": "null"}, {
            "type": "object",
            "required": [*_BAND, "t_capture", "age_s", "components", "tared", "tare", "accepted", "reason"],
            "additionalProperties": False,
            "properties": {**_BAND,
                           "t_capture": {"type": "number", "description": "capture time of the frames [s]"},
                           "age_s": {"type": "number", "description": "t - t_capture [s]"},
                           "components": {"type": "array", "items": {"enum": [0, 1, 2]}, "minItems": 1,
                                          "maxItems": 3, "description": "components measured (fz alone: [2])"},
                           "tared": {"type": "boolean"},
                           "tare": {"enum": ["reference", "map", "none"],
                                    "description": "measured against the unloaded reference at its joints, the "
                                                   "tare map at the present joints, or nothing (untared)"},
                           "accepted": {"type": "boolean", "description": "fused by the filter"},
                           "reason": {"type": "string", "description": "why it was not fused"}}}]},
        "sources": {"type": "array", "items": {"enum": ["currents", "vision"]}, "uniqueItems": True},
        "vision_age_s": {"type": ["number", "null"],
                         "description": "t minus the capture time of the latest fused vision estimate [s]"},
        "q_rad": {**_VEC3, "description": "joints of the servo read [rad]"},
        "information": {
            "type": "object", "required": ["force", "reason"], "additionalProperties": False,
            "description": "the verdict a display follows: show fused as a force only where force is true",
            "properties": {"force": {"type": "boolean",
                                     "description": "the fused 2-sigma band is narrower than the force (2 x largest sd < |F|)"},
                           "reason": {"type": "string", "description": "'no force information: ...' and why"}}},
        "servo_model": {
            "type": "object", "required": ["calibrated", "source"], "additionalProperties": False,
            "properties": {"calibrated": {"type": "boolean", "description": "servo calibration in use "
                                          "(trirod calibrate servos); false: datasheet constants, currents not fused"},
                           "source": {"type": "string"}}},
    },
}
"""JSON Schema (draft 2020-12) of :meth:`ForceMessage.to_dict`."""
