"""The recording format, one definition: topics, their schemas, attachments and metadata.

Every message is stamped with a Unix time in nanoseconds (``log_time``; ``publish_time`` is
when the recorder received it). Foxglove's own types (images, transforms, the 3-D scene) are
protobuf-encoded with the schemas foxglove-sdk ships; the project's contracts are JSON with a
JSON schema: the :class:`~app.contracts.estimates.Estimate` contract, the force stream's
message (``docs/force_message.schema.json``) and the small records below.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from typing import Any

PROFILE = "trirod"
"""The MCAP header's profile."""
FORMAT_VERSION = 1
METADATA_NAME = "trirod"
"""The metadata record: format version, robot, rates, what made the file (string values)."""

ATTACH_CONFIG = "robot.toml"
"""The robot configuration in use (TOML, ``model.load_config`` reads it)."""
ATTACH_CALIBRATION = "calibration.json"
"""The camera calibration in use (design.md section 5, with its ``calibration`` entry)."""
ATTACH_TWIN = "twin.json"
"""A twin dataset's truth (seed, true robot and cameras): never read by an estimator."""

SERVOS = "/servos"
FORCE = "/force"
ESTIMATE_JOINTS = "/estimates/joints"
ESTIMATE_FORCE = "/estimates/force"
EVENTS = "/events"
CAPTURES = "/captures"
TRUTH = "/truth"
REFERENCE = "/reference"
TF = "/tf"
SCENE = "/scene"
WORLD_FRAME = "world"


def topics_of(cameras) -> list[str]:
    """Every topic a recording of these cameras can have."""
    per_camera = [f(c) for c in cameras for f in (image_topic, calibration_topic, reference_image_topic)]
    return [SERVOS, FORCE, ESTIMATE_JOINTS, ESTIMATE_FORCE, EVENTS, CAPTURES, TRUTH, REFERENCE, TF, SCENE, *per_camera]


def image_topic(camera: str) -> str:
    """A camera's frames (foxglove.CompressedImage, stamped with the capture time)."""
    return f"/cameras/{camera}/image"


def calibration_topic(camera: str) -> str:
    """A camera's intrinsics (foxglove.CameraCalibration), at the start and on every change."""
    return f"/cameras/{camera}/calibration"


def reference_image_topic(camera: str) -> str:
    """The unloaded reference's frames (tared forces are measured against them), always PNG."""
    return f"/reference/{camera}/image"


def camera_frame(camera: str) -> str:
    """The frame id of a camera (optical frame: z forward, x right, y down, OpenCV)."""
    return f"camera_{camera}"


def estimate_topic(kind: str) -> str:
    return ESTIMATE_JOINTS if kind == "joints" else ESTIMATE_FORCE


@dataclass(frozen=True)
class TopicSchema:
    """What a channel's messages are: the schema record and the message encoding."""

    name: str
    encoding: str
    """The schema encoding ('jsonschema' or 'protobuf')."""
    data: bytes
    message_encoding: str
    """'json' or 'protobuf'."""


_V3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_V3_OR_NULL = {"oneOf": [{"type": "null"}, _V3]}

SERVOS_SCHEMA: dict[str, Any] = {
    "title": "trirod.ServoReading",
    "description": "One reading of the three servos (the control rate), with the goal and setpoint the "
                   "motion service had then. SI units; currents in the sense of growing q.",
    "type": "object",
    "required": ["t_monotonic", "positions_rad", "velocities_rad_s", "currents_a", "temperatures_c",
                 "stopped", "stop_reason", "goal_rad", "setpoint_rad"],
    "additionalProperties": False,
    "properties": {
        "t_monotonic": {"type": "number", "description": "the server's monotonic clock at the reading [s]"},
        "positions_rad": _V3, "velocities_rad_s": _V3, "currents_a": _V3,
        "temperatures_c": {**_V3, "description": "servo temperatures [degC]"},
        "stopped": {"type": "boolean", "description": "the servo layer has latched a stop"},
        "stop_reason": {"type": "string"},
        "goal_rad": _V3, "setpoint_rad": _V3,
    },
}

CAPTURE_SCHEMA: dict[str, Any] = {
    "title": "trirod.Capture",
    "description": "One set of full-resolution frames, taken together; its images are on "
                   "/cameras/<name>/image with the same log time.",
    "type": "object",
    "required": ["capture", "time", "t_monotonic", "cameras", "q_measured_rad", "encoding"],
    "additionalProperties": False,
    "properties": {
        "capture": {"type": "integer", "minimum": 0, "description": "the set's number in this file"},
        "time": {"type": "number", "description": "Unix time of the exposure [s]"},
        "t_monotonic": {"type": ["number", "null"], "description": "the server's monotonic clock [s]"},
        "cameras": {"type": "array", "items": {"type": "string"}},
        "q_measured_rad": {**_V3_OR_NULL, "description": "the servos' joints during the exposure [rad]"},
        "encoding": {"enum": ["jpeg", "png"]},
        "sample": {"type": "object", "description": "a dataset's sample: what its index knows (q_rad, "
                                                    "force_n, moment_nm, mass_g, reference)"},
    },
}

