"""What the calibration card says of the calibration in use (``GET /api/calibration/overview``).

Read from the hub's :class:`~app.dashboard.parts.SetupPart`: the camera file's ``calibration``
entry (written by the page's camera calibration, ``trirod calibrate cameras`` and a model
calibration that refined the poses) and the record a model calibration saves beside the
configuration. Files written before these records existed say less: the answer then gives
what is known (the file and when it was last written) and None for the rest.
"""

from __future__ import annotations

import math
from pathlib import Path

from app.contracts.calibration import CalibrationInUse, CamerasInUse, ModelInUse
from app.contracts.common import deg

from .parts import SetupPart


def _mtime(source: str) -> float | None:
    try:
        return Path(source).stat().st_mtime
    except (OSError, ValueError):
        return None


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _board(board) -> str:
    if not isinstance(board, dict):
        return ""
    label = board.get("label")
    if isinstance(label, str) and label:
        return label
    kind = "ChArUco" if board.get("type") == "charuco" else "chessboard"
    square = _num(board.get("square_m"))
    size = f", {square * 1e3:g} mm squares" if square is not None else ""
    return f"{kind} {board.get('cols', '?')} x {board.get('rows', '?')}{size}"


def _rms(values) -> list[float | None] | None:
    return [_num(v) for v in values] if isinstance(values, list) else None


def cameras_in_use(setup: SetupPart) -> CamerasInUse:
    entry = setup.calibration_entry if isinstance(setup.calibration_entry, dict) else {}
    refined = entry.get("refined_on_rods") if isinstance(entry.get("refined_on_rods"), dict) else None
    base = entry.get("intrinsics_from") if refined is not None and isinstance(entry.get("intrinsics_from"), dict) \
        else entry
    saved = _mtime(setup.calibration_source)
    if setup.cameras_registered:
        kind = "board"
    elif refined is not None:
        kind = "refined"
    elif saved is None and setup.calibration_source.startswith("nominal"):
        kind = "nominal"
    else:
        kind = "file"
    warnings = base.get("warnings")
    return CamerasInUse(
        source=setup.calibration_source, kind=kind, registered=setup.cameras_registered,
        made_at=_num((refined or entry).get("made_at")), file_saved_at=saved,
        cameras=[c.name for c in setup.cameras], board=_board(base.get("board")), rms_px=_rms(base.get("rms_px")),
        fit_rms_px=None if refined is None else _num(refined.get("fit_rms_px")),
        run_id=None if refined is None else str(refined.get("run_id") or "") or None,
        warnings=[str(w) for w in warnings] if isinstance(warnings, list) else [],
        report=str(base["report"]) if isinstance(base.get("report"), str) else None,
    )


def model_in_use(setup: SetupPart) -> ModelInUse:
    cfg = setup.config
    rec = setup.model_record if isinstance(setup.model_record, dict) and cfg.calibrated else {}
    flag = rec.get("stiffness_calibrated")
    refined = rec.get("refined_cameras")
    return ModelInUse(
        source=setup.config_source, calibrated=cfg.calibrated, made_at=_num(rec.get("made_at")),
        file_saved_at=_mtime(setup.config_source), run_id=str(rec["run_id"]) if rec.get("run_id") else None,
        joint_offsets_deg=deg(cfg.joint_offsets), stiffness_scale=float(cfg.stiffness_scale),
        stiffness_calibrated=flag if isinstance(flag, bool) else None, mass_g=_num(rec.get("mass_g")),
        fit_rms_px=_num(rec.get("fit_rms_px")),
        joint_error_rms_deg_before=_num(rec.get("joint_error_rms_deg_before")),
        joint_error_rms_deg_after=_num(rec.get("joint_error_rms_deg_after")),
        held_out_error_max_deg_before=_num(rec.get("held_out_error_max_deg_before")),
        held_out_error_max_deg_after=_num(rec.get("held_out_error_max_deg_after")),
        refined_cameras=refined if isinstance(refined, bool) else None,
        uncertainty=setup.model_uncertainty is not None,
    )


def calibration_in_use(setup: SetupPart) -> CalibrationInUse:
    """The camera calibration and the robot model in use, with when and how well they were made."""
    return CalibrationInUse(cameras=cameras_in_use(setup), model=model_in_use(setup))
