"""Equations of motion of the plant and their fixed-step RK4 integration (compiled with numba).

Generalised coordinates (THEORY.md §2 extended to the roll-axis model of §4):
  q = (z, phi, theta, z1_fl, z1_fr, z1_rl, z1_rr)
z: CG height change from the static equilibrium, phi/theta: body roll and pitch (ISO 8855, exact
rotation R = R_y(theta) R_x(phi), yaw 0), z1_i: wheel (tire contact point) height change.

Potential energy V(q): corner springs acting at the strut (strut rate x MR(w)^2 at the wheel),
progressive end stops at the ends of the free stroke, anti-roll bars, tires (unilateral: a tire
cannot pull), gravity. Wheel travel w_i (bump +) is defined exactly, not in small angles: the tire
contact point TC_i(w_i) of the linkage, carried by the rotated body, lies at the wheel's height,
    z + R3 . TC_i(w_i) - TC_z0_i = z1_i        (R3: third row of R),
solved per corner by Newton's method. The corner forces therefore act at the linkage's tire
contact for the current travel, with their exact lever arms, and the energy is a function of q.

Kinetic energy T = 1/2 qdot' M(w) qdot: the body rotates about the instantaneous roll axis with
the effective inertias of THEORY.md §4 (``firmware_py.kinematics.rollaxis``, recomputed here from
the current roll centres at every evaluation), i.e. with the RA velocities
    zdot_RA = zdot + o_y phidot - o_x thetadot, phidot_RA = ex . omega, thetadot_RA = ey . omega,
T_body = 1/2 (m zdot_RA^2 + I_RA,xx phidot_RA^2 + I_RA,yy thetadot_RA^2), wheels 1/2 m_w z1dot^2.
Because M depends on the travels, Lagrange's equations carry the terms -Mdot qdot +
1/2 d(qdot' M qdot)/dq (dM/dw by central differences); with them the total energy is conserved
exactly by the continuous equations and only the dampers (and tire damping) remove it.

Dampers: force along the strut opposing the strut velocity, semi-active (coefficient from the
delivered current, the shared DamperCharacteristic table), linear, or the degressive passive
damper. Actuator: current_delivered'' = wn^2 (I_cmd - I) - 2 wn I'  (zeta = 1).

State x (22): q (7), qdot (7), delivered current (4), its rate (4).
"""
from __future__ import annotations

import math

import numpy as np

try:
    from numba import njit
except ImportError:  # the same code runs (slowly) as plain Python without numba
    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

N_STATE = 22
N_Q = 7

# Scalar parameter vector layout (filled by vehicle.py).
P_MASS, P_G, P_MW_F, P_MW_R, P_IXX, P_IYY, P_KS_F, P_KS_R, P_SPRE_F, P_SPRE_R = range(10)
P_KT, P_CT, P_KSTOP, P_PSTOP, P_WBUMP_F, P_WREB_F, P_WBUMP_R, P_WREB_R, P_KARB_F, P_KARB_R = range(10, 20)
P_TDEF_F, P_TDEF_R, P_SPEED, P_REAR_DELAY_X, P_DAMPER_MODE, P_C_LIN, P_WN, P_MR0 = range(20, 28)
P_CB_LO, P_CB_HI, P_CR_LO, P_CR_HI, P_VK_B, P_VK_R, P_FD_STEP, P_REC_ENERGY = range(28, 36)
N_PARAMS = 36

DAMPER_NONE, DAMPER_SEMI, DAMPER_LINEAR, DAMPER_DEGRESSIVE = 0, 1, 2, 3

