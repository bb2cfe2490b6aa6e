"""Corner-force allocation: four corner forces from the body demands.

Conditions (THEORY §5), corner order fl, fr, rl, rr, forces on the body, up positive, arms
``x_i``/``y_i`` of each corner's force point in the control frame (CG or roll axis):

    row 0  heave   Σ F_i                                        = F_h
    row 1  pitch  −Σ x_i F_i                                    = M_p
    row 2  roll    Σ y_i F_i                                    = M_r
    row 3  split   (1 − s)(y_fl F_fl + y_fr F_fr) − s(y_rl F_rl + y_rr F_rr) = 0

Row 3 says the front axle carries the share ``s`` of the roll couple; with s = 0.5 it is
0.5 x (front couple − rear couple) = 0, i.e. exactly the warp-zero condition (the dampers do not
twist the body). Rows 2 and 3 are independent for every s (their 2x2 combination has determinant
−1), so the matrix is singular only for degenerate geometry (zero track on an axle, or both axles
at the same x on the centre line).

The 4x4 inverse is formed every cycle in closed form (a Gauss-Jordan inversion in plain Python
costs ~70 µs, the closed form ~5 µs; ``invert_in_place`` is kept as the general guarded solver and
the tests check one against the other). With any right-hand side (F_h, M_p, M_r, W):

    front / rear roll couple   R_f = s M_r + W,   R_r = (1 − s) M_r − W
    axle sums                  S_f = −(M_p + α_r F_h + β_f R_f + β_r R_r) / (α_f − α_r),  S_r = F_h − S_f
    per axle (fl, fr)          F_fl = (y_fr S_f − R_f) / (y_fr − y_fl),  F_fr = (R_f − y_fl S_f) / (y_fr − y_fl)

(rear alike), with α = (x_l y_r − x_r y_l) / (y_r − y_l) the axle's x where it crosses the centre
line and β = (x_r − x_l) / (y_r − y_l) its skew. det A ∝ (y_fr − y_fl)(y_rr − y_rl)(α_f − α_r):
zero only for no track on an axle or no wheelbase. The inverse gives the exact 1-norm condition
number ``cond_1 = |A|_1 |A^-1|_1`` (SI units: rows in N and N m with arms of order 1 m, naturally
of similar scale). A vanishing denominator or ``cond_1 > allocation_condition_max`` falls back to
the inverse of the design geometry (computed once, refused at construction if degenerate).

Degraded operation (one corner lost): the remaining three forces minimise the weighted residual
``|W (A_J F_J − d)|²`` over the same four rows, with row weights 1, 1/L_x, 1/L_y, w_warp/L_y
(L_x half wheelbase, L_y half track at design: moments become equivalent corner forces, so the
rows are commensurate). The lost corner's own force cannot be estimated (its strut velocity is
unknown) and is not counted. With ``w_warp = 0`` the three rigid-body demands are met exactly by
the three corners; ``w_warp > 0`` trades demand accuracy for less body twist. The 3x3 normal
equations ``(A_J^T W² A_J) F_J = A_J^T W² d`` are solved by the guarded adjugate inverse; its
condition (that of the normal matrix, i.e. about the square of the 3-corner system's) is checked
against the same limit, with the design-geometry operator as fallback.
"""
from __future__ import annotations

# Pivot magnitudes below this (relative to the largest entry of the matrix) count as exactly
# singular; the condition-number check usually fires long before.
_SINGULAR_RELATIVE = 1e-14


