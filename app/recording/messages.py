"""What goes on each topic of a recording: plain data in, message bytes out (no I/O, no state).

The recorder's writer thread calls these (image encoding is the costly part: about 12 ms for a
2560 x 1920 JPEG, 170 ms for a PNG); the control thread and the estimator only hand over
references to immutable data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from app.contracts.recordings import DEFAULT_JPEG_QUALITY

from . import topics as T

PNG_LEVEL = 1
"""zlib level of recorded PNG frames: 1 is the fastest and only 8 % larger than 3."""
ROD_RGBA = (0.78, 0.80, 0.84, 1.0)
ARM_RGBA = (0.35, 0.39, 0.47, 1.0)
SPHERE_RGBA = (0.88, 0.67, 0.24, 1.0)
GHOST_RGBA = (0.27, 0.59, 1.0, 0.9)
FORCE_RGBA = (0.92, 0.24, 0.16, 1.0)
FORCE_SCALE_M_PER_N = 0.20
"""The force arrow's length per newton [m/N], as in the dashboard's 3-D view."""
FORCE_ARROW_MAX_M = 0.10


def ns(t_unix: float) -> int:
    """Unix seconds to the nanoseconds MCAP stamps messages with."""
    return int(round(float(t_unix) * 1e9))


def _vec(a: Any) -> list[float]:
    return np.asarray(a, dtype=float).reshape(-1).tolist()


def _stamp(t_unix: float):
    import foxglove.messages as fm

    t = ns(t_unix)
    return fm.Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)


def _quats(Rs: Sequence[np.ndarray]) -> list:
    """Rotation matrices as foxglove quaternions, in one SciPy call (a call costs far more
    than the rotations themselves, and the scene is recorded up to 30 times a second)."""
    import foxglove.messages as fm

    q = Rotation.from_matrix(np.asarray(Rs, dtype=float).reshape(-1, 3, 3)).as_quat()
    return [fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)) for x, y, z, w in q]


def _color(rgba):
    import foxglove.messages as fm

    return fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


# --- images -------------------------------------------------------------------------------
def encode_image(image: np.ndarray, encoding: str, jpeg_quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """An 8-bit image as JPEG or PNG bytes."""
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    else:
        raise ValueError(f"image encoding: expected 'jpeg' or 'png', got {encoding!r}")
    if not ok:
        raise ValueError(f"the image could not be encoded as {encoding}")
    return buf.tobytes()


def decode_image(data: bytes, *, reduce: int = 1) -> np.ndarray:
    """JPEG or PNG bytes back to an 8-bit grey image; ``reduce`` 2, 4 or 8 decodes it smaller
    (cheaply, for previews)."""
    flag = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
            8: cv2.IMREAD_REDUCED_GRAYSCALE_8}[int(reduce)]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        raise ValueError("a recorded frame is not a readable image")
    return img


def image_message(camera: str, data: bytes, t_unix: float, encoding: str) -> bytes:
    """foxglove.CompressedImage of one camera's frame, stamped with its capture time."""
    import foxglove.messages as fm

    return fm.CompressedImage(timestamp=_stamp(t_unix), frame_id=T.camera_frame(camera), data=data,
                              format=encoding).encode()


def calibration_message(camera, t_unix: float) -> bytes:
    """foxglove.CameraCalibration of a :class:`model.imaging.camera.Camera` (OpenCV's plumb bob)."""
    import foxglove.messages as fm

    K = np.asarray(camera.K, dtype=float)
    P = np.hstack([K, np.zeros((3, 1))])
    return fm.CameraCalibration(timestamp=_stamp(t_unix), frame_id=T.camera_frame(camera.name),
                                width=int(camera.width), height=int(camera.height), distortion_model="plumb_bob",
                                D=_vec(camera.dist), K=_vec(K), R=_vec(np.eye(3)), P=_vec(P)).encode()


# --- JSON records ---------------------------------------------------------------------------
def servo_record(reading, goal: Any, setpoint: Any) -> dict[str, Any]:
    """A :class:`app.dashboard.interfaces.ServoReading` with the goal and setpoint then."""
    return {"t_monotonic": float(reading.timestamp), "positions_rad": _vec(reading.q),
            "velocities_rad_s": _vec(reading.velocity), "currents_a": _vec(reading.current),
            "temperatures_c": _vec(reading.temperature), "stopped": bool(reading.stopped),
            "stop_reason": str(reading.stop_reason or ""), "goal_rad": _vec(goal), "setpoint_rad": _vec(setpoint)}


def capture_record(capture: int, t_unix: float, t_monotonic: float | None, cameras: Sequence[str],
                   q_measured: Any, encoding: str, sample: dict | None = None) -> dict[str, Any]:
    doc = {"capture": int(capture), "time": float(t_unix),
           "t_monotonic": None if t_monotonic is None else float(t_monotonic), "cameras": list(cameras),
           "q_measured_rad": None if q_measured is None else _vec(q_measured), "encoding": encoding}
    if sample is not None:
        doc["sample"] = sample
    return doc


def truth_record(capture: int, q: Any, force: Any, moment: Any, equilibrium=None) -> dict[str, Any]:
    doc = {"capture": int(capture), "q_rad": _vec(q), "force_n": _vec(force), "moment_nm": _vec(moment)}
    if equilibrium is not None:
        doc.update(platform_position_m=_vec(equilibrium.platform_position),
                   platform_rotation_vector=_vec(equilibrium.platform_rotation_vector),
                   rods_m=np.asarray(equilibrium.rod_points, dtype=float).tolist())
    return doc


