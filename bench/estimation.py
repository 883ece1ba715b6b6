"""``trirod bench estimation``: the paper's two experiments (design.md section 8) on the twin,
and the joints from no prior anywhere in the box with the failures that must say so.

Cases (``--case NAME``, repeatable; default all):

- ``paper``: the paper's experiments (below);
- ``global``: at least 100 twin configurations drawn uniformly over the whole joint box
  (3 seeds x 40; ``--quick``: 1 x 8), each estimated from no prior (the global stage, then
  the local fit), on the model calibrated from images at other configurations (offsets,
  camera poses, rod geometry, EI); share recovered (all joints within 0.5 deg), mean and
  max error, time per cold estimate (wall clock, image preparation included, the table of
  the global stage cached; its build time reported apart);
- ``global-matte``: the same with the twin's second image formation ("matte": other blur,
  no specular stripe, flat sphere, other background level and noise), calibration included;
- ``coverage``: whether the 95 % intervals are honest (below);
- ``lab``: the estimators on lab scenes, the clean twin beside (``bench/estimation_lab.py``);
- ``failures``: cases that must be reported unreliable, counted (goal 0 reliable): a
  calibration file of other cameras, force estimated at joints 3 deg off, a loaded image
  given as the unloaded reference, images of the parallel-clamps robot estimated with the
  default configuration (and the reverse); a rod masked out in one view and a foreign object
  (a hand-sized bright blob) across the rods, which the estimate may do without (reliable
  only when right, with a note: goal 0 reliable but wrong); plus the same configurations
  without a fault (controls, which should be reliable).

The paper case, for every seed: draw the mismatched twin; calibrate the nominal model from images at
configurations other than the test ones (joint offsets and camera poses from five unloaded
configurations, the EI scale from three loaded ones with a 50 g mass); then

- joints: five trajectories from q = 0 to a random final configuration in [0, 75] deg in
  six steps, followed frame by frame by each method's tracker;
- loads: five configurations near the workspace centre (joints in [15, 35] deg), the joints
  first estimated from the unloaded images, then 3 to 6 hanging masses of 9.2 to 64.5 g:
  fz alone (the paper) and the full 3-D force; forces tared on the unloaded images;
- the Cramer-Rao bound on the force at those configurations: Fisher information of the
  Poisson-Gaussian pixel noise with the expected image's derivatives (finite differences of
  the twin's noise-free image formation) with respect to the force.

The coverage case, for every seed (``COVERAGE_SEEDS`` of them: the model's errors are one draw
per seed, so the estimates of one seed share them and a few seeds say little): draw the
mismatched twin; at ``COVERAGE_CONFIGS`` configurations (joints in [10, 50] deg) estimate the
joints from the unloaded images (hint: the commanded joints), then for ``COVERAGE_MASSES``
hanging masses the force tared on those images (fz alone and 3-D) and untared (3-D, at the
commanded joints, as the dashboard asks for it), with
the model calibrated as in the paper case (its ``uncertainty`` in the options) and with the
nominal, uncalibrated model (the design spread). Reported per model and quantity: the share
of components with |error| <= 1.96 sd (goal 0.90 to 0.98), the median sd, the median |error|.

Prints the JSON on stdout (via app/commands/bench.py) and a table on stderr.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
from typing import Any

import cv2
import numpy as np

from bench.common import machine_info, summary
from model.errors import InvalidRequest
from model.estimation import DEFAULT_METHOD
from model import DEFAULT_CONFIG, load_config, solve
from model.estimation import (GeomOptions, JointTracker, MIOptions, calibrate_model, estimate_force, estimate_joints,
                              table_for)
from model.imaging.camera import with_pose
from model.imaging.render import scene_from_equilibrium
from model.imaging.twin import make_twin, render_radiance, twin_equilibrium, twin_images

CASES = ("paper", "global", "global-matte", "coverage", "failures", "lab")

G = 9.81
MASSES_G = (9.2, 15.0, 20.0, 30.0, 40.0, 50.0, 64.5)
CALIB_Q_DEG = ((0, 0, 0), (25, 5, 15), (10, 30, 20), (35, 20, 5), (15, 15, 40))
CALIB_LOAD_Q_DEG = ((25, 5, 15), (10, 30, 20), (35, 20, 5))
CALIB_MASS_G = 50.0
METHODS = ("geom-lm", "mi-nm")


def _stats(errors: list[float]) -> dict[str, float]:
    a = np.abs(np.asarray(errors, float))
    if a.size == 0:
        return {"mean": math.nan, "min": math.nan, "max": math.nan, "n": 0}
    return {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def _median(xs):
    return float(statistics.median(xs)) if xs else math.nan


def _expected_image(twin, ci: int, eq) -> np.ndarray:
    """The twin camera's noise-free, unquantised image [DN] (float64) of an equilibrium."""
    cam, opt = twin.cameras[ci], twin.optics[ci]
    rad = render_radiance(cam, scene_from_equilibrium(eq), opt, grid=twin.ray_grids[ci])
    img = cv2.GaussianBlur(rad * twin.vignettes[ci], (0, 0), opt.blur_sigma, borderType=cv2.BORDER_REFLECT)
    return img.astype(np.float64) * 255.0 + opt.black_level


def cramer_rao_force(twin, q, force, *, step: float = 0.02) -> dict[str, Any]:
    """CRB on the force at (q, force) from one image per camera (pixels independent,
    variance of the Poisson-Gaussian noise plus quantisation)."""
    eq0 = twin_equilibrium(twin, q, force)
    fisher = np.zeros((3, 3))
    for ci in range(len(twin.cameras)):
        opt = twin.optics[ci]
        mu = _expected_image(twin, ci, eq0)
        gain = 255.0 / opt.full_well
        var = np.maximum(mu - opt.black_level, 0.0) * gain + (opt.read_noise * gain) ** 2 + 1.0 / 12.0
        grads = []
        for k in range(3):
            df = np.zeros(3)
            df[k] = step
            up = _expected_image(twin, ci, twin_equilibrium(twin, q, np.asarray(force) + df, initial=eq0))
            dn = _expected_image(twin, ci, twin_equilibrium(twin, q, np.asarray(force) - df, initial=eq0))
            grads.append(((up - dn) / (2 * step)).ravel())
        Gm = np.stack(grads)  # (3, P)
        fisher += (Gm / var.ravel()) @ Gm.T
    cov3 = np.linalg.inv(fisher)
    sd_z = 1.0 / math.sqrt(fisher[2, 2])
    return {"sd_fz_only_n": sd_z, "sd_3d_n": np.sqrt(np.diag(cov3)).tolist()}