def invert_in_place(a: list[list[float]], inv: list[list[float]], n: int) -> bool:
    """Invert the n x n matrix ``a`` into ``inv`` (Gauss-Jordan, partial pivoting).

    ``a`` is destroyed. Returns False (``inv`` undefined) when a pivot vanishes.
    """
    scale = 0.0
    for i in range(n):
        row_i = inv[i]
        for j in range(n):
            row_i[j] = 1.0 if i == j else 0.0
            v = abs(a[i][j])
            if v > scale:
                scale = v
    if scale == 0.0:
        return False
    tiny = scale * _SINGULAR_RELATIVE
    for col in range(n):
        pivot_row = col
        best = abs(a[col][col])
        for r in range(col + 1, n):
            v = abs(a[r][col])
            if v > best:
                best, pivot_row = v, r
        if best <= tiny:
            return False
        if pivot_row != col:
            a[col], a[pivot_row] = a[pivot_row], a[col]
            inv[col], inv[pivot_row] = inv[pivot_row], inv[col]
        a_col, inv_col = a[col], inv[col]
        p = 1.0 / a_col[col]
        for j in range(n):
            a_col[j] *= p
            inv_col[j] *= p
        for r in range(n):
            if r == col:
                continue
            a_r = a[r]
            f = a_r[col]
            if f != 0.0:
                inv_r = inv[r]
                for j in range(n):
                    a_r[j] -= f * a_col[j]
                    inv_r[j] -= f * inv_col[j]
    return True


