"""``trirod bench solver``: warm and cold solve times, success rate, discretization error.

Figures (medians over repeats, seconds):
- warm: a random walk of small steps in q (0.1 deg sigma) and in force (2 mN sigma), each
  solve warm-started from the previous equilibrium;
- cold: every point of an 8 x 8 x 8 grid over the joint box from scratch (the cached
  reference equilibrium excepted, built once per configuration);
- success rate over that grid and over random loaded configurations (|F| <= 1 N);
- platform position error against a 4x finer discretization;
- a same-run baseline: the time of one kernel assembly (residual and Jacobian), so
  figures from different machines can be compared by their ratio;
- where a warm solve's time goes (the compiled warm start, one residual, the Python around it);
- case ``till``: John Till's optimised C++ example (ContinuumRobotExamples,
  01_Statics/03_CSG_IK_Speedup/Cpp_5: 6 rods x 39 RK4 steps, Levenberg-Marquardt with
  finite differences), timed in the same run when its binary is given by the environment
  variable ``TRIROD_TILL_BINARY`` (it is built outside the project; nothing of it is shipped).
  Both are reported per solve and per rod-step (solve time / (rods x steps)).
"""

from __future__ import annotations

import argparse
import itertools
import os
import re
import subprocess
import time

import numpy as np

from model import DEFAULT_CONFIG, SolverOptions, solve
from model.mechanics import _shooting as _solver

from .common import machine_info, summary

CASES = ("solver", "till")
TILL_ENV = "TRIROD_TILL_BINARY"
TILL_RODS, TILL_STEPS, TILL_SOLVES = 6, 39, 50000
"""Cpp_5's problem and loop: 6 rods of 39 RK4 steps, 50000 warm solves along a path."""


def _till(repeats: int) -> dict:
    """Run Till's binary ``repeats`` times; its own clock (std::clock over 50000 solves)."""
    path = os.environ.get(TILL_ENV, "")
    if not path or not os.access(path, os.X_OK):
        return {"present": False, "note": f"set {TILL_ENV} to the built Cpp_5 binary to time it in this run"}
    per_solve = []
    for _ in range(repeats):
        out = subprocess.run([path], capture_output=True, text=True, timeout=600, check=True).stdout
        m = re.search(r"Time ela\w*:\s*([0-9.eE+-]+)s", out)
        if m is None:
            return {"present": True, "error": f"unexpected output: {out[:200]!r}"}
        per_solve.append(float(m.group(1)) / TILL_SOLVES)
    med = float(np.median(per_solve))
    return {"present": True, "binary": path, "solves_per_run": TILL_SOLVES, "runs": repeats,
            "mean_solve_s_per_run": per_solve, "solve_s": med,
            "rods": TILL_RODS, "steps_per_rod": TILL_STEPS, "rod_step_s": med / (TILL_RODS * TILL_STEPS)}


def _warm_breakdown(cfg, opts, prev_next: list) -> dict:
    """Median time of the parts of a warm solve, over recorded (previous, q, F) steps."""
    from model.mechanics import solver as _sv

    t_kernel, t_res, t_total = [], [], []
    for prev, q, F in prev_next:
        work = _solver._Work.new(opts.n_steps)
        t0 = time.perf_counter()
        _sv._warm(cfg, opts, q, F, np.zeros(3), prev, work)
        t_kernel.append(time.perf_counter() - t0)
        prob = _solver._problem(cfg, q, F, np.zeros(3))
        x, R = np.array(prev.x), np.array(prev.R_world_platform)
        t0 = time.perf_counter()
        _solver._assemble(prob, x, R, work, jacobian=False)
        t_res.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        solve(cfg, q, F, initial=prev)
        t_total.append(time.perf_counter() - t0)
    k, r, t = (float(np.median(v)) for v in (t_kernel, t_res, t_total))
    return {"solve_s": t, "warm_start_call_s": k, "one_residual_s": r,
            "python_around_s": t - k}


def run(args: argparse.Namespace) -> dict:
    cases = list(getattr(args, "case", None) or CASES)
    out: dict = {"benchmark": "solver", "machine": machine_info(), "load_average": list(os.getloadavg())}
    repeats = 1 if args.quick else 3
    if "till" in cases:
        out["till_before"] = _till(repeats)
    if "solver" in cases:
        out.update(_solver_case(args))
    if "till" in cases:
        out["till_after"] = _till(repeats)
        runs = [r for r in (out["till_before"], out["till_after"]) if r.get("solve_s")]
        if runs and "warm" in out:
            till = float(np.median([r["solve_s"] for r in runs]))
            ours_step = out["warm"]["rod_step_s"]
            out["till"] = {"solve_s": till, "rod_step_s": till / (TILL_RODS * TILL_STEPS),
                           "ours_warm_rod_step_s": ours_step,
                           "ours_over_till_per_rod_step": ours_step / (till / (TILL_RODS * TILL_STEPS)),
                           "ours_over_till_per_solve": out["warm"]["median_s"] / till}
    out["load_average_end"] = list(os.getloadavg())
    return out