def _safe_final(rng, config) -> np.ndarray:
    for _ in range(50):
        q = np.radians(rng.uniform(0.0, 75.0, 3))
        if solve(config, q).converged:
            return q
    raise RuntimeError("no solvable final configuration drawn")


def run_seed(seed: int, *, quick: bool, log) -> dict[str, Any]:
    twin = make_twin(seed)
    rng = np.random.default_rng([seed, 505])
    out: dict[str, Any] = {"seed": seed}
    # --- calibration on configurations other than the test ones --------------------------
    t0 = time.perf_counter()
    cq = CALIB_Q_DEG[:3] if quick else CALIB_Q_DEG
    lq = CALIB_LOAD_Q_DEG[:2] if quick else CALIB_LOAD_Q_DEG
    frames = [(twin_images(twin, np.radians(q), rng=1000 + i), np.radians(q)) for i, q in enumerate(cq)]
    fc = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * G])
    pairs = [(twin_images(twin, np.radians(q), rng=2000 + i), twin_images(twin, np.radians(q), fc, rng=3000 + i),
              np.radians(q), fc) for i, q in enumerate(lq)]
    cal = calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG)
    cfg, cams = cal.config, list(cal.cameras)
    true_ei = twin.config.bending_stiffness / DEFAULT_CONFIG.bending_stiffness
    out["calibration"] = {
        "joint_offset_error_deg": (cal.joint_offsets_deg - np.degrees(twin.config.joint_offsets)).tolist(),
        "stiffness_scale": cal.stiffness_scale, "true_ei_ratio": true_ei,
        "camera_rotation_deg": cal.camera_rotation_deg.tolist(), "rms_px": cal.rms_px,
        "force_model_error": cal.force_model_error,
        "time_s": time.perf_counter() - t0,
    }
    log(f"seed {seed}: calibrated in {time.perf_counter() - t0:.1f} s, offsets error "
        f"{np.round(out['calibration']['joint_offset_error_deg'], 3)} deg, EI {cal.stiffness_scale:.4f} (true {true_ei:.4f})")
    # --- joints --------------------------------------------------------------------------
    n_traj = 2 if quick else 5
    gopts = GeomOptions(model_uncertainty=cal.uncertainty)
    joints = {m: {"errors_deg": [], "percent": [], "times": [], "solves": [], "covered": [], "unreliable": 0}
              for m in METHODS}
    nm_compare = {"paper": {"errors_deg": [], "times": [], "solves": []},
                  "scipy": {"errors_deg": [], "times": [], "solves": []}}
    for ti in range(n_traj):
        qf = _safe_final(rng, twin.config)
        trackers = {m: JointTracker(cams, cfg, method=m, options=gopts if m == "geom-lm" else None) for m in METHODS}
        scipy_nm = JointTracker(cams, cfg, method="mi-nm", options=MIOptions(implementation="scipy")) if ti == 0 else None
        traj_err = {m: [] for m in METHODS}
        for k in range(1, 7):
            qt = qf * k / 6.0
            ims = twin_images(twin, qt, rng=10_000 * seed + 100 * ti + k)
            if scipy_nm is not None:  # the hand-written simplex of Fig. 8 against scipy's, same settings
                est = scipy_nm.update(ims)
                nm_compare["scipy"]["errors_deg"].extend(np.abs(np.degrees(est.q - qt)).tolist())
                nm_compare["scipy"]["times"].append(est.time_s)
                nm_compare["scipy"]["solves"].append(est.n_solves)
            for m in METHODS:
                est = trackers[m].update(ims)
                if m == "mi-nm" and scipy_nm is not None:
                    nm_compare["paper"]["errors_deg"].extend(np.abs(np.degrees(est.q - qt)).tolist())
                    nm_compare["paper"]["times"].append(est.time_s)
                    nm_compare["paper"]["solves"].append(est.n_solves)
                err = np.degrees(est.q - qt)
                joints[m]["errors_deg"].extend(np.abs(err).tolist())
                traj_err[m].extend(np.abs(err).tolist())
                joints[m]["times"].append(est.time_s)
                joints[m]["solves"].append(est.n_solves)
                joints[m]["unreliable"] += int(not est.reliable)
                if not est.reliable:
                    joints[m].setdefault("unreliable_messages", []).append(est.message[:200])
                    log(f"  seed {seed} trajectory {ti + 1} step {k} {m}: unreliable: {est.message[:160]}")
                if est.covariance is not None:
                    sd = np.degrees(np.sqrt(np.diag(est.covariance)))
                    joints[m]["covered"].extend((np.abs(err) <= 1.96 * sd).tolist())
        for m in METHODS:
            joints[m]["percent"].append(100.0 * float(np.mean(traj_err[m])) / float(np.linalg.norm(np.degrees(qf))))
        log(f"seed {seed}: trajectory {ti + 1}/{n_traj} to {np.round(np.degrees(qf), 1)} deg: "
            + ", ".join(f"{m} mean {np.mean(traj_err[m]):.3f} deg" for m in METHODS))
    out["joints"] = {
        m: {**_stats(v["errors_deg"]), "percent_mean": float(np.mean(v["percent"])),
            "time_per_frame_median_s": _median(v["times"]), "solves_per_estimate_median": _median(v["solves"]),
            "coverage_95": float(np.mean(v["covered"])) if v["covered"] else None, "unreliable": v["unreliable"],
            "errors_deg": v["errors_deg"]}
        for m, v in joints.items()
    }
    out["nelder_mead_paper_vs_scipy"] = {
        k: {**_stats(v["errors_deg"]), "time_median_s": _median(v["times"]), "solves_median": _median(v["solves"])}
        for k, v in nm_compare.items()}
    # --- loads ---------------------------------------------------------------------------
    n_cfg = 2 if quick else 5
    loads = {key: {"errors": [], "true": [], "times": [], "solves": [], "covered": [], "untared": [], "geometric": []}
             for key in ("geom-lm/fz", "geom-lm/3d", "geom-lm/3d+joints", "mi-nm/fz", "mi-nm/3d")}
    crb = []
    oblique = {m: {"errors": [], "true": [], "covered": []} for m in METHODS}
    for ci in range(n_cfg):
        qc = np.radians(rng.uniform(15.0, 35.0, 3))
        n_m = 2 if quick else int(rng.integers(3, 7))
        masses = sorted(rng.choice(MASSES_G, n_m, replace=False))
        ims0 = twin_images(twin, qc, rng=50_000 * seed + 10 * ci)
        refs = {m: estimate_joints(ims0, cams, cfg, q0=qc, method=m, options=gopts if m == "geom-lm" else None)
                for m in METHODS}
        for mass in masses:
            f_true = np.array([0.0, 0.0, -mass * 1e-3 * G])
            ims = twin_images(twin, qc, f_true, rng=50_000 * seed + 10 * ci + 1 + masses.index(mass))
            for m in METHODS:
                for kind in ("fz", "3d", "3d+joints"):
                    if m == "mi-nm" and kind == "3d" and (quick or ci >= 2):
                        continue  # the 3-D simplex costs ~4x: on two configurations only
                    if m == "mi-nm" and kind == "3d+joints":
                        continue
                    est = estimate_force(ims, cams, cfg, refs[m].q, method=m, z_only=(kind == "fz"), reference=refs[m],
                                         free_joints=(kind == "3d+joints"), options=gopts if m == "geom-lm" else None)
                    d = loads[f"{m}/{kind}"]
                    err = est.force - f_true
                    d["errors"].append(err.tolist())
                    d["true"].append(f_true.tolist())
                    d["times"].append(est.time_s)
                    d["solves"].append(est.n_solves)
                    if "untared_force" in est.details:
                        d["untared"].append((np.asarray(est.details["untared_force"]) - f_true).tolist())
                    if "geometric_force" in est.details:
                        d["geometric"].append((np.asarray(est.details["geometric_force"]) - f_true).tolist())
                    if est.covariance is not None:
                        sd = np.sqrt(np.diag(est.covariance))
                        comp = [2] if kind == "fz" else [0, 1, 2]
                        if not np.all(np.isfinite(sd[comp])) or np.any(sd[comp] <= 0):
                            continue
                        d["covered"].extend((np.abs(err[comp]) <= 1.96 * sd[comp]).tolist())
        # any direction (the paper's claim): an oblique pull through a pulley, 3-D estimate
        f_obl = np.array([0.12, -0.08, -0.25]) if ci % 2 else np.array([-0.12, 0.08, -0.25])
        ims = twin_images(twin, qc, f_obl, rng=50_000 * seed + 10 * ci + 9)
        for m in METHODS:
            if m == "mi-nm" and (quick or ci >= 2):
                continue
            est = estimate_force(ims, cams, cfg, refs[m].q, method=m, reference=refs[m],
                                 options=gopts if m == "geom-lm" else None)
            d = oblique[m]
            d["errors"].append((est.force - f_obl).tolist())
            d["true"].append(f_obl.tolist())
            if est.covariance is not None:
                sd = np.sqrt(np.diag(est.covariance))
                d["covered"].extend((np.abs(est.force - f_obl) <= 1.96 * sd).tolist())
        log(f"seed {seed}: load configuration {ci + 1}/{n_cfg} at {np.round(np.degrees(qc), 1)} deg, "
            f"{len(masses)} masses: " + ", ".join(
                f"{k} fz err {1e3 * np.mean(np.abs(np.asarray(v['errors'])[-len(masses):, 2])):.1f} mN"
                for k, v in loads.items() if v["errors"]))
        if ci < (1 if quick else n_cfg):
            c = cramer_rao_force(twin, qc, np.array([0.0, 0.0, -0.3]))
            crb.append(c)
    res = {}
    for k, v in loads.items():
        if not v["errors"]:
            continue
        e = np.asarray(v["errors"])
        t = np.asarray(v["true"])
        r = {"fz": _stats(e[:, 2].tolist()),
             "percent_fz": 100.0 * float(np.mean(np.abs(e[:, 2]))) / float(np.mean(np.abs(t[:, 2]))),
             "time_per_estimate_median_s": _median(v["times"]), "solves_per_estimate_median": _median(v["solves"]),
             "coverage_95": float(np.mean(v["covered"])) if v["covered"] else None, "n": int(len(e))}
        if "3d" in k:
            r["fx"] = _stats(e[:, 0].tolist())
            r["fy"] = _stats(e[:, 1].tolist())
            r["per_component_mean"] = float(np.mean(np.abs(e)))
        if v["untared"]:
            r["untared_fz"] = _stats(np.asarray(v["untared"])[:, 2].tolist())
        if v["geometric"]:
            g = np.asarray(v["geometric"])
            r["geometric_stage_fz"] = _stats(g[:, 2].tolist())
            r["geometric_stage_per_component_mean"] = float(np.mean(np.abs(g))) if "3d" in k else None
        r["errors_n"] = v["errors"]
        res[k] = r
    out["loads"] = res
    out["oblique_3d"] = {
        m: {"per_component_mean": float(np.mean(np.abs(v["errors"]))) if v["errors"] else None,
            "max": float(np.max(np.abs(v["errors"]))) if v["errors"] else None,
            "coverage_95": float(np.mean(v["covered"])) if v["covered"] else None,
            "errors_n": v["errors"], "true_n": v["true"]}
        for m, v in oblique.items()}
    sdz = [c["sd_fz_only_n"] for c in crb]
    out["cramer_rao"] = {"per_configuration": crb,
                         "sd_fz_single_image_n_median": _median(sdz),
                         "mean_abs_fz_tared_n": _median(sdz) * math.sqrt(2.0) * math.sqrt(2.0 / math.pi)}
    return out


