"""``trirod bench estimation --case lab``: the estimators on a lab's images, the clean twin beside.

Labs (``LABS``; ``--quick``: 2), each a twin seed with its own room (:func:`model.imaging.lab.
draw_lab_scene`: fabric, servos, screws, cables, objects, light and its drift, motion blur and
JPEG in some) and its own cameras: the paper's (2560 x 1920) in even labs, webcam-class ones
(1280 x 720 to 1920 x 1080, 60 to 70 deg) in odd ones. The robot and cameras are the nominal
ones (``perturb=False``), as an outside renderer of the default robot would make them; each lab
first calibrates its model from its own images (``calibrate_model`` at the paper case's five
unloaded configurations and three 50 g loads, under the lab's first light), as a lab does, and
every estimate uses that calibration and the uncertainty it left (so a camera knocked after it
is weighed against what the calibration could not pin down).
Per lab ``SCENES_PER_LAB`` scenes, each at joints drawn over the whole box and a 3-D load
(fz 0.09 to 0.633 N down, up to 0.1 N sideways), a finger or a cable in front of a rod in
``OCCLUDED_SHARE`` of them:

- joints from no prior on the unloaded pair (light 0);
- the tared 3-D force on the loaded pair with the light changed (light 1), tared on that
  joints estimate;
- one camera knocked by 0.2 to 0.5 deg: joints from no prior, and the loaded pair tared on
  the unknocked reference: is it flagged ("camera ... moved")?
- the clean twin's pair of the same scene, joints and tared force (the baseline, same run).

A joints estimate is right when every joint is within ``RIGHT_JOINT_DEG`` (0.5 deg), a force
when every component is within ``RIGHT_FORCE_N`` (10 mN). Reported per condition and camera
kind: recovered share, mean / max error, reliable share of the right and of the wrong ones,
the share of force components within their stated 95 % bands, flagged share of the knocked
ones, median time.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from bench.common import summary
from model import DEFAULT_CONFIG, solve
from model.estimation import GeomOptions, estimate_force, estimate_joints
from model.imaging.camera import default_cameras, webcam_cameras
from model.imaging.lab import bumped_camera, draw_lab_scene, knocked_layer, lab_images, lab_layers, occluder_for
from model.imaging.twin import make_twin, twin_equilibrium, twin_images

LABS = 12
SCENES_PER_LAB = 5
OCCLUDED_SHARE = 0.4
RIGHT_JOINT_DEG = 0.5
RIGHT_FORCE_N = 0.010
WEBCAM_SIZES = ((1280, 720), (1600, 900), (1920, 1080))
CALIB_Q_DEG = ((0, 0, 0), (25, 5, 15), (10, 30, 20), (35, 20, 5), (15, 15, 40))
CALIB_LOAD_Q_DEG = ((25, 5, 15), (10, 30, 20), (35, 20, 5))
CALIB_MASS_G = 50.0


def lab_calibration(twin, room, layers, seed: int):
    """The model calibrated from the lab's own images (its first light, no occluder)."""
    from model.estimation import calibrate_model

    frames = [(lab_images(twin, room, np.radians(q), rng=[seed, 1000 + i], layers=layers, occluders=False),
               np.radians(q)) for i, q in enumerate(CALIB_Q_DEG)]
    fc = np.array([0.0, 0.0, -CALIB_MASS_G * 1e-3 * 9.81])
    pairs = [(lab_images(twin, room, np.radians(q), rng=[seed, 2000 + i], layers=layers, occluders=False),
              lab_images(twin, room, np.radians(q), fc, rng=[seed, 3000 + i], layers=layers, occluders=False),
              np.radians(q), fc) for i, q in enumerate(CALIB_LOAD_Q_DEG)]
    return calibrate_model(frames, pairs, twin.nominal_cameras, DEFAULT_CONFIG)


def lab_cameras(lab: int, rng: np.random.Generator) -> tuple[str, list]:
    """The paper's cameras in even labs, webcam-class ones in odd labs."""
    if lab % 2 == 0:
        return "paper", default_cameras()
    w, h = WEBCAM_SIZES[int(rng.integers(len(WEBCAM_SIZES)))]
    return f"webcam {w}x{h}", webcam_cameras(width=w, height=h, hfov_deg=float(rng.uniform(60.0, 70.0)))


def _uniform_q(rng, config) -> np.ndarray:
    while True:
        q = rng.uniform(config.joint_min, config.joint_max, 3)
        if solve(config, q).converged:
            return q


def _moved(est) -> bool:
    return any("moved" in r for r in est.reasons)