def _solver_case(args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    cfg = DEFAULT_CONFIG
    opts = SolverOptions()
    solve(cfg, np.zeros(3))  # compile / load the kernel and build the reference once

    # baseline: one full assembly
    eq = solve(cfg, np.radians([30.0, 40.0, 50.0]))
    prob = _solver._problem(cfg, np.asarray(eq.q), np.zeros(3), np.zeros(3))
    work = _solver._Work.new(opts.n_steps)
    x, R = np.array(eq.x), np.array(eq.R_world_platform)
    base = []
    for _ in range(50 if args.quick else 300):
        t0 = time.perf_counter()
        _solver._assemble(prob, x, R, work, jacobian=True)
        base.append(time.perf_counter() - t0)

    # warm: random walk
    n_walk = 300 if args.quick else 3000
    q = np.radians([30.0, 30.0, 30.0])
    F = np.zeros(3)
    prev = solve(cfg, q, F)
    warm, warm_ok, warm_its, steps = [], 0, [], []
    for _ in range(n_walk):
        q = np.clip(q + rng.normal(0.0, np.radians(0.1), 3), 0.05, np.radians(85.0))
        F = np.clip(F + rng.normal(0.0, 0.002, 3), -0.5, 0.5)
        eq = solve(cfg, q, F, initial=prev)
        warm.append(eq.solve_time_s)
        warm_its.append(eq.iterations)
        if len(steps) < 300:
            steps.append((prev, q.copy(), F.copy()))
        if eq.converged:
            warm_ok += 1
            prev = eq
    breakdown = _warm_breakdown(cfg, opts, steps)
    breakdown["median_residual_evaluations"] = float(np.median(warm_its)) + 1.0
    breakdown["residual_share"] = breakdown["median_residual_evaluations"] * breakdown["one_residual_s"] / breakdown["solve_s"]

    # cold: grid over the joint box
    n = 4 if args.quick else 8
    grid = np.linspace(cfg.joint_min, cfg.joint_max, n)
    cold, cold_ok, worst_err = [], 0, 0.0
    fine_opts = SolverOptions(n_steps=4 * opts.n_steps)
    errs = []
    for k, qq in enumerate(itertools.product(grid, grid, grid)):
        eq = solve(cfg, qq)
        cold.append(eq.solve_time_s)
        cold_ok += eq.converged
        if eq.converged and (k % (1 if args.quick else 4) == 0):
            fine = solve(cfg, qq, options=fine_opts)
            errs.append(float(np.linalg.norm(eq.platform_position - fine.platform_position)))
    # loaded cold starts, |F| up to 1 N in random directions, and their discretization error
    n_loaded = 30 if args.quick else 200
    loaded_ok, loaded_t = 0, []
    for _ in range(n_loaded):
        qq = rng.uniform(cfg.joint_min, cfg.joint_max, 3)
        d = rng.normal(size=3)
        Fl = d / np.linalg.norm(d) * rng.uniform(0.0, 1.0)
        eq = solve(cfg, qq, Fl)
        loaded_t.append(eq.solve_time_s)
        loaded_ok += eq.converged
        if eq.converged and len(errs) < 400:
            fine = solve(cfg, qq, Fl, options=fine_opts)
            errs.append(float(np.linalg.norm(eq.platform_position - fine.platform_position)))
    worst_err = max(errs) if errs else float("nan")
    return {
        "points_per_rod": opts.n_steps + 1,
        "warm_breakdown": breakdown,
        "baseline_assembly_s": summary(base),
        "warm": {**summary(warm), "mean_s": float(np.mean(warm)), "rod_step_s": float(np.median(warm)) / (3 * opts.n_steps),
                 "success_rate": warm_ok / n_walk, "steps": n_walk,
                 "step_sigma_deg": 0.1, "force_step_sigma_n": 0.002},
        "warm_over_baseline": float(np.median(warm) / np.median(base)),
        "cold_grid": {**summary(cold), "grid": f"{n}x{n}x{n}", "success_rate": cold_ok / n**3},
        "cold_loaded": {**summary(loaded_t), "success_rate": loaded_ok / n_loaded, "max_force_n": 1.0},
        "discretization": {
            "finer_points_per_rod": fine_opts.n_steps + 1,
            "max_platform_error_m": worst_err,
            "median_platform_error_m": float(np.median(errs)) if errs else float("nan"),
            "samples": len(errs),
        },
        "targets": {"warm_median_s": 1.3e-4, "warm_rod_step_s": 1.4e-6, "cold_median_s": 2e-3, "grid_success_rate": 1.0,
                    "max_platform_error_m": 1e-6},
    }