def _merge(runs: list[dict]) -> dict[str, Any]:
    merged: dict[str, Any] = {"joints": {}, "loads": {}}
    for m in METHODS:
        errs = sum((r["joints"][m]["errors_deg"] for r in runs), [])
        merged["joints"][m] = {
            **_stats(errs),
            "percent_mean": float(np.mean([r["joints"][m]["percent_mean"] for r in runs])),
            "time_per_frame_median_s": _median([r["joints"][m]["time_per_frame_median_s"] for r in runs]),
            "solves_per_estimate_median": _median([r["joints"][m]["solves_per_estimate_median"] for r in runs]),
            "coverage_95": (float(np.mean([r["joints"][m]["coverage_95"] for r in runs]))
                            if runs[0]["joints"][m]["coverage_95"] is not None else None),
            "unreliable": sum(r["joints"][m]["unreliable"] for r in runs),
        }
    for k in runs[0]["loads"]:
        e = np.concatenate([np.asarray(r["loads"][k]["errors_n"]) for r in runs])
        cov = [r["loads"][k]["coverage_95"] for r in runs if r["loads"][k]["coverage_95"] is not None]
        d = {"fz": _stats(e[:, 2].tolist()),
             "percent_fz": float(np.mean([r["loads"][k]["percent_fz"] for r in runs])),
             "time_per_estimate_median_s": _median([r["loads"][k]["time_per_estimate_median_s"] for r in runs]),
             "solves_per_estimate_median": _median([r["loads"][k]["solves_per_estimate_median"] for r in runs]),
             "coverage_95": float(np.mean(cov)) if cov else None, "n": int(len(e))}
        if "3d" in k:
            d["fx"], d["fy"] = _stats(e[:, 0].tolist()), _stats(e[:, 1].tolist())
            d["per_component_mean"] = float(np.mean(np.abs(e)))
        merged["loads"][k] = d
    if all("oblique_3d" in r for r in runs):
        merged["oblique_3d"] = {
            m: {"per_component_mean": float(np.mean(np.abs(np.concatenate([np.asarray(r["oblique_3d"][m]["errors_n"]).reshape(-1, 3) for r in runs])))) if any(r["oblique_3d"][m]["errors_n"] for r in runs) else None}
            for m in METHODS}
    merged["nelder_mead_paper_vs_scipy"] = {
        k: {"mean_deg": float(np.mean([r["nelder_mead_paper_vs_scipy"][k]["mean"] for r in runs])),
            "time_median_s": _median([r["nelder_mead_paper_vs_scipy"][k]["time_median_s"] for r in runs]),
            "solves_median": _median([r["nelder_mead_paper_vs_scipy"][k]["solves_median"] for r in runs])}
        for k in ("paper", "scipy")}
    geo_fz = [r["loads"]["geom-lm/fz"]["geometric_stage_fz"]["mean"] for r in runs
              if "geometric_stage_fz" in r["loads"].get("geom-lm/fz", {})]
    merged["geom_lm_geometric_stage_only_fz_mean_n"] = float(np.mean(geo_fz)) if geo_fz else None
    crb = [r["cramer_rao"]["mean_abs_fz_tared_n"] for r in runs]
    merged["cramer_rao_mean_abs_fz_tared_n"] = _median(crb)
    merged["cramer_rao_sd_fz_single_image_n"] = _median([r["cramer_rao"]["sd_fz_single_image_n_median"] for r in runs])
    for k, d in merged["loads"].items():
        if k.endswith("/fz"):
            d["ratio_to_cramer_rao"] = d["fz"]["mean"] / merged["cramer_rao_mean_abs_fz_tared_n"]
    return merged