def run_lab(lab: int, *, seed0: int, scenes: int, log) -> list[dict[str, Any]]:
    seed = seed0 + lab
    rng = np.random.default_rng([seed, 0x1AB5])
    kind, cams = lab_cameras(lab, rng)
    twin = make_twin(seed, nominal_cameras=cams, perturb=False)
    room = draw_lab_scene(seed, twin.config)
    layers = lab_layers(twin, room)
    t0 = time.perf_counter()
    cal = lab_calibration(twin, replace(room, occluders=()), layers, seed)
    config, nominal = cal.config, list(cal.cameras)
    options = GeomOptions(model_uncertainty=cal.uncertainty)
    log(f"lab {lab} ({kind}): calibrated in {time.perf_counter() - t0:.1f} s, RMS {cal.rms_px:.2f} px, "
        f"offsets {np.round(cal.joint_offsets_deg, 3)} deg")
    rows = []
    for k in range(scenes):
        q = _uniform_q(rng, twin.config)
        f = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), -rng.uniform(0.09, 0.633)])
        eq0 = twin_equilibrium(twin, q)
        eqf = twin_equilibrium(twin, q, f)
        scene = room
        if rng.uniform() < OCCLUDED_SHARE:
            occ_cam = int(rng.integers(len(cams)))
            scene = replace(room, occluders=(occluder_for(eq0, twin.cameras[occ_cam], rng),))
        noise = 10_000 * seed + 10 * k
        row: dict[str, Any] = {"lab_index": lab, "seed": seed, "cameras": kind, "q_true_deg": np.degrees(q).tolist(),
                               "force_true_n": f.tolist(), "occluded": bool(scene.occluders),
                               "jpeg": scene.jpeg_quality, "motion_blur_px": scene.motion_blur_px}
        for cond in ("lab", "clean"):
            if cond == "lab":
                unloaded = lab_images(twin, scene, q, rng=noise, layers=layers, equilibrium=eq0, light=0)
                loaded = lab_images(twin, scene, q, f, rng=noise + 1, layers=layers, equilibrium=eqf, light=1)
            else:
                unloaded = twin_images(twin, q, rng=noise + 2, equilibrium=eq0)
                loaded = twin_images(twin, q, f, rng=noise + 3, equilibrium=eqf)
            t = time.perf_counter()
            j = estimate_joints(unloaded, nominal, config, options=options)
            tj = time.perf_counter() - t
            t = time.perf_counter()
            fe = estimate_force(loaded, nominal, config, j.q, reference=j, options=options)
            tf = time.perf_counter() - t
            row[cond] = {
                "joints_error_deg": np.abs(np.degrees(j.q - q)).tolist(), "joints_reliable": bool(j.reliable),
                "joints_time_s": tj, "joints_reasons": list(j.reasons), "joints_notes": list(j.notes),
                "force_error_n": (fe.force - f).tolist(), "force_reliable": bool(fe.reliable), "force_time_s": tf,
                "force_sd_n": None if fe.std is None else np.asarray(fe.std).tolist(),
                "force_reasons": list(fe.reasons),
                "force_camera_split": (fe.details.get("photometric") or {}).get("camera_split"),
            }
            if cond == "lab":
                reference = j
        # one camera knocked after the calibration (and after the reference)
        ci = int(rng.integers(len(cams)))
        angle = math.radians(float(rng.uniform(0.2, 0.5)))
        knocked = list(twin.cameras)
        knocked[ci] = bumped_camera(knocked[ci], angle, rng)
        kl = list(layers)
        kl[ci] = knocked_layer(layers[ci], knocked[ci], scene, ci, twin.optics[ci].light_dir)
        unloaded = lab_images(twin, scene, q, rng=noise + 4, layers=kl, cameras=knocked, equilibrium=eq0, light=0)
        loaded = lab_images(twin, scene, q, f, rng=noise + 5, layers=kl, cameras=knocked, equilibrium=eqf, light=1)
        jb = estimate_joints(unloaded, nominal, config, options=options)
        fb = estimate_force(loaded, nominal, config, reference.q, reference=reference, options=options)
        row["knocked"] = {"camera": cams[ci].name, "angle_deg": math.degrees(angle),
                          "joints_flagged": _moved(jb), "joints_reliable": bool(jb.reliable),
                          "joints_error_deg": np.abs(np.degrees(jb.q - q)).tolist(),
                          "force_flagged": _moved(fb), "force_reliable": bool(fb.reliable),
                          "joints_reasons": list(jb.reasons)[:2], "force_reasons": list(fb.reasons)[:2]}
        row["calibration_rms_px"] = cal.rms_px
        rows.append(row)
        lab_j = row["lab"]
        log(f"lab {lab} ({kind}) scene {k}: joints {np.round(lab_j['joints_error_deg'], 3)} deg "
            f"{'reliable' if lab_j['joints_reliable'] else 'unreliable'}, force "
            f"{np.round(1000 * np.asarray(lab_j['force_error_n']), 1)} mN "
            f"{'reliable' if lab_j['force_reliable'] else 'unreliable'}; clean joints "
            f"{np.round(row['clean']['joints_error_deg'], 3)}; knocked {row['knocked']['angle_deg']:.2f} deg "
            f"flagged {row['knocked']['joints_flagged']}/{row['knocked']['force_flagged']}"
            + ("" if lab_j["joints_reliable"] else f" [{'; '.join(lab_j['joints_reasons'])[:160]}]"))
    return rows


