"""Compiled hot loop: Cosserat rod shooting with its exact tangent (numba).

Hand-written because no library offers a quasi-static Cosserat shooting kernel that is
fast enough for 0.5 ms solves; numba compiles it once per machine (``cache=True``).

State of one rod, world frame, shape (18,):
    p (0:3) centreline, R (3:12) material frame row-major (columns d1, d2, d3),
    n (12:15) internal force, m (15:18) internal moment.
Cosserat equations (Rucker & Webster 2011), no distributed moment:
    p' = R v,  v = e3 + Kse^-1 R^T n      (shear and extension)
    R' = R hat(u),  u = Kbt^-1 R^T m      (bending and torsion, straight reference)
    n' = -f                               (f: weight per unit length)
    m' = -p' x n
The tangent T (18, k) is integrated with the same RK4 stages, so it is the exact
derivative of the discrete shooting map: Newton converges quadratically and the
implicit-function sensitivities are exact for the discretized model.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_NB = dict(cache=True, nogil=True, fastmath=False)


@nb.njit(**_NB)
def _rhs(y, T, kse_inv, kbt_inv, f, dy, dT):
    """Write dy = F(y) and dT = DF(y) T."""
    n0 = y[12]
    n1 = y[13]
    n2 = y[14]
    m0 = y[15]
    m1 = y[16]
    m2 = y[17]
    # R^T n and R^T m (R row-major at y[3:12])
    rtn0 = y[3] * n0 + y[6] * n1 + y[9] * n2
    rtn1 = y[4] * n0 + y[7] * n1 + y[10] * n2
    rtn2 = y[5] * n0 + y[8] * n1 + y[11] * n2
    rtm0 = y[3] * m0 + y[6] * m1 + y[9] * m2
    rtm1 = y[4] * m0 + y[7] * m1 + y[10] * m2
    rtm2 = y[5] * m0 + y[8] * m1 + y[11] * m2
    v0 = kse_inv[0] * rtn0
    v1 = kse_inv[1] * rtn1
    v2 = 1.0 + kse_inv[2] * rtn2
    u0 = kbt_inv[0] * rtm0
    u1 = kbt_inv[1] * rtm1
    u2 = kbt_inv[2] * rtm2
    # p' = R v
    dp0 = y[3] * v0 + y[4] * v1 + y[5] * v2
    dp1 = y[6] * v0 + y[7] * v1 + y[8] * v2
    dp2 = y[9] * v0 + y[10] * v1 + y[11] * v2
    dy[0] = dp0
    dy[1] = dp1
    dy[2] = dp2
    # R' = R hat(u): column j of R hat(u) -> row r: sum_k R[r,k] hat(u)[k,j]
    for r in range(3):
        a = y[3 + 3 * r]
        b = y[4 + 3 * r]
        c = y[5 + 3 * r]
        dy[3 + 3 * r] = b * u2 - c * u1
        dy[4 + 3 * r] = c * u0 - a * u2
        dy[5 + 3 * r] = a * u1 - b * u0
    dy[12] = -f[0]
    dy[13] = -f[1]
    dy[14] = -f[2]
    dy[15] = -(dp1 * n2 - dp2 * n1)
    dy[16] = -(dp2 * n0 - dp0 * n2)
    dy[17] = -(dp0 * n1 - dp1 * n0)

    k = T.shape[1]
    for j in range(k):
        dn0 = T[12, j]
        dn1 = T[13, j]
        dn2 = T[14, j]
        dm0 = T[15, j]
        dm1 = T[16, j]
        dm2 = T[17, j]
        # dR^T n + R^T dn,  dR^T m + R^T dm
        a0 = T[3, j] * n0 + T[6, j] * n1 + T[9, j] * n2 + y[3] * dn0 + y[6] * dn1 + y[9] * dn2
        a1 = T[4, j] * n0 + T[7, j] * n1 + T[10, j] * n2 + y[4] * dn0 + y[7] * dn1 + y[10] * dn2
        a2 = T[5, j] * n0 + T[8, j] * n1 + T[11, j] * n2 + y[5] * dn0 + y[8] * dn1 + y[11] * dn2
        b0 = T[3, j] * m0 + T[6, j] * m1 + T[9, j] * m2 + y[3] * dm0 + y[6] * dm1 + y[9] * dm2
        b1 = T[4, j] * m0 + T[7, j] * m1 + T[10, j] * m2 + y[4] * dm0 + y[7] * dm1 + y[10] * dm2
        b2 = T[5, j] * m0 + T[8, j] * m1 + T[11, j] * m2 + y[5] * dm0 + y[8] * dm1 + y[11] * dm2
        dv0 = kse_inv[0] * a0
        dv1 = kse_inv[1] * a1
        dv2 = kse_inv[2] * a2
        du0 = kbt_inv[0] * b0
        du1 = kbt_inv[1] * b1
        du2 = kbt_inv[2] * b2
        # dp' = dR v + R dv
        ddp0 = T[3, j] * v0 + T[4, j] * v1 + T[5, j] * v2 + y[3] * dv0 + y[4] * dv1 + y[5] * dv2
        ddp1 = T[6, j] * v0 + T[7, j] * v1 + T[8, j] * v2 + y[6] * dv0 + y[7] * dv1 + y[8] * dv2
        ddp2 = T[9, j] * v0 + T[10, j] * v1 + T[11, j] * v2 + y[9] * dv0 + y[10] * dv1 + y[11] * dv2
        dT[0, j] = ddp0
        dT[1, j] = ddp1
        dT[2, j] = ddp2
        # dR' = dR hat(u) + R hat(du)
        for r in range(3):
            ta = T[3 + 3 * r, j]
            tb = T[4 + 3 * r, j]
            tc = T[5 + 3 * r, j]
            a = y[3 + 3 * r]
            b = y[4 + 3 * r]
            c = y[5 + 3 * r]
            dT[3 + 3 * r, j] = tb * u2 - tc * u1 + b * du2 - c * du1
            dT[4 + 3 * r, j] = tc * u0 - ta * u2 + c * du0 - a * du2
            dT[5 + 3 * r, j] = ta * u1 - tb * u0 + a * du1 - b * du0
        dT[12, j] = 0.0
        dT[13, j] = 0.0
        dT[14, j] = 0.0
        # dm' = -(dp' x n + p' x dn)
        dT[15, j] = -((ddp1 * n2 - ddp2 * n1) + (dp1 * dn2 - dp2 * dn1))
        dT[16, j] = -((ddp2 * n0 - ddp0 * n2) + (dp2 * dn0 - dp0 * dn2))
        dT[17, j] = -((ddp0 * n1 - ddp1 * n0) + (dp0 * dn1 - dp1 * dn0))


@nb.njit(**_NB)
def integrate(y0, T0, length, kse_inv, kbt_inv, f, Y, TT):
    """RK4 from s = 0 to ``length`` in ``Y.shape[0] - 1`` equal steps.

    Y (N+1, 18) receives the state at every node, TT (N+1, 18, k) the tangent.
    """
    n_steps = Y.shape[0] - 1
    k = T0.shape[1]
    h = length / n_steps
    y = y0.copy()
    T = T0.copy()
    yt = np.empty(18)
    Tt = np.empty((18, k))
    k1 = np.empty(18)
    k2 = np.empty(18)
    k3 = np.empty(18)
    k4 = np.empty(18)
    K1 = np.empty((18, k))
    K2 = np.empty((18, k))
    K3 = np.empty((18, k))
    K4 = np.empty((18, k))
    Y[0] = y
    TT[0] = T
    for step in range(n_steps):
        _rhs(y, T, kse_inv, kbt_inv, f, k1, K1)
        for i in range(18):
            yt[i] = y[i] + 0.5 * h * k1[i]
            for j in range(k):
                Tt[i, j] = T[i, j] + 0.5 * h * K1[i, j]
        _rhs(yt, Tt, kse_inv, kbt_inv, f, k2, K2)
        for i in range(18):
            yt[i] = y[i] + 0.5 * h * k2[i]
            for j in range(k):
                Tt[i, j] = T[i, j] + 0.5 * h * K2[i, j]
        _rhs(yt, Tt, kse_inv, kbt_inv, f, k3, K3)
        for i in range(18):
            yt[i] = y[i] + h * k3[i]
            for j in range(k):
                Tt[i, j] = T[i, j] + h * K3[i, j]
        _rhs(yt, Tt, kse_inv, kbt_inv, f, k4, K4)
        for i in range(18):
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            for j in range(k):
                T[i, j] += h / 6.0 * (K1[i, j] + 2.0 * K2[i, j] + 2.0 * K3[i, j] + K4[i, j])
        Y[step + 1] = y
        TT[step + 1] = T


@nb.njit(**_NB)
def _rhs_state(y, kse_inv, kbt_inv, f, dy):
    """Write dy = F(y) only (the residual-only path: no tangent, no loop over columns)."""
    n0 = y[12]
    n1 = y[13]
    n2 = y[14]
    v0 = kse_inv[0] * (y[3] * n0 + y[6] * n1 + y[9] * n2)
    v1 = kse_inv[1] * (y[4] * n0 + y[7] * n1 + y[10] * n2)
    v2 = 1.0 + kse_inv[2] * (y[5] * n0 + y[8] * n1 + y[11] * n2)
    u0 = kbt_inv[0] * (y[3] * y[15] + y[6] * y[16] + y[9] * y[17])
    u1 = kbt_inv[1] * (y[4] * y[15] + y[7] * y[16] + y[10] * y[17])
    u2 = kbt_inv[2] * (y[5] * y[15] + y[8] * y[16] + y[11] * y[17])
    dp0 = y[3] * v0 + y[4] * v1 + y[5] * v2
    dp1 = y[6] * v0 + y[7] * v1 + y[8] * v2
    dp2 = y[9] * v0 + y[10] * v1 + y[11] * v2
    dy[0] = dp0
    dy[1] = dp1
    dy[2] = dp2
    dy[3] = y[4] * u2 - y[5] * u1
    dy[4] = y[5] * u0 - y[3] * u2
    dy[5] = y[3] * u1 - y[4] * u0
    dy[6] = y[7] * u2 - y[8] * u1
    dy[7] = y[8] * u0 - y[6] * u2
    dy[8] = y[6] * u1 - y[7] * u0
    dy[9] = y[10] * u2 - y[11] * u1
    dy[10] = y[11] * u0 - y[9] * u2
    dy[11] = y[9] * u1 - y[10] * u0
    dy[12] = -f[0]
    dy[13] = -f[1]
    dy[14] = -f[2]
    dy[15] = -(dp1 * n2 - dp2 * n1)
    dy[16] = -(dp2 * n0 - dp0 * n2)
    dy[17] = -(dp0 * n1 - dp1 * n0)


@nb.njit(**_NB)
def integrate_state(length, kse_inv, kbt_inv, f, Y, S):
    """RK4 of the state alone from Y[0] (set by the caller) to Y[-1]; S (5, 18) is scratch.

    The same arithmetic as :func:`integrate` without the tangent, in place on the node rows
    (no allocation: a warm solve calls it a few times per solve).
    """
    n_steps = Y.shape[0] - 1
    h = length / n_steps
    hh = 0.5 * h
    h6 = h / 6.0
    yt = S[0]
    k1 = S[1]
    k2 = S[2]
    k3 = S[3]
    k4 = S[4]
    for step in range(n_steps):
        y = Y[step]
        _rhs_state(y, kse_inv, kbt_inv, f, k1)
        for i in range(18):
            yt[i] = y[i] + hh * k1[i]
        _rhs_state(yt, kse_inv, kbt_inv, f, k2)
        for i in range(18):
            yt[i] = y[i] + hh * k2[i]
        _rhs_state(yt, kse_inv, kbt_inv, f, k3)
        for i in range(18):
            yt[i] = y[i] + h * k3[i]
        _rhs_state(yt, kse_inv, kbt_inv, f, k4)
        yn = Y[step + 1]
        for i in range(18):
            yn[i] = y[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@nb.njit(**_NB)
def _matmul3(A, B, out):
    """out = A @ B for 3x3 matrices (no BLAS call: it costs more than the product)."""
    for a in range(3):
        for b in range(3):
            out[a, b] = A[a, 0] * B[0, b] + A[a, 1] * B[1, b] + A[a, 2] * B[2, b]


@nb.njit(**_NB)
def _vee_sym(A, B, out):
    """out = 0.5 vee(A^T B - B^T A) for 3x3 A, B: the small-angle rotation from A to B."""
    # S = A^T B ; result = 0.5 * (S[2,1]-S[1,2], S[0,2]-S[2,0], S[1,0]-S[0,1])
    s21 = 0.0
    s12 = 0.0
    s02 = 0.0
    s20 = 0.0
    s10 = 0.0
    s01 = 0.0
    for r in range(3):
        s21 += A[r, 2] * B[r, 1]
        s12 += A[r, 1] * B[r, 2]
        s02 += A[r, 0] * B[r, 2]
        s20 += A[r, 2] * B[r, 0]
        s10 += A[r, 1] * B[r, 0]
        s01 += A[r, 0] * B[r, 1]
    out[0] = 0.5 * (s21 - s12)
    out[1] = 0.5 * (s02 - s20)
    out[2] = 0.5 * (s10 - s01)


@nb.njit(**_NB)
def _hat(w, H):
    """H = hat(w), the cross-product matrix."""
    H[0, 0] = 0.0
    H[1, 1] = 0.0
    H[2, 2] = 0.0
    H[0, 1] = -w[2]
    H[0, 2] = w[1]
    H[1, 0] = w[2]
    H[1, 2] = -w[0]
    H[2, 0] = -w[1]
    H[2, 1] = w[0]


@nb.njit(**_NB)
def assemble(
    x,
    Rc,
    base_pos,
    base_R,
    dbase_pos,
    dbase_R,
    att_pos,
    att_R,
    lengths,
    kse_inv,
    kbt_inv,
    f,
    platform_force,
    ext_moment,
    Y,
    TT,
    r,
    J,
    Jq,
):
    """Residual r (24), Jacobian J (24, 24) and dr/dq Jq (24, 3) of the TriRod shooting problem.

    Unknowns x: per rod i, n_i(0) at 6i and m_i(0) at 6i+3 (world); platform centre c at 18;
    platform rotation increment at 21 (body frame, zero at assembly: Rc is the current pose).
    Residuals: per rod, tip position and orientation mismatch with the platform clamp (6i,
    6i+3); platform force (18) and moment about c (21) balance.
    ``platform_force`` is the external force plus the platform weight; ``ext_moment`` the
    external moment. dbase_* are derivatives of the clamp pose with respect to q_i.
    Y (3, N+1, 18) and TT (3, N+1, 18, 7) receive the rods' states and tangents; with
    TT of shape (3, N+1, 18, 0) only the residual is computed (8 times cheaper).
    """
    r[:] = 0.0
    k = TT.shape[3]
    with_jacobian = k > 0
    if with_jacobian:
        J[:, :] = 0.0
        Jq[:, :] = 0.0
    N = Y.shape[1] - 1
    c = x[18:21]
    y0 = np.empty(18)
    T0 = np.zeros((18, k))
    S = np.empty((5, 18))
    Rd = np.empty((3, 3))
    Rt = np.empty((3, 3))
    dR = np.empty((3, 3))
    dRd = np.empty((3, 3))
    H = np.empty((3, 3))
    RcH = np.empty((3, 3))
    tmp = np.empty((3, 3))
    e = np.empty(3)
    eb = np.empty(3)
    for i in range(3):
        y0[0:3] = base_pos[i]
        for a in range(3):
            for b in range(3):
                y0[3 + 3 * a + b] = base_R[i, a, b]
        y0[12:18] = x[6 * i : 6 * i + 6]
        if with_jacobian:
            T0[:, :] = 0.0
            for j in range(6):
                T0[12 + j, j] = 1.0
            T0[0:3, 6] = dbase_pos[i]
            for a in range(3):
                for b in range(3):
                    T0[3 + 3 * a + b, 6] = dbase_R[i, a, b]
        if with_jacobian:
            integrate(y0, T0, lengths[i], kse_inv, kbt_inv, f, Y[i], TT[i])
        else:
            Y[i, 0, :] = y0
            integrate_state(lengths[i], kse_inv, kbt_inv, f, Y[i], S)

        yL = Y[i, N]
        TL = TT[i, N]
        p0 = yL[0] - c[0]
        p1 = yL[1] - c[1]
        p2 = yL[2] - c[2]
        n0 = yL[12]
        n1 = yL[13]
        n2 = yL[14]
        for a in range(3):
            for b in range(3):
                Rt[a, b] = yL[3 + 3 * a + b]
        # target clamp frame Rd = Rc Q_i and point c + Rc a_i
        _matmul3(Rc, att_R[i], Rd)
        row = 6 * i
        for a in range(3):
            ra = Rc[a, 0] * att_pos[i, 0] + Rc[a, 1] * att_pos[i, 1] + Rc[a, 2] * att_pos[i, 2]
            r[row + a] = yL[a] - c[a] - ra
        _vee_sym(Rd, Rt, e)
        for a in range(3):
            r[row + 3 + a] = e[a]
        # balances: sum n = F + W, sum m + (p - c) x n = M
        r[18] += n0
        r[19] += n1
        r[20] += n2
        r[21] += yL[15] + (p1 * n2 - p2 * n1)
        r[22] += yL[16] + (p2 * n0 - p0 * n2)
        r[23] += yL[17] + (p0 * n1 - p1 * n0)
        if not with_jacobian:
            continue
        # rod-column derivatives (6 unknowns + q)
        for j in range(7):
            for a in range(3):
                for b in range(3):
                    dR[a, b] = TL[3 + 3 * a + b, j]
            _vee_sym(Rd, dR, e)
            dp0 = TL[0, j]
            dp1 = TL[1, j]
            dp2 = TL[2, j]
            dn0 = TL[12, j]
            dn1 = TL[13, j]
            dn2 = TL[14, j]
            # dm + dp x n + (p - c) x dn
            mom0 = TL[15, j] + (dp1 * n2 - dp2 * n1) + (p1 * dn2 - p2 * dn1)
            mom1 = TL[16, j] + (dp2 * n0 - dp0 * n2) + (p2 * dn0 - p0 * dn2)
            mom2 = TL[17, j] + (dp0 * n1 - dp1 * n0) + (p0 * dn1 - p1 * dn0)
            # the 6 base unknowns fill J; the joint column fills Jq
            M = J if j < 6 else Jq
            col = 6 * i + j if j < 6 else i
            M[row, col] = dp0
            M[row + 1, col] = dp1
            M[row + 2, col] = dp2
            for a in range(3):
                M[row + 3 + a, col] = e[a]
            M[18, col] += dn0
            M[19, col] += dn1
            M[20, col] += dn2
            M[21, col] += mom0
            M[22, col] += mom1
            M[23, col] += mom2
        # platform-position and platform-rotation columns: d(Rc a)/dtheta = -Rc hat(a)
        _hat(att_pos[i], H)
        _matmul3(Rc, H, RcH)
        for a in range(3):
            J[row + a, 18 + a] = -1.0
            for b in range(3):
                J[row + a, 21 + b] = RcH[a, b]
        for b in range(3):
            eb[:] = 0.0
            eb[b] = 1.0
            _hat(eb, H)
            _matmul3(Rc, H, tmp)
            _matmul3(tmp, att_R[i], dRd)
            # e(Rd, R) is linear in Rd: its derivative is e(dRd, R)
            _vee_sym(dRd, Rt, e)
            for a in range(3):
                J[row + 3 + a, 21 + b] = e[a]
        # d/dc of (p - c) x n = hat(n) dc
        J[21, 19] += -n2
        J[21, 20] += n1
        J[22, 18] += n2
        J[22, 20] += -n0
        J[23, 18] += -n1
        J[23, 19] += n0
    for a in range(3):
        r[18 + a] -= platform_force[a]
        r[21 + a] -= ext_moment[a]


@nb.njit(**_NB)
def so3_exp(w):
    """Rotation matrix of a rotation vector (Rodrigues), shape (3,) -> (3, 3)."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    H = np.empty((3, 3))
    _hat(w, H)
    if th2 < 1e-16:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th2
    return np.eye(3) + a * H + b * (H @ H)