def _table(merged: dict) -> str:
    lines = ["", "joints (deg)        mean    min     max     %     frame[s] solves  cov95  unreliable"]
    for m, d in merged["joints"].items():
        cov = "-" if d["coverage_95"] is None else f"{d['coverage_95']:.2f}"
        lines.append(f"  {m:16s} {d['mean']:6.3f} {d['min']:6.3f} {d['max']:7.3f} {d['percent_mean']:6.2f} "
                     f"{d['time_per_frame_median_s']:8.3f} {d['solves_per_estimate_median']:6.0f} {cov:>6s} {d['unreliable']:4d}")
    lines.append("loads (mN, fz)      mean    min     max     %    est[s]  solves  cov95  per-comp 3D  /CRB")
    for k, d in merged["loads"].items():
        cov = "-" if d["coverage_95"] is None else f"{d['coverage_95']:.2f}"
        pc = f"{1e3 * d['per_component_mean']:8.1f}" if "per_component_mean" in d else "       -"
        ratio = f"{d['ratio_to_cramer_rao']:5.1f}" if "ratio_to_cramer_rao" in d else "    -"
        lines.append(f"  {k:16s} {1e3 * d['fz']['mean']:6.1f} {1e3 * d['fz']['min']:6.1f} {1e3 * d['fz']['max']:7.1f} "
                     f"{d['percent_fz']:6.2f} {d['time_per_estimate_median_s']:7.3f} {d['solves_per_estimate_median']:6.0f} "
                     f"{cov:>6s} {pc}   {ratio}")
    nm = merged["nelder_mead_paper_vs_scipy"]
    lines.append(f"Nelder-Mead (mi-nm joints, first trajectory): Fig. 8 by hand {nm['paper']['mean_deg']:.3f} deg, "
                 f"{nm['paper']['solves_median']:.0f} solves, {nm['paper']['time_median_s']:.2f} s; scipy "
                 f"{nm['scipy']['mean_deg']:.3f} deg, {nm['scipy']['solves_median']:.0f} solves, {nm['scipy']['time_median_s']:.2f} s")
    if merged.get("geom_lm_geometric_stage_only_fz_mean_n") is not None:
        lines.append(f"geom-lm fz from edge geometry alone (before the photometric refinement): "
                     f"{1e3 * merged['geom_lm_geometric_stage_only_fz_mean_n']:.1f} mN mean")
    if "oblique_3d" in merged:
        lines.append("oblique pull (3-D, any direction): " + ", ".join(
            f"{m} {1e3 * v['per_component_mean']:.1f} mN per component" for m, v in merged["oblique_3d"].items()
            if v["per_component_mean"] is not None))
    lines.append(f"Cramer-Rao floor: sd(fz) {1e3 * merged['cramer_rao_sd_fz_single_image_n']:.2f} mN per image, "
                 f"mean |error| of a tared fz {1e3 * merged['cramer_rao_mean_abs_fz_tared_n']:.2f} mN")
    return "\n".join(lines)


