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
solved per corner by Newton's method (three steps from the design contact point reach rounding
level, see ``NEWTON_STEPS``). The corner forces therefore act at the linkage's tire
contact for the current travel, with their exact lever arms, and the energy is a function of q.

Kinetic energy T = 1/2 qdot' M(w) qdot: the body rotates about the instantaneous roll axis with
the effective inertias of THEORY.md §4 (the roll-axis frame, recomputed here from
the current roll centres at every evaluation), i.e. with the RA velocities
    zdot_RA = zdot + o_y phidot - o_x thetadot, phidot_RA = ex . omega, thetadot_RA = ey . omega,
T_body = 1/2 (m zdot_RA^2 + I_RA,xx phidot_RA^2 + I_RA,yy thetadot_RA^2), wheels 1/2 m_w z1dot^2.
Because M depends on the travels, Lagrange's equations carry the terms -Mdot qdot +
1/2 d(qdot' M qdot)/dq; with them the total energy is conserved exactly by the continuous
equations and only the dampers (and tire damping) remove it. dM/dw_i is exact: forward-mode
derivatives of the roll-centre construction and of the RA inertias, seeded with the tabulated
splines' own slopes dTC/dw and dIC/dw (so it is the derivative of the very M the energy uses).

Dampers: force along the strut opposing the strut velocity: the plant's own semi-active valve
damper (``plant_sim.damper``: non-linear valve per flow direction, series compliance, friction;
its valve force is a state), linear, or the degressive passive damper, each times the as-built
force scale P_DAMPER_SCALE. Valve current (the pilot stage after the dead time):
current_delivered'' = wn^2 (I_cmd - I) - 2 wn I'  (zeta = 1).

State x (26): q (7), qdot (7), delivered valve current (4), its rate (4), valve force (4, N).

Speed (about 3 us per RK4 step): the integration loop and the evaluation are compiled without
numba's reference-counting runtime (``_nrt=False``: no allocation, no atomic refcount per array
view or call; the caller passes the scratch, ``new_work``), the helpers of one evaluation are
inlined into it, the four corners' Newton iterations are interleaved (independent dependency
chains), one grid search serves every tabulated quantity of a corner (kin[axle, interval, :]
holds them contiguously) and the road is evaluated once per instant (stages 2 and 3 share it).
No approximation: a trajectory agrees with the previous kernel (central-difference dM/dw) to
rounding level.
"""
from __future__ import annotations

import math

import numpy as np

from plant_sim.damper import friction_force, valve_force_rate

from plant_sim.jit import njit

N_STATE = 26
# Valve force of the semi-active damper per corner (the Maxwell element, plant_sim.damper).
X_VALVE_FORCE = 22
N_Q = 7

# Scalar parameter vector layout (filled by vehicle.py).
P_MASS, P_G, P_MW_F, P_MW_R, P_IXX, P_IYY, P_KS_F, P_KS_R, P_SPRE_F, P_SPRE_R = range(10)
P_KT, P_CT, P_KSTOP, P_PSTOP, P_WBUMP_F, P_WREB_F, P_WBUMP_R, P_WREB_R, P_KARB_F, P_KARB_R = range(10, 20)
P_TDEF_F, P_TDEF_R, P_SPEED, P_REAR_DELAY_X, P_DAMPER_MODE, P_C_LIN, P_WN, P_MR0 = range(20, 28)
P_CB_LO, P_CB_HI, P_CR_LO, P_CR_HI, P_VK_B, P_VK_R, P_REC_ENERGY, P_TRACK_X0, P_TRACK_DX = range(28, 37)
# Blocks: design tire contact (front x y z, rear x y z), IMU and seat points (x y z), and the
# per-axle uniform travel grid of the kinematics table (first node, last node, 1/step, intervals).
P_TC0, P_IMU, P_SEAT = 37, 43, 46
P_KIN_LO, P_KIN_HI, P_KIN_INV_STEP, P_KIN_N_INT = 49, 51, 53, 55
# The damper as built delivers this fraction of its nominal force (every damper model); the
# run-up from rest: longitudinal acceleration (0: constant speed from t = 0), the front
# axle's road position at t = 0 and the time standing before driving off.
P_DAMPER_SCALE, P_ACCEL, P_X_START, P_STANDSTILL = 57, 58, 59, 60
N_PARAMS = 61

# Packed kinematics table kin[axle, interval, :]: the cubic's 4 coefficients (highest power
# first) of each tabulated quantity (kintables.QUANTITIES order), then the interval's first node.
KIN_NODE = 20
KIN_WIDTH = 21
# Newton steps on the contact-height condition; the third leaves a residual at rounding level
# (the contact point moves a few mm per 100 mm of travel, so convergence is quadratic from a
# start that is already within a fraction of a millimetre).
NEWTON_STEPS = 3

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
D_ALONG = 31   # longitudinal acceleration of the vehicle (run-up)
N_DIAG = 32
# A row of the road at one instant: heights (4), vertical speeds (4), longitudinal acceleration.
ROAD_WIDTH = 9
# xdot, diagnostics and the IMU's specific force at the end of an integration call.
N_FINAL = N_STATE + N_DIAG + 3
# Scratch of one evaluation, so the integration loop allocates nothing and passes no views:
# per corner (cw[i, :]) the travel, the tabulated values at it (strut deflection, motion ratio,
# tire contact TC x y z and instant centre IC y z with their travel slopes; y signed by side),
# dw_i/d(z, phi, theta, z1_i), travel rate, generalised spring/damper force along the travel,
# the roll centre's travel tangent and dM/dw_i (packed 00 01 02 11 12 22) ...
(C_W, C_S, C_MR, C_TCX, C_DTCX, C_TCY, C_DTCY, C_TCZ, C_ICY, C_DICY, C_ICZ, C_DICZ,
 C_DW, C_WDOT, C_G, C_DRC, C_DM) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 16, 17, 18, 21)
N_CORNER = 27
# ... and for the body (bw[:]): mass matrix (packed as dM), roll centres front/rear (x y z),
# RA origin and inertias (o_x o_y o_z I_xx I_yy), generalised forces Q (7), Mdot qdot (3).
B_M, B_RC, B_RA, B_Q, B_MDQ = 0, 6, 12, 17, 24
N_BODY = 27
NEED_TANGENTS, NO_TANGENTS = True, False
# Rows of the integrator's scratch (``new_work``): stage derivatives, stage state, diagnostics,
# commanded currents, road at the step's three instants, corner and body scratch.
W_KS, W_XS, W_DIAG, W_CMD, W_ROAD, W_CORNER, W_BODY = 0, 4, 5, 6, 7, 10, 14
N_WORK_ROWS = 15
WORK_WIDTH = 32
assert max(N_STATE, N_DIAG, N_CORNER, N_BODY, ROAD_WIDTH) <= WORK_WIDTH


def new_work() -> np.ndarray:
    """Scratch for ``integrate`` (allocated once by the caller)."""
    return np.zeros((N_WORK_ROWS, WORK_WIDTH))


@njit(cache=True, error_model="numpy", inline="always")
def _kin_locate(P, axle, w):
    """Interval of the uniform travel grid holding w, and w clamped to the grid."""
    lo, hi = P[P_KIN_LO + axle], P[P_KIN_HI + axle]
    wc = lo if w < lo else (hi if w > hi else w)
    k = int((wc - lo) * P[P_KIN_INV_STEP + axle])
    n_int = int(P[P_KIN_N_INT + axle])
    if k > n_int - 1:
        k = n_int - 1
    return k, wc


@njit(cache=True, error_model="numpy", inline="always")
def _kin_cubic(kin, axle, k, q, d, beyond):
    """Value and slope of tabulated quantity q in interval k at offset d from its node, linearly
    extrapolated by ``beyond`` past the end of the grid."""
    c0, c1 = kin[axle, k, 4 * q], kin[axle, k, 4 * q + 1]
    c2, c3 = kin[axle, k, 4 * q + 2], kin[axle, k, 4 * q + 3]
    v = ((c0 * d + c1) * d + c2) * d + c3
    g = (3.0 * c0 * d + 2.0 * c1) * d + c2
    return v + g * beyond, g


@njit(cache=True, error_model="numpy")
def _lookup(kin, P, axle, q, w):
    """Value and derivative of tabulated quantity q of an axle at travel w (linear extrapolation
    beyond the ends of the grid; kintables.evaluate is the Python mirror)."""
    k, wc = _kin_locate(P, axle, w)
    return _kin_cubic(kin, axle, k, q, wc - kin[axle, k, KIN_NODE], w - wc)


@njit(cache=True, error_model="numpy", inline="always")
def _corner_values(kin, P, i, w, cw):
    """Travel and every tabulated quantity of corner i at travel w into cw[i] (one grid search)."""
    axle = i // 2
    side = 1.0 if i % 2 == 0 else -1.0
    k, wc = _kin_locate(P, axle, w)
    d = wc - kin[axle, k, KIN_NODE]
    beyond = w - wc
    cw[i, C_W] = w
    cw[i, C_S], cw[i, C_MR] = _kin_cubic(kin, axle, k, 0, d, beyond)
    cw[i, C_TCX], cw[i, C_DTCX] = _kin_cubic(kin, axle, k, 1, d, beyond)
    v, g = _kin_cubic(kin, axle, k, 2, d, beyond)
    cw[i, C_TCY], cw[i, C_DTCY] = side * v, side * g
    cw[i, C_TCZ] = P[P_TC0 + 3 * axle + 2] + w
    v, g = _kin_cubic(kin, axle, k, 3, d, beyond)
    cw[i, C_ICY], cw[i, C_DICY] = side * v, side * g
    cw[i, C_ICZ], cw[i, C_DICZ] = _kin_cubic(kin, axle, k, 4, d, beyond)


@njit(cache=True, error_model="numpy", inline="always")
def _travels(x, P, kin, cw):
    """Exact wheel travels w_i(q) (Newton on the TC height condition), the corner values at them
    and their derivatives dw_i / d(z, phi, theta, z1_i), into cw."""
    z, phi, th = x[0], x[1], x[2]
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    r0, r1, r2 = -st, ct * sp, ct * cp
    dphi0, dphi1, dphi2 = 0.0, ct * cp, -ct * sp
    dth0, dth1, dth2 = -ct, -st * sp, -st * cp
    # The four corners' Newton iterations are interleaved: independent dependency chains the
    # CPU overlaps (each step is a table lookup followed by a division).
    for i in range(4):
        axle = i // 2
        side = 1.0 if i % 2 == 0 else -1.0
        tcx0, tcy0, tcz0 = P[P_TC0 + 3 * axle], P[P_TC0 + 3 * axle + 1], P[P_TC0 + 3 * axle + 2]
        # Start from the design contact point carried by the rotated body.
        cw[i, C_W] = x[3 + i] - z - (r0 * tcx0 + r1 * side * tcy0 + (r2 - 1.0) * tcz0)
    for _ in range(NEWTON_STEPS):
        for i in range(4):
            axle = i // 2
            side = 1.0 if i % 2 == 0 else -1.0
            tcz0 = P[P_TC0 + 3 * axle + 2]
            wi = cw[i, C_W]
            k, wc = _kin_locate(P, axle, wi)
            d = wc - kin[axle, k, KIN_NODE]
            px, gx = _kin_cubic(kin, axle, k, 1, d, wi - wc)
            py, gy = _kin_cubic(kin, axle, k, 2, d, wi - wc)
            py *= side
            gy *= side
            pz = tcz0 + wi
            g = z + r0 * px + r1 * py + r2 * pz - tcz0 - x[3 + i]
            gw = r0 * gx + r1 * gy + r2
            cw[i, C_W] = wi - g / gw
    for i in range(4):
        _corner_values(kin, P, i, cw[i, C_W], cw)
    for i in range(4):
        px, py, pz = cw[i, C_TCX], cw[i, C_TCY], cw[i, C_TCZ]
        gw = r0 * cw[i, C_DTCX] + r1 * cw[i, C_DTCY] + r2
        cw[i, C_DW] = -1.0 / gw
        cw[i, C_DW + 1] = -(dphi0 * px + dphi1 * py + dphi2 * pz) / gw
        cw[i, C_DW + 2] = -(dth0 * px + dth1 * py + dth2 * pz) / gw
        cw[i, C_DW + 3] = 1.0 / gw


@njit(cache=True, error_model="numpy", inline="always")
def _axle_rc(cw, il, ir, bw, axle, tangents):
    """Roll centre of an axle (linkage.roll_centre) from corners il (left) and ir (right): lines
    TC-IC of both corners in the y-z plane, x on the line joining the two contacts; into
    bw[B_RC + 3 axle:], and with ``tangents`` d rc / d w of each corner into its cw[:, C_DRC:]."""
    tlx, tly, tlz, ily, ilz = cw[il, C_TCX], cw[il, C_TCY], cw[il, C_TCZ], cw[il, C_ICY], cw[il, C_ICZ]
    trx, tryy, trz, iry, irz = cw[ir, C_TCX], cw[ir, C_TCY], cw[ir, C_TCZ], cw[ir, C_ICY], cw[ir, C_ICZ]
    dpy, dpz = ily - tly, ilz - tlz
    dqy, dqz = iry - tryy, irz - trz
    det = dqy * dpz - dpy * dqz
    ry, rz = tryy - tly, trz - tlz
    s = (dqy * rz - ry * dqz) / det
    y, z = tly + s * dpy, tlz + s * dpz
    span_x, span_y = trx - tlx, tryy - tly
    x = tlx + (y - tly) * span_x / span_y
    k = B_RC + 3 * axle
    bw[k], bw[k + 1], bw[k + 2] = x, y, z
    if not tangents:
        return
    # Left travel: the left contact and instant centre move (TC_z slope 1 by definition).
    gtlx, gtly, gily, gilz = cw[il, C_DTCX], cw[il, C_DTCY], cw[il, C_DICY], cw[il, C_DICZ]
    dpy_l, dpz_l = gily - gtly, gilz - 1.0
    det_l = dqy * dpz_l - dpy_l * dqz
    num_l = -dqy + gtly * dqz
    s_l = (num_l - s * det_l) / det
    y_l = gtly + s_l * dpy + s * dpy_l
    a = y - tly
    cw[il, C_DRC] = gtlx + ((y_l - gtly) * span_x - a * gtlx) / span_y + a * span_x * gtly / (span_y * span_y)
    cw[il, C_DRC + 1] = y_l
    cw[il, C_DRC + 2] = 1.0 + s_l * dpz + s * dpz_l
    # Right travel.
    gtrx, gtry, giry, girz = cw[ir, C_DTCX], cw[ir, C_DTCY], cw[ir, C_DICY], cw[ir, C_DICZ]
    dqy_r, dqz_r = giry - gtry, girz - 1.0
    det_r = dqy_r * dpz - dpy * dqz_r
    num_r = dqy_r * rz + dqy - gtry * dqz - ry * dqz_r
    s_r = (num_r - s * det_r) / det
    y_r = s_r * dpy
    cw[ir, C_DRC] = (y_r * span_x + a * gtrx) / span_y - a * span_x * gtry / (span_y * span_y)
    cw[ir, C_DRC + 1] = y_r
    cw[ir, C_DRC + 2] = s_r * dpz


@njit(cache=True, error_model="numpy", inline="always")
def _ra_mass(P, bw, cw, tangents):
    """Body mass matrix (z, phi, theta) of the roll-axis model for the two roll centres in bw;
    into bw[B_M:] (packed 00 01 02 11 12 22) and bw[B_RA:] (o_x, o_y, o_z, I_RA,xx, I_RA,yy).
    The RA frame is that of THEORY.md §4 (axis through both roll centres). With ``tangents``,
    also dM/dw_i into cw[i, C_DM:] (packed, dM00 = 0): the directional derivative along corner
    i's roll-centre tangent cw[i, C_DRC:] (only its own axle's roll centre moves)."""
    xf, yf, zf = bw[B_RC], bw[B_RC + 1], bw[B_RC + 2]
    xr, yr, zr = bw[B_RC + 3], bw[B_RC + 4], bw[B_RC + 5]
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
    bw[B_M] = m
    bw[B_M + 1] = m * u1
    bw[B_M + 2] = m * u2
    bw[B_M + 3] = m * u1 * u1 + i_ra_xx * a1 * a1 + i_ra_yy * b1 * b1
    bw[B_M + 4] = m * u1 * u2 + i_ra_xx * a1 * a2 + i_ra_yy * b1 * b2
    bw[B_M + 5] = m * u2 * u2 + i_ra_xx * a2 * a2 + i_ra_yy * b2 * b2
    bw[B_RA], bw[B_RA + 1], bw[B_RA + 2], bw[B_RA + 3], bw[B_RA + 4] = ox, oy, oz, i_ra_xx, i_ra_yy
    if not tangents:
        return
    inv_length = 1.0 / length
    sl = s * inv_length
    for i in range(4):
        txf = tyf = tzf = txr = tyr = tzr = 0.0
        if i < 2:
            txf, tyf, tzf = cw[i, C_DRC], cw[i, C_DRC + 1], cw[i, C_DRC + 2]
        else:
            txr, tyr, tzr = cw[i, C_DRC], cw[i, C_DRC + 1], cw[i, C_DRC + 2]
        tdx, tdy = txf - txr, tyf - tyr
        tlength = (dx * tdx + dy * tdy) * inv_length
        texx, texy = (tdx - exx * tlength) * inv_length, (tdy - exy * tlength) * inv_length
        ts = -(txr * exx + xr * texx + tyr * exy + yr * texy)
        tox, toy = txr + ts * exx + s * texx, tyr + ts * exy + s * texy
        tsl = (ts - sl * tlength) * inv_length
        toz = tzr + (tzf - tzr) * sl + (zf - zr) * tsl
        teyx, teyy = -texy, texx
        tcg_x = -(tox * exx + ox * texx + toy * exy + oy * texy)
        tcg_y = -(tox * eyx + ox * teyx + toy * eyy + oy * teyy)
        tcg_z = -toz
        ti_xx = 2.0 * (exx * texx * ixx + exy * texy * iyy + m * (cg_y * tcg_y + cg_z * tcg_z))
        ti_yy = 2.0 * (eyx * teyx * ixx + eyy * teyy * iyy + m * (cg_x * tcg_x + cg_z * tcg_z))
        tu1, tu2 = toy, -tox
        ta1, ta2 = texx, texy
        tb1, tb2 = teyx, teyy
        cw[i, C_DM] = 0.0
        cw[i, C_DM + 1] = m * tu1
        cw[i, C_DM + 2] = m * tu2
        cw[i, C_DM + 3] = (2.0 * m * u1 * tu1 + ti_xx * a1 * a1 + 2.0 * i_ra_xx * a1 * ta1
                           + ti_yy * b1 * b1 + 2.0 * i_ra_yy * b1 * tb1)
        cw[i, C_DM + 4] = (m * (tu1 * u2 + u1 * tu2) + ti_xx * a1 * a2 + i_ra_xx * (ta1 * a2 + a1 * ta2)
                           + ti_yy * b1 * b2 + i_ra_yy * (tb1 * b2 + b1 * tb2))
        cw[i, C_DM + 5] = (2.0 * m * u2 * tu2 + ti_xx * a2 * a2 + 2.0 * i_ra_xx * a2 * ta2
                           + ti_yy * b2 * b2 + 2.0 * i_ra_yy * b2 * tb2)


@njit(cache=True, error_model="numpy", inline="always")
def _body_mass(P, cw, bw, tangents):
    """Roll centres, RA mass matrix and (with ``tangents``) its travel derivatives at the
    corners' current values."""
    _axle_rc(cw, 0, 1, bw, 0, tangents)
    _axle_rc(cw, 2, 3, bw, 1, tangents)
    _ra_mass(P, bw, cw, tangents)