def _shares(right: np.ndarray, reliable: np.ndarray) -> dict[str, Any]:
    return {"right": int(right.sum()), "wrong": int((~right).sum()),
            "reliable_share_of_right": float(reliable[right].mean()) if right.any() else None,
            "reliable_share_of_wrong": float(reliable[~right].mean()) if (~right).any() else None}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Figures per condition (lab, clean) over all scenes and per camera kind."""
    out: dict[str, Any] = {"scenes": len(rows)}
    groups = {"all": rows}
    for kind in sorted({r["cameras"].split()[0] for r in rows}):
        groups[kind] = [r for r in rows if r["cameras"].split()[0] == kind]
    for name, group in groups.items():
        g: dict[str, Any] = {"scenes": len(group)}
        for cond in ("lab", "clean"):
            je = np.array([r[cond]["joints_error_deg"] for r in group])
            jr = np.array([r[cond]["joints_reliable"] for r in group])
            fe = np.abs(np.array([r[cond]["force_error_n"] for r in group]))
            fr = np.array([r[cond]["force_reliable"] for r in group])
            jright = je.max(axis=1) <= RIGHT_JOINT_DEG
            fright = fe.max(axis=1) <= RIGHT_FORCE_N
            sd = np.array([r[cond]["force_sd_n"] or [np.nan] * 3 for r in group], float)
            within = fe <= 1.96 * sd  # the stated 95 % bands, per component
            g[cond] = {
                "joints": {"recovered_share": float(jright.mean()), "mean_deg": float(je.mean()),
                           "max_deg": float(je.max()), **_shares(jright, jr),
                           "time": summary([r[cond]["joints_time_s"] for r in group])},
                "force": {"mean_component_n": float(fe.mean()), "mean_fz_n": float(fe[:, 2].mean()),
                          "max_component_n": float(fe.max()), **_shares(fright, fr),
                          "band95_share": float(within.mean()), "band95_share_fz": float(within[:, 2].mean()),
                          "median_sd_n": np.nanmedian(sd, axis=0).tolist(),
                          "time": summary([r[cond]["force_time_s"] for r in group])},
            }
        kn = [r["knocked"] for r in group]
        g["knocked"] = {"n": len(kn), "joints_flagged_share": float(np.mean([k["joints_flagged"] for k in kn])),
                        "force_flagged_share": float(np.mean([k["force_flagged"] for k in kn])),
                        "joints_reliable_share": float(np.mean([k["joints_reliable"] for k in kn]))}
        occ = [r for r in group if r["occluded"]]
        g["occluded"] = {"n": len(occ), "with_notes": int(sum(bool(r["lab"]["joints_notes"]) for r in occ)),
                         "joints_reliable": int(sum(r["lab"]["joints_reliable"] for r in occ))}
        out[name] = g
    return out


def table(s: dict[str, Any]) -> str:
    lines = ["lab scenes (the clean twin beside): joints from no prior, tared 3-D force with the light changed",
             f"{'':10} {'cond':6} {'n':>3} {'J mean':>8} {'J max':>7} {'rel|right':>9} {'rel|wrong':>9} "
             f"{'F mean':>8} {'fz mean':>8} {'F max':>7} {'rel|right':>9} {'rel|wrong':>9} {'band95':>6} {'knock J/F':>10}"]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for name, g in s.items():
        if not isinstance(g, dict):
            continue
        for cond in ("lab", "clean"):
            j, f = g[cond]["joints"], g[cond]["force"]
            kn = f"{g['knocked']['joints_flagged_share']:.2f}/{g['knocked']['force_flagged_share']:.2f}" \
                if cond == "lab" else ""
            lines.append(f"{name:10} {cond:6} {g['scenes']:3d} {j['mean_deg']:8.3f} {j['max_deg']:7.3f} "
                         f"{fmt(j['reliable_share_of_right']):>9} {fmt(j['reliable_share_of_wrong']):>9} "
                         f"{1000 * f['mean_component_n']:7.2f}m {1000 * f['mean_fz_n']:7.2f}m "
                         f"{1000 * f['max_component_n']:6.1f}m {fmt(f['reliable_share_of_right']):>9} "
                         f"{fmt(f['reliable_share_of_wrong']):>9} {f['band95_share']:6.2f} {kn:>10}")
    return "\n".join(lines)


def run_case(*, quick: bool, seed0: int, log) -> dict[str, Any]:
    labs = 2 if quick else LABS
    scenes = 2 if quick else SCENES_PER_LAB
    t0 = time.perf_counter()
    rows = [r for lab in range(labs) for r in run_lab(lab, seed0=seed0, scenes=scenes, log=log)]
    s = summarise(rows)
    log(table(s))
    return {"summary": s, "rows": rows, "time_s": time.perf_counter() - t0,
            "targets": {"joints_recovered_share": 1.0, "joints_mean_deg": 0.1, "joints_max_deg": 0.5,
                        "force_mean_component_n": 0.005, "force_mean_fz_n": 0.003,
                        "reliable_share_of_right": 0.95, "reliable_share_of_wrong": 0.02,
                        "knocked_flagged_share": 0.95}}
