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


# ------------------------------------------------------------------------------------------------
# Saturation-aware allocation (COMFORT_RA only; the skyhook modes keep the plain allocation above)
# ------------------------------------------------------------------------------------------------
class SaturationAwareAllocator:
    """Corner forces within per-corner bounds ``lo_i <= F_i <= hi_i`` (what each damper can do
    this cycle), warp zero kept first.

    1. The unconstrained solution ``F = A^-1 d`` (``ForceAllocator.allocate``, with its guards).
    2. While some corner lies outside its bounds: clamp every such corner to the bound it
       crossed, and re-allocate the residual demand ``r = d − A_K F_K`` over the free corners J:
       minimise ``Σ_k w_k² (A_k,J F_J − r_k)²`` over the rigid-body rows k = heave, pitch, roll
       (the allocator's row weights 1, 1/L_x, 1/L_y) subject to the split row exactly
       (``A_split,J F_J = r_split``, i.e. warp zero at s = 0.5). The KKT system has |J| + 1
       unknowns (at most 4 + 1) and is solved by the guarded Gauss-Jordan inverse.
    3. With one free corner the split row alone fixes its force; if even that is out of bounds,
       or the KKT system is singular, the clamped forces stand: warp zero is not feasible within
       the bounds and the residual is what the dampers cannot do.

    At most four passes (each clamps at least one more corner). ``saturated`` counts the corners
    at a bound, ``warp_residual`` is the split row's value of the final forces (0 when feasible).
    """

    def __init__(self, allocator: ForceAllocator, design_arm_x, design_arm_y):
        self.allocator = allocator
        self.design_arm_x, self.design_arm_y = tuple(design_arm_x), tuple(design_arm_y)
        self.row_weights_sq = tuple(w * w for w in allocator.row_weights[:3])
        self._a = _zeros(4, 4)
        self._kkt = [_zeros(n, n) for n in range(6)]
        self._kkt_inv = [_zeros(n, n) for n in range(6)]
        self._rhs = [0.0] * 5
        self._fixed = [False, False, False, False]
        self.saturated = 0
        self.warp_residual = 0.0
        self.fallback = False

    def allocate(self, arm_x, arm_y, heave_N: float, pitch_Nm: float, roll_Nm: float,
                 lo, hi, forces_out: list[float]) -> bool:
        """Forces within ``[lo_i, hi_i]``; returns True when the plain allocation fell back to the
        design arms (the re-allocation then also uses the design arms)."""
        allocator = self.allocator
        self.fallback = fallback = allocator.allocate(arm_x, arm_y, heave_N, pitch_Nm, roll_Nm, forces_out)
        if fallback:
            arm_x, arm_y = self.design_arm_x, self.design_arm_y
        a = self._a
        fill_allocation_matrix(arm_x, arm_y, allocator.split_front, a)
        demand = (heave_N, pitch_Nm, roll_Nm, 0.0)
        fixed = self._fixed
        for j in range(4):
            fixed[j] = False
        for _ in range(4):
            clamped_any = False
            for j in range(4):
                if fixed[j]:
                    continue
                f = forces_out[j]
                if f < lo[j]:
                    forces_out[j] = lo[j]
                    fixed[j] = clamped_any = True
                elif f > hi[j]:
                    forces_out[j] = hi[j]
                    fixed[j] = clamped_any = True
            if not clamped_any:
                break
            if not self._reallocate(a, demand, forces_out):
                break
        else:
            for j in range(4):   # the last pass's solution may still cross a bound
                f = forces_out[j]
                forces_out[j] = lo[j] if f < lo[j] else hi[j] if f > hi[j] else f
        n_fixed = 0
        for j in range(4):
            f = forces_out[j]
            if f <= lo[j] or f >= hi[j]:
                n_fixed += 1
        self.saturated = n_fixed
        split = a[3]
        self.warp_residual = (split[0] * forces_out[0] + split[1] * forces_out[1]
                              + split[2] * forces_out[2] + split[3] * forces_out[3])
        return fallback

    def _reallocate(self, a, demand, forces: list[float]) -> bool:
        """Least squares over the free corners with the split row as a constraint; False when
        nothing is free or the system is singular (the clamped forces then stand)."""
        fixed = self._fixed
        free = [j for j in range(4) if not fixed[j]]
        n = len(free)
        if n == 0:
            return False
        residual = [demand[k] - (a[k][0] * forces[0] * fixed[0] + a[k][1] * forces[1] * fixed[1]
                                 + a[k][2] * forces[2] * fixed[2] + a[k][3] * forces[3] * fixed[3])
                    for k in range(4)]
        split = a[3]
        if n == 1:
            j = free[0]
            if split[j] == 0.0:
                return False
            forces[j] = residual[3] / split[j]
            return True
        size = n + 1
        kkt, inv, rhs = self._kkt[size], self._kkt_inv[size], self._rhs
        w2 = self.row_weights_sq
        for p in range(n):
            jp = free[p]
            row = kkt[p]
            for q in range(n):
                jq = free[q]
                row[q] = w2[0] * a[0][jp] * a[0][jq] + w2[1] * a[1][jp] * a[1][jq] + w2[2] * a[2][jp] * a[2][jq]
            row[n] = split[jp]
            kkt[n][p] = split[jp]
            rhs[p] = w2[0] * a[0][jp] * residual[0] + w2[1] * a[1][jp] * residual[1] + w2[2] * a[2][jp] * residual[2]
        kkt[n][n] = 0.0
        rhs[n] = residual[3]
        if not invert_in_place(kkt, inv, size):
            return False
        for p in range(n):
            inv_p = inv[p]
            s = 0.0
            for q in range(size):
                s += inv_p[q] * rhs[q]
            forces[free[p]] = s
        return True