# Recorder channels (one row per recorded step).
REC_NAMES = (
    ["t", "z", "phi", "theta", "zdot", "phidot", "thetadot", "zddot", "phiddot", "thetaddot"]
    + [f"sf_cg_{a}" for a in "xyz"] + [f"sf_seat_{a}" for a in "xyz"] + [f"sf_imu_{a}" for a in "xyz"]
    + [f"tire_force_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"strut_defl_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"wheel_travel_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"damper_velocity_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"damper_force_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"end_stop_force_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"current_delivered_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"current_commanded_{c}" for c in ("fl", "fr", "rl", "rr")]
    + [f"road_{c}" for c in ("fl", "fr", "rl", "rr")]
    + ["kinematics_out_of_range", "ra_origin_y", "ra_origin_z", "inertia_ra_xx", "inertia_ra_yy",
       "body_rate_x", "body_rate_y", "body_rate_z", "energy"]
)
REC = {name: i for i, name in enumerate(REC_NAMES)}
N_REC = len(REC_NAMES)

# Outputs of one evaluation (diagnostics) layout.
D_TIRE, D_DEFL, D_TRAVEL, D_DVEL, D_DFORCE, D_STOP = 0, 4, 8, 12, 16, 20
D_OUT, D_OY, D_OZ, D_IXX, D_IYY, D_OX, D_RC = 24, 25, 26, 27, 28, 29, 30
N_DIAG = 31
# xdot, diagnostics and the IMU's specific force at the end of an integration call.
N_FINAL = 22 + N_DIAG + 3
# Scratch vector of one evaluation (travels, road, forces, RA frame).
WORK_SIZE = 48


@njit(cache=True)
def _lookup(nodes, coef, q, w):
    """Value and derivative of tabulated quantity q at travel w on the uniform grid ``nodes``
    (linear extrapolation beyond the ends)."""
    n = nodes.shape[0]
    w_lo, w_hi = nodes[0], nodes[n - 1]
    if w <= w_lo:
        return coef[q, 3, 0] + coef[q, 2, 0] * (w - w_lo), coef[q, 2, 0]
    k = int((w - w_lo) * ((n - 1) / (w_hi - w_lo)))
    if k > n - 2:
        k = n - 2
    if w >= w_hi:
        d = w_hi - nodes[k]
    else:
        d = w - nodes[k]
    c0, c1, c2, c3 = coef[q, 0, k], coef[q, 1, k], coef[q, 2, k], coef[q, 3, k]
    v = ((c0 * d + c1) * d + c2) * d + c3
    g = (3.0 * c0 * d + 2.0 * c1) * d + c2
    if w >= w_hi:
        v += g * (w - w_hi)
    return v, g


@njit(cache=True)
def _corner_points(nodes, coef, w, side, tcz0, geo, variant, i):
    """TC (x, y, z) and IC (y, z) of corner i at travel w into geo[variant, i] (right mirrored)."""
    geo[variant, i, 0] = _lookup(nodes, coef, 1, w)[0]
    geo[variant, i, 1] = side * _lookup(nodes, coef, 2, w)[0]
    geo[variant, i, 2] = tcz0 + w
    geo[variant, i, 3] = side * _lookup(nodes, coef, 3, w)[0]
    geo[variant, i, 4] = _lookup(nodes, coef, 4, w)[0]


@njit(cache=True)
def _axle_rc(geo, vl, il, vr, ir):
    """Roll centre of an axle (linkage.roll_centre): lines TC-IC of both corners in the y-z plane;
    x on the line joining the two contacts."""
    tly, tlz, ily, ilz = geo[vl, il, 1], geo[vl, il, 2], geo[vl, il, 3], geo[vl, il, 4]
    tryy, trz, iry, irz = geo[vr, ir, 1], geo[vr, ir, 2], geo[vr, ir, 3], geo[vr, ir, 4]
    dpy, dpz = ily - tly, ilz - tlz
    dqy, dqz = iry - tryy, irz - trz
    det = dqy * dpz - dpy * dqz
    ry, rz = tryy - tly, trz - tlz
    s = (dqy * rz - ry * dqz) / det
    y, z = tly + s * dpy, tlz + s * dpz
    tlx, trx = geo[vl, il, 0], geo[vr, ir, 0]
    x = tlx + (y - tly) * (trx - tlx) / (tryy - tly)
    return x, y, z


@njit(cache=True)
def _ra_mass(xf, yf, zf, xr, yr, zr, P, M, ra):
    """Body mass matrix (z, phi, theta) of the roll-axis model for the two roll centres; ra gets
    (o_x, o_y, o_z, I_RA,xx, I_RA,yy). The RA frame is that of
    firmware_py.kinematics.rollaxis.roll_axis_frame."""
    dx, dy = xf - xr, yf - yr
    length = math.sqrt(dx * dx + dy * dy)
    exx, exy = dx / length, dy / length
    s = -(xr * exx + yr * exy)
    ox, oy = xr + s * exx, yr + s * exy
    oz = zr + (zf - zr) * (s / length)
    eyx, eyy = -exy, exx
    cg_x = -(ox * exx + oy * exy)
    cg_y = -(ox * eyx + oy * eyy)
    cg_z = -oz
    m = P[P_MASS]
    ixx, iyy = P[P_IXX], P[P_IYY]
    i_ra_xx = exx * exx * ixx + exy * exy * iyy + m * (cg_y * cg_y + cg_z * cg_z)
    i_ra_yy = eyx * eyx * ixx + eyy * eyy * iyy + m * (cg_x * cg_x + cg_z * cg_z)
    # T = 1/2 (m (u.qd)^2 + Ixx (a.qd)^2 + Iyy (b.qd)^2), qd = (zdot, phidot, thetadot)
    u1, u2 = oy, -ox
    a1, a2 = exx, exy
    b1, b2 = eyx, eyy
    M[0, 0] = m
    M[0, 1] = m * u1
    M[0, 2] = m * u2
    M[1, 1] = m * u1 * u1 + i_ra_xx * a1 * a1 + i_ra_yy * b1 * b1
    M[1, 2] = m * u1 * u2 + i_ra_xx * a1 * a2 + i_ra_yy * b1 * b2
    M[2, 2] = m * u2 * u2 + i_ra_xx * a2 * a2 + i_ra_yy * b2 * b2
    M[1, 0] = M[0, 1]
    M[2, 0] = M[0, 2]
    M[2, 1] = M[1, 2]
    ra[0], ra[1], ra[2], ra[3], ra[4] = ox, oy, oz, i_ra_xx, i_ra_yy


@njit(cache=True)
def _mass_matrix_at(w, nodes_f, coef_f, nodes_r, coef_r, tc0, P, M, ra):
    """Mass matrix at travels w (used by the energy)."""
    geo = np.empty((1, 4, 5))
    for i in range(4):
        axle = i // 2
        _corner_points(nodes_f if axle == 0 else nodes_r, coef_f if axle == 0 else coef_r, w[i],
                       1.0 if i % 2 == 0 else -1.0, tc0[axle, 2], geo, 0, i)
    xf, yf, zf = _axle_rc(geo, 0, 0, 0, 1)
    xr, yr, zr = _axle_rc(geo, 0, 2, 0, 3)
    _ra_mass(xf, yf, zf, xr, yr, zr, P, M, ra)


@njit(cache=True)
def _road(t, track_z, track_dz, track_x0, track_dx, P, z0, zd0):
    """Road height and vertical speed under the four wheels at time t (front at x = v t, rear one
    wheelbase behind): cubic Hermite on the track grid, as tracks.Track.profile."""
    v = P[P_SPEED]
    n = track_z.shape[1]
    for axle in range(2):
        x = v * t - (0.0 if axle == 0 else P[P_REAR_DELAY_X])
        u = (x - track_x0) / track_dx
        for side in range(2):
            i = 2 * axle + side
            if u <= 0.0:
                z0[i] = 0.0
                zd0[i] = 0.0
                continue
            k = int(math.floor(u))
            if k > n - 2:
                k = n - 2
            tt = u - k
            if tt > 1.0:
                tt = 1.0
            za, zb = track_z[side, k], track_z[side, k + 1]
            ma, mb = track_dz[side, k] * track_dx, track_dz[side, k + 1] * track_dx
            h00 = (1 + 2 * tt) * (1 - tt) ** 2
            h10 = tt * (1 - tt) ** 2
            h01 = tt * tt * (3 - 2 * tt)
            h11 = tt * tt * (tt - 1)
            z0[i] = h00 * za + h10 * ma + h01 * zb + h11 * mb
            if u >= n - 1:
                zd0[i] = 0.0
            else:
                g00 = 6 * tt * tt - 6 * tt
                g10 = 3 * tt * tt - 4 * tt + 1
                g11 = 3 * tt * tt - 2 * tt
                slope = (g00 * za - g00 * zb + g10 * ma + g11 * mb) / track_dx
                zd0[i] = slope * v


@njit(cache=True)
def _damper_coefficient(current, cur_bp, coef_bp):
    n = cur_bp.shape[0]
    if current <= cur_bp[0]:
        return coef_bp[0]
    if current >= cur_bp[n - 1]:
        return coef_bp[n - 1]
    k = np.searchsorted(cur_bp, current, side="right") - 1
    return coef_bp[k] + (coef_bp[k + 1] - coef_bp[k]) * (current - cur_bp[k]) / (cur_bp[k + 1] - cur_bp[k])


@njit(cache=True)
def damper_strut_force(mode, v, current, P, cur_bp, coef_bp):
    """Damper force along the strut (N), positive resisting compression, for strut velocity v
    (compression +)."""
    if mode == DAMPER_SEMI:
        mr0 = P[P_MR0]
        return _damper_coefficient(current, cur_bp, coef_bp) / (mr0 * mr0) * v
    if mode == DAMPER_LINEAR:
        return P[P_C_LIN] * v
    if mode == DAMPER_DEGRESSIVE:
        if v >= 0.0:
            vk = P[P_VK_B]
            if v <= vk:
                return P[P_CB_LO] * v
            return P[P_CB_LO] * vk + P[P_CB_HI] * (v - vk)
        vk = P[P_VK_R]
        if -v <= vk:
            return P[P_CR_LO] * v
        return -(P[P_CR_LO] * vk + P[P_CR_HI] * (-v - vk))
    return 0.0


@njit(cache=True)
def _travels(x, nodes_f, coef_f, nodes_r, coef_r, tc0, w, dw):
    """Exact wheel travels w_i(q) (Newton on the TC height condition) and dw_i/dq (7)."""
    z, phi, th = x[0], x[1], x[2]
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    r0, r1, r2 = -st, ct * sp, ct * cp
    dphi0, dphi1, dphi2 = 0.0, ct * cp, -ct * sp
    dth0, dth1, dth2 = -ct, -st * sp, -st * cp
    for i in range(4):
        axle = i // 2
        side = 1.0 if i % 2 == 0 else -1.0
        nodes = nodes_f if axle == 0 else nodes_r
        coef = coef_f if axle == 0 else coef_r
        tcz0 = tc0[axle, 2]
        # Start from the design contact point carried by the rotated body; Newton converges
        # quadratically (the contact moves a few mm per 100 mm of travel).
        wi = x[3 + i] - z - (r0 * tc0[axle, 0] + r1 * side * tc0[axle, 1] + (r2 - 1.0) * tcz0)
        for _ in range(3):
            px, gx = _lookup(nodes, coef, 1, wi)
            py, gy = _lookup(nodes, coef, 2, wi)
            py *= side
            gy *= side
            pz = tcz0 + wi
            g = z + r0 * px + r1 * py + r2 * pz - tcz0 - x[3 + i]
            gw = r0 * gx + r1 * gy + r2
            wi -= g / gw
        px, gx = _lookup(nodes, coef, 1, wi)
        py, gy = _lookup(nodes, coef, 2, wi)
        py *= side
        gy *= side
        pz = tcz0 + wi
        gw = r0 * gx + r1 * gy + r2
        w[i] = wi
        for j in range(N_Q):
            dw[i, j] = 0.0
        dw[i, 0] = -1.0 / gw
        dw[i, 1] = -(dphi0 * px + dphi1 * py + dphi2 * pz) / gw
        dw[i, 2] = -(dth0 * px + dth1 * py + dth2 * pz) / gw
        dw[i, 3 + i] = 1.0 / gw


@njit(cache=True)
def derivative(t, x, xdot, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
               track_z, track_dz, track_x0, track_dx, i_cmd, diag):
    """xdot = f(t, x); ``diag`` receives per-corner forces and RA quantities of this state."""
    work = np.empty(WORK_SIZE)
    dw = np.empty((4, N_Q))
    geo = np.empty((3, 4, 5))
    mats = np.empty((3, 3, 3))
    derivative_ws(t, x, xdot, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                  track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats)



@njit(cache=True)
def derivative_ws(t, x, xdot, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                  track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats):
    """``derivative`` with caller-provided scratch arrays (no allocation in the integration loop)."""
    w = work[0:4]
    z0 = work[4:8]
    zd0 = work[8:12]
    Q = work[12:19]
    wdot = work[19:23]
    G = work[23:27]
    ra = work[27:32]
    scratch = work[32:37]
    Mdot_qd = work[37:40]
    M = mats[0]
    Mp = mats[1]
    Mm = mats[2]
    _travels(x, nodes_f, coef_f, nodes_r, coef_r, tc0, w, dw)
    _road(t, track_z, track_dz, track_x0, track_dx, P, z0, zd0)
    qd = x[N_Q:2 * N_Q]
    for j in range(N_Q):
        Q[j] = 0.0
    mode = int(P[P_DAMPER_MODE])
    out_of_range = 0.0
    for i in range(4):
        wdot[i] = 0.0
        for j in range(N_Q):
            wdot[i] += dw[i, j] * qd[j]
    for i in range(4):
        axle = i // 2
        nodes = nodes_f if axle == 0 else nodes_r
        coef = coef_f if axle == 0 else coef_r
        wi = w[i]
        if wi < nodes[0] or wi > nodes[nodes.shape[0] - 1]:
            out_of_range = 1.0
        s, mr = _lookup(nodes, coef, 0, wi)
        ks = P[P_KS_F + axle]
        spre = P[P_SPRE_F + axle]
        gi = -ks * (s + spre) * mr
        wb, wr = P[P_WBUMP_F + 2 * axle], P[P_WREB_F + 2 * axle]
        stop = 0.0
        if wi > wb:
            e = wi - wb
            stop = -P[P_KSTOP] * e * (1.0 + P[P_PSTOP] * e)
        elif wi < wr:
            e = wr - wi
            stop = P[P_KSTOP] * e * (1.0 + P[P_PSTOP] * e)
        vs = mr * wdot[i]
        fd = damper_strut_force(mode, vs, x[14 + i], P, cur_bp, coef_bp)
        gi += stop - fd * mr
        G[i] = gi
        diag[D_DEFL + i] = s
        diag[D_TRAVEL + i] = wi
        diag[D_DVEL + i] = vs
        diag[D_DFORCE + i] = fd
        diag[D_STOP + i] = -stop
    for axle in range(2):
        k_arb = P[P_KARB_F + axle]
        diff = w[2 * axle] - w[2 * axle + 1]
        G[2 * axle] -= k_arb * diff
        G[2 * axle + 1] += k_arb * diff
    for i in range(4):
        for j in range(N_Q):
            Q[j] += G[i] * dw[i, j]
        axle = i // 2
        delta = z0[i] - x[3 + i] + P[P_TDEF_F + axle]
        ft = 0.0
        if delta > 0.0:
            ft = P[P_KT] * delta + P[P_CT] * (zd0[i] - qd[3 + i])
            if ft < 0.0:
                ft = 0.0
        Q[3 + i] += ft - P[P_MW_F + axle] * P[P_G]
        diag[D_TIRE + i] = ft
    Q[0] -= P[P_MASS] * P[P_G]
    # Roll-axis mass matrix and its travel derivatives (Lagrange's velocity terms): corner
    # points at w (variant 0), w + h (1) and w - h (2).
    h = P[P_FD_STEP]
    for i in range(4):
        axle = i // 2
        nodes = nodes_f if axle == 0 else nodes_r
        coef = coef_f if axle == 0 else coef_r
        side = 1.0 if i % 2 == 0 else -1.0
        _corner_points(nodes, coef, w[i], side, tc0[axle, 2], geo, 0, i)
        _corner_points(nodes, coef, w[i] + h, side, tc0[axle, 2], geo, 1, i)
        _corner_points(nodes, coef, w[i] - h, side, tc0[axle, 2], geo, 2, i)
    xf, yf, zf = _axle_rc(geo, 0, 0, 0, 1)
    xr, yr, zr = _axle_rc(geo, 0, 2, 0, 3)
    _ra_mass(xf, yf, zf, xr, yr, zr, P, M, ra)
    for a in range(3):
        Mdot_qd[a] = 0.0
    for i in range(4):
        for variant in range(1, 3):
            vl = variant if i == 0 or i == 2 else 0
            vr = variant if i == 1 or i == 3 else 0
            Mv = Mp if variant == 1 else Mm
            if i < 2:
                a, b, c = _axle_rc(geo, vl, 0, vr, 1)
                _ra_mass(a, b, c, xr, yr, zr, P, Mv, scratch)
            else:
                a, b, c = _axle_rc(geo, vl, 2, vr, 3)
                _ra_mass(xf, yf, zf, a, b, c, P, Mv, scratch)
        quad = 0.0
        for a in range(3):
            row = 0.0
            for b in range(3):
                row += (Mp[a, b] - Mm[a, b]) / (2.0 * h) * qd[b]
            Mdot_qd[a] += row * wdot[i]
            quad += qd[a] * row
        for j in range(N_Q):
            Q[j] += 0.5 * quad * dw[i, j]
    rhs0 = Q[0] - Mdot_qd[0]
    rhs1 = Q[1] - Mdot_qd[1]
    rhs2 = Q[2] - Mdot_qd[2]
    # 3x3 symmetric solve (Cramer: M is well conditioned, m ~ 1e4 and I ~ 1e4)
    a00, a01, a02, a11, a12, a22 = M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    for j in range(N_Q):
        xdot[j] = qd[j]
    xdot[N_Q + 0] = (c00 * rhs0 + c01 * rhs1 + c02 * rhs2) / det
    xdot[N_Q + 1] = (c01 * rhs0 + c11 * rhs1 + c12 * rhs2) / det
    xdot[N_Q + 2] = (c02 * rhs0 + c12 * rhs1 + c22 * rhs2) / det
    for i in range(4):
        xdot[N_Q + 3 + i] = Q[3 + i] / P[P_MW_F + i // 2]
    wn = P[P_WN]
    for i in range(4):
        xdot[14 + i] = x[18 + i]
        xdot[18 + i] = wn * wn * (i_cmd[i] - x[14 + i]) - 2.0 * wn * x[18 + i]
    diag[D_OUT] = out_of_range
    diag[D_OX], diag[D_OY], diag[D_OZ], diag[D_IXX], diag[D_IYY] = ra[0], ra[1], ra[2], ra[3], ra[4]


@njit(cache=True)
def energy(x, P, nodes_f, coef_f, nodes_r, coef_r, tc0, track_z, track_dz, track_x0, track_dx, t):
    """Total mechanical energy (J) relative to the static equilibrium on a flat road: kinetic
    (roll-axis body + wheels) + springs + end stops + anti-roll bars + tires + gravity."""
    w = np.empty(4)
    dw = np.empty((4, N_Q))
    _travels(x, nodes_f, coef_f, nodes_r, coef_r, tc0, w, dw)
    z0 = np.empty(4)
    zd0 = np.empty(4)
    _road(t, track_z, track_dz, track_x0, track_dx, P, z0, zd0)
    M = np.empty((3, 3))
    ra = np.empty(5)
    _mass_matrix_at(w, nodes_f, coef_f, nodes_r, coef_r, tc0, P, M, ra)
    e = 0.0
    for a in range(3):
        for b in range(3):
            e += 0.5 * x[N_Q + a] * M[a, b] * x[N_Q + b]
    for i in range(4):
        axle = i // 2
        e += 0.5 * P[P_MW_F + axle] * x[N_Q + 3 + i] ** 2
        nodes = nodes_f if axle == 0 else nodes_r
        coef = coef_f if axle == 0 else coef_r
        s = _lookup(nodes, coef, 0, w[i])[0]
        spre = P[P_SPRE_F + axle]
        e += 0.5 * P[P_KS_F + axle] * ((s + spre) ** 2 - spre * spre)
        wb, wr = P[P_WBUMP_F + 2 * axle], P[P_WREB_F + 2 * axle]
        d = 0.0
        if w[i] > wb:
            d = w[i] - wb
        elif w[i] < wr:
            d = wr - w[i]
        e += P[P_KSTOP] * (0.5 * d * d + P[P_PSTOP] * d * d * d / 3.0)
        delta = z0[i] - x[3 + i] + P[P_TDEF_F + axle]
        d0 = P[P_TDEF_F + axle]
        if delta > 0.0:
            e += 0.5 * P[P_KT] * delta * delta
        e -= 0.5 * P[P_KT] * d0 * d0
        e += P[P_MW_F + axle] * P[P_G] * x[3 + i]
    for axle in range(2):
        diff = w[2 * axle] - w[2 * axle + 1]
        e += 0.5 * P[P_KARB_F + axle] * diff * diff
    e += P[P_MASS] * P[P_G] * x[0]
    return e


@njit(cache=True)
def _specific_force(p0, p1, p2, ox, oy, oz, zdd, pdd, tdd, pd, td, phi, th, g, out, k):
    """Specific force at body point p (relative to the CG) in body axes: the point's acceleration
    (RA origin fixed horizontally, vertical from the CG's) minus gravity, rotated into the body."""
    # omega x (omega x r) with omega = (pd, td, 0)
    d0, d1, d2 = p0 - ox, p1 - oy, p2 - oz
    ax = tdd * d2 + td * (pd * d1 - td * d0)
    ay = -pdd * d2 - pd * (pd * d1 - td * d0)
    az = zdd + pdd * p1 - tdd * p0 - (pd * pd + td * td) * p2
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    # R = R_y(theta) R_x(phi); body = R^T (a + g e_z)
    wz = az + g
    out[k] = ct * ax - st * wz
    out[k + 1] = st * sp * ax + cp * ay + ct * sp * wz
    out[k + 2] = st * cp * ax - sp * ay + ct * cp * wz


@njit(cache=True)
def integrate(x, t0, n_steps, h, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
              track_z, track_dz, track_x0, track_dx, cmd_times, cmd_values, cmd_index,
              rec, rec_row, rec_every, step_index, imu, seat, final):
    """n_steps of classical RK4 from t0 (state x updated in place). Commanded currents switch at
    the first step boundary at or after each cmd_times[k]. A row is recorded at the end of every
    step whose global index is a multiple of rec_every; ``final`` (N_FINAL) receives the
    evaluation at the end state. Returns (rec_row, cmd_index)."""
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    xs = np.empty(N_STATE)
    diag = np.empty(N_DIAG)
    i_cmd = np.empty(4)
    work = np.empty(WORK_SIZE)
    dw = np.empty((4, N_Q))
    geo = np.empty((3, 4, 5))
    mats = np.empty((3, 3, 3))
    n_cmd = cmd_times.shape[0]
    record_energy = P[P_REC_ENERGY] != 0.0
    for n in range(n_steps + 1):
        t = t0 + n * h
        while cmd_index + 1 < n_cmd and cmd_times[cmd_index + 1] <= t + 1e-9:
            cmd_index += 1
        for i in range(4):
            i_cmd[i] = cmd_values[cmd_index, i]
        # Recording at the end of a step and stage 1 of the next are the same evaluation.
        recording = n > 0 and rec_every > 0 and (step_index + n) % rec_every == 0 and rec_row < rec.shape[0]
        derivative_ws(t, x, k1, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                      track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats)
        if recording:
            _record(rec, rec_row, t, x, k1, diag, i_cmd, P, imu, seat, track_z, track_dz,
                    track_x0, track_dx, nodes_f, coef_f, nodes_r, coef_r, tc0, record_energy)
            rec_row += 1
        if n == n_steps:
            break
        for j in range(N_STATE):
            xs[j] = x[j] + 0.5 * h * k1[j]
        derivative_ws(t + 0.5 * h, xs, k2, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                      track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats)
        for j in range(N_STATE):
            xs[j] = x[j] + 0.5 * h * k2[j]
        derivative_ws(t + 0.5 * h, xs, k3, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                      track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats)
        for j in range(N_STATE):
            xs[j] = x[j] + h * k3[j]
        derivative_ws(t + h, xs, k4, P, nodes_f, coef_f, nodes_r, coef_r, tc0, cur_bp, coef_bp,
                      track_z, track_dz, track_x0, track_dx, i_cmd, diag, work, dw, geo, mats)
        for j in range(N_STATE):
            x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    # The evaluation at the end state serves the sensors: xdot, diagnostics, specific force at the IMU.
    for j in range(N_STATE):
        final[j] = k1[j]
    for j in range(N_DIAG):
        final[N_STATE + j] = diag[j]
    _specific_force(imu[0], imu[1], imu[2], diag[D_OX], diag[D_OY], diag[D_OZ], k1[N_Q], k1[N_Q + 1],
                    k1[N_Q + 2], x[N_Q + 1], x[N_Q + 2], x[1], x[2], P[P_G], final, N_STATE + N_DIAG)
    return rec_row, cmd_index


@njit(cache=True)
def _record(rec, row, t, x, xd, diag, i_cmd, P, imu, seat, track_z, track_dz, track_x0,
            track_dx, nodes_f, coef_f, nodes_r, coef_r, tc0, record_energy):
    r = rec[row]
    r[0] = t
    for j in range(3):
        r[1 + j] = x[j]
        r[4 + j] = x[N_Q + j]
        r[7 + j] = xd[N_Q + j]
    g = P[P_G]
    ox, oy, oz = diag[D_OX], diag[D_OY], diag[D_OZ]
    zdd, pdd, tdd = xd[N_Q], xd[N_Q + 1], xd[N_Q + 2]
    pd, td = x[N_Q + 1], x[N_Q + 2]
    _specific_force(0.0, 0.0, 0.0, ox, oy, oz, zdd, pdd, tdd, pd, td, x[1], x[2], g, r, 10)
    _specific_force(seat[0], seat[1], seat[2], ox, oy, oz, zdd, pdd, tdd, pd, td, x[1], x[2], g, r, 13)
    _specific_force(imu[0], imu[1], imu[2], ox, oy, oz, zdd, pdd, tdd, pd, td, x[1], x[2], g, r, 16)
    for i in range(4):
        r[19 + i] = diag[D_TIRE + i]
        r[23 + i] = diag[D_DEFL + i]
        r[27 + i] = diag[D_TRAVEL + i]
        r[31 + i] = diag[D_DVEL + i]
        r[35 + i] = diag[D_DFORCE + i]
        r[39 + i] = diag[D_STOP + i]
        r[43 + i] = x[14 + i]
        r[47 + i] = i_cmd[i]
    z0 = np.empty(4)
    zd0 = np.empty(4)
    _road(t, track_z, track_dz, track_x0, track_dx, P, z0, zd0)
    for i in range(4):
        r[51 + i] = z0[i]
    r[55] = diag[D_OUT]
    r[56] = diag[D_OY]
    r[57] = diag[D_OZ]
    r[58] = diag[D_IXX]
    r[59] = diag[D_IYY]
    r[60] = x[N_Q + 1]
    r[61] = x[N_Q + 2] * math.cos(x[1])
    r[62] = -x[N_Q + 2] * math.sin(x[1])
    r[63] = np.nan
    if record_energy:
        r[63] = energy(x, P, nodes_f, coef_f, nodes_r, coef_r, tc0, track_z, track_dz, track_x0, track_dx, t)