@nb.njit(**_NB)
def base_clamps(theta, e_r, e_t, A, beta, arm_length, offsets, direction, B, R, dB, dR):
    """Rod base clamps at arm angles theta (see model.mechanics.geometry.base_clamps)."""
    for i in range(3):
        c = np.cos(theta[i])
        s = np.sin(theta[i])
        cb = np.cos(beta - theta[i])
        sb = np.sin(beta - theta[i])
        lever = arm_length + offsets[i, 0]
        for k in range(3):
            ez = 1.0 if k == 2 else 0.0
            a = c * e_r[i, k] - s * ez
            da = -s * e_r[i, k] - c * ez
            t0 = cb * e_r[i, k] + sb * ez
            d1 = sb * e_r[i, k] - cb * ez
            B[i, k] = A[i, k] + lever * a + offsets[i, 1] * e_t[i, k] + offsets[i, 2] * t0
            dB[i, k] = (lever * da + offsets[i, 2] * d1) * direction
            R[i, k, 0] = d1
            R[i, k, 1] = e_t[i, k]
            R[i, k, 2] = t0
            dR[i, k, 0] = -t0 * direction
            dR[i, k, 1] = 0.0
            dR[i, k, 2] = d1 * direction


@nb.njit(**_NB)
def chord_iterations(
    x, Rc, Jinv, w_res, tol, max_iter,
    base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
    platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy,
):
    """Quasi-Newton from a nearby inverse Jacobian, in place on (x, Rc, Jinv).

    Each step updates Jinv by Broyden's rank-one ("good") formula, so a Jacobian carried
    over from earlier warm starts keeps improving instead of going stale. Returns (status, iterations, scaled residual): status 0 converged, 1 the residual
    stopped falling fast (x, Rc left at the best state), 2 out of iterations. On return
    Y holds the states at (x, Rc).
    """
    n = x.shape[0]
    assemble(x, Rc, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
             platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy)
    res = 0.0
    for a in range(n):
        res += (w_res[a] * r[a]) ** 2
    res = np.sqrt(res)
    x_old = np.empty(n)
    R_old = np.empty((3, 3))
    dx = np.empty(n)
    w = np.empty(3)
    r_old = np.empty(n)
    dr = np.empty(n)
    Hdr = np.empty(n)
    dxH = np.empty(n)
    for it in range(max_iter):
        if res < tol:
            return 0, it, res
        for a in range(n):
            s = 0.0
            for b in range(n):
                s += Jinv[a, b] * r[b]
            dx[a] = -s
        x_old[:] = x
        R_old[:, :] = Rc
        r_old[:] = r
        for a in range(n):
            x[a] += dx[a]
        w[0] = dx[21]
        w[1] = dx[22]
        w[2] = dx[23]
        x[21] = 0.0
        x[22] = 0.0
        x[23] = 0.0
        Rn = Rc @ so3_exp(w)
        Rc[:, :] = Rn
        assemble(x, Rc, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
                 platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy)
        res_new = 0.0
        for a in range(n):
            res_new += (w_res[a] * r[a]) ** 2
        res_new = np.sqrt(res_new)
        if not (res_new < 0.5 * res) and res_new >= tol:
            if res_new > res or not np.isfinite(res_new):
                # undo: back to the better state
                x[:] = x_old
                Rc[:, :] = R_old
                assemble(x, Rc, base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv,
                         f, platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy)
                return 1, it + 1, res
            return 1, it + 1, res_new
        # Broyden update of the inverse: H += (dx - H dr) (dx^T H) / (dx^T H dr)
        for a in range(n):
            dr[a] = r[a] - r_old[a]
        denom = 0.0
        for a in range(n):
            s1 = 0.0
            s2 = 0.0
            for b in range(n):
                s1 += Jinv[a, b] * dr[b]
                s2 += dx[b] * Jinv[b, a]
            Hdr[a] = s1
            dxH[a] = s2
        for a in range(n):
            denom += dx[a] * Hdr[a]
        if abs(denom) > 1e-300:
            for a in range(n):
                ca = (dx[a] - Hdr[a]) / denom
                for b in range(n):
                    Jinv[a, b] += ca * dxH[b]
        res = res_new
    if res < tol:
        return 0, max_iter, res
    return 2, max_iter, res