TRUTH_SCHEMA: dict[str, Any] = {
    "title": "trirod.Truth",
    "description": "What the simulated robot (the twin) really did at a capture: for scoring estimates, "
                   "never read by an estimator.",
    "type": "object",
    "required": ["capture", "q_rad", "force_n", "moment_nm"],
    "additionalProperties": False,
    "properties": {
        "capture": {"type": "integer", "minimum": 0},
        "q_rad": _V3, "force_n": _V3, "moment_nm": _V3,
        "platform_position_m": _V3,
        "platform_rotation_vector": _V3,
        "rods_m": {"type": "array", "items": {"type": "array", "items": _V3}},
    },
}

EVENT_SCHEMA: dict[str, Any] = {
    "title": "trirod.Event",
    "description": "A change of state: a fault, a stop and its release, a new reference or calibration, "
                   "a message of the dashboard, the recording's own start and end.",
    "type": "object",
    "required": ["kind", "text"],
    "properties": {
        "kind": {"enum": ["recording", "stop", "release", "fault", "fault_cleared", "bus_lost", "bus_back",
                          "message", "reference", "calibration", "run"]},
        "text": {"type": "string"},
    },
}

REFERENCE_SCHEMA: dict[str, Any] = {
    "title": "trirod.Reference",
    "description": "The unloaded reference tared forces are measured against; its frames are on "
                   "/reference/<name>/image with the same log time.",
    "type": "object",
    "required": ["run_id", "captured_at", "q_rad", "q_at_capture_rad", "method", "cameras"],
    "additionalProperties": False,
    "properties": {
        "run_id": {"type": "string"},
        "captured_at": {"type": "number", "description": "Unix time of its frames [s]"},
        "q_rad": {**_V3, "description": "its estimated joints [rad]"},
        "q_at_capture_rad": {**_V3, "description": "the servos' joints at its capture (its estimate's hint)"},
        "method": {"type": "string"},
        "cameras": {"type": "array", "items": {"type": "string"},
                    "description": "the cameras whose frames follow (empty: the frames were not kept)"},
        "load_warning": {"type": "string"},
    },
}


def _json_schema(schema: dict[str, Any]) -> TopicSchema:
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
    return TopicSchema(schema["title"], "jsonschema", json.dumps(doc).encode(), "json")


def _foxglove(cls) -> TopicSchema:
    s = cls.get_schema()
    return TopicSchema(s.name, s.encoding, bytes(s.data), s.encoding)


@cache
def schema_of(topic: str) -> TopicSchema:
    """The schema of a topic of the format (camera topics included)."""
    import foxglove.messages as fm

    from app.contracts.estimates import Estimate
    from model.fusion.messages import FORCE_MESSAGE_SCHEMA

    if topic.endswith("/image"):
        return _foxglove(fm.CompressedImage)
    if topic.endswith("/calibration"):
        return _foxglove(fm.CameraCalibration)
    fixed = {
        SERVOS: lambda: _json_schema(SERVOS_SCHEMA),
        FORCE: lambda: TopicSchema("trirod.ForceMessage", "jsonschema", json.dumps(FORCE_MESSAGE_SCHEMA).encode(),
                                   "json"),
        ESTIMATE_JOINTS: lambda: _json_schema({**Estimate.model_json_schema(), "title": "trirod.Estimate"}),
        ESTIMATE_FORCE: lambda: _json_schema({**Estimate.model_json_schema(), "title": "trirod.Estimate"}),
        EVENTS: lambda: _json_schema(EVENT_SCHEMA),
        CAPTURES: lambda: _json_schema(CAPTURE_SCHEMA),
        TRUTH: lambda: _json_schema(TRUTH_SCHEMA),
        REFERENCE: lambda: _json_schema(REFERENCE_SCHEMA),
        TF: lambda: _foxglove(fm.FrameTransforms),
        SCENE: lambda: _foxglove(fm.SceneUpdate),
    }
    if topic not in fixed:
        raise KeyError(f"{topic!r} is not a topic of the recording format")
    return fixed[topic]()


def json_bytes(doc: Any) -> bytes:
    """A JSON message's bytes (compact; NaN is an error of the producer)."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
