"""Does each camera see the robot? A check of a camera calibration against the robot model.

A calibration can be well-formed and still impossible: a camera behind the robot, a
translation of 1e9 m, a pose from another setup. Such a file would be saved and then break
every estimate (OpenCV asserts on points behind the camera). The check projects a few points
the robot always has (the servo pivots, the arm tips and the sphere at standstill and at the
far end of the joint box) and asks that all be in front of every camera at a plausible
distance, and that the sphere at standstill lies inside every camera's image.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import ConfigError
from ..mechanics.config import RobotConfig
from ..mechanics.geometry import arm_geometry
from ..mechanics.solver import solve
from .camera import Camera

MIN_DEPTH_M = 0.02
"""Nearer than this the robot cannot be in focus (nor fit in a view)."""
MAX_DEPTH_M = 10.0
"""Farther than this the robot (a 0.2 m object) is a few pixels in any camera."""


def robot_landmarks(config: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """(points that must be in front of every camera (n, 3), the sphere at standstill (3,)) [m]."""
    points = []
    standstill = None
    for q in (np.zeros(3), np.full(3, np.pi / 2)):
        A, B = arm_geometry(config, q)
        points.extend([*A, *B])
        eq = solve(config, q)
        if eq.converged:
            points.append(eq.platform_position)
            if standstill is None:
                standstill = eq.platform_position
    if standstill is None:  # a configuration whose standstill does not solve: its arm tips' centre
        standstill = np.mean(arm_geometry(config, np.zeros(3))[1], axis=0)
    return np.asarray(points, dtype=np.float64), np.asarray(standstill, dtype=np.float64)


def robot_view_problems(cameras: Sequence[Camera], config: RobotConfig) -> list[str]:
    """What is wrong with each camera's view of the robot (empty: every camera sees it)."""
    points, sphere = robot_landmarks(config)
    problems: list[str] = []
    for cam in cameras:
        depth = cam.depth(points)
        if not np.all(np.isfinite(depth)) or depth.min() <= MIN_DEPTH_M:
            behind = int(np.sum(~(depth > MIN_DEPTH_M)))
            problems.append(f"camera {cam.name}: {behind} of the robot's {len(points)} landmarks are behind it "
                            f"or nearer than {MIN_DEPTH_M * 100:.0f} cm (is the pose of another setup, or inverted?)")
            continue
        if depth.max() > MAX_DEPTH_M:
            problems.append(f"camera {cam.name}: the robot is {depth.max():.3g} m away (more than {MAX_DEPTH_M:g} m: "
                            "is tvec in metres?)")
            continue
        u, v = cam.project(sphere[None])[0]
        w, h = cam.size
        if not (np.isfinite(u) and np.isfinite(v) and 0 <= u < w and 0 <= v < h):
            problems.append(f"camera {cam.name}: the sphere at standstill projects to ({u:.0f}, {v:.0f}) px, "
                            f"outside its {w} x {h} image")
    return problems


def check_cameras_see_robot(cameras: Sequence[Camera], config: RobotConfig) -> None:
    """:class:`ConfigError` naming each camera that does not see the robot."""
    problems = robot_view_problems(cameras, config)
    if problems:
        raise ConfigError("the calibration does not see the robot: " + "; ".join(problems))