# --- joints from no prior over the whole box (cases "global", "global-matte") -------------------

WIDE_CALIB_Q_DEG = CALIB_Q_DEG + ((60, 45, 75), (80, 70, 30), (45, 85, 60))
"""Unloaded calibration configurations of the whole-box cases: the paper case's five and
three at large angles (the geometry refinement needs them)."""
RECOVERED_DEG = 0.5
GLOBAL_PER_SEED = 40


def calibrated(twin, seed: int, *, cache: dict) -> tuple[Any, list, dict]:
    """The model calibrated from the twin's images at ``WIDE_CALIB_Q_DEG`` (offsets, camera
    poses, rod geometry) and three 50 g loads (EI), cached per (seed, formation)."""
    key = (seed, twin.formation)
    if key not in cache:
        t0 = time.perf_counter()
        frames = [(twin_images(twin, np.radians(q), rng=1000 + i), np.radians(q)) for i, q in enumerate(WIDE_CALIB_Q_DEG)]
        fc = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * G])
        pairs = [(twin_images(twin, np.radians(q), rng=2000 + i), twin_images(twin, np.radians(q), fc, rng=3000 + i),
                  np.radians(q), fc) for i, q in enumerate(CALIB_LOAD_Q_DEG)]
        cal = calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG, refine_geometry=True)
        info = {"rms_px": cal.rms_px, "time_s": time.perf_counter() - t0,
                "joint_offset_error_deg": (cal.joint_offsets_deg - np.degrees(twin.config.joint_offsets)).tolist()}
        cache[key] = (cal.config, list(cal.cameras), info)
    return cache[key]


def _uniform_box(rng, config, n: int) -> list[np.ndarray]:
    """``n`` configurations drawn uniformly over the joint box (where the true robot solves)."""
    out = []
    while len(out) < n:
        q = rng.uniform(config.joint_min, config.joint_max, 3)
        if solve(config, q).converged:
            out.append(q)
    return out


def run_global(seed: int, *, formation: str, quick: bool, log, cache: dict) -> dict[str, Any]:
    twin = make_twin(seed, formation=formation)
    cfg, cams, cal = calibrated(twin, seed, cache=cache)
    t0 = time.perf_counter()
    table = table_for(cfg, cams)
    table_s = time.perf_counter() - t0
    rng = np.random.default_rng([seed, 1313])
    qs = _uniform_box(rng, twin.config, 8 if quick else GLOBAL_PER_SEED)
    rows = []
    for k, qt in enumerate(qs):
        ims = twin_images(twin, qt, rng=70_000 + 100 * seed + k)
        t = time.perf_counter()
        est = estimate_joints(ims, cams, cfg)  # no prior: the global stage, then the local fit
        wall = time.perf_counter() - t
        err = np.abs(np.degrees(est.q - qt))
        s = est.details.get("search", {})
        rows.append({"q_true_deg": np.degrees(qt).tolist(), "error_deg": err.tolist(), "reliable": bool(est.reliable),
                     "time_s": wall, "refined": s.get("refined"), "message": est.message[:200]})
        if err.max() >= RECOVERED_DEG or not est.reliable:
            log(f"  {formation} seed {seed}: q {np.round(np.degrees(qt), 1)} deg, error {np.round(err, 2)} deg, "
                f"reliable {est.reliable}: {est.message[:120]}")
    errs = np.array([r["error_deg"] for r in rows])
    log(f"{formation} seed {seed}: {len(rows)} configurations, recovered {np.mean(errs.max(1) < RECOVERED_DEG):.2f}, "
        f"mean {errs.mean():.3f} deg, max {errs.max():.3f} deg, median time {np.median([r['time_s'] for r in rows]):.3f} s")
    return {"seed": seed, "formation": formation, "calibration": cal, "table_build_s": table.time_s,
            "table_first_call_s": table_s, "rows": rows}


def _merge_global(runs: list[dict]) -> dict[str, Any]:
    rows = [r for run in runs for r in run["rows"]]
    errs = np.array([r["error_deg"] for r in rows])
    rec = errs.max(axis=1) < RECOVERED_DEG
    rel = np.array([r["reliable"] for r in rows])
    return {
        "n": len(rows), "recovered_share": float(rec.mean()), "reliable_share": float(rel.mean()),
        "reliable_but_wrong": int(np.sum(rel & ~rec)),
        "error_mean_deg": float(errs.mean()), "error_max_deg": float(errs.max()),
        "error_mean_recovered_deg": float(errs[rec].mean()) if rec.any() else math.nan,
        "time_per_cold_estimate": summary([r["time_s"] for r in rows]),
        "local_fits_per_estimate_median": _median([r["refined"] for r in rows if r["refined"] is not None]),
        "table_build_s_median": _median([run["table_build_s"] for run in runs]),
        "calibration_rms_px": [run["calibration"]["rms_px"] for run in runs],
    }


# --- honest 95 % intervals (case "coverage") ---------------------------------------------------

COVERAGE_SEEDS = 16
COVERAGE_CONFIGS = 4
COVERAGE_MASSES = 2
COVERAGE_QUANTITIES = ("joints", "tared_fz", "tared_3d", "untared_3d")
COVERAGE_MODELS = ("calibrated", "uncalibrated")