def invert_3x3(m: list[list[float]], inv: list[list[float]]) -> bool:
    """Adjugate inverse of a 3x3 matrix; False when the determinant vanishes (relative)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    scale = max(abs(a), abs(b), abs(c), abs(d), abs(e), abs(f), abs(g), abs(h), abs(i))
    if not abs(det) > _SINGULAR_RELATIVE * scale * scale * scale:  # also catches NaN
        return False
    k = 1.0 / det
    r0, r1, r2 = inv
    r0[0], r0[1], r0[2] = c00 * k, (c * h - b * i) * k, (b * f - c * e) * k
    r1[0], r1[1], r1[2] = c01 * k, (a * i - c * g) * k, (c * d - a * f) * k
    r2[0], r2[1], r2[2] = c02 * k, (b * g - a * h) * k, (a * e - b * d) * k
    return True


def norm_1(m: list[list[float]], n: int) -> float:
    """Maximum absolute column sum."""
    best = 0.0
    for j in range(n):
        s = 0.0
        for i in range(n):
            s += abs(m[i][j])
        if s > best:
            best = s
    return best


def fill_allocation_matrix(arm_x, arm_y, split_front: float, out: list[list[float]]) -> None:
    """Rows heave, pitch, roll, roll-couple split (see the module docstring) into ``out`` (4x4)."""
    rear_share = 1.0 - split_front
    h, p, r, s = out
    for j in range(4):
        x, y = arm_x[j], arm_y[j]
        h[j] = 1.0
        p[j] = -x
        r[j] = y
        s[j] = rear_share * y if j < 2 else -split_front * y


# Corners that remain when corner ``lost`` is dropped, in corner order.
_REMAINING = tuple(tuple(j for j in range(4) if j != lost) for lost in range(4))


def _zeros(rows: int, cols: int) -> list[list[float]]:
    return [[0.0] * cols for _ in range(rows)]


class ForceAllocator:
    """Guarded full and degraded allocation with preallocated work space (no per-call allocation)."""

    def __init__(self, design_arm_x, design_arm_y, split_front: float, condition_max: float,
                 degraded_warp_weight: float):
        self.split_front = float(split_front)
        self.condition_max = float(condition_max)
        half_wheelbase = 0.25 * (design_arm_x[0] + design_arm_x[1] - design_arm_x[2] - design_arm_x[3])
        half_track = 0.25 * (design_arm_y[0] - design_arm_y[1] + design_arm_y[2] - design_arm_y[3])
        if not (half_wheelbase > 0.0 and half_track > 0.0):
            raise ValueError(f"design arms are degenerate: x = {list(design_arm_x)}, y = {list(design_arm_y)} "
                             "(front must be ahead of rear, left of right)")
        self.row_weights = (1.0, 1.0 / half_wheelbase, 1.0 / half_track, degraded_warp_weight / half_track)
        self._row_weights_sq = tuple(w * w for w in self.row_weights)
        self._a = _zeros(4, 4)
        self._inv = _zeros(4, 4)
        self._normal = _zeros(3, 3)
        self._normal_inv = _zeros(3, 3)
        self._rhs = [0.0, 0.0, 0.0]
        self._demand = [0.0, 0.0, 0.0, 0.0]
        self.condition = 0.0
        self.design_inverse = _zeros(4, 4)
        if not self._invert_full(design_arm_x, design_arm_y, self.design_inverse):
            raise ValueError(f"design geometry gives an allocation matrix with condition {self.condition:.3g} "
                             f"(limit {self.condition_max:.3g}) or a singular one")
        self.design_condition = self.condition
        # Degraded: per lost corner, the design-geometry solution operator (3 x 4: F_J = G d).
        self.design_degraded = []
        for lost in range(4):
            g = _zeros(3, 4)
            if not self._degraded_operator(design_arm_x, design_arm_y, lost, g):
                raise ValueError(f"design geometry cannot be allocated with corner {lost} lost")
            self.design_degraded.append(g)
        self._degraded_op = _zeros(3, 4)

    # ---------------------------------------------------------------- full (four corners)
    def _invert_full(self, arm_x, arm_y, inv: list[list[float]]) -> bool:
        """Closed-form inverse of the allocation matrix (module docstring) and its cond_1."""
        s = self.split_front
        x1, x2, x3, x4 = arm_x[0], arm_x[1], arm_x[2], arm_x[3]
        y1, y2, y3, y4 = arm_y[0], arm_y[1], arm_y[2], arm_y[3]
        d_front, d_rear = y2 - y1, y4 - y3
        scale = abs(x1) + abs(x2) + abs(x3) + abs(x4) + abs(y1) + abs(y2) + abs(y3) + abs(y4)
        tiny = scale * _SINGULAR_RELATIVE
        if not (abs(d_front) > tiny and abs(d_rear) > tiny):  # also catches NaN
            self.condition = float("inf")
            return False
        alpha_f, beta_f = (x1 * y2 - x2 * y1) / d_front, (x2 - x1) / d_front
        alpha_r, beta_r = (x3 * y4 - x4 * y3) / d_rear, (x4 - x3) / d_rear
        wheelbase = alpha_f - alpha_r
        if not abs(wheelbase) > tiny:
            self.condition = float("inf")
            return False
        inv_l = -1.0 / wheelbase
        # S_f per unit (F_h, M_p, M_r, W); R_f = (0, 0, s, 1), R_r = (0, 0, 1 - s, -1).
        sf_h, sf_p = alpha_r * inv_l, inv_l
        sf_r = (beta_f * s + beta_r * (1.0 - s)) * inv_l
        sf_w = (beta_f - beta_r) * inv_l
        inv_df, inv_dr = 1.0 / d_front, 1.0 / d_rear
        # F_fl = (y2 S_f - R_f) / d_front, F_fr = (R_f - y1 S_f) / d_front
        a00, a01, a02, a03 = (y2 * sf_h * inv_df, y2 * sf_p * inv_df, (y2 * sf_r - s) * inv_df,
                              (y2 * sf_w - 1.0) * inv_df)
        a10, a11, a12, a13 = (-y1 * sf_h * inv_df, -y1 * sf_p * inv_df, (s - y1 * sf_r) * inv_df,
                              (1.0 - y1 * sf_w) * inv_df)
        # S_r = F_h - S_f; F_rl = (y4 S_r - R_r) / d_rear, F_rr = (R_r - y3 S_r) / d_rear
        sr_h, sr_p, sr_r, sr_w = 1.0 - sf_h, -sf_p, -sf_r, -sf_w
        q = 1.0 - s
        a20, a21, a22, a23 = (y4 * sr_h * inv_dr, y4 * sr_p * inv_dr, (y4 * sr_r - q) * inv_dr,
                              (y4 * sr_w + 1.0) * inv_dr)
        a30, a31, a32, a33 = (-y3 * sr_h * inv_dr, -y3 * sr_p * inv_dr, (q - y3 * sr_r) * inv_dr,
                              (-1.0 - y3 * sr_w) * inv_dr)
        r0, r1, r2, r3 = inv
        r0[:] = a00, a01, a02, a03
        r1[:] = a10, a11, a12, a13
        r2[:] = a20, a21, a22, a23
        r3[:] = a30, a31, a32, a33
        norm_a = max(1.0 + abs(x1) + abs(y1) * (1.0 + q), 1.0 + abs(x2) + abs(y2) * (1.0 + q),
                     1.0 + abs(x3) + abs(y3) * (1.0 + s), 1.0 + abs(x4) + abs(y4) * (1.0 + s))
        # largest column sum of |inverse| (cond_1); a NaN column compares false and does not count
        norm_inv = 0.0
        for col in (abs(a00) + abs(a10) + abs(a20) + abs(a30), abs(a01) + abs(a11) + abs(a21) + abs(a31),
                    abs(a02) + abs(a12) + abs(a22) + abs(a32), abs(a03) + abs(a13) + abs(a23) + abs(a33)):
            if col > norm_inv:
                norm_inv = col
        self.condition = norm_a * norm_inv
        return self.condition <= self.condition_max

    def allocate(self, arm_x, arm_y, heave_N: float, pitch_Nm: float, roll_Nm: float,
                 forces_out: list[float]) -> bool:
        """Forces for the current arms; returns True when it had to fall back to the design arms."""
        inv = self._inv
        fallback = not self._invert_full(arm_x, arm_y, inv)
        if fallback:
            inv = self.design_inverse
        for j in range(4):
            row = inv[j]
            forces_out[j] = row[0] * heave_N + row[1] * pitch_Nm + row[2] * roll_Nm
        return fallback

    def allocate_design(self, heave_N: float, pitch_Nm: float, roll_Nm: float,
                        forces_out: list[float]) -> None:
        """Forces for the fixed design arms (S-A CG: the inverse is computed once)."""
        self.condition = self.design_condition
        inv = self.design_inverse
        for j in range(4):
            row = inv[j]
            forces_out[j] = row[0] * heave_N + row[1] * pitch_Nm + row[2] * roll_Nm

    # ---------------------------------------------------------------- degraded (three corners)
    def _degraded_operator(self, arm_x, arm_y, lost: int, g: list[list[float]]) -> bool:
        """G (3x4) with F_J = G d: (A_J^T W² A_J)^-1 A_J^T W²; J = corners other than ``lost``."""
        a = self._a
        fill_allocation_matrix(arm_x, arm_y, self.split_front, a)
        w2 = self._row_weights_sq
        normal, normal_inv = self._normal, self._normal_inv
        cols = _REMAINING[lost]
        for p, jp in enumerate(cols):
            for q, jq in enumerate(cols):
                normal[p][q] = (w2[0] * a[0][jp] * a[0][jq] + w2[1] * a[1][jp] * a[1][jq]
                                + w2[2] * a[2][jp] * a[2][jq] + w2[3] * a[3][jp] * a[3][jq])
        norm_normal = norm_1(normal, 3)
        if not invert_3x3(normal, normal_inv):
            self.condition = float("inf")
            return False
        self.condition = norm_normal * norm_1(normal_inv, 3)
        if self.condition > self.condition_max:
            return False
        for p in range(3):
            inv_p = normal_inv[p]
            g_p = g[p]
            for k in range(4):
                g_p[k] = w2[k] * (inv_p[0] * a[k][cols[0]] + inv_p[1] * a[k][cols[1]] + inv_p[2] * a[k][cols[2]])
        return True

    def allocate_degraded(self, arm_x, arm_y, lost: int, heave_N: float, pitch_Nm: float,
                          roll_Nm: float, forces_out: list[float]) -> bool:
        """Weighted least-squares forces of the three remaining corners; ``forces_out[lost] = 0``.

        Returns True when it had to fall back to the design arms.
        """
        g = self._degraded_op
        fallback = not self._degraded_operator(arm_x, arm_y, lost, g)
        if fallback:
            g = self.design_degraded[lost]
        p = 0
        for j in range(4):
            if j == lost:
                forces_out[j] = 0.0
                continue
            row = g[p]
            forces_out[j] = row[0] * heave_N + row[1] * pitch_Nm + row[2] * roll_Nm
            p += 1
        return fallback
