"""``trirod calibrate cameras|board|model`` and ``trirod dataset make|show``: calibration, twin datasets.

``trirod calibrate cameras`` (docs/calibration.md): board images in one folder per camera
(``--images LEFT_DIR RIGHT_DIR``) or in one folder holding a sub-folder per camera
(``--images DIR``); views pair up by sorted file name, and the reference view (the board on
its fixture, at the pose given by ``--fixture`` or the ``--fixture-*`` flags) is the first
file unless ``--reference NAME`` says otherwise. Writes the calibration JSON (design.md
section 5, with a short ``calibration`` summary beside ``cameras``) and the full quality
report (``NAME.report.json``); ``--json`` prints both. ``trirod calibrate board`` draws the
board to print.

``trirod calibrate model`` reads a dataset folder (below, or one made by hand with the same
``index.json``): the unloaded samples (zero force and moment, no ``mass_g``) at known
commanded joints give the joint offsets and refined camera poses; each sample with a
``mass_g`` (a known hanging mass) and its unloaded ``reference`` at the same joints gives
the rods' stiffness scale (EI). Only ``q_rad`` (or ``q_deg``), ``force_n``, ``moment_nm``,
``images``, ``mass_g`` and ``reference`` of the index are read; ``twin.json`` never.

A dataset folder (``trirod dataset make``)::

    cams.json            nominal calibration (design.md section 5): what estimators get
    twin.json            the twin's truth: seed, true robot and cameras, optics, spread
    index.json           the samples: q, force, moment, file names
    000/left.png ...     one 8-bit image per camera
    000/truth.json       q, force, moment, true platform pose, true rod centrelines
                         (with --mass-g M every pose is followed by a loaded sample:
                         ``mass_g`` and ``reference``, the index of the unloaded one)
    calibration/<cam>/   board views by the true cameras (with --calibration-views)

``-o FILE.mcap`` writes the same samples in the recording format instead (docs/recording.md:
one capture per sample with its index record, lossless PNG frames, the truth on ``/truth``,
``cams.json`` and ``twin.json`` as attachments); ``trirod dataset convert DIR -o FILE.mcap``
turns a folder into one. ``calibrate model --dataset`` and ``dataset show`` read both.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from model.errors import InvalidRequest

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm"}


def register(sub: argparse._SubParsersAction) -> None:
    cal = sub.add_parser("calibrate", help="calibrate the cameras (chessboard), the robot model (images) or the "
                                           "servos (currents)")
    cal_sub = cal.add_subparsers(dest="what", metavar="WHAT")
    cal_sub.required = True
    p = cal_sub.add_parser("cameras", help="intrinsics and the cameras' poses in the robot's world frame, with a "
                                           "quality report (docs/calibration.md)")
    p.add_argument("--images", nargs="+", required=True, metavar="DIR",
                   help="one folder per camera, or one folder with a sub-folder per camera")
    add_board_arguments(p)
    p.add_argument("--reference", help="file name (without suffix) of the reference view (default: the first)")
    fx = p.add_argument_group("reference fixture (default: upright on the robot's axis, centre at z = 80 mm, "
                              "printed face towards +x)")
    fx.add_argument("--fixture", metavar="FIXTURE.json",
                    help="the fixture pose as a file: center_m [3] and rotation_vector [3] (of R_world_board) "
                         "or azimuth_rad / tilt_rad / roll_rad")
    fx.add_argument("--fixture-xyz-mm", "--board-center-mm", dest="fixture_xyz_mm", type=float, nargs=3,
                    metavar=("X", "Y", "Z"), help="centre of the board's squares, world frame [mm] (default 0 0 80)")
    fx.add_argument("--fixture-azimuth-deg", type=float, metavar="DEG",
                    help="direction the printed face looks to, from +x towards +y [deg] (default 0)")
    fx.add_argument("--fixture-tilt-deg", type=float, metavar="DEG",
                    help="face turned up from the horizontal [deg] (90: lying flat, face up; default 0)")
    fx.add_argument("--fixture-roll-deg", type=float, metavar="DEG",
                    help="board turned about its face's normal, clockwise as seen from the front [deg] (default 0)")
    p.add_argument("--allow-unseen-reference", action="store_true",
                   help="place a camera that does not see the reference board through the views it shares "
                        "with the others (default: refuse)")
    p.add_argument("--free-k3", action="store_true", help="also fit k3 (wide-angle lenses; default: k3 = 0)")
    p.add_argument("-o", "--output", required=True, help="calibration JSON to write (design.md section 5)")
    p.add_argument("--report", metavar="REPORT.json",
                   help="quality report to write (default: beside -o, NAME.report.json)")
    p.add_argument("--json", action="store_true", help="print the cameras and the whole report as one JSON object")
    p.set_defaults(func=_calibrate)
    b = cal_sub.add_parser("board", help="draw a calibration board as printed (PNG, to print at 100 %% scale)")
    add_board_arguments(b)
    b.add_argument("--px-per-mm", type=float, default=10.0, help="resolution [px/mm] (default 10: 254 dpi)")
    b.add_argument("--margin-mm", type=float, default=10.0, help="white margin around the squares [mm] (default 10)")
    b.add_argument("--axes", action="store_true", help="draw the board frame in the margin (needs --margin-mm >= 8)")
    b.add_argument("-o", "--output", required=True, help="PNG to write")
    b.set_defaults(func=_board)
    mc = cal_sub.add_parser("model", help="joint offsets and rod stiffness (EI) from images at known joints "
                                          "(paper IV-A), written into the robot configuration")
    mc.add_argument("--dataset", required=True, metavar="DIR",
                    help="dataset folder with index.json (e.g. `trirod dataset make --mass-g 50`)")
    mc.add_argument("--calib", metavar="CAMS.json", help="camera calibration (default: the dataset's cams.json)")
    mc.add_argument("--config", metavar="ROBOT.toml", help="robot configuration to start from (default: nominal)")
    mc.add_argument("-o", "--output", required=True, metavar="ROBOT_OUT.toml", help="calibrated configuration to write")
    mc.add_argument("--cameras-out", metavar="CAMS_OUT.json",
                    help="refined cameras to write (default: beside -o, ROBOT_OUT.cams.json)")
    refine = mc.add_mutually_exclusive_group()
    refine.add_argument("--refine-cameras", dest="refine_cameras", action="store_true", default=None,
                        help="also fit the camera poses on the rods (default when the calibration is not registered "
                             "to the robot by a board on the reference fixture)")
    refine.add_argument("--no-refine-cameras", dest="refine_cameras", action="store_false",
                        help="keep the camera poses, fit the joint offsets and EI alone (the paper; default for a "
                             "calibration from `trirod calibrate cameras`, whose poses the fixture registered)")
    mc.add_argument("--json", action="store_true", help="print one JSON object (SI units and the figures)")
    mc.set_defaults(func=_calibrate_model)
    from .servo_calibration import add_parser as _add_servo_calibration

    _add_servo_calibration(cal_sub)

    ds = sub.add_parser("dataset", help="synthetic twin datasets")
    ds_sub = ds.add_subparsers(dest="what", metavar="WHAT")
    ds_sub.required = True
    m = ds_sub.add_parser("make", help="render twin image pairs with their truth")
    m.add_argument("-o", "--output", required=True,
                   help="folder to create, or a FILE.mcap: the recording format (docs/recording.md), lossless PNG")
    m.add_argument("--seed", type=int, default=0, help="twin seed (default 0)")
    m.add_argument("--count", type=int, default=3, help="random poses when no --q-deg (default 3)")
    m.add_argument("--q-deg", type=float, nargs=3, action="append", metavar=("Q1", "Q2", "Q3"),
                   help="joint angles [deg]; repeat for several samples")
    m.add_argument("--max-q-deg", type=float, default=75.0, help="range of random poses [deg]")
    m.add_argument("--force", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("FX", "FY", "FZ"),
                   help="force on the platform [N]")
    m.add_argument("--moment", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("MX", "MY", "MZ"),
                   help="moment on the platform [N m]")
    m.add_argument("--mass-g", type=float, default=0.0,
                   help="also render every pose with this mass hanging from the platform [g], as an extra "
                        "sample after the unloaded one (for `trirod calibrate model`; default 0: none)")
    m.add_argument("--calibration-views", type=int, default=0,
                   help="also render this many board views per camera, the first on the default fixture "
                        "(0: none)")
    m.add_argument("--calibration-board", choices=("chessboard", "charuco"), default="chessboard",
                   help="board of those views (default chessboard 9x6, 20 mm; charuco: the same squares with "
                        "15 mm DICT_5X5_100 markers)")
    m.add_argument("--scale", type=float, default=1.0, help="image scale (0.5: 1280 x 960)")
    m.add_argument("--scene", choices=("clean", "lab"), default="clean",
                   help="the twin's clean scene (default) or a lab's room, light and optics (the unloaded samples "
                        "under the lab's first light, the loaded ones under its second)")
    m.set_defaults(func=_make)

    c = ds_sub.add_parser("convert", help="write a dataset folder again as an MCAP file (the recording format)")
    c.add_argument("folder", help="a dataset folder (index.json)")
    c.add_argument("-o", "--output", required=True, help="FILE.mcap to write")
    c.set_defaults(func=_convert)

    s = ds_sub.add_parser("show", help="draw the model's projection over a sample (paper Fig. 10)")
    s.add_argument("folder", help="a dataset folder or an MCAP file (a dataset or a recording)")
    s.add_argument("--sample", type=int, default=0, help="sample index (default 0)")
    s.add_argument("--q-deg", type=float, nargs=3, metavar=("Q1", "Q2", "Q3"),
                   help="model joint angles [deg] (default: the sample's true q)")
    s.add_argument("--force", type=float, nargs=3, metavar=("FX", "FY", "FZ"),
                   help="model force [N] (default: the sample's)")
    s.add_argument("--config", help="model configuration TOML (default: nominal)")
    s.add_argument("--calib", help="calibration JSON (default: the dataset's cams.json)")
    s.add_argument("-o", "--output", required=True, help="PNG to write")
    s.set_defaults(func=_show)


# --- calibrate ----------------------------------------------------------------------------


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)


def read_gray(path: Path) -> np.ndarray:
    """An image file as 8-bit grey (colour converted); one clear error if unreadable."""
    from model.imaging.boards import to_gray

    from .images import read_image

    return to_gray(read_image(path))


def _camera_folders(dirs: list[str]) -> list[Path]:
    paths = [Path(d) for d in dirs]
    for p in paths:
        if not p.is_dir():
            raise InvalidRequest(f"--images: {p} is not a folder")
    if len(paths) == 1:
        subs = sorted(d for d in paths[0].iterdir() if d.is_dir() and _image_files(d))
        if subs:
            return subs
    return paths


def add_board_arguments(p: argparse.ArgumentParser) -> None:
    """The board's flags (one definition for every command that needs a board)."""
    g = p.add_argument_group("board (docs/calibration.md)")
    g.add_argument("--board-type", choices=("chessboard", "charuco"), default="chessboard",
                   help="chessboard (default) or ChArUco (recommended: partial views are used)")
    g.add_argument("--board", default="9x6",
                   help="inner corners COLSxROWS (default 9x6: 10 x 7 squares, the outer top-left square black)")
    g.add_argument("--square-mm", type=float, default=20.0, help="square side [mm] (default 20)")
    g.add_argument("--marker-mm", type=float, help="ChArUco marker side [mm] (default 3/4 of the square)")
    g.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco marker dictionary (default DICT_5X5_100)")


