"""Did a camera move after its calibration? Two tests, each where its evidence is.

- :func:`camera_motion_test`, for a fit of the joints: a camera knocked by a small angle moves
  all it sees by one rigid image motion (a shift and a roll) and nothing in the other cameras;
  joints move the robot's image consistently in every camera and leave its fixed parts where
  they are. One robust Gauss-Newton step over the joints and a rigid motion per camera, from
  the fit, separates the two; a camera whose motion is larger than :data:`MOVED_ANGLE_RAD` and
  than its uncertainty by :data:`MOVED_SIGMAS` moved (an uncalibrated model's, larger than
  :data:`UNCALIBRATED_MOVED_ANGLE_RAD` and explaining the misfit: :data:`MOVED_FIT_PX`) (the joints fitted without it would carry the knock: 0.2 deg
  of one camera put the joints 0.3 to 1.6 deg off on the lab scenes). A model too far off to
  tell (uncalibrated) gets a note instead (:func:`apparent_motion_note`).
- :func:`image_shift`, for a tared force: between the unloaded reference's images and the
  measurement's, the room does not move (the rods move by the load's deflection only): the
  phase correlation of the two images away from the rods measures a camera's shift directly,
  to a tenth of a pixel, whatever the light did in between.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..mechanics.config import RobotConfig
from . import geometric as geo
from .observe import Observation, View

MOVED_ANGLE_RAD = math.radians(0.1)
"""A camera whose image moved by more than this (shift over focal length, or roll) moved ..."""
MOVED_SIGMAS = 15.0
"""... by more than this many of its standard deviations (the model's own misfit moves the
estimate of a still camera by 0.004 to 0.08 deg at 5 to 14 sigmas on the lab scenes and the
clean twin; a knock of 0.2 deg is measured as 0.14 to 0.19 deg, at 40 to 130 sigmas) ..."""
UNCALIBRATED_MOVED_ANGLE_RAD = math.radians(0.35)
"""The same threshold for a model not calibrated with its cameras: the design spread's own
errors (joint offsets, attachments, camera poses) look like motions of 0.06 to 0.3 deg."""
MOVED_MODEL_SIGMAS = 4.0
"""With the model's covariance: a camera's motion beyond this many standard deviations of the
pixel noise and the model's errors together (its calibrated camera pose among them) moved.
Without it (``model_covariance=False``) the thresholds below decide."""
MOVED_FIT_PX = 0.45
"""An uncalibrated model's apparent motion counts only when the model fits the images once
it is freed (RMS below this [px]): the design spread's own errors show apparent motions of
0.06 to 0.3 deg with 0.46 to 1 px left, no evidence of a knock. (A calibrated model's does
not need it: a large knock leaves the one-step fit up to 1.4 px off, the joints being far.)"""
MOVED_SHIFT_PX = 1.0
"""Between a reference and a measurement, a camera whose room moved by more than this [px]."""


def camera_motion_test(fit: geo.FitResult, obs: Observation, config: RobotConfig, huber_px: float, *,
                       shifts: np.ndarray | None = None, uncertainty=None,
                       model_covariance: list | None = None) -> list[dict] | None:
    """Whether a camera moved after its calibration: from the fit, one robust Gauss-Newton step
    over the joints and, per camera, a rigid motion of its image (a shift du, dv [px] and a
    roll about the principal point [rad]: what a knock that turns a camera by a small angle
    does). Joints move all of a robot's image but its fixed parts and in every camera
    consistently; a camera's own motion moves everything it sees by one rigid motion and
    nothing in the others, so the two separate. Per camera: its motion as an angle [rad]
    (the shift over the focal length, and the roll), and the motion's size in units of its
    standard deviation from the pixel noise (``sigmas``) and, given the residuals' derivatives
    with respect to the model's parameters (``shifts`` (N, P), as the model covariance of the
    joints uses them) and their ``uncertainty``, or that part already worked out
    (``model_covariance``, per camera 3 x 3: a tracker's), from both (``sigmas_with_model``):
    a model's own errors (its camera poses among them, as the calibration left them) move
    the estimate as a knock would, and only a motion beyond them is evidence of one.
    None when it cannot be computed (too few nodes)."""
    fr = fit.residuals
    if fit.eq is None or fr is None or fr.J is None or len(obs.views) < 2:
        return None
    params = geo.Parameters((0, 1, 2), np.concatenate([np.asarray(fit.eq.q, float), np.zeros(3)]))
    mv = geo.evaluate(config, params, np.asarray(fit.eq.q, float), obs, initial=fit.eq, jacobian=False)
    if mv is None:
        return None
    ok, r = fr.ok, fr.r
    if int(ok.sum()) < 12 + 3 * len(obs.views):
        return None
    n_c = len(obs.views)
    cols = [fr.J[:, :3]]
    start = 0
    for ci, view in enumerate(obs.views):
        pix = mv.pix[ci].reshape(-1, 2)
        nrm = geo._normals(mv.pix[ci]).reshape(-1, 2)
        cam = view.camera
        Jm = np.zeros((r.size, 3))
        sl = slice(start, start + pix.shape[0])
        dx, dy = pix[:, 0] - cam.K[0, 2], pix[:, 1] - cam.K[1, 2]
        # the residual is n . (model - observed): an image motion of the camera moves the observed
        # rods by +m, the residual by -n . m
        Jm[sl, 0] = -nrm[:, 0]
        Jm[sl, 1] = -nrm[:, 1]
        Jm[sl, 2] = -(nrm[:, 0] * -dy + nrm[:, 1] * dx)
        cols.append(Jm)
        start += pix.shape[0]
    J = np.concatenate(cols, axis=1)[ok]
    rr = r[ok]
    w = np.minimum(1.0, huber_px / np.maximum(np.abs(rr), 1e-12))
    H = (J * w[:, None]).T @ J
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    step = -Hinv @ ((J * w[:, None]).T @ rr)
    res = rr + J @ step
    s2 = float(np.sum(w * res**2) / max(rr.size - J.shape[1], 1))
    # the joints alone, for comparison: how much of the misfit the cameras' motions explain
    Jq = J[:, :3]
    try:
        step_q = -np.linalg.solve((Jq * w[:, None]).T @ Jq, (Jq * w[:, None]).T @ rr)
    except np.linalg.LinAlgError:
        step_q = np.zeros(3)
    rms_q = float(np.sqrt(np.mean((rr + Jq @ step_q) ** 2)))
    rms_m = float(np.sqrt(np.mean(res**2)))
    if model_covariance is None and shifts is not None and uncertainty is not None:
        G = Hinv @ ((J * w[:, None]).T @ shifts[ok])  # how the step follows the model's errors
        full = G @ uncertainty.covariance @ G.T
        model_covariance = [full[3 + 3 * ci: 6 + 3 * ci, 3 + 3 * ci: 6 + 3 * ci] for ci in range(n_c)]
    out = []
    for ci, view in enumerate(obs.views):
        m = step[3 + 3 * ci: 6 + 3 * ci]
        cov = s2 * Hinv[3 + 3 * ci: 6 + 3 * ci, 3 + 3 * ci: 6 + 3 * ci]
        try:
            z = float(np.sqrt(m @ np.linalg.solve(cov, m)))
        except np.linalg.LinAlgError:
            z = 0.0
        f = view.camera.fx
        item = {"camera": view.camera.name, "shift_px": m[:2].tolist(), "roll_rad": float(m[2]),
                "angle_rad": float(max(np.hypot(m[0], m[1]) / f, abs(m[2]))), "sigmas": z,
                "rms_joints_px": rms_q, "rms_with_motion_px": rms_m}
        if model_covariance is not None:
            mc = np.asarray(model_covariance[ci], float)
            try:
                item["sigmas_with_model"] = float(np.sqrt(m @ np.linalg.solve(cov + mc, m)))
            except np.linalg.LinAlgError:
                item["sigmas_with_model"] = 0.0
            item["model_covariance"] = mc
        out.append(item)
    return out


def moved_cameras(motion: list[dict] | None, *, calibrated: bool = True) -> list[dict]:
    """The cameras :func:`camera_motion_test` finds moved: the one that moved most, when beyond
    the thresholds, and any other beyond them by at least 70 % of its motion (a knock of one
    camera leaks a little into the other's estimate). ``calibrated``: the model and cameras
    were calibrated together (else :data:`UNCALIBRATED_MOVED_ANGLE_RAD`)."""
    if not motion:
        return []
    top = max(motion, key=lambda m: m["angle_rad"])
    if all("sigmas_with_model" in m for m in motion):
        # the model's own errors weighed in: a motion beyond them and beyond the angle
        hit = [m for m in motion if m["angle_rad"] > MOVED_ANGLE_RAD and m["sigmas_with_model"] > MOVED_MODEL_SIGMAS]
        return [m for m in hit if m["angle_rad"] >= 0.7 * top["angle_rad"]]
    limit = MOVED_ANGLE_RAD if calibrated else UNCALIBRATED_MOVED_ANGLE_RAD
    if top["angle_rad"] <= limit or top["sigmas"] <= MOVED_SIGMAS:
        return []
    if not calibrated and top["rms_with_motion_px"] >= MOVED_FIT_PX:
        return []  # a model this far off may look moved: the motion must explain the misfit
    return [m for m in motion if m["angle_rad"] > limit and m["sigmas"] > MOVED_SIGMAS
            and m["angle_rad"] >= 0.7 * top["angle_rad"]]


def apparent_motion_note(motion: list[dict] | None, *, calibrated: bool = True) -> str | None:
    """A note when a camera's image sits off the model by more than a knock would make but the
    evidence is not enough to say the camera moved (:func:`moved_cameras`)."""
    if not motion or moved_cameras(motion, calibrated=calibrated):
        return None
    top = max(motion, key=lambda m: m["angle_rad"])
    if top["angle_rad"] <= MOVED_ANGLE_RAD or top["sigmas"] <= MOVED_SIGMAS:
        return None
    if "sigmas_with_model" in top:
        return (f"camera {top['camera']!r}: its image sits {math.degrees(top['angle_rad']):.2f} deg off the model, "
                f"within what the model's own errors can do ({top['sigmas_with_model']:.1f} sd): if a camera was "
                "knocked, register it; a calibration of the model and cameras narrows what can be told")
    return (f"camera {top['camera']!r}: its image sits {math.degrees(top['angle_rad']):.2f} deg off the model "
            f"({top['rms_with_motion_px']:.2f} px left with it freed): the camera moved, or the model and cameras "
            "are not calibrated together (trirod calibrate model)")


SHIFT_MIN_WIDTH = 400
"""The phase correlation works on the image reduced to about this width (1/6 of the paper's
cameras: a knock of 0.1 deg is 1 px there, ECC aligns to a few hundredths)."""
SHIFT_MIN_ECC = 0.6
"""The ECC alignment's correlation below which the room has too little texture to tell a
shift (the clean twin's black velvet): no verdict."""


def image_shift(reference: View, view: View, rods_px: np.ndarray, reach_px: float) -> tuple[float, float, float] | None:
    """How far ``view``'s room moved against ``reference``'s: (du, dv) [px] and the roll [rad]
    about the image centre; None when the room has too little texture to tell
    (:data:`SHIFT_MIN_ECC`). At about :data:`SHIFT_MIN_WIDTH` pixels across, each image
    high-passed (the light's slow changes out), the rods' band (``rods_px`` (R, M, 2) their
    centrelines in the reference, and ``reach_px`` around them, where a load moves them) left
    out: the phase correlation for the shift, then OpenCV's ECC alignment (a Euclidean
    motion) from it for the roll (a knock turns a camera about any axis)."""
    s = max(1, reference.grey.shape[1] // SHIFT_MIN_WIDTH)
    h, w = reference.grey.shape[0] // s, reference.grey.shape[1] // s
    band = np.zeros((h, w), np.uint8)
    pts = [np.round((np.asarray(r) + 0.5) / s - 0.5).astype(np.int32) for r in rods_px]
    cv2.polylines(band, pts, False, 1, max(1, int(round(2 * reach_px / s))))
    out = []
    for v in (reference, view):
        g = cv2.resize(v.grey[: h * s, : w * s], (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        g = g - cv2.GaussianBlur(g, (0, 0), 6.0)
        g[band > 0] = 0.0
        out.append(g)
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (du, dv), _ = cv2.phaseCorrelate(out[0], out[1], win)
    # ECC about the image centre: warp x' = R (x - c) + c + t
    c = np.array([0.5 * (w - 1), 0.5 * (h - 1)])
    warp = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]], np.float32)
    roll = 0.0
    try:
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-4)
        cc, warp = cv2.findTransformECC(out[0], out[1], warp, cv2.MOTION_EUCLIDEAN, crit, (1 - band).astype(np.uint8), 3)
    except cv2.error:
        return None  # no texture to align on
    if not cc > SHIFT_MIN_ECC:
        return None
    roll = float(math.atan2(warp[1, 0], warp[0, 0]))
    # the translation about the centre rather than the origin
    t = warp[:, 2] - (c - warp[:, :2] @ c)
    return s * float(t[0]), s * float(t[1]), roll
