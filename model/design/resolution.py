"""The force resolution a camera setup gives: the Cramer-Rao bound of a tared force.

A tared force is fitted to the sub-pixel offsets of the rods' observed centrelines from the
model's, along each projected rod's image normal (:mod:`model.estimation.geometric`), with a
reference fit of the unloaded robot subtracted. With independent edge samples of standard
deviation ``sigma`` [px], one per pixel of projected rod length, the Fisher information of the
force is ``I = sum_samples a a^T / sigma^2`` with ``a = n^T (d pixel / d point)
(d point / d force)`` [px/N]: the model's exact sensitivities chained with the cameras'
analytic projection Jacobian. Taring doubles the noise variance of each offset. The bound
``2 I^-1`` is what an unbiased estimator cannot beat; the estimators reach about it when the
model is right (docs/estimation.md). Occlusions (rods crossing, the arms) are not removed:
the bound is for a rod seen over its whole length in every camera, inside the image.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..imaging.camera import Camera
from ..mechanics.sensitivity import Sensitivities, sensitivities
from ..mechanics.solver import Equilibrium


def force_information(eq: Equilibrium, cameras: Sequence[Camera], edge_noise_px: float,
                      sens: Sensitivities | None = None) -> np.ndarray:
    """Fisher information (3, 3) [1/N^2] of the force at ``eq`` from one image per camera."""
    sens = sens or sensitivities(eq)
    pts = np.asarray(eq.rod_points)  # (3, N+1, 3)
    dX = sens.drods_dforce  # (3, N+1, 3, 3): rod, node, xyz, force component
    info = np.zeros((3, 3))
    for cam in cameras:
        pix, Jp = cam.project_with_jacobian(pts)  # (3, N+1, 2), (3, N+1, 2, 3)
        depth = cam.depth(pts.reshape(-1, 3)).reshape(pts.shape[:2])
        inside = ((depth > 0) & (pix[..., 0] >= 0) & (pix[..., 0] < cam.width)
                  & (pix[..., 1] >= 0) & (pix[..., 1] < cam.height))
        t = np.gradient(pix, axis=1)  # image tangent per node spacing [px]
        ds = np.linalg.norm(t, axis=-1)  # pixels of rod per node spacing: samples per node
        n = np.stack([-t[..., 1], t[..., 0]], axis=-1) / np.maximum(ds, 1e-12)[..., None]
        w = ds.copy()
        w[:, [0, -1]] *= 0.5  # trapezoid: the end nodes stand for half a spacing
        w *= inside
        a = np.einsum("rnp,rnpk,rnkf->rnf", n, Jp, dX)  # (3, N+1, 3) [px/N]
        info += np.einsum("rn,rnf,rng->fg", w, a, a)
    return info / edge_noise_px**2


def tared_force_covariance(eq: Equilibrium, cameras: Sequence[Camera], edge_noise_px: float,
                           sens: Sensitivities | None = None) -> np.ndarray:
    """Cramer-Rao covariance (3, 3) [N^2] of a tared force at ``eq`` (inf where unobservable)."""
    info = force_information(eq, cameras, edge_noise_px, sens)
    try:
        return 2.0 * np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.inf)