def board_from_args(args: argparse.Namespace):
    from model.imaging.boards import CharucoBoard, Chessboard

    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise InvalidRequest(f"--board: expected COLSxROWS like 9x6, got {args.board!r}") from None
    for flag, v in (("--square-mm", args.square_mm), ("--marker-mm", args.marker_mm)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise InvalidRequest(f"{flag}: must be a length > 0 [mm], got {v}")
    if args.board_type == "chessboard":
        if args.marker_mm is not None:
            raise InvalidRequest("--marker-mm: only for --board-type charuco")
        return Chessboard(cols, rows, args.square_mm * 1e-3)
    marker = args.marker_mm if args.marker_mm is not None else 0.75 * args.square_mm
    return CharucoBoard(cols, rows, args.square_mm * 1e-3, marker * 1e-3, args.dictionary)


def _fixture_from_args(args: argparse.Namespace):
    from model.imaging.calibration import DEFAULT_FIXTURE, FixturePose, load_fixture

    flags = {"--fixture-xyz-mm": args.fixture_xyz_mm, "--fixture-azimuth-deg": args.fixture_azimuth_deg,
             "--fixture-tilt-deg": args.fixture_tilt_deg, "--fixture-roll-deg": args.fixture_roll_deg}
    given = [k for k, v in flags.items() if v is not None]
    if args.fixture:
        if given:
            raise InvalidRequest(f"{given[0]}: give the fixture pose as --fixture FILE or as flags, not both")
        return load_fixture(args.fixture)
    if not given:
        return DEFAULT_FIXTURE
    for k, v in flags.items():
        vals = v if isinstance(v, (list, tuple)) else [v]
        if v is not None and not all(math.isfinite(x) for x in vals):
            raise InvalidRequest(f"{k}: must be finite, got {v}")
    xyz = np.asarray(args.fixture_xyz_mm, float) * 1e-3 if args.fixture_xyz_mm else DEFAULT_FIXTURE.center
    return FixturePose.facing(tuple(xyz), math.radians(args.fixture_azimuth_deg or 0.0),
                              math.radians(args.fixture_tilt_deg or 0.0), math.radians(args.fixture_roll_deg or 0.0))


def _calibrate(args: argparse.Namespace) -> int:
    from model.imaging.boards import detect_board
    from model.imaging.calibration import CalibrationOptions, calibrate_from_detections
    from model.imaging.camera import camera_to_dict, save_cameras

    board = board_from_args(args)
    fixture = _fixture_from_args(args)
    out = Path(args.output)
    report_path = Path(args.report) if args.report else out.with_name(out.stem + ".report.json")
    if report_path.resolve() == out.resolve():
        raise InvalidRequest("--report: must not be the calibration file itself")
    folders = _camera_folders(args.images)
    names = [f.name for f in folders]
    if len(set(names)) != len(names):
        raise InvalidRequest(f"--images: camera folders need distinct names, got {names}")
    files = [_image_files(f) for f in folders]
    stems = [[p.stem for p in fs] for fs in files]
    for n, s in zip(names, stems):
        if not s:
            raise InvalidRequest(f"--images: no image in {n}")
        if s != stems[0]:
            raise InvalidRequest(f"--images: camera {n} does not have the same file names as {names[0]}")
    reference = 0
    if args.reference is not None:
        if args.reference not in stems[0]:
            raise InvalidRequest(f"--reference: no view named {args.reference!r}")
        reference = stems[0].index(args.reference)
    t0 = time.perf_counter()
    detections = []
    for name, fs in zip(names, files):
        detections.append([detect_board(read_gray(p), board) for p in fs])
    options = CalibrationOptions(fix_k3=not args.free_k3, require_reference=not args.allow_unseen_reference)
    cameras, report = calibrate_from_detections(detections, board, fixture, names=names, reference=reference,
                                                view_names=stems[0], options=options)
    rep = report.to_dict()
    save_cameras(list(cameras), out, calibration=report.file_entry(report_path.name, made_at=time.time()))
    report_path.write_text(json.dumps(rep, indent=1) + "\n", encoding="utf-8")
    elapsed = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"output": str(out), "report_file": str(report_path),
                          "cameras": [camera_to_dict(c) for c in cameras], "report": rep, "time_s": elapsed}))
        return 0
    print(f"board: {board.label()}; reference view {report.reference_name}")
    for cam, c in zip(cameras, report.cameras):
        rejected = [v for v in c.views if not v.used]
        ref = (f"reference RMS {c.reference.rms_px:.3f} px at {c.reference.obliquity_deg:.0f} deg"
               if c.reference.seen else f"reference: {c.reference.message}")
        print(f"{cam.name}: RMS {c.rms_px:.3f} px over {c.views_used} views ({len(rejected)} left out), "
              f"coverage {100 * c.coverage:.0f} %, f = ({cam.fx:.1f}, {cam.fy:.1f}) px, "
              f"centre {np.round(1e3 * cam.center_world, 1).tolist()} mm; {ref}")
        for v in rejected:
            print(f"  view {v.name}: {v.reason}")
    for st in report.stereo:
        print(f"{st.second} vs {st.first}: baseline {st.baseline_mm:.1f} mm, epipolar RMS {st.epipolar_rms_px:.3f} px, "
              f"stereoCalibrate RMS {st.stereo_rms_px:.3f} px, differs from the final poses by "
              f"{st.vs_final_rotation_deg:.3f} deg / {st.vs_final_translation_mm:.2f} mm")
    for w in report.warnings:
        print(f"warning: {w}")
    print(f"wrote {out} and {report_path} ({elapsed:.1f} s)")
    return 0