@nb.njit(**_NB)
def outputs(Y, A, e_t, kbt_inv0, youngs, radius, stress, torques):
    """Bending stress at every node (3, N+1) and servo torques about e_t (3,).

    Also restores the orthonormality of the frames in Y, which RK4 keeps only to
    O(h^4) (about 1e-8 here), by one Newton step of the polar decomposition
    R <- R (3 I - R^T R) / 2.
    """
    G = np.empty((3, 3))
    Rm = np.empty((3, 3))
    for i in range(Y.shape[0]):
        for j in range(Y.shape[1]):
            y = Y[i, j]
            for a in range(3):
                for b in range(3):
                    Rm[a, b] = y[3 + 3 * a + b]
            for a in range(3):
                for b in range(3):
                    G[a, b] = -0.5 * (Rm[0, a] * Rm[0, b] + Rm[1, a] * Rm[1, b] + Rm[2, a] * Rm[2, b])
                G[a, a] += 1.5
            for a in range(3):
                for b in range(3):
                    y[3 + 3 * a + b] = Rm[a, 0] * G[0, b] + Rm[a, 1] * G[1, b] + Rm[a, 2] * G[2, b]
            m0 = y[3] * y[15] + y[6] * y[16] + y[9] * y[17]
            m1 = y[4] * y[15] + y[7] * y[16] + y[10] * y[17]
            stress[i, j] = youngs * radius * kbt_inv0 * np.sqrt(m0 * m0 + m1 * m1)
        y = Y[i, 0]
        l0 = y[0] - A[i, 0]
        l1 = y[1] - A[i, 1]
        l2 = y[2] - A[i, 2]
        c0 = l1 * y[14] - l2 * y[13]
        c1 = l2 * y[12] - l0 * y[14]
        c2 = l0 * y[13] - l1 * y[12]
        torques[i] = e_t[i, 0] * (y[15] + c0) + e_t[i, 1] * (y[16] + c1) + e_t[i, 2] * (y[17] + c2)