def _paper_calibration(twin):
    """The model calibrated as in the paper case (offsets and camera poses at five unloaded
    configurations, EI from three 50 g loads)."""
    frames = [(twin_images(twin, np.radians(q), rng=1000 + i), np.radians(q)) for i, q in enumerate(CALIB_Q_DEG)]
    fc = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * G])
    pairs = [(twin_images(twin, np.radians(q), rng=2000 + i), twin_images(twin, np.radians(q), fc, rng=3000 + i),
              np.radians(q), fc) for i, q in enumerate(CALIB_LOAD_Q_DEG)]
    return calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG)


def run_coverage(seed: int, *, quick: bool, log) -> dict[str, Any]:
    """Errors and standard deviations of every component, per model and quantity."""
    twin = make_twin(seed)
    t0 = time.perf_counter()
    cal = _paper_calibration(twin)
    models = {"calibrated": (cal.config, list(cal.cameras), GeomOptions(model_uncertainty=cal.uncertainty)),
              "uncalibrated": (DEFAULT_CONFIG, list(twin.nominal_cameras), GeomOptions())}
    cal_s = time.perf_counter() - t0
    rng = np.random.default_rng([seed, 777])
    rows = {m: {k: [] for k in COVERAGE_QUANTITIES} for m in COVERAGE_MODELS}
    times = {m: {k: [] for k in COVERAGE_QUANTITIES} for m in COVERAGE_MODELS}
    unreliable = {m: {k: 0 for k in COVERAGE_QUANTITIES} for m in COVERAGE_MODELS}

    def add(model, kind, est, err, comp):
        times[model][kind].append(est.time_s)
        unreliable[model][kind] += int(not est.reliable)
        if est.covariance is None:
            rows[model][kind].extend([[float(err[c]), math.nan] for c in comp])
            return
        sd = np.sqrt(np.maximum(np.diag(est.covariance), 0.0))
        rows[model][kind].extend([[float(err[c]), float(sd[c])] for c in comp])

    for k in range(2 if quick else COVERAGE_CONFIGS):
        qc = np.radians(rng.uniform(10.0, 50.0, 3))
        masses = sorted(rng.choice(MASSES_G, 1 if quick else COVERAGE_MASSES, replace=False))
        ims0 = twin_images(twin, qc, rng=60_000 + 100 * seed + 10 * k)
        loaded = [(np.array([0.0, 0.0, -m * 1e-3 * G]), twin_images(twin, qc, np.array([0.0, 0.0, -m * 1e-3 * G]),
                                                                    rng=60_001 + 100 * seed + 10 * k + i))
                  for i, m in enumerate(masses)]
        for model, (cfg, cams, opts) in models.items():
            ref = estimate_joints(ims0, cams, cfg, q0=qc, options=opts)
            add(model, "joints", ref, np.degrees(ref.q - qc), range(3))
            for f_true, ims in loaded:
                for kind, z_only, tare in (("tared_fz", True, ref), ("tared_3d", False, ref), ("untared_3d", False, None)):
                    # untared: at the commanded joints, as the dashboard asks
                    est = estimate_force(ims, cams, cfg, ref.q if tare is not None else qc, z_only=z_only,
                                         reference=tare, options=opts)
                    add(model, kind, est, est.force - f_true, [2] if z_only else range(3))
        log(f"coverage seed {seed}: configuration {k + 1} at {np.round(np.degrees(qc), 1)} deg done")
    # joint sd in degrees like their errors
    for model in COVERAGE_MODELS:
        rows[model]["joints"] = [[e, math.degrees(sd)] for e, sd in rows[model]["joints"]]
    return {"seed": seed, "calibration_s": cal_s, "rows": rows, "times": times, "unreliable": unreliable}


def _merge_coverage(runs: list[dict]) -> dict[str, Any]:
    """Per model and quantity: share of components within 1.96 sd, median sd and |error|
    (joints [deg], forces [N]), the worst seed's share, the estimates' median time."""
    out: dict[str, Any] = {}
    for model in COVERAGE_MODELS:
        out[model] = {}
        for kind in COVERAGE_QUANTITIES:
            a = np.array([r for run in runs for r in run["rows"][model][kind]], float).reshape(-1, 2)
            ok = np.isfinite(a[:, 1])
            covered = np.abs(a[ok, 0]) <= 1.96 * a[ok, 1]
            per_seed = []
            for run in runs:
                b = np.array(run["rows"][model][kind], float).reshape(-1, 2)
                b = b[np.isfinite(b[:, 1])]
                if len(b):
                    per_seed.append(float(np.mean(np.abs(b[:, 0]) <= 1.96 * b[:, 1])))
            # the estimates of one seed share its draw of the model's errors: the share's
            # uncertainty from resampling whole seeds (bootstrap, 2.5 to 97.5 %)
            boot = np.random.default_rng(0).choice(len(per_seed), (2000, len(per_seed))) if per_seed else None
            ci = (np.percentile(np.asarray(per_seed)[boot].mean(axis=1), [2.5, 97.5]).tolist()
                  if per_seed else None)
            out[model][kind] = {
                "coverage_95": float(covered.mean()) if covered.size else None,
                "coverage_95_seed_bootstrap_95": ci,
                "n": int(covered.size), "without_covariance": int(np.sum(~ok)),
                "median_sd": float(np.median(a[ok, 1])) if ok.any() else None,
                "median_abs_error": float(np.median(np.abs(a[:, 0]))) if len(a) else None,
                "rms_z": float(np.sqrt(np.mean((a[ok, 0] / a[ok, 1]) ** 2))) if ok.any() else None,
                "worst_seed_coverage": min(per_seed) if per_seed else None,
                "unit": "deg" if kind == "joints" else "N",
                "time_per_estimate_median_s": _median([t for run in runs for t in run["times"][model][kind]]),
                "unreliable": int(sum(run["unreliable"][model][kind] for run in runs)),
            }
    out["goal"] = [0.90, 0.98]
    out["met"] = all(0.90 <= out[m][k]["coverage_95"] <= 0.98 for m in COVERAGE_MODELS for k in COVERAGE_QUANTITIES
                     if out[m][k]["coverage_95"] is not None)
    return out


