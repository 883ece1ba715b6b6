"""``trirod estimate joints|force``: shape-based estimation from camera images (design.md s. 7).

Exit status: 0 for a reliable estimate; 4 when the estimate is printed but flagged
unreliable or not converged (the reasons go to stderr; ``--no-require-reliable`` exits 0
then); 1-3 for errors (bad file, unreadable or wrong-size image, solver failure), one line
on stderr, no traceback.

``estimate joints`` needs no initial guess: without ``--q0-deg`` the global stage searches
the whole joint box; with it, the hint is tried first and the global stage runs only if
the fit from there is unreliable.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from app.contracts.estimates import Estimate

from .images import read_images
from .parser import Parser
from model import load_config
from model.imaging.camera import load_cameras
from model.imaging.views import check_cameras_see_robot
from model.errors import InvalidRequest
from model.estimation import DEFAULT_METHOD, METHODS, GeomOptions, estimate_force, estimate_joints, uncertainty_from_dict

EXIT_UNRELIABLE = 4


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estimate", help="estimate joints or external force from camera images")
    kinds = p.add_subparsers(dest="kind", metavar="KIND")
    kinds.required = True
    common = Parser(add_help=False)
    source = common.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", nargs="+", metavar="IMAGE",
                        help="one image per camera, in the calibration file's order")
    source.add_argument("--recording", metavar="FILE.mcap",
                        help="estimate every capture of a recording again, offline (docs/recording.md): "
                             "-o OUT.csv or OUT.mcap; its calibration and robot configuration unless --calib / "
                             "--config replace them")
    common.add_argument("--calib", metavar="CAMS.json",
                        help="camera calibration (design.md s. 5); required with --images")
    common.add_argument("-o", "--output", metavar="OUT",
                        help="with --recording: the estimates as CSV (one row per capture) or MCAP (.mcap)")
    common.add_argument("--config", help="robot configuration (TOML), e.g. a calibrated one; default: nominal")
    common.add_argument("--uncertainty", metavar="ROBOT.uncertainty.json",
                        help="what the model calibration of --config and --calib left of the model's errors "
                             "(written by `trirod calibrate model`): the estimates' model covariance (geom-lm); "
                             "default: the design spread (an uncalibrated model)")
    common.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help="geom-lm: geometric residuals + robust LM (default); mi-nm: the paper's "
                             "mutual information + Nelder-Mead")
    common.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    common.add_argument("--require-reliable", action=argparse.BooleanOptionalAction, default=True,
                        help=f"exit {EXIT_UNRELIABLE} when the estimate is unreliable or not converged (default); "
                             "--no-require-reliable: exit 0 and print it anyway (its 'reliable' and 'reasons' say so)")
    j = kinds.add_parser("joints", parents=[common], help="joint angles of the unloaded robot")
    j.add_argument("--q0-deg", nargs=3, type=float, default=None, metavar=("Q1", "Q2", "Q3"),
                   help="a hint [deg], e.g. the commanded joints (default: none, the whole joint box is searched)")
    j.set_defaults(func=_joints)
    f = kinds.add_parser("force", parents=[common], help="external force on the platform at fixed joints")
    f.add_argument("--q-deg", nargs=3, type=float, metavar=("Q1", "Q2", "Q3"),
                   help="joint angles [deg] (required with --images)")
    f.add_argument("--z-only", action="store_true", help="estimate fz alone (the paper)")
    f.add_argument("--reference-images", nargs="+", metavar="IMAGE",
                   help="images of the unloaded robot at the same joints: the joints are estimated from them "
                        "(starting at --q-deg) and the force is tared on them (recommended)")
    f.add_argument("--free-joints", action="store_true", help="estimate the joints together with the force (geom-lm)")
    f.set_defaults(func=_force)


def _setup(args):
    if args.calib is None:
        raise InvalidRequest("--calib: the cameras' calibration is needed with --images")
    cams = load_cameras(args.calib)
    config = load_config(args.config)
    check_cameras_see_robot(cams, config)
    images = read_images(args.images)
    if len(images) != len(cams):
        raise InvalidRequest(f"--images: {len(images)} given, the calibration has {len(cams)} cameras")
    return cams, config, images


def _options(args, n_cameras: int):
    """geom-lm's options with ``--uncertainty``'s model covariance (None without it)."""
    if args.uncertainty is None:
        return None
    if args.method != "geom-lm":
        raise InvalidRequest(f"--uncertainty: only geom-lm has a model covariance, not {args.method}")
    try:
        data = json.loads(Path(args.uncertainty).read_text(encoding="utf-8"))
    except OSError as exc:
        raise InvalidRequest(f"--uncertainty: cannot read {args.uncertainty} ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise InvalidRequest(f"--uncertainty: {args.uncertainty} is not valid JSON ({exc})") from None
    return GeomOptions(model_uncertainty=uncertainty_from_dict(data, n_cameras))


def _finite(name, values):
    if not all(math.isfinite(v) for v in values):
        raise InvalidRequest(f"{name}: must be finite numbers")


def _finish(record: Estimate, args, extra_time: float = 0.0) -> int:
    payload = record.model_dump(exclude={"run_id", "captured_at", "reference_run_id"})
    payload["time_s"] = record.time_s + extra_time
    if args.json:
        json.dump(payload, sys.stdout)
        sys.stdout.write("\n")
    else:
        _print_readable(record)
    if not (record.converged and record.reliable):
        print(f"trirod: estimate unreliable: {record.message}", file=sys.stderr)
        return EXIT_UNRELIABLE if args.require_reliable else 0
    return 0


def _print_readable(r: Estimate) -> None:
    def pm(values, std, fmt):
        return ", ".join(fmt.format(v) + ("" if std is None else " +- " + fmt.format(2 * s))
                         for v, s in zip(values, std if std is not None else [0.0] * 3))

    print(f"joints             {pm(r.q_deg, r.q_std_deg, '{:.3f}')} deg" + ("" if r.q_std_deg is None else " (2 sigma)"))
    if r.force_n is not None:
        print(f"force              {pm(r.force_n, r.force_std_n, '{:.4f}')} N (2 sigma), |F| {r.force_norm_n:.4f} N"
              + (", tared" if r.tared else ", untared"))
    print(f"reliable           {r.reliable}" + ("" if r.reliable else f": {r.message}"))
    if r.search is not None and r.search.ran:
        print(f"global search      {r.search.local_fits} local fits from {len(r.search.candidates_deg)} starts")
    rms = "-" if r.rms_px is None else f"{r.rms_px:.2f} px"
    print(f"method             {r.method}, RMS {rms}, {r.n_solves} solves, {r.time_s:.3f} s")


def _joints(args) -> int:
    if args.recording:
        return _recording(args, "joints")
    q0 = None
    if args.q0_deg is not None:
        _finite("--q0-deg", args.q0_deg)
        q0 = np.radians(args.q0_deg)
    cams, config, images = _setup(args)
    est = estimate_joints(images, cams, config, q0=q0, method=args.method, options=_options(args, len(cams)))
    return _finish(Estimate.from_joints(est), args)


def _force(args) -> int:
    if args.recording:
        return _recording(args, "force")
    if args.q_deg is None:
        raise InvalidRequest("--q-deg: the joints are needed with --images")
    _finite("--q-deg", args.q_deg)
    cams, config, images = _setup(args)
    options = _options(args, len(cams))
    q = np.radians(args.q_deg)
    ref = None
    if args.reference_images:
        ref_images = read_images(args.reference_images)
        ref = estimate_joints(ref_images, cams, config, q0=q, method=args.method, options=options)
        if ref.equilibrium is None:
            raise InvalidRequest(f"--reference-images: no joints found in them ({ref.message})")
        q = ref.q  # an unreliable reference makes the force unreliable (exit 4), with its reasons
    est = estimate_force(images, cams, config, q, method=args.method, z_only=args.z_only, reference=ref,
                         free_joints=args.free_joints, options=options)
    return _finish(Estimate.from_force(est, z_only=args.z_only), args, ref.time_s if ref is not None else 0.0)


def _recording(args, kind: str) -> int:
    """Every capture of a recording estimated again (:mod:`app.recording.offline`)."""
    import time

    from app.recording import reader as R
    from app.recording.offline import Output, reestimate, score

    if args.output is None:
        raise InvalidRequest("-o: with --recording, the estimates go to a file (OUT.csv or OUT.mcap)")
    for flag in ("q_deg", "q0_deg", "reference_images"):
        if getattr(args, flag, None):
            raise InvalidRequest(f"--{flag.replace('_', '-')}: not with --recording (the recording has the joints "
                                 "and the reference)")
    info = R.summarize(args.recording)
    config, cams, _ = R.recording_setup(info, calib=args.calib, config=args.config)
    options = _options(args, len(cams))
    total = info.counts.get("/captures", 0)
    out = Output(args.output, kind)
    results = []
    t0 = time.perf_counter()
    try:
        for r in reestimate(args.recording, kind, method=args.method, cameras=cams, config=config, options=options,
                            z_only=bool(getattr(args, "z_only", False))):
            out.add(r)
            results.append(r)
            if not args.json:
                print(f"\r{len(results)}/{total} captures", end="", file=sys.stderr, flush=True)
    finally:
        out.close()
    elapsed = time.perf_counter() - t0
    times = [r.time for r in results]
    span = (times[-1] - times[0]) if len(times) > 1 else 0.0
    summary = {"recording": str(args.recording), "kind": kind, "method": args.method, "output": str(args.output),
               "captures": len(results), "time_s": elapsed,
               "rate_hz": len(results) / elapsed if elapsed > 0 else None,
               "recorded_rate_hz": (len(results) - 1) / span if span > 0 else None,
               "reliable": sum(r.estimate.reliable for r in results), "cut": info.cut,
               "truth": score(results, kind)}
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(file=sys.stderr)
        rate = "" if summary["rate_hz"] is None else f", {summary['rate_hz']:.1f} per s"
        print(f"wrote {args.output}: {len(results)} {kind} estimates ({summary['reliable']} reliable) in "
              f"{elapsed:.1f} s{rate}")
        t = summary["truth"]
        if t.get("with_truth") and kind == "joints":
            print(f"against the twin's truth: mean {t['mean_abs_deg']:.4f} deg, max {t['max_abs_deg']:.4f} deg")
        elif t.get("with_truth"):
            print(f"against the twin's truth: mean {t['mean_abs_n'] * 1e3:.2f} mN, max {t['max_abs_n'] * 1e3:.2f} mN")
    return 0