@nb.njit(**_NB)
def warm_solve(
    theta, dq, dF, dM, x, Rc, Jinv, Jq, w_res, tol, max_iter,
    e_r, e_t, A, beta, arm_length, offsets, direction,
    base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
    platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy,
):
    """A whole warm start in one compiled call, in place on (x, Rc, Jinv).

    Fills the base clamps at arm angles ``theta``, takes the first-order predictor from the
    previous equilibrium (dr = Jq dq - (dF, dM), dx = -Jinv dr) and runs
    :func:`chord_iterations` (Broyden-updated quasi-Newton) from it. Returns what
    :func:`chord_iterations` returns. No Python runs between the iterations.
    """
    base_clamps(theta, e_r, e_t, A, beta, arm_length, offsets, direction, base_pos, base_R, dbase_pos, dbase_R)
    n = x.shape[0]
    dr = np.empty(n)
    for a in range(n):
        dr[a] = Jq[a, 0] * dq[0] + Jq[a, 1] * dq[1] + Jq[a, 2] * dq[2]
    for a in range(3):
        dr[18 + a] -= dF[a]
        dr[21 + a] -= dM[a]
    w = np.empty(3)
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += Jinv[a, b] * dr[b]
        if a >= 21:
            w[a - 21] = -s
        else:
            x[a] -= s
    x[21] = 0.0
    x[22] = 0.0
    x[23] = 0.0
    Rn = Rc @ so3_exp(w)
    Rc[:, :] = Rn
    return chord_iterations(
        x, Rc, Jinv, w_res, tol, max_iter,
        base_pos, base_R, dbase_pos, dbase_R, att_pos, att_R, lengths, kse_inv, kbt_inv, f,
        platform_force, ext_moment, Y, TT_none, r, J_dummy, Jq_dummy,
    )