@njit(cache=True, error_model="numpy")
def _unpack_symmetric(packed, k, M):
    M[0, 0] = packed[k]
    M[0, 1] = M[1, 0] = packed[k + 1]
    M[0, 2] = M[2, 0] = packed[k + 2]
    M[1, 1] = packed[k + 3]
    M[1, 2] = M[2, 1] = packed[k + 4]
    M[2, 2] = packed[k + 5]


@njit(cache=True, error_model="numpy")
def _mass_matrix_at(w, P, kin, M, ra):
    """Mass matrix (3, 3) and RA quantities (5) at travels w (used by the modes and the tests)."""
    cw = np.zeros((4, N_CORNER))
    bw = np.zeros(N_BODY)
    for i in range(4):
        _corner_values(kin, P, i, w[i], cw)
    _body_mass(P, cw, bw, NO_TANGENTS)
    _unpack_symmetric(bw, B_M, M)
    for j in range(5):
        ra[j] = bw[B_RA + j]


@njit(cache=True, error_model="numpy")
def mass_matrix_travel_derivatives(w, P, kin, dM):
    """dM / dw_i (i = fl, fr, rl, rr) at travels w into dM (4, 3, 3): the kernel's analytic
    derivative (exposed for its check against finite differences of ``_mass_matrix_at``)."""
    cw = np.zeros((4, N_CORNER))
    bw = np.zeros(N_BODY)
    for i in range(4):
        _corner_values(kin, P, i, w[i], cw)
    _body_mass(P, cw, bw, NEED_TANGENTS)
    for i in range(4):
        _unpack_symmetric(cw[i], C_DM, dM[i])