def _board(args: argparse.Namespace) -> int:
    from model.imaging.boards import board_print, draw_board_frame

    board = board_from_args(args)
    img = board_print(board, px_per_mm=args.px_per_mm, margin_mm=args.margin_mm)
    if args.axes:
        img = draw_board_frame(img, board, px_per_mm=args.px_per_mm, margin_mm=args.margin_mm)
    if not cv2.imwrite(args.output, img):
        raise InvalidRequest(f"-o: cannot write {args.output}")
    w, h = board.extent
    print(f"wrote {args.output}: {board.label()}, squares {1e3 * w:g} x {1e3 * h:g} mm; print at "
          f"{25.4 * args.px_per_mm:g} dpi (100 % scale) and check one square with a ruler")
    return 0


# --- calibrate model -----------------------------------------------------------------------


def _q_of(sample: dict, where: str) -> np.ndarray:
    if "q_rad" in sample:
        q = np.asarray(sample["q_rad"], float)
    elif "q_deg" in sample:
        q = np.radians(np.asarray(sample["q_deg"], float))
    else:
        raise InvalidRequest(f"{where}: no q_rad or q_deg")
    if q.shape != (3,) or not np.all(np.isfinite(q)):
        raise InvalidRequest(f"{where}: q must be three finite joint angles")
    return q