def _table_coverage(merged: dict) -> str:
    lines = ["", "coverage of the 95 % intervals   cov95 (seeds' 95 %)  worst seed  median sd  median |err|  rms z"
                 "    n  est[s]"]
    for model in COVERAGE_MODELS:
        for kind in COVERAGE_QUANTITIES:
            d = merged[model][kind]
            if d["coverage_95"] is None:
                lines.append(f"  {model:12s} {kind:12s}      -")
                continue
            scale, unit = (1.0, "deg") if d["unit"] == "deg" else (1e3, "mN ")
            lo, hi = d["coverage_95_seed_bootstrap_95"]
            lines.append(f"  {model:12s} {kind:12s}   {d['coverage_95']:5.2f} ({lo:4.2f} to {hi:4.2f})  "
                         f"{d['worst_seed_coverage']:5.2f}     "
                         f"{scale * d['median_sd']:7.3f} {unit} {scale * d['median_abs_error']:7.3f} {unit} "
                         f"{d['rms_z']:5.2f} {d['n']:5d}  {d['time_per_estimate_median_s']:.3f}")
    lines.append(f"goal 0.90 to 0.98 on all: {'met' if merged['met'] else 'not met'}")
    return "\n".join(lines)


# --- failures that must say so (case "failures") ------------------------------------------------

FAILURES = ("other_cameras", "force_joints_3deg_off", "loaded_reference", "wrong_config", "wrong_config_reverse")
"""Faults an estimate must be called unreliable for."""
LOST_PARTS = ("rod_masked", "foreign_object")
"""A part of a rod lost in one view: the estimate uses the rest (issue 22), and must be right
when it is called reliable, with a note naming the camera and the rod."""
FAILURE_MASS_G = 50.0


def other_cameras(cams: list) -> list:
    """A calibration of other cameras: each turned 20 deg about the vertical through the
    robot and set back 40 mm (another setup's file)."""
    import cv2 as _cv2

    Rz, _ = _cv2.Rodrigues(np.array([0.0, 0.0, math.radians(20.0)]))
    out = []
    for c in cams:
        centre = Rz @ c.center_world
        centre = centre * (1.0 + 0.04 / np.linalg.norm(centre))
        R = c.R_cam_world @ Rz.T
        out.append(with_pose(c, R, -R @ centre))
    return out


def mask_rod(image: np.ndarray, camera, eq, rod: int) -> np.ndarray:
    """The image with one rod painted over by the background level along its true projection."""
    out = image.copy()
    pix = camera.project(np.asarray(eq.rod_points)[rod][1:])
    width = int(round(camera.fx * 0.004 / float(np.median(camera.depth(np.asarray(eq.rod_points)[rod])))))
    cv2.polylines(out, [np.round(pix).astype(np.int32)], False, int(np.median(image)), max(width, 3))
    return out


def foreign_object(image: np.ndarray, camera, eq, rod: int, rng) -> np.ndarray:
    """A hand-sized (70 x 45 mm) bright, textured blob in front of one rod's middle, soft-edged."""
    c = np.asarray(eq.rod_points)[rod, 18]
    px = camera.project(c[None])[0]
    s = camera.fx / float(camera.depth(c))
    alpha = np.zeros(image.shape, np.float32)
    cv2.ellipse(alpha, (int(px[0]), int(px[1])), (int(0.035 * s), int(0.0225 * s)), float(rng.uniform(0, 180)),
                0, 360, 1.0, -1)
    alpha = cv2.GaussianBlur(alpha, (0, 0), 0.002 * s)
    skin = 170.0 + 15.0 * cv2.GaussianBlur(rng.standard_normal(image.shape).astype(np.float32), (0, 0), 6.0)
    return np.clip(image * (1 - alpha) + skin * alpha, 0, 255).astype(np.uint8)


def run_failures(seed: int, *, quick: bool, log, cache: dict) -> dict[str, Any]:
    twin = make_twin(seed)
    cfg, cams, _ = calibrated(twin, seed, cache=cache)
    pc = load_config("parallel-clamps")
    twin_pc = make_twin(seed, nominal_config=pc)
    rng = np.random.default_rng([seed, 4242])
    n = 2 if quick else 6
    qs = [np.radians([30.0, 30.0, 30.0]), np.radians([10.0, 25.0, 40.0])] + _uniform_box(rng, twin_pc.config, n - 2)
    out = {k: [] for k in FAILURES + LOST_PARTS + ("control_joints", "control_force")}
    fz = np.array([0.0, 0.0, -FAILURE_MASS_G * 1e-3 * G])

    def record(kind, est, extra=None):
        out[kind].append({"reliable": bool(est.reliable), "message": est.message[:240], **(extra or {})})

    for k, qt in enumerate(qs[:n]):
        eq = twin_equilibrium(twin, qt)
        ims = twin_images(twin, qt, rng=90_000 + 10 * k, equilibrium=eq)
        loaded = twin_images(twin, qt, fz, rng=90_001 + 10 * k)
        good = estimate_joints(ims, cams, cfg)
        record("control_joints", good, {"error_deg": np.abs(np.degrees(good.q - qt)).tolist()})
        record("control_force", estimate_force(loaded, cams, cfg, good.q, reference=good))
        record("other_cameras", estimate_joints(ims, other_cameras(cams), cfg))
        rod, cam_i = k % 3, k % len(cams)
        masked = list(ims)
        masked[cam_i] = mask_rod(ims[cam_i], twin.cameras[cam_i], eq, rod)
        lost = estimate_joints(masked, cams, cfg)
        record("rod_masked", lost, {"error_deg": np.abs(np.degrees(lost.q - qt)).tolist(), "notes": list(lost.notes)})
        blob = list(ims)
        blob[cam_i] = foreign_object(ims[cam_i], twin.cameras[cam_i], eq, rod, rng)
        lost = estimate_joints(blob, cams, cfg)
        record("foreign_object", lost, {"error_deg": np.abs(np.degrees(lost.q - qt)).tolist(), "notes": list(lost.notes)})
        off = np.array(good.q, float)
        j = k % 3
        off[j] = off[j] + math.radians(3.0) if off[j] < math.radians(45.0) else off[j] - math.radians(3.0)
        record("force_joints_3deg_off", estimate_force(loaded, cams, cfg, off))
        ref = estimate_joints(loaded, cams, cfg)  # the loaded image given as the unloaded reference
        loaded2 = twin_images(twin, qt, fz * 1.3, rng=90_002 + 10 * k)
        f = estimate_force(loaded2, cams, cfg, ref.q, reference=ref) if ref.equilibrium is not None else ref
        record("loaded_reference", f, {"reference_reliable": bool(ref.reliable)})
        ims_pc = twin_images(twin_pc, qt, rng=90_003 + 10 * k)
        record("wrong_config", estimate_joints(ims_pc, cams, cfg))
        record("wrong_config_reverse", estimate_joints(ims, cams, pc))
        log(f"failures seed {seed}, configuration {k + 1}/{n} at {np.round(np.degrees(qt), 1)} deg: reported reliable "
            + ", ".join(f"{key} {int(v[-1]['reliable'])}" for key, v in out.items()))
    return {"seed": seed, "cases": out}