@njit(cache=True, error_model="numpy", _nrt=False)
def _road(t, road, P, out):
    """Road height (out[0:4]) and vertical speed (out[4:8]) under the four wheels at time t,
    and the vehicle's longitudinal acceleration (out[8]): front axle at x = x_start + distance
    travelled (from rest at P_ACCEL up to P_SPEED, then constant; P_ACCEL = 0: v t from x = 0),
    rear one wheelbase behind (standing still for P_STANDSTILL first); cubic Hermite on the track grid (road[0] heights, road[1]
    slopes), as tracks.Track.profile."""
    v = P[P_SPEED]
    a = P[P_ACCEL]
    travelled = v * t
    speed = v
    out[8] = 0.0
    if a > 0.0:
        t = t - P[P_STANDSTILL]
        t_acc = v / a
        if t <= 0.0:
            travelled = 0.0
            speed = 0.0
        elif t < t_acc:
            travelled = 0.5 * a * t * t
            speed = a * t
            out[8] = a
        else:
            travelled = 0.5 * a * t_acc * t_acc + v * (t - t_acc)
    track_x0, track_dx = P[P_TRACK_X0], P[P_TRACK_DX]
    n = road.shape[2]
    for axle in range(2):
        x = P[P_X_START] + travelled - (0.0 if axle == 0 else P[P_REAR_DELAY_X])
        u = (x - track_x0) / track_dx
        for side in range(2):
            i = 2 * axle + side
            if u <= 0.0:
                out[i] = 0.0
                out[4 + i] = 0.0
                continue
            k = int(math.floor(u))
            if k > n - 2:
                k = n - 2
            tt = u - k
            if tt > 1.0:
                tt = 1.0
            za, zb = road[0, side, k], road[0, side, k + 1]
            ma, mb = road[1, side, k] * track_dx, road[1, side, k + 1] * track_dx
            h00 = (1 + 2 * tt) * (1 - tt) ** 2
            h10 = tt * (1 - tt) ** 2
            h01 = tt * tt * (3 - 2 * tt)
            h11 = tt * tt * (tt - 1)
            out[i] = h00 * za + h10 * ma + h01 * zb + h11 * mb
            if u >= n - 1:
                out[4 + i] = 0.0
            else:
                g00 = 6 * tt * tt - 6 * tt
                g10 = 3 * tt * tt - 4 * tt + 1
                g11 = 3 * tt * tt - 2 * tt
                slope = (g00 * za - g00 * zb + g10 * ma + g11 * mb) / track_dx
                out[4 + i] = slope * speed