def _calibrate_model(args: argparse.Namespace) -> int:
    from model import load_config, save_config
    from model.estimation import calibrate_model, uncertainty_to_dict
    from model.imaging.camera import registered_to_robot, save_cameras

    from app.recording.dataset import open_dataset

    ds = open_dataset(args.dataset, calib=args.calib)
    samples, cams, cams_extra = ds.samples, ds.cameras, ds.cameras_extra
    index_path = Path(ds.source.name)
    registered = registered_to_robot(cams_extra)
    refine_cameras = (not registered) if args.refine_cameras is None else bool(args.refine_cameras)
    config = load_config(args.config)
    out = Path(args.output)
    cams_out = Path(args.cameras_out) if args.cameras_out else out.with_suffix(".cams.json")

    unloaded, loaded = [], []
    for k, smp in enumerate(samples):
        where = f"{index_path.name}: samples[{k}]"
        if not isinstance(smp, dict):
            raise InvalidRequest(f"{where}: not an object")
        mass = smp.get("mass_g")
        if mass:
            if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
                raise InvalidRequest(f"{where}: mass_g must be a positive number of grams")
            loaded.append(k)
        elif not np.any(smp.get("force_n") or [0.0]) and not np.any(smp.get("moment_nm") or [0.0]):
            unloaded.append(k)
    if len(unloaded) < 2:
        raise InvalidRequest(f"--dataset: {len(unloaded)} unloaded sample(s); the joint offsets need at least two "
                             f"known configurations")
    qs = {k: _q_of(samples[k], f"samples[{k}]") for k in unloaded + loaded}
    pairs_idx = []
    for k in loaded:
        ref = samples[k].get("reference")
        if ref is None:  # a hand-made index: the unloaded sample at the same joints
            ref = next((u for u in unloaded if np.allclose(qs[u], qs[k], atol=1e-9)), None)
        if ref not in unloaded:
            raise InvalidRequest(f"samples[{k}]: no unloaded sample at the same joints to tare the load on")
        pairs_idx.append((ref, k))

    t0 = time.perf_counter()
    imgs = {k: ds.images(k) for k in unloaded + loaded}
    frames = [(imgs[k], qs[k]) for k in unloaded]
    g = np.asarray(config.gravity, float)
    pairs = [(imgs[u], imgs[k], qs[k], float(samples[k]["mass_g"]) * 1e-3 * g) for u, k in pairs_idx]
    print(f"calibrating on {len(frames)} unloaded and {len(pairs)} loaded samples ...", file=sys.stderr)
    cal = calibrate_model(frames, pairs, cams, config, refine_cameras=refine_cameras)
    summary = {
        "refined_cameras": refine_cameras, "cameras_registered": registered,
        "joint_offsets_rad": [float(v) for v in cal.config.joint_offsets],
        "joint_offsets_deg": [float(v) for v in cal.joint_offsets_deg],
        "stiffness_scale": float(cal.stiffness_scale),
        "stiffness_calibrated": bool(pairs),
        "force_model_error": float(cal.force_model_error),
        "rms_px": float(cal.rms_px),
        "camera_rotation_deg": np.asarray(cal.camera_rotation_deg).tolist(),
        "camera_translation_mm": np.asarray(cal.camera_translation_mm).tolist(),
        "n_unloaded": len(frames), "n_loaded": len(pairs),
    }
    save_config(cal.config, out)
    u_out = out.with_suffix(".uncertainty.json")
    if cal.uncertainty is not None:  # the estimates' model covariance with this model (trirod estimate --uncertainty)
        u_out.write_text(json.dumps(uncertainty_to_dict(cal.uncertainty)) + "\n", encoding="utf-8")
    kept = {"calibration": cams_extra["calibration"]} if registered and not refine_cameras else {}
    save_cameras(list(cal.cameras), cams_out, **kept, model_calibration={
        k: summary[k] for k in ("rms_px", "refined_cameras", "camera_rotation_deg", "camera_translation_mm",
                                "n_unloaded")})
    elapsed = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"output": str(out), "cameras_output": str(cams_out),
                          "uncertainty_output": str(u_out) if cal.uncertainty is not None else None, **summary,
                          "time_s": elapsed}))
    else:
        print("joint offsets     " + "  ".join(f"{v:+.3f}" for v in cal.joint_offsets_deg) + " deg")
        if pairs:
            print(f"EI scale          {cal.stiffness_scale:.4f}  (force model error {100 * cal.force_model_error:.1f} %)")
        else:
            print(f"EI scale          {cal.stiffness_scale:.4f}  (unchanged: no loaded sample)")
        print(f"residual RMS      {cal.rms_px:.3f} px over {len(frames)} unloaded samples")
        if refine_cameras:
            for cam, r, t in zip(cal.cameras, cal.camera_rotation_deg, cal.camera_translation_mm):
                print(f"camera {cam.name:10s} moved by {np.linalg.norm(r):.3f} deg, {np.linalg.norm(t):.3f} mm")
        else:
            why = "registered to the robot by the board on its fixture" if registered else "--no-refine-cameras"
            print(f"camera poses kept ({why})")
        also = f", {u_out}" if cal.uncertainty is not None else ""
        print(f"wrote {out}, {cams_out}{also} ({elapsed:.1f} s)")
    return 0


