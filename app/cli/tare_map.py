"""``trirod tare-map``: survey the model's mismatch over the joints on a running dashboard.

``survey`` moves the unloaded robot over a grid of joints (``model.estimation.tare_map.
survey_joints``: around the present joints by ``--span-deg``, or over ``--box-deg``), estimates
the untared force at each pose through the API and hands the points to the server
(``PUT /api/tare-map``), which fits the map and tares untared vision with it from then on
(``docs/teleop.md``). ``show`` prints the map in use, ``clear`` stops using it. The robot must
be unloaded and free to move over the grid: the survey's moves go through the server's safety
rule like every other goal.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.errors import InvalidRequest, TriRodError

from .record import ApiClient

SETTLE_TIMEOUT_S = 20.0
AT_GOAL_DEG = 0.2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tare-map", help="survey the model's mismatch over the joints (the tare at every pose)",
                       description="Survey the unloaded robot's untared force over a grid of joints on a running "
                                   "dashboard and make it the server's tare map; show it; clear it.")
    p.add_argument("action", choices=("survey", "show", "clear"))
    p.add_argument("--url", default="http://127.0.0.1:8080", help="the dashboard (default http://127.0.0.1:8080)")
    p.add_argument("--token", default=None, help="the server's token (or $TRIROD_TOKEN)")
    p.add_argument("--per-axis", type=int, default=3, help="poses per joint: the grid has N^3 (default 3)")
    p.add_argument("--span-deg", type=float, default=8.0,
                   help="the grid's half-width about the present joints [deg] (default 8)")
    p.add_argument("--box-deg", type=float, nargs=6, default=None, metavar=("LO1", "LO2", "LO3", "HI1", "HI2", "HI3"),
                   help="the grid's joint box [deg] instead of --span-deg")
    p.add_argument("-o", "--output", default=None, help="also write the survey's points (JSON)")
    p.set_defaults(func=_run)


def survey(api: ApiClient, joints: np.ndarray, log: Callable[[str], None] = lambda _s: None) -> list[dict]:
    """At each row of ``joints`` [rad]: move there, wait for the robot to stand still, estimate
    the untared force at the present joints; the points ``PUT /api/tare-map`` takes."""
    points = []
    for k, q in enumerate(np.asarray(joints, dtype=float)):
        api.call("PUT", "/api/joints", json={"q_rad": [float(x) for x in q]})
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while True:
            st = api.call("GET", "/api/state").json()["joints"]
            if not st["moving"] and np.max(np.abs(np.subtract(st["present_deg"], np.degrees(q)))) <= AT_GOAL_DEG:
                break
            if time.monotonic() > deadline:
                raise TriRodError(f"pose {k + 1}: the robot did not reach {np.round(np.degrees(q), 2).tolist()} deg")
            time.sleep(0.05)
        run = api.call("POST", "/api/estimations", json={"kind": "force", "options": {"tare": False}}).json()
        while run["status"] not in ("done", "failed", "cancelled"):
            time.sleep(0.1)
            run = api.call("GET", f"/api/estimations/{run['id']}").json()
        result = run.get("result")
        if run["status"] != "done" or result is None or result.get("force_n") is None:
            raise TriRodError(f"pose {k + 1}: the untared estimate {run['status']}: {run.get('message', '')}")
        points.append({"q_rad": result["q_rad"], "force_n": result["force_n"]})
        log(f"  pose {k + 1}/{len(joints)} at {np.round(np.degrees(result['q_rad']), 2).tolist()} deg: "
            f"{np.round(np.multiply(result['force_n'], 1e3), 1).tolist()} mN")
    return points


def grid_about(api: ApiClient, span_deg: float, per_axis: int) -> np.ndarray:
    """The survey grid about the present joints, held inside each joint's safe band there (the
    server's safety rule still judges every move)."""
    from model.estimation.tare_map import survey_joints

    joints = api.call("GET", "/api/state").json()["joints"]
    q0 = np.radians(joints["present_deg"])
    band = np.array(joints["safe_band_rad"], dtype=float)
    lo = np.maximum(q0 - np.radians(span_deg), band[:, 0])
    hi = np.minimum(q0 + np.radians(span_deg), band[:, 1])
    return survey_joints(lo, hi, per_axis)


def _run(args: argparse.Namespace) -> int:
    from model.estimation.tare_map import survey_joints

    api = ApiClient(args.url, args.token or os.environ.get("TRIROD_TOKEN"))
    if args.action == "show":
        print(json.dumps(api.call("GET", "/api/tare-map").json(), indent=1))
        return 0
    if args.action == "clear":
        api.call("DELETE", "/api/tare-map")
        print("trirod tare-map: the server no longer tares untared vision by a map")
        return 0
    if not (2 <= args.per_axis <= 8):
        raise InvalidRequest(f"--per-axis: 2 to 8, got {args.per_axis}")
    if args.box_deg is not None:
        b = np.radians(args.box_deg)
        joints = survey_joints(b[:3], b[3:], args.per_axis)
    else:
        if not (0 < args.span_deg <= 45):
            raise InvalidRequest(f"--span-deg: (0, 45] deg, got {args.span_deg}")
        joints = grid_about(api, args.span_deg, args.per_axis)
    out = Path(args.output) if args.output else None
    if out is not None and out.exists():
        raise InvalidRequest(f"-o: {out} exists")
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    log(f"trirod tare-map: surveying {len(joints)} poses on {args.url} (the robot unloaded) ...")
    points = survey(api, joints, log)
    body = {"points": points, "source": f"trirod tare-map survey, {len(points)} poses"}
    if out is not None:
        out.write_text(json.dumps(body, indent=1) + "\n", encoding="utf-8")
    kept = api.call("PUT", "/api/tare-map", json=body).json()
    print(json.dumps(kept, indent=1))
    return 0