@nb.njit(**_NB)
def outputs_max(Y, A, e_t, kbt_inv0, youngs, radius, stress, torques):
    """:func:`outputs`, then the flat index of the largest stress (one call instead of two)."""
    outputs(Y, A, e_t, kbt_inv0, youngs, radius, stress, torques)
    best = 0
    flat = stress.ravel()
    for k in range(flat.shape[0]):
        if flat[k] > flat[best]:
            best = k
    return best


@nb.njit(**_NB)
def _det_lu(M):
    """Determinant of a small square matrix by LU with partial pivoting (M is overwritten)."""
    n = M.shape[0]
    det = 1.0
    for c in range(n):
        p = c
        big = abs(M[c, c])
        for r in range(c + 1, n):
            if abs(M[r, c]) > big:
                big = abs(M[r, c])
                p = r
        if big == 0.0:
            return 0.0
        if p != c:
            det = -det
            for j in range(n):
                t = M[c, j]
                M[c, j] = M[p, j]
                M[p, j] = t
        piv = M[c, c]
        det *= piv
        for r in range(c + 1, n):
            fac = M[r, c] / piv
            if fac != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= fac * M[c, j]
    return det


@nb.njit(**_NB)
def conjugate_point(s, frames, tangent, idx):
    """Arc length of the first conjugate point (see model.mechanics.rod.first_conjugate_point),
    or -1.0 if there is none. frames (N+1, 3, 3); tangent (N+1, 18, >= 6): derivatives with
    respect to (n0, m0); idx: the (p, theta) rows and (n0, m0) columns kept (all six: 0..5)."""
    N1 = s.shape[0]
    m = idx.shape[0]
    full = np.empty((6, 6))
    Ms = np.empty((m, m))
    det_prev = 0.0
    sign0 = 0.0
    for j in range(1, N1):
        sc = 1.0 / s[j] if s[j] > 0 else 0.0
        for k in range(6):
            for a in range(3):
                full[a, k] = tangent[j, a, k] * sc
            # W = R^T dR, w = vee of its skew part
            W21 = 0.0
            W12 = 0.0
            W02 = 0.0
            W20 = 0.0
            W10 = 0.0
            W01 = 0.0
            for b in range(3):
                W21 += frames[j, b, 2] * tangent[j, 3 + 3 * b + 1, k]
                W12 += frames[j, b, 1] * tangent[j, 3 + 3 * b + 2, k]
                W02 += frames[j, b, 0] * tangent[j, 3 + 3 * b + 2, k]
                W20 += frames[j, b, 2] * tangent[j, 3 + 3 * b + 0, k]
                W10 += frames[j, b, 1] * tangent[j, 3 + 3 * b + 0, k]
                W01 += frames[j, b, 0] * tangent[j, 3 + 3 * b + 1, k]
            full[3, k] = 0.5 * (W21 - W12)
            full[4, k] = 0.5 * (W02 - W20)
            full[5, k] = 0.5 * (W10 - W01)
        for a in range(m):
            for b in range(m):
                Ms[a, b] = full[idx[a], idx[b]]
        det = _det_lu(Ms)
        if j == 1:
            sign0 = np.sign(det)
        elif np.sign(det) != sign0:
            a = det_prev
            b = det
            t = a / (a - b) if a != b else 0.0
            return s[j - 1] + t * (s[j] - s[j - 1])
        det_prev = det
    return -1.0