@njit(cache=True, error_model="numpy", inline="always")
def damper_strut_force(mode, v, P):
    """Force of a passive (memoryless) damper along the strut (N), positive resisting
    compression, for strut velocity v (compression +)."""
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


@njit(cache=True, error_model="numpy", _nrt=False)
def _evaluate(x, xdot, P, kin, damper, road_now, i_cmd, diag, cw, bw):
    """xdot = f(t, x) for the road road_now (heights, vertical speeds: a row of ``_road``) under
    the wheels at t; ``diag`` receives per-corner forces and RA quantities of this state; cw
    (4, N_CORNER) and bw (N_BODY) are scratch."""
    _travels(x, P, kin, cw)
    mode = int(P[P_DAMPER_MODE])
    out_of_range = 0.0
    for j in range(N_Q):
        bw[B_Q + j] = 0.0
    for i in range(4):
        axle = i // 2
        wi = cw[i, C_W]
        # dw_i / dq is non-zero for z, phi, theta and the corner's own wheel only.
        wdot = (cw[i, C_DW] * x[N_Q] + cw[i, C_DW + 1] * x[N_Q + 1] + cw[i, C_DW + 2] * x[N_Q + 2]
                + cw[i, C_DW + 3] * x[N_Q + 3 + i])
        cw[i, C_WDOT] = wdot
        if wi < P[P_KIN_LO + axle] or wi > P[P_KIN_HI + axle]:
            out_of_range = 1.0
        s, mr = cw[i, C_S], cw[i, C_MR]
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
        vs = mr * wdot
        if mode == DAMPER_SEMI:
            # the damper as built delivers P_DAMPER_SCALE of its nominal force
            fd = (x[X_VALVE_FORCE + i] + friction_force(vs, damper)) * P[P_DAMPER_SCALE]
            xdot[X_VALVE_FORCE + i] = valve_force_rate(x[X_VALVE_FORCE + i], vs, x[14 + i], damper)
        else:
            fd = damper_strut_force(mode, vs, P) * P[P_DAMPER_SCALE]
            xdot[X_VALVE_FORCE + i] = 0.0
        gi += stop - fd * mr
        cw[i, C_G] = gi
        diag[D_DEFL + i] = s
        diag[D_TRAVEL + i] = wi
        diag[D_DVEL + i] = vs
        diag[D_DFORCE + i] = fd
        diag[D_STOP + i] = -stop
    for axle in range(2):
        k_arb = P[P_KARB_F + axle]
        diff = cw[2 * axle, C_W] - cw[2 * axle + 1, C_W]
        cw[2 * axle, C_G] -= k_arb * diff
        cw[2 * axle + 1, C_G] += k_arb * diff
    for i in range(4):
        gi = cw[i, C_G]
        bw[B_Q] += gi * cw[i, C_DW]
        bw[B_Q + 1] += gi * cw[i, C_DW + 1]
        bw[B_Q + 2] += gi * cw[i, C_DW + 2]
        bw[B_Q + 3 + i] += gi * cw[i, C_DW + 3]
        axle = i // 2
        delta = road_now[i] - x[3 + i] + P[P_TDEF_F + axle]
        ft = 0.0
        if delta > 0.0:
            ft = P[P_KT] * delta + P[P_CT] * (road_now[4 + i] - x[N_Q + 3 + i])
            if ft < 0.0:
                ft = 0.0
        bw[B_Q + 3 + i] += ft - P[P_MW_F + axle] * P[P_G]
        diag[D_TIRE + i] = ft
    bw[B_Q] -= P[P_MASS] * P[P_G]
    # Roll-axis mass matrix and its exact travel derivatives (Lagrange's velocity terms).
    _body_mass(P, cw, bw, NEED_TANGENTS)
    # Run-up: the body's d'Alembert force -m a at the CG pitches it about the roll axis, whose
    # origin lies o_z below the CG (the wheels' share and the linkage's anti-squat neglected).
    along = road_now[8]
    bw[B_Q + 2] += P[P_MASS] * along * bw[B_RA + 2]
    diag[D_ALONG] = along
    q0, q1, q2 = x[N_Q], x[N_Q + 1], x[N_Q + 2]
    mdq0 = mdq1 = mdq2 = 0.0
    for i in range(4):
        k = C_DM
        row0 = cw[i, k] * q0 + cw[i, k + 1] * q1 + cw[i, k + 2] * q2
        row1 = cw[i, k + 1] * q0 + cw[i, k + 3] * q1 + cw[i, k + 4] * q2
        row2 = cw[i, k + 2] * q0 + cw[i, k + 4] * q1 + cw[i, k + 5] * q2
        wdot = cw[i, C_WDOT]
        mdq0 += row0 * wdot
        mdq1 += row1 * wdot
        mdq2 += row2 * wdot
        half_quad = 0.5 * (q0 * row0 + q1 * row1 + q2 * row2)
        bw[B_Q] += half_quad * cw[i, C_DW]
        bw[B_Q + 1] += half_quad * cw[i, C_DW + 1]
        bw[B_Q + 2] += half_quad * cw[i, C_DW + 2]
        bw[B_Q + 3 + i] += half_quad * cw[i, C_DW + 3]
    bw[B_MDQ], bw[B_MDQ + 1], bw[B_MDQ + 2] = mdq0, mdq1, mdq2
    rhs0 = bw[B_Q] - mdq0
    rhs1 = bw[B_Q + 1] - mdq1
    rhs2 = bw[B_Q + 2] - mdq2
    # 3x3 symmetric solve (Cramer: M is well conditioned, m ~ 1e4 and I ~ 1e4)
    a00, a01, a02 = bw[B_M], bw[B_M + 1], bw[B_M + 2]
    a11, a12, a22 = bw[B_M + 3], bw[B_M + 4], bw[B_M + 5]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    for j in range(N_Q):
        xdot[j] = x[N_Q + j]
    xdot[N_Q + 0] = (c00 * rhs0 + c01 * rhs1 + c02 * rhs2) / det
    xdot[N_Q + 1] = (c01 * rhs0 + c11 * rhs1 + c12 * rhs2) / det
    xdot[N_Q + 2] = (c02 * rhs0 + c12 * rhs1 + c22 * rhs2) / det
    for i in range(4):
        xdot[N_Q + 3 + i] = bw[B_Q + 3 + i] / P[P_MW_F + i // 2]
    wn = P[P_WN]
    for i in range(4):
        xdot[14 + i] = x[18 + i]
        xdot[18 + i] = wn * wn * (i_cmd[i] - x[14 + i]) - 2.0 * wn * x[18 + i]
    diag[D_OUT] = out_of_range
    diag[D_OX], diag[D_OY], diag[D_OZ] = bw[B_RA], bw[B_RA + 1], bw[B_RA + 2]
    diag[D_IXX], diag[D_IYY] = bw[B_RA + 3], bw[B_RA + 4]


@njit(cache=True, error_model="numpy")
def derivative(t, x, xdot, P, kin, damper, road, i_cmd, diag):
    """xdot = f(t, x); ``diag`` receives per-corner forces and RA quantities of this state."""
    # The integrator's scratch layout, so this shares its compiled evaluation.
    work = np.zeros((N_WORK_ROWS, WORK_WIDTH))
    road_at = work[W_ROAD:W_ROAD + 3]
    cw, bw = work[W_CORNER:W_CORNER + 4], work[W_BODY]
    _road(t, road, P, road_at[0])
    _evaluate(x, xdot, P, kin, damper, road_at[0], i_cmd, diag, cw, bw)


@njit(cache=True, error_model="numpy", _nrt=False)
def _energy(x, P, kin, road_now, cw, bw):
    """Total mechanical energy (J) relative to the static equilibrium on a flat road, for the
    road road_now (a row of ``_road``) under the wheels: kinetic (roll-axis body + wheels) + springs + end stops +
    anti-roll bars + tires + gravity. The semi-active damper's compliance store (F^2 / 2k,
    ``plant_sim.damper``) is the damper's and not counted."""
    _travels(x, P, kin, cw)
    _body_mass(P, cw, bw, NO_TANGENTS)
    q0, q1, q2 = x[N_Q], x[N_Q + 1], x[N_Q + 2]
    e = 0.5 * (bw[B_M] * q0 * q0 + bw[B_M + 3] * q1 * q1 + bw[B_M + 5] * q2 * q2) + (
        bw[B_M + 1] * q0 * q1 + bw[B_M + 2] * q0 * q2 + bw[B_M + 4] * q1 * q2)
    for i in range(4):
        axle = i // 2
        wi = cw[i, C_W]
        e += 0.5 * P[P_MW_F + axle] * x[N_Q + 3 + i] ** 2
        s = cw[i, C_S]
        spre = P[P_SPRE_F + axle]
        e += 0.5 * P[P_KS_F + axle] * ((s + spre) ** 2 - spre * spre)
        wb, wr = P[P_WBUMP_F + 2 * axle], P[P_WREB_F + 2 * axle]
        d = 0.0
        if wi > wb:
            d = wi - wb
        elif wi < wr:
            d = wr - wi
        e += P[P_KSTOP] * (0.5 * d * d + P[P_PSTOP] * d * d * d / 3.0)
        delta = road_now[i] - x[3 + i] + P[P_TDEF_F + axle]
        d0 = P[P_TDEF_F + axle]
        if delta > 0.0:
            e += 0.5 * P[P_KT] * delta * delta
        e -= 0.5 * P[P_KT] * d0 * d0
        e += P[P_MW_F + axle] * P[P_G] * x[3 + i]
    for axle in range(2):
        diff = cw[2 * axle, C_W] - cw[2 * axle + 1, C_W]
        e += 0.5 * P[P_KARB_F + axle] * diff * diff
    e += P[P_MASS] * P[P_G] * x[0]
    return e


@njit(cache=True, error_model="numpy")
def energy(x, P, kin, road, t):
    """Total mechanical energy (J) of state x at time t (see ``_energy``)."""
    work = np.zeros((N_WORK_ROWS, WORK_WIDTH))
    road_at, cw, bw = work[W_ROAD:W_ROAD + 3], work[W_CORNER:W_CORNER + 4], work[W_BODY]
    _road(t, road, P, road_at[0])
    return _energy(x, P, kin, road_at[0], cw, bw)


@njit(cache=True, error_model="numpy", _nrt=False)
def _specific_force(p0, p1, p2, ox, oy, oz, zdd, pdd, tdd, pd, td, phi, th, g, along, out, k):
    """Specific force at body point p (relative to the CG) in body axes: the point's acceleration
    (RA origin moving with the vehicle's longitudinal acceleration ``along``, vertical from the
    CG's) minus gravity, rotated into the body."""
    # omega x (omega x r) with omega = (pd, td, 0)
    d0, d1, d2 = p0 - ox, p1 - oy, p2 - oz
    ax = along + tdd * d2 + td * (pd * d1 - td * d0)
    ay = -pdd * d2 - pd * (pd * d1 - td * d0)
    az = zdd + pdd * p1 - tdd * p0 - (pd * pd + td * td) * p2
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    # R = R_y(theta) R_x(phi); body = R^T (a + g e_z)
    wz = az + g
    out[k] = ct * ax - st * wz
    out[k + 1] = st * sp * ax + cp * ay + ct * sp * wz
    out[k + 2] = st * cp * ax - sp * ay + ct * cp * wz


@njit(cache=True, error_model="numpy", _nrt=False)
def specific_force_at(P, block, x, xd, diag, out, k):
    """Specific force at the body point P[block:block + 3] (P_IMU, P_SEAT) of state x with
    derivative xd and diagnostics diag into out[k:k + 3]."""
    _specific_force(P[block], P[block + 1], P[block + 2], diag[D_OX], diag[D_OY], diag[D_OZ],
                    xd[N_Q], xd[N_Q + 1], xd[N_Q + 2], x[N_Q + 1], x[N_Q + 2], x[1], x[2], P[P_G],
                    diag[D_ALONG], out, k)


@njit(cache=True, error_model="numpy", _nrt=False)
def integrate(x, t0, n_steps, h, P, kin, damper, road, cmd_times, cmd_values, cmd_index,
              rec, rec_row, rec_every, step_index, final, work):
    """n_steps of classical RK4 from t0 (state x updated in place). Commanded currents switch at
    the first step boundary at or after each cmd_times[k]. A row is recorded at the end of every
    step whose global index is a multiple of rec_every; ``final`` (N_FINAL) receives the
    evaluation at the end state; ``work`` (new_work()) is scratch. Returns (rec_row, cmd_index).
    Compiled without the reference-counting runtime (no allocation, no atomic refcounts on the
    views in the loop)."""
    ks = work[W_KS:W_KS + 4]      # the RK4 stage derivatives k1..k4
    xs = work[W_XS]               # the state a stage is evaluated at
    diag = work[W_DIAG]
    i_cmd = work[W_CMD]
    # Road under the wheels at the step start (stage 1), mid-step (stages 2 and 3) and step end
    # (stage 4; the next step's start).
    road_at = work[W_ROAD:W_ROAD + 3]
    cw = work[W_CORNER:W_CORNER + 4]
    bw = work[W_BODY]
    n_cmd = cmd_times.shape[0]
    record_energy = P[P_REC_ENERGY] != 0.0
    _road(t0, road, P, road_at[0])
    for n in range(n_steps + 1):
        t = t0 + n * h
        while cmd_index + 1 < n_cmd and cmd_times[cmd_index + 1] <= t + 1e-9:
            cmd_index += 1
        for i in range(4):
            i_cmd[i] = cmd_values[cmd_index, i]
        last = n == n_steps
        if not last:
            _road(t + 0.5 * h, road, P, road_at[1])
            _road(t0 + (n + 1) * h, road, P, road_at[2])
        # One call site of the (inlined) evaluation for the four stages.
        for stage in range(1 if last else 4):
            if stage == 0:
                for j in range(N_STATE):
                    xs[j] = x[j]
            else:
                c = h if stage == 3 else 0.5 * h
                for j in range(N_STATE):
                    xs[j] = x[j] + c * ks[stage - 1, j]
            which = 0 if stage == 0 else (2 if stage == 3 else 1)
            _evaluate(xs, ks[stage], P, kin, damper, road_at[which], i_cmd, diag, cw, bw)
            # Recording at the end of a step and stage 1 of the next are the same evaluation.
            if (stage == 0 and n > 0 and rec_every > 0 and (step_index + n) % rec_every == 0
                    and rec_row < rec.shape[0]):
                _record(rec, rec_row, t, x, ks, diag, i_cmd, P, kin, road_at, record_energy, cw, bw)
                rec_row += 1
        if last:
            break
        for j in range(N_STATE):
            x[j] += h / 6.0 * (ks[0, j] + 2.0 * ks[1, j] + 2.0 * ks[2, j] + ks[3, j])
        for j in range(ROAD_WIDTH):
            road_at[0, j] = road_at[2, j]
    # The evaluation at the end state serves the sensors: xdot, diagnostics, specific force at the IMU.
    for j in range(N_STATE):
        final[j] = ks[0, j]
    for j in range(N_DIAG):
        final[N_STATE + j] = diag[j]
    specific_force_at(P, P_IMU, x, ks[0], diag, final, N_STATE + N_DIAG)
    return rec_row, cmd_index


@njit(cache=True, error_model="numpy", _nrt=False)
def _record(rec, row, t, x, ks, diag, i_cmd, P, kin, road_at, record_energy, cw, bw):
    """Row ``row`` of the recorder at time t from state x, its derivative ks[0] and diagnostics
    (road road_at[0] under the wheels)."""
    xd = ks[0]
    rec[row, 0] = t
    for j in range(3):
        rec[row, 1 + j] = x[j]
        rec[row, 4 + j] = x[N_Q + j]
        rec[row, 7 + j] = xd[N_Q + j]
    g = P[P_G]
    ox, oy, oz = diag[D_OX], diag[D_OY], diag[D_OZ]
    zdd, pdd, tdd = xd[N_Q], xd[N_Q + 1], xd[N_Q + 2]
    pd, td = x[N_Q + 1], x[N_Q + 2]
    r = rec[row]
    _specific_force(0.0, 0.0, 0.0, ox, oy, oz, zdd, pdd, tdd, pd, td, x[1], x[2], g, diag[D_ALONG], r, 10)
    specific_force_at(P, P_SEAT, x, xd, diag, r, 13)
    specific_force_at(P, P_IMU, x, xd, diag, r, 16)
    for i in range(4):
        r[19 + i] = diag[D_TIRE + i]
        r[23 + i] = diag[D_DEFL + i]
        r[27 + i] = diag[D_TRAVEL + i]
        r[31 + i] = diag[D_DVEL + i]
        r[35 + i] = diag[D_DFORCE + i]
        r[39 + i] = diag[D_STOP + i]
        r[43 + i] = x[14 + i]
        r[47 + i] = i_cmd[i]
        r[51 + i] = road_at[0, i]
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
        # The energy's evaluation reuses the scratch; the step's derivatives are already taken.
        r[63] = _energy(x, P, kin, road_at[0], cw, bw)