def event_record(kind: str, text: str, **extra: Any) -> dict[str, Any]:
    return {"kind": kind, "text": text, **extra}


# --- the 3-D scene --------------------------------------------------------------------------
def transforms_message(model, cameras: Sequence, t_unix: float) -> bytes:
    """foxglove.FrameTransforms: world -> arm_i (x along the arm, y the servo axis), world ->
    platform (the sphere's pose), world -> camera_<name> (OpenCV optical frames)."""
    import foxglove.messages as fm

    stamp = _stamp(t_unix)
    frames: list[tuple[str, np.ndarray, np.ndarray]] = []  # (child frame, origin, rotation)
    A, B = np.asarray(model.arm_A, dtype=float), np.asarray(model.arm_B, dtype=float)
    for i in range(len(A)):
        x = B[i] - A[i]
        x /= max(float(np.linalg.norm(x)), 1e-12)
        phi = math.atan2(A[i][1], A[i][0])
        y = np.array([-math.sin(phi), math.cos(phi), 0.0])
        frames.append((f"arm_{i + 1}", A[i], np.column_stack([x, y, np.cross(x, y)])))
    frames.append(("platform", np.asarray(model.platform_position, dtype=float), np.asarray(model.R_world_platform)))
    for cam in cameras:
        frames.append((T.camera_frame(cam.name), np.asarray(cam.center_world, dtype=float),
                       np.asarray(cam.R_cam_world).T))
    out = [fm.FrameTransform(timestamp=stamp, parent_frame_id=T.WORLD_FRAME, child_frame_id=child,
                             translation=fm.Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])), rotation=q)
           for (child, c, _), q in zip(frames, _quats([R for _, _, R in frames]))]
    return fm.FrameTransforms(transforms=out).encode()


def _strips(polylines: np.ndarray, rgba, thickness: float) -> list:
    import foxglove.messages as fm

    return [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=thickness, scale_invariant=False,
                             points=[fm.Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in rod],
                             color=_color(rgba)) for rod in np.asarray(polylines, dtype=float)]


def scene_message(model, t_unix: float, *, platform_radius: float, estimate_rods: np.ndarray | None = None,
                  force: np.ndarray | None = None, force_label: str = "") -> bytes:
    """foxglove.SceneUpdate in the world frame: the rods as line strips, the arms, the sphere,
    the estimate's rods (the ghost) and the force arrow at the sphere's centre."""
    import foxglove.messages as fm

    stamp = _stamp(t_unix)
    A, B = np.asarray(model.arm_A, dtype=float), np.asarray(model.arm_B, dtype=float)
    p = np.asarray(model.platform_position, dtype=float)
    arms = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.004, color=_color(ARM_RGBA),
                            points=[fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                                    for a, b in zip(A, B) for v in (a, b)])
    sphere = fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=p[0], y=p[1], z=p[2]),
                                             orientation=fm.Quaternion(w=1.0)),
                                size=fm.Vector3(x=2 * platform_radius, y=2 * platform_radius, z=2 * platform_radius),
                                color=_color(SPHERE_RGBA))
    entities = [fm.SceneEntity(timestamp=stamp, frame_id=T.WORLD_FRAME, id="robot",
                               lines=_strips(model.rod_points, ROD_RGBA, 0.0015) + [arms], spheres=[sphere])]
    deletions = []
    if estimate_rods is not None:
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id=T.WORLD_FRAME, id="estimate",
                                       lines=_strips(estimate_rods, GHOST_RGBA, 0.0008)))
    else:
        deletions.append(fm.SceneEntityDeletion(timestamp=stamp, type=fm.SceneEntityDeletionType.MatchingId,
                                                id="estimate"))
    f = None if force is None else np.asarray(force, dtype=float)
    if f is not None and np.all(np.isfinite(f)) and float(np.linalg.norm(f)) > 0:
        norm = float(np.linalg.norm(f))
        length = min(FORCE_SCALE_M_PER_N * norm, FORCE_ARROW_MAX_M)
        u = f / norm
        # the arrow points along its pose's +x: turn +x onto the force's direction
        rot, _ = Rotation.align_vectors([u], [[1.0, 0.0, 0.0]])
        x, y, z, w = rot.as_quat()
        pose = fm.Pose(position=fm.Vector3(x=p[0], y=p[1], z=p[2]),
                       orientation=fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))
        head = min(0.006, 0.5 * length)
        arrow = fm.ArrowPrimitive(pose=pose, shaft_length=max(length - head, 0.0), shaft_diameter=0.0024,
                                  head_length=head, head_diameter=0.006, color=_color(FORCE_RGBA))
        tip = p + u * length
        text = fm.TextPrimitive(pose=fm.Pose(position=fm.Vector3(x=tip[0] + 0.004, y=tip[1], z=tip[2]),
                                             orientation=fm.Quaternion(w=1.0)),
                                billboard=True, font_size=14.0, scale_invariant=True, color=_color(FORCE_RGBA),
                                text=force_label)
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id=T.WORLD_FRAME, id="force", arrows=[arrow],
                                       texts=[text]))
    else:
        deletions.append(fm.SceneEntityDeletion(timestamp=stamp, type=fm.SceneEntityDeletionType.MatchingId,
                                                id="force"))
    return fm.SceneUpdate(deletions=deletions, entities=entities).encode()
