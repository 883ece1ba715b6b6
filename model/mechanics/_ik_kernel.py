"""Compiled quasi-Newton iterations of the inverse-kinematics system (numba).

The warm inverse kinematics spends its time in a few Broyden iterations, each one residual
assembly of the rods (:func:`model.mechanics._rod_kernel.assemble`); in Python the loop's
overhead would cost as much as the assemblies, so it is compiled like the forward solver's
``chord_iterations``. Unknowns z = (x (24), q (3)); see :mod:`model.mechanics._ik_system`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _rod_kernel as kernel

_NB = dict(cache=True, nogil=True, fastmath=False)


@nb.njit(**_NB)
def _aug_residual(x, Rc, q, target, e_r, e_t, A, beta, arm_length, offsets, direction, joint_offsets,
                  base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                  platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy, r_aug, w):
    theta = np.empty(3)
    for i in range(3):
        theta[i] = direction * q[i] + joint_offsets[i]
    kernel.base_clamps(theta, e_r, e_t, A, beta, arm_length, offsets, direction, base_pos, base_R, dbase_pos, dbase_R)
    kernel.assemble(x, Rc, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                    platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy)
    n = r.shape[0]
    for a in range(n):
        r_aug[a] = r[a]
    for a in range(3):
        r_aug[n + a] = x[18 + a] - target[a]
    s = 0.0
    for a in range(n + 3):
        s += (w[a] * r_aug[a]) ** 2
    return np.sqrt(s)


@nb.njit(**_NB)
def aug_broyden(x, Rc, q, H, w, tol, max_iter, target, e_r, e_t, A, beta, arm_length, offsets, direction,
                joint_offsets, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy, r_aug):
    """Quasi-Newton from the inverse Jacobian H (27, 27), in place on (x, Rc, q, H).

    Each step updates H by Broyden's rank-one ("good") formula. Returns (status, iterations,
    scaled residual): 0 converged, 1 the residual stopped falling by half (left at the better
    state), 2 out of iterations. On return r_aug and Y are those of (x, Rc, q).
    """
    n = r_aug.shape[0]
    res = _aug_residual(x, Rc, q, target, e_r, e_t, A, beta, arm_length, offsets, direction, joint_offsets,
                        base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                        platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy, r_aug, w)
    x_old = np.empty(x.shape[0])
    R_old = np.empty((3, 3))
    q_old = np.empty(3)
    dz = np.empty(n)
    wv = np.empty(3)
    r_old = np.empty(n)
    dr = np.empty(n)
    Hdr = np.empty(n)
    dzH = np.empty(n)
    m = x.shape[0]
    for it in range(max_iter):
        if res < tol:
            return 0, it, res
        if not np.isfinite(res):
            return 1, it, res
        for a in range(n):
            s = 0.0
            for b in range(n):
                s += H[a, b] * r_aug[b]
            dz[a] = -s
        x_old[:] = x
        R_old[:, :] = Rc
        q_old[:] = q
        r_old[:] = r_aug
        for a in range(m):
            x[a] += dz[a]
        for a in range(3):
            wv[a] = dz[21 + a]
            x[21 + a] = 0.0
            q[a] += dz[m + a]
        Rn = Rc @ kernel.so3_exp(wv)
        Rc[:, :] = Rn
        res_new = _aug_residual(x, Rc, q, target, e_r, e_t, A, beta, arm_length, offsets, direction, joint_offsets,
                                base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                                platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy, r_aug, w)
        if not (res_new < 0.5 * res) and res_new >= tol:
            if res_new > res or not np.isfinite(res_new):
                x[:] = x_old
                Rc[:, :] = R_old
                q[:] = q_old
                res = _aug_residual(x, Rc, q, target, e_r, e_t, A, beta, arm_length, offsets, direction,
                                    joint_offsets, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths,
                                    kse_inv, kbt_inv, f, platform_force, ext_moment, Y, TT_none, r, J_dummy,
                                    Jq_dummy, r_aug, w)
                return 1, it + 1, res
            return 1, it + 1, res_new
        for a in range(n):
            dr[a] = r_aug[a] - r_old[a]
        denom = 0.0
        for a in range(n):
            s1 = 0.0
            s2 = 0.0
            for b in range(n):
                s1 += H[a, b] * dr[b]
                s2 += dz[b] * H[b, a]
            Hdr[a] = s1
            dzH[a] = s2
        for a in range(n):
            denom += dz[a] * Hdr[a]
        if abs(denom) > 1e-300:
            for a in range(n):
                ca = (dz[a] - Hdr[a]) / denom
                for b in range(n):
                    H[a, b] += ca * dzH[b]
        res = res_new
    if res < tol:
        return 0, max_iter, res
    return 2, max_iter, res
