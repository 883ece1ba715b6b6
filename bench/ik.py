"""``trirod bench ik``: inverse kinematics and vision-corrected positioning.

Figures (medians unless said otherwise, seconds and metres):
- warm: a random walk of the target (0.2 mm sigma per axis and step) and of the load (2 mN
  sigma), each IK warm-started from the previous result; without the safety rule (the solve
  alone, comparable with ``bench solver``'s warm forward solve) and with it;
- cold: targets on a grid of the workspace (the images of an 8 x 8 x 8 joint grid, off the
  cold-start table's nodes) and at random joints under random loads up to 1 N, each from
  scratch (the workspace table built once per configuration, its time reported apart);
  success rate over the reachable targets (those whose own equilibrium passes the safety
  rule; the others must be answered 'outside_safe_region'), the joints recovered, and the
  model accuracy of the reached point: an independent cold forward solve at the IK joints
  against the target; the discretization error of that point (forward solve with 4x the
  rod nodes) for scale;
- targets outside the workspace or the safe region: outcome and time;
- several solutions: every distinct solution from seeds spread over the joint box, at
  targets over the workspace, and the sign of det(dp/dq) over a 13^3 joint grid;
- straight-line Cartesian paths: time per checked 0.5 mm step;
- the mismatched twin: the sphere's *true* position error after the open-loop IK and after
  the vision-corrected loop (sphere located in the images, goal corrected, at most 3
  corrections), with the nominal model and cameras (uncalibrated), with the model and
  cameras calibrated from images (``calibrate_model``, as ``bench estimation`` does), with
  the cameras registered to the robot by a board on the reference fixture (``trirod
  calibrate cameras`` on rendered board views; the model calibration then keeps their poses),
  once with the board exactly on the fixture and once placed within FIXTURE_TOLERANCE; and, to
  separate the loop from the cameras' calibration, with the twin's true cameras. The twin's
  servos reach goals to one tick (0.088 deg, 0.06 to 0.1 mm at the sphere) and the loop picks
  the tick lattice's best corner (``joint_step``);
- a same-run baseline: the warm forward solve (``solve(..., initial=previous)``).
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
import time
from typing import Any

import cv2
import numpy as np

from model import (
    DEFAULT_CONFIG,
    IKOptions,
    SolverOptions,
    load_config,
    plan_line,
    solve,
    solve_ik,
)
from model.errors import NotConverged
from model.estimation import calibrate_model, measure_sphere, position_with_feedback
from model.imaging.board_render import render_board_view, session_poses
from model.imaging.boards import CharucoBoard, detect_board
from model.imaging.calibration import DEFAULT_FIXTURE, calibrate_from_detections
from model.imaging.twin import Optics
from model.imaging.twin import make_twin, twin_equilibrium, twin_images
from model.mechanics.ik import (  # the one safety rule the IK applies
    _safety,
    workspace_table,
)

from .common import machine_info, summary

G = 9.81
SERVO_STEP_RAD = 2.0 * math.pi / 4096
"""The twin's servos, as an XM430's, reach joint angles in steps of one tick (0.088 deg)."""
FIXTURE_TOLERANCE = {"position_m": 0.02e-3, "rotation_rad": math.radians(0.02)}
"""How far the real board may sit from the fixture's nominal pose, per axis: a plate located
by two dowel pins 60 mm apart in reamed holes (0.01 to 0.02 mm of play each)."""
CALIB_Q_DEG = ((0, 0, 0), (25, 5, 15), (10, 30, 20), (35, 20, 5), (15, 15, 40))
CALIB_LOAD_Q_DEG = ((25, 5, 15), (10, 30, 20), (35, 20, 5))
CALIB_MASS_G = 50.0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stats(xs) -> dict[str, float]:
    a = np.asarray(list(xs), float)
    if a.size == 0:
        return {"median": math.nan, "max": math.nan, "n": 0}
    return {"median": float(np.median(a)), "mean": float(a.mean()), "max": float(a.max()), "min": float(a.min()),
            "n": int(a.size)}


def _warm(cfg, rng, n: int, safety: bool) -> dict[str, Any]:
    opts = IKOptions(check_safety=safety)
    p = np.asarray(solve(cfg, np.radians([40.0, 40.0, 40.0])).platform_position)
    F = np.zeros(3)
    prev = solve_ik(cfg, p, F, options=opts)
    times, ok, its = [], 0, []
    for _ in range(n):
        p_new = p + rng.normal(0.0, 0.2e-3, 3)
        F_new = np.clip(F + rng.normal(0.0, 0.002, 3), -0.5, 0.5)
        r = solve_ik(cfg, p_new, F_new, initial=prev, options=opts)
        times.append(r.solve_time_s)
        its.append(r.iterations)
        if r.reachable:
            ok += 1
            p, F, prev = p_new, F_new, r
        # else: the walk stepped out of the workspace; step again from the last point
    return {**summary(times), "reached_rate": ok / n, "steps": n, "iterations_median": float(np.median(its)),
            "step_sigma_m": 0.2e-3, "force_step_sigma_n": 0.002, "safety_rule_checked": safety}


def _cold_case(cfg, q, F, fine_opts, with_fine: bool) -> dict[str, Any]:
    eq = solve(cfg, q, F).require_converged()
    target = np.asarray(eq.platform_position)
    r = solve_ik(cfg, target, F)
    out = {"time": r.solve_time_s, "reached": bool(r.reachable), "status": r.status,
           "reachable": _safety(eq)[0]}  # the target's own equilibrium is safe: it must be reached
    if r.equilibrium is not None:
        fwd = solve(cfg, r.q, F)  # independent cold forward solve at the IK joints
        out["forward_error"] = float(np.linalg.norm(np.asarray(fwd.platform_position) - target))
        out["joint_error"] = float(np.max(np.abs(r.q - q)))
        if with_fine:
            fine = solve(cfg, r.q, F, options=fine_opts)
            out["discretization"] = float(np.linalg.norm(np.asarray(fine.platform_position) - target))
    return out


def _cold(cfg, rng, quick: bool) -> dict[str, Any]:
    fine_opts = SolverOptions(n_steps=4 * SolverOptions().n_steps)
    n = 4 if quick else 8
    g = np.radians(np.linspace(1.0, 89.0, n))
    grid = [_cold_case(cfg, np.array(q), np.zeros(3), fine_opts, k % 4 == 0)
            for k, q in enumerate(itertools.product(g, g, g))]
    n_loaded = 30 if quick else 200
    loaded = []
    for k in range(n_loaded):
        q = rng.uniform(cfg.joint_min, cfg.joint_max, 3)
        d = rng.normal(size=3)
        F = d / np.linalg.norm(d) * rng.uniform(0.0, 1.0)
        loaded.append(_cold_case(cfg, q, F, fine_opts, k % 4 == 0))

    def fold(cases, label):
        reached = [c for c in cases if c["reached"]]
        reachable = [c for c in cases if c["reachable"]]
        unsafe = [c for c in cases if not c["reachable"]]
        return {
            **summary([c["time"] for c in cases]), "targets": label, "reachable_targets": len(reachable),
            "reached_rate": sum(c["reached"] for c in reachable) / max(len(reachable), 1),
            "unsafe_targets": len(unsafe),
            "unsafe_targets_answered_outside_safe_region": sum(c["status"] == "outside_safe_region" for c in unsafe),
            "forward_error_max_m": max((c["forward_error"] for c in reached), default=math.nan),
            "forward_error_median_m": float(np.median([c["forward_error"] for c in reached])) if reached else math.nan,
            "joint_error_max_rad": max((c["joint_error"] for c in reached), default=math.nan),
            "discretization_error_max_m": max((c["discretization"] for c in reached if "discretization" in c),
                                              default=math.nan),
        }

    return {"grid": fold(grid, f"images of a {n}x{n}x{n} joint grid over [1, 89] deg, no load"),
            "loaded": fold(loaded, f"{n_loaded} random joints, random |F| <= 1 N")}


def _unreachable(cfg) -> list[dict[str, Any]]:
    out = []
    cases = [("above the standstill", cfg, (0.0, 0.0, 0.20)), ("lateral, out of reach", cfg, (0.09, 0.02, 0.11)),
             ("below the lowest point", cfg, (0.0, 0.0, 0.05))]
    pc = load_config("parallel-clamps")
    bad = solve(pc, np.radians([60.0, 0.0, 60.0]))
    cases.append(("over the stress limit (parallel-clamps robot)", pc, tuple(bad.platform_position)))
    for label, c, p in cases:
        workspace_table(c)
        r = solve_ik(c, p)
        out.append({"case": label, "target_m": list(map(float, p)), "status": r.status, "reachable": r.reachable,
                    "success": r.success, "distance_m": r.position_error, "time_s": r.solve_time_s,
                    "max_bending_stress_pa": r.equilibrium.max_bending_stress if r.equilibrium else None})
    return out


def _solutions(cfg, quick: bool) -> dict[str, Any]:
    table = workspace_table(cfg, points=9 if quick else 13)
    det = table.det_dpdq
    opts = IKOptions(search_solutions=True, check_safety=False)
    n = 3 if quick else 5
    g = np.radians(np.linspace(3.0, 87.0, n))
    counts, times = [], []
    for q in itertools.product(g, g, g):
        for F in ((0.0, 0.0, 0.0), (0.3, -0.2, -0.6)):
            target = solve(cfg, q, F).platform_position
            r = solve_ik(cfg, target, F, options=opts)
            counts.append(len(r.solutions))
            times.append(r.solve_time_s)
    return {"targets": len(counts), "distinct_solutions_histogram": np.bincount(counts).tolist(),
            "search_time_median_s": float(np.median(times)),
            "det_dpdq_grid": f"{round(len(det) ** (1 / 3))}^3 joint grid", "det_dpdq_min": float(det.min()),
            "det_dpdq_max": float(det.max()), "det_dpdq_sign_constant": bool(np.all(det < 0) or np.all(det > 0))}


def _paths(cfg, quick: bool) -> dict[str, Any]:
    start = solve(cfg, np.radians([30.0, 30.0, 30.0]))
    goals = [np.asarray(start.platform_position) + d for d in
             (np.array([0.02, 0.0, 0.0]), np.array([0.0, -0.015, -0.01]), np.array([-0.01, 0.01, 0.005]))]
    per_step, ok = [], 0
    for gl in goals[: 1 if quick else 3]:
        path = plan_line(cfg, start, gl)
        ok += path.ok
        per_step.append(path.solve_time_s / len(path.points))
    return {"paths": len(per_step), "ok": ok, "time_per_step_median_s": float(np.median(per_step)),
            "max_step_m": 0.5e-3}


# --- the twin ---------------------------------------------------------------------------


def _calibration_images(twin, quick: bool):
    cq = CALIB_Q_DEG[:3] if quick else CALIB_Q_DEG
    lq = CALIB_LOAD_Q_DEG[:2] if quick else CALIB_LOAD_Q_DEG
    frames = [(twin_images(twin, np.radians(q), rng=1000 + i), np.radians(q)) for i, q in enumerate(cq)]
    fc = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * G])
    pairs = [(twin_images(twin, np.radians(q), rng=2000 + i), twin_images(twin, np.radians(q), fc, rng=3000 + i),
              np.radians(q), fc) for i, q in enumerate(lq)]
    return frames, pairs


def _register_cameras(twin, seed: int, fixture_error: bool):
    """The twin's cameras calibrated with a printed ChArUco board as ``trirod calibrate
    cameras`` does: 20 views, the first on the reference fixture, which defines the robot's
    frame (docs/calibration.md). ``fixture_error``: the real board sits off the fixture's
    nominal pose by a draw within FIXTURE_TOLERANCE (the calibration assumes the nominal one).
    Returns the cameras and their pose errors against the truth."""
    rng = np.random.default_rng([seed, 1717, int(fixture_error)])
    board = CharucoBoard()
    fixture = DEFAULT_FIXTURE
    R0, t0 = fixture.R_world_board, fixture.t_world_board(board)
    if fixture_error:  # a rigid error of the board about its centre, in the world frame
        dR, _ = cv2.Rodrigues(rng.uniform(-1, 1, 3) * FIXTURE_TOLERANCE["rotation_rad"])
        c = np.asarray(fixture.center, float)
        R0 = dR @ R0
        t0 = dR @ (t0 - c) + c + rng.uniform(-1, 1, 3) * FIXTURE_TOLERANCE["position_m"]
    cams = list(twin.cameras)
    poses = session_poses(cams, board, 20, rng, partial_edges=True, first=(R0, t0))
    dets = []
    for cam in cams:
        optics = Optics(blur_sigma=float(rng.uniform(0.8, 1.3)))
        dets.append([detect_board(render_board_view(cam, board, R, t, optics=optics, rng=rng), board)
                     for R, t in poses])
    got, _ = calibrate_from_detections(dets, board, fixture, names=[c.name for c in cams])
    errs = []
    for g, c in zip(got, cams):
        rv, _ = cv2.Rodrigues(g.R_cam_world @ c.R_cam_world.T)
        errs.append({"rotation_deg": math.degrees(float(np.linalg.norm(rv))),
                     "centre_mm": 1e3 * float(np.linalg.norm(g.center_world - c.center_world))})
    return list(got), errs


def _loop_on_twin(twin, model_cfg, cams, target, F, noise_seed: int) -> dict[str, Any]:
    state: dict[str, Any] = {"n": 0}

    def move_to(q):  # the servos go to the nearest tick of any goal
        q = np.round(np.asarray(q, float) / SERVO_STEP_RAD) * SERVO_STEP_RAD
        state["q"] = q
        state["true_eq"] = twin_equilibrium(twin, q, F)

    def observe():
        state["n"] += 1
        q = state["q"]
        ims = twin_images(twin, q, F, rng=noise_seed + state["n"], equilibrium=state["true_eq"])
        est = measure_sphere(ims, cams, solve(model_cfg, q, F).require_converged())
        if not est.reliable:
            raise NotConverged(est.message)
        return est.position

    r = position_with_feedback(model_cfg, target, move_to, observe, force=F, joint_step=SERVO_STEP_RAD)
    true_err = [float(np.linalg.norm(twin_equilibrium(twin, s.q, F).platform_position - target)) for s in r.steps]
    return {"success": r.success, "message": r.message, "corrections": r.corrections,
            "true_error_open_loop_m": true_err[0] if true_err else math.nan,
            "true_error_final_m": true_err[-1] if true_err else math.nan,
            "true_error_per_move_m": true_err, "measured_error_per_move_m": [s.error for s in r.steps],
            "time_s": r.time_s}


def _twin(seed: int, quick: bool) -> dict[str, Any]:
    twin = make_twin(seed)
    rng = np.random.default_rng([seed, 1616])
    t0 = time.perf_counter()
    frames, pairs = _calibration_images(twin, quick)
    cal = calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG)
    _log(f"seed {seed}: calibrated in {time.perf_counter() - t0:.1f} s (offset errors "
         f"{np.round(cal.joint_offsets_deg - np.degrees(twin.config.joint_offsets), 3).tolist()} deg)")
    cases = {"uncalibrated": (DEFAULT_CONFIG, list(twin.nominal_cameras)),
             "calibrated": (cal.config, list(cal.cameras))}
    registration = {}
    for name, fixture_error in (("registered", False), ("registered_fixture_tolerance", True)):
        t0 = time.perf_counter()
        reg_cams, errs = _register_cameras(twin, seed, fixture_error)
        # the model calibration keeps registered poses (what the dashboard and the CLI do by default)
        reg_cal = calibrate_model(frames, pairs, reg_cams, DEFAULT_CONFIG, refine_cameras=False)
        cases[name] = (reg_cal.config, reg_cams)
        registration[name] = {"camera_errors": errs, "time_s": time.perf_counter() - t0}
        _log(f"seed {seed}: {name}: cameras off by " + ", ".join(
            f"{e['rotation_deg']:.4f} deg / {e['centre_mm']:.3f} mm" for e in errs))
    cases["exact_cameras"] = (DEFAULT_CONFIG, list(twin.cameras))
    n_targets = 2 if quick else 5
    runs = {k: [] for k in cases}
    for t in range(n_targets):
        q = np.radians(rng.uniform(10.0, 70.0, 3))
        F = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * G]) if t == n_targets - 1 else np.zeros(3)
        target = np.asarray(solve(DEFAULT_CONFIG, q, F).platform_position)
        for name, (mcfg, cams) in cases.items():
            out = _loop_on_twin(twin, mcfg, cams, target, F, 100_000 * seed + 1000 * t)
            out["target_m"] = target.tolist()
            out["force_n"] = F.tolist()
            runs[name].append(out)
            _log(f"seed {seed} target {t + 1}/{n_targets} {name}: true error open loop "
                 f"{out['true_error_open_loop_m'] * 1e3:.3f} mm, after {out['corrections']} corrections "
                 f"{out['true_error_final_m'] * 1e3:.3f} mm ({out['message']})")
    return {"seed": seed, "runs": runs, "registration": registration,
            "calibration": {"joint_offset_error_deg": (cal.joint_offsets_deg
                                                       - np.degrees(twin.config.joint_offsets)).tolist(),
                            "stiffness_scale": cal.stiffness_scale,
                            "true_ei_ratio": twin.config.bending_stiffness / DEFAULT_CONFIG.bending_stiffness}}


def _twin_summary(seeds: list[dict]) -> dict[str, Any]:
    out = {}
    for name in seeds[0]["runs"]:
        rs = [r for s in seeds for r in s["runs"][name]]
        fin = [r["true_error_final_m"] for r in rs]
        out[name] = {
            "true_error_open_loop_m": _stats(r["true_error_open_loop_m"] for r in rs),
            "true_error_corrected_m": _stats(fin),
            "within_0.1mm_rate": float(np.mean([e <= 1e-4 for e in fin])),
            "loop_converged_rate": float(np.mean([r["success"] for r in rs])),
            "corrections_median": float(statistics.median(r["corrections"] for r in rs)),
            "corrections_max": int(max(r["corrections"] for r in rs)),
            "measured_error_final_median_m": float(np.median([r["measured_error_per_move_m"][-1] for r in rs])),
        }
    return out


def run(args: argparse.Namespace) -> dict:
    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))
    rng = np.random.default_rng(seed)
    cfg = DEFAULT_CONFIG
    t_start = time.perf_counter()
    solve(cfg, np.zeros(3))
    t0 = time.perf_counter()
    table = workspace_table(cfg)
    table_s = time.perf_counter() - t0
    solve_ik(cfg, table.p[100])  # compile / load every kernel once

    # baseline: warm forward solves of a random walk in q
    q = np.radians([30.0, 30.0, 30.0])
    prev = solve(cfg, q)
    base = []
    for _ in range(200 if quick else 1000):
        q = np.clip(q + rng.normal(0.0, math.radians(0.1), 3), 0.05, math.radians(85.0))
        prev = solve(cfg, q, initial=prev)
        base.append(prev.solve_time_s)
    _log("baseline done")
    warm = _warm(cfg, rng, 300 if quick else 3000, safety=False)
    warm_safe = _warm(cfg, rng, 50 if quick else 300, safety=True)
    _log(f"warm: {warm['median_s'] * 1e3:.3f} ms ({warm_safe['median_s'] * 1e3:.3f} ms with the safety rule)")
    cold = _cold(cfg, rng, quick)
    _log(f"cold: grid {cold['grid']['median_s'] * 1e3:.2f} ms, reached {cold['grid']['reached_rate']:.3f}; "
         f"loaded {cold['loaded']['median_s'] * 1e3:.2f} ms, reached {cold['loaded']['reached_rate']:.3f}")
    unreachable = _unreachable(cfg)
    sols = _solutions(cfg, quick)
    _log(f"solutions: {sols['distinct_solutions_histogram']} (count of targets with 0, 1, 2 ... solutions)")
    paths = _paths(cfg, quick)
    seeds = [seed] if quick else [seed, seed + 1, seed + 2]
    twin_runs = [_twin(s, quick) for s in seeds]
    twin = _twin_summary(twin_runs)
    for name, d in twin.items():
        _log(f"twin {name}: true error open loop {d['true_error_open_loop_m']['median'] * 1e3:.3f} mm, corrected "
             f"{d['true_error_corrected_m']['median'] * 1e3:.3f} mm median (max "
             f"{d['true_error_corrected_m']['max'] * 1e3:.3f}), within 0.1 mm {d['within_0.1mm_rate']:.2f}, "
             f"{d['corrections_median']:.0f} corrections")
    return {
        "benchmark": "ik",
        "quick": quick,
        "machine": machine_info(),
        "points_per_rod": SolverOptions().n_steps + 1,
        "baseline_warm_forward_solve_s": summary(base),
        "workspace_table": {"points": len(table.q), "build_time_s": table_s},
        "warm": warm,
        "warm_with_safety_rule": warm_safe,
        "warm_over_baseline": warm["median_s"] / float(np.median(base)),
        "cold": cold,
        "unreachable": unreachable,
        "solutions": sols,
        "cartesian_paths": paths,
        "twin": {"summary": twin, "seeds": twin_runs,
                 "registration_camera_errors": {
                     name: {"rotation_deg_max": max(e["rotation_deg"] for r in twin_runs
                                                    for e in r["registration"][name]["camera_errors"]),
                            "centre_mm_max": max(e["centre_mm"] for r in twin_runs
                                                 for e in r["registration"][name]["camera_errors"])}
                     for name in twin_runs[0]["registration"]},
                 "fixture_tolerance": {"position_m": FIXTURE_TOLERANCE["position_m"],
                                       "rotation_deg": math.degrees(FIXTURE_TOLERANCE["rotation_rad"])},
                 "note": "true error: the twin's real sphere against the target; 'registered': cameras from a "
                         "board calibration whose reference view is on the fixture (model calibrated with those "
                         "poses kept), 'registered_fixture_tolerance': the board off the fixture's nominal pose "
                         "within the tolerance; 'exact_cameras' uses the twin's true camera poses (separates the "
                         "loop from the cameras' calibration)"},
        "time_s": time.perf_counter() - t_start,
        "targets": {"warm_median_s": 5e-4, "cold_median_s": 1e-2, "cold_reached_rate": 1.0,
                    "forward_error_max_m": 1e-6, "twin_corrected_true_error_m": 1e-4, "twin_corrections_max": 3},
    }