# --- dataset make --------------------------------------------------------------------------


def _make(args: argparse.Namespace) -> int:
    from model.imaging.board_render import render_board_view, session_poses
    from model.imaging.boards import CharucoBoard, Chessboard
    from model.imaging.calibration import DEFAULT_FIXTURE
    from model.imaging.camera import camera_to_dict, default_cameras, save_cameras
    from model.imaging.twin import make_twin, twin_equilibrium, twin_images

    if not (0 < args.scale <= 1):
        raise InvalidRequest(f"--scale: must be in (0, 1], got {args.scale}")
    out = Path(args.output)
    as_mcap = out.suffix.lower() == ".mcap"
    if as_mcap and out.exists():
        raise InvalidRequest(f"--output: {out} exists")
    if as_mcap and args.calibration_views:
        raise InvalidRequest("--calibration-views: board views are written to a dataset folder only")
    if not as_mcap and out.exists() and any(out.iterdir()):
        raise InvalidRequest(f"--output: {out} exists and is not empty")
    nominal = [c.scaled(args.scale) if args.scale != 1 else c for c in default_cameras()]
    twin = make_twin(args.seed, nominal_cameras=nominal)
    rng = np.random.default_rng([args.seed, 1])
    if args.q_deg:
        qs = [np.radians(q) for q in args.q_deg]
    else:
        if args.count < 1:
            raise InvalidRequest(f"--count: must be >= 1, got {args.count}")
        qs = [rng.uniform(0.0, math.radians(args.max_q_deg), 3) for _ in range(args.count)]
    force, moment = np.asarray(args.force, float), np.asarray(args.moment, float)
    if not (math.isfinite(args.mass_g) and args.mass_g >= 0):
        raise InvalidRequest(f"--mass-g: must be a mass >= 0 [g], got {args.mass_g}")
    hanging = args.mass_g * 1e-3 * np.asarray(twin.config.gravity, float)
    # (q, force, mass [g], index of the unloaded sample at the same q or None)
    plan = []
    for q in qs:
        plan.append((q, force, 0.0, None))
        if args.mass_g > 0:
            plan.append((q, force + hanging, args.mass_g, len(plan) - 1))
    if as_mcap:
        from app.recording.dataset import DatasetWriter

        writer = DatasetWriter(out, twin.nominal_cameras, twin=twin.to_dict())
    else:
        out.mkdir(parents=True, exist_ok=True)
        save_cameras(list(twin.nominal_cameras), out / "cams.json")
        (out / "twin.json").write_text(json.dumps(twin.to_dict(), indent=2) + "\n", encoding="utf-8")
    lab = layers = None
    if args.scene == "lab":
        from model.imaging.lab import draw_lab_scene, lab_images, lab_layers

        lab = draw_lab_scene(args.seed, twin.config)
        layers = lab_layers(twin, lab)
    index, eq, eqs = [], None, {}
    for k, (q, f, mass_g, ref) in enumerate(plan):
        eq = twin_equilibrium(twin, q, f, moment, initial=eq if ref is None else eqs[ref])
        eqs[k] = eq
        if lab is not None:  # the light changes between an unloaded sample and its loaded one
            imgs = lab_images(twin, lab, q, f, moment, rng=rng, layers=layers, equilibrium=eq,
                              light=0 if ref is None else 1)
        else:
            imgs = twin_images(twin, q, f, moment, rng=rng, equilibrium=eq)
        d = out / f"{k:03d}"
        names = [f"{d.name}/{cam.name}.png" for cam in twin.cameras]
        if not as_mcap:
            d.mkdir()
            for cam, img in zip(twin.cameras, imgs):
                cv2.imwrite(str(d / f"{cam.name}.png"), img)
        truth = {
            "q_rad": list(map(float, q)),
            "q_deg": list(map(float, np.degrees(q))),
            "force_n": f.tolist(),
            "moment_nm": moment.tolist(),
            "platform_position_m": eq.platform_position.tolist(),
            "platform_rotation_vector": eq.platform_rotation_vector.tolist(),
            "rods_m": eq.rod_points.tolist(),
            "images": names,
            "twin_seed": twin.seed,
            "scene": args.scene,
        }
        if mass_g:
            truth["mass_g"] = float(mass_g)
            truth["reference"] = ref  # the unloaded sample at the same joints
        record = {k2: truth[k2] for k2 in ("q_rad", "q_deg", "force_n", "moment_nm", "images", "mass_g",
                                           "reference") if k2 in truth}
        if as_mcap:
            del record["images"]
            writer.add(imgs, record, {k2: truth[k2] for k2 in ("q_rad", "force_n", "moment_nm", "platform_position_m",
                                                               "platform_rotation_vector", "rods_m")})
        else:
            (d / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
        index.append(record)
        load = f", {mass_g:g} g hanging" if mass_g else ""
        print(f"{d.name}: q = {np.degrees(q).round(2).tolist()} deg{load}", file=sys.stderr)
    if as_mcap:
        writer.close()
        print(f"wrote {len(plan)} samples to {out}")
        return 0
    if args.calibration_views:
        board = CharucoBoard() if args.calibration_board == "charuco" else Chessboard()
        first = (DEFAULT_FIXTURE.R_world_board, DEFAULT_FIXTURE.t_world_board(board))
        poses = session_poses(list(twin.cameras), board, args.calibration_views, np.random.default_rng([args.seed, 2]),
                              first=first)
        for cam, optics in zip(twin.cameras, twin.optics):
            cd = out / "calibration" / cam.name
            cd.mkdir(parents=True)
            for v, (R, t) in enumerate(poses):
                img = render_board_view(cam, board, R, t, optics=optics, rng=rng)
                cv2.imwrite(str(cd / f"{v:03d}.png"), img)
    (out / "index.json").write_text(json.dumps({
        "cameras": [camera_to_dict(c)["name"] for c in twin.cameras],
        "calibration": "cams.json",
        "truth": "twin.json",
        "samples": index,
    }, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(plan)} samples to {out}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from app.recording.dataset import convert_folder

    n = convert_folder(args.folder, args.output)
    print(f"wrote {n} samples to {args.output}")
    return 0


# --- dataset show --------------------------------------------------------------------------

_COLOURS = ((60, 80, 255), (80, 220, 80), (255, 160, 40))  # BGR per rod


def _show(args: argparse.Namespace) -> int:
    from model import load_config, solve
    from model.imaging.render import project_centrelines, scene_from_equilibrium

    from app.recording.dataset import open_dataset

    ds = open_dataset(args.folder, calib=args.calib)
    samples = ds.samples
    if not 0 <= args.sample < len(samples):
        raise InvalidRequest(f"--sample: {args.sample} out of range (0 to {len(samples) - 1})")
    sample = samples[args.sample]
    cams = ds.cameras
    images = ds.images(args.sample)
    config = load_config(args.config)
    if args.q_deg is None and sample.get("q_rad") is None:
        raise InvalidRequest("--q-deg: the sample has no joints")
    q = np.radians(args.q_deg) if args.q_deg else np.asarray(sample["q_rad"])
    force = np.asarray(args.force) if args.force else np.asarray(sample.get("force_n") or (0.0, 0.0, 0.0))
    eq = solve(config, q, force, sample.get("moment_nm")).require_converged()
    scene = scene_from_equilibrium(eq)
    panels = []
    for img, cam in zip(images, cams):
        panels.append(draw_tube_outlines(img, cam, scene, project_centrelines(cam, scene)))
    h = max(p.shape[0] for p in panels)
    canvas = np.concatenate([cv2.copyMakeBorder(p, 0, h - p.shape[0], 0, 8, cv2.BORDER_CONSTANT) for p in panels], 1)
    label = f"model at q = {np.degrees(q).round(2).tolist()} deg, force = {np.round(force, 3).tolist()} N"
    cv2.putText(canvas, label, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.4, (255, 255, 255), 2, cv2.LINE_AA)
    if not cv2.imwrite(args.output, canvas):
        raise InvalidRequest(f"-o: cannot write {args.output}")
    print(f"wrote {args.output}")
    return 0


def draw_tube_outlines(gray: np.ndarray, camera, scene, centrelines) -> np.ndarray:
    """Colour image: the grey image with the model's rod outlines and centrelines drawn
    over it (visible parts solid, hidden parts as dots), the sphere outline in white."""
    from model.imaging.render import project_tubes

    out = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    shift = 4
    tp = project_tubes(camera, scene.rods, scene.rod_diameter)
    for i in range(scene.rods.shape[0]):
        colour = _COLOURS[i % len(_COLOURS)]
        for edge in (tp.left[i], tp.right[i]):
            pts = np.round(edge * (1 << shift)).astype(np.int32)
            cv2.polylines(out, [pts], False, colour, 1, cv2.LINE_AA, shift)
        pix = centrelines.pixels[i]
        vis = centrelines.visible[i]
        for j in range(len(pix) - 1):
            a = tuple(np.round(pix[j] * (1 << shift)).astype(int))
            b = tuple(np.round(pix[j + 1] * (1 << shift)).astype(int))
            if vis[j] and vis[j + 1]:
                cv2.line(out, a, b, colour, 1, cv2.LINE_AA, shift)
            elif j % 3 == 0:
                cv2.circle(out, a, 2 << shift, colour, -1, cv2.LINE_AA, shift)
    if scene.sphere_center is not None:
        from model.imaging.render import _sphere_outline

        ring = _sphere_outline(camera, scene.sphere_center, scene.sphere_radius, 96)
        cv2.polylines(out, [np.round(ring * (1 << shift)).astype(np.int32)], True, (255, 255, 255), 1,
                      cv2.LINE_AA, shift)
    return out