def _merge_failures(runs: list[dict]) -> dict[str, Any]:
    res = {}
    for key in FAILURES + LOST_PARTS + ("control_joints", "control_force"):
        items = [c for run in runs for c in run["cases"][key]]
        res[key] = {"n": len(items), "reported_reliable": int(sum(c["reliable"] for c in items))}
        if key in LOST_PARTS:
            wrong = [c for c in items if max(c["error_deg"]) > RECOVERED_DEG]
            res[key].update({"wrong": len(wrong), "reliable_but_wrong": int(sum(c["reliable"] for c in wrong)),
                             "with_notes": int(sum(bool(c["notes"]) for c in items)),
                             "error_max_deg": float(max(max(c["error_deg"]) for c in items)) if items else None})
    res["failures_reported_reliable"] = int(sum(res[k]["reported_reliable"] for k in FAILURES))
    res["failures_n"] = int(sum(res[k]["n"] for k in FAILURES))
    return res


def run_recording(path: str, *, log) -> dict[str, Any]:
    """Every capture of a twin recording estimated again (joints, and tared forces when it holds
    an unloaded reference), scored against the truth recorded with each capture."""
    from app.recording import reader as R
    from app.recording import topics as T
    from app.recording.offline import reestimate, score

    info = R.summarize(path)
    if not info.counts.get(T.TRUTH):
        raise InvalidRequest(f"--recording: {path} holds no truth ({T.TRUTH}): only a recording of the twin "
                             "(the simulated robot) can be scored")
    config, cams, _ = R.recording_setup(info)
    out: dict[str, Any] = {"recording": str(path), "captures": info.counts.get(T.CAPTURES, 0), "cut": info.cut}
    kinds = ["joints"] + (["force"] if info.counts.get(T.REFERENCE) else [])
    for kind in kinds:
        t0 = time.perf_counter()
        results = list(reestimate(path, kind, method=DEFAULT_METHOD, cameras=cams, config=config))
        elapsed = time.perf_counter() - t0
        times = [r.time for r in results]
        out[kind] = {"estimates": len(results), "time_s": elapsed, "rate_hz": len(results) / elapsed if elapsed else None,
                     "recorded_rate_hz": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else None,
                     "frame_s_median": float(np.median([r.estimate.time_s for r in results])) if results else None,
                     **score(results, kind)}
        log(f"{kind}: {json.dumps(out[kind])}")
    return out


def run(args) -> dict[str, Any]:
    if getattr(args, "recording", None):
        def log_(msg):
            print(msg, file=sys.stderr, flush=True)

        return {"benchmark": "estimation", "machine": machine_info(), "load_average": list(os.getloadavg()),
                **run_recording(args.recording, log=log_)}
    quick = bool(getattr(args, "quick", False))
    base = int(getattr(args, "seed", 0))
    seeds = [base] if quick else [base, base + 1, base + 2]
    cases = list(getattr(args, "case", None) or CASES)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    result: dict[str, Any] = {"benchmark": "estimation", "quick": quick, "seeds": seeds, "cases": cases,
                              "machine": machine_info()}
    cache: dict = {}
    if "paper" in cases:
        runs = [run_seed(s, quick=quick, log=log) for s in seeds]
        merged = _merge(runs)
        print(_table(merged), file=sys.stderr, flush=True)
        result.update({"summary": merged, "runs": runs})
    for case, formation in (("global", "standard"), ("global-matte", "matte")):
        if case in cases:
            runs = [run_global(s, formation=formation, quick=quick, log=log, cache=cache) for s in seeds]
            result[case] = {"summary": _merge_global(runs), "runs": runs}
            log(f"{case}: {json.dumps(result[case]['summary'])}")
    if "coverage" in cases:
        cov_seeds = [base] if quick else list(range(base, base + COVERAGE_SEEDS))
        runs = [run_coverage(s, quick=quick, log=log) for s in cov_seeds]
        merged = _merge_coverage(runs)
        print(_table_coverage(merged), file=sys.stderr, flush=True)
        result["coverage"] = {"summary": merged, "seeds": cov_seeds, "runs": runs}
    if "failures" in cases:
        runs = [run_failures(s, quick=quick, log=log, cache=cache) for s in (seeds[:1] if quick else seeds[:2])]
        result["failures"] = {"summary": _merge_failures(runs), "runs": runs}
        log(f"failures: {json.dumps(result['failures']['summary'])}")
    if "lab" in cases:
        from bench.estimation_lab import run_case

        result["lab"] = run_case(quick=quick, seed0=base, log=log)
    result["time_s"] = time.perf_counter() - t0
    result["targets"] = {"joints_paper_mean_deg": 1.6, "joints_geom_mean_deg": 0.3, "joints_geom_max_deg": 1.0,
                         "joints_geom_frame_s": 0.040, "force_mi_mean_fz_n": 0.020, "force_geom_mean_fz_n": 0.010,
                         "force_geom_mean_component_n": 0.020, "force_geom_estimate_s": 0.100,
                         "global_recovered_share": 1.0, "global_mean_deg": 0.1, "global_cold_estimate_s": 1.5,
                         "failures_reported_reliable": 0}
    return result
