"""Allocation laws: the four conditions, split 0.5 == warp zero, degraded least squares, guards."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.allocation import (ForceAllocator, fill_allocation_matrix, invert_3x3,
                                            invert_in_place, norm_1)

DESIGN_X = (1.5, 1.5, -1.5, -1.5)
DESIGN_Y = (1.2, -1.2, 1.2, -1.2)

front_x = st.floats(0.3, 3.0)
rear_x = st.floats(-3.0, -0.3)
left_y = st.floats(0.3, 1.6)
right_y = st.floats(-1.6, -0.3)
demand = st.floats(-2e5, 2e5)
geometries = st.tuples(st.tuples(front_x, front_x, rear_x, rear_x), st.tuples(left_y, right_y, left_y, right_y))


def residuals(arm_x, arm_y, split, forces, rhs):
    a = [[0.0] * 4 for _ in range(4)]
    fill_allocation_matrix(arm_x, arm_y, split, a)
    out = []
    for k in range(4):
        terms = [a[k][j] * forces[j] for j in range(4)]
        out.append((sum(terms) - rhs[k], sum(abs(t) for t in terms) + abs(rhs[k])))
    return out


@settings(max_examples=300, deadline=None)
@given(geometries, st.floats(0.0, 1.0), demand, demand, demand)
def test_four_conditions_hold(geometry, split, heave, pitch, roll):
    arm_x, arm_y = geometry
    alloc = ForceAllocator(DESIGN_X, DESIGN_Y, split, 1e8, 0.0)
    forces = [0.0] * 4
    assert not alloc.allocate(arm_x, arm_y, heave, pitch, roll, forces)
    for residual, scale in residuals(arm_x, arm_y, split, forces, (heave, pitch, roll, 0.0)):
        assert abs(residual) <= 1e-9 * max(scale, 1e-300)
    # The named conditions, spelled out once more against THEORY §5.
    assert math.isclose(sum(forces), heave, rel_tol=1e-9, abs_tol=1e-9 * sum(map(abs, forces)) + 1e-12)
    front = arm_y[0] * forces[0] + arm_y[1] * forces[1]
    rear = arm_y[2] * forces[2] + arm_y[3] * forces[3]
    couple_scale = sum(abs(y * f) for y, f in zip(arm_y, forces))
    assert abs(front - split * (front + rear)) <= 1e-9 * couple_scale + 1e-300


@settings(max_examples=200, deadline=None)
@given(geometries, st.floats(0.0, 1.0))
def test_closed_form_inverse_matches_gauss_jordan(geometry, split):
    arm_x, arm_y = geometry
    alloc = ForceAllocator(DESIGN_X, DESIGN_Y, split, 1e12, 0.0)
    closed = [[0.0] * 4 for _ in range(4)]
    assert alloc._invert_full(arm_x, arm_y, closed)
    a = [[0.0] * 4 for _ in range(4)]
    fill_allocation_matrix(arm_x, arm_y, split, a)
    reference_norm = norm_1(a, 4)
    general = [[0.0] * 4 for _ in range(4)]
    assert invert_in_place(a, general, 4)
    norm_inv = norm_1(general, 4)
    for i in range(4):
        for j in range(4):
            assert abs(closed[i][j] - general[i][j]) <= 1e-9 * norm_inv
    assert math.isclose(alloc.condition, reference_norm * norm_inv, rel_tol=1e-9)


@settings(max_examples=200, deadline=None)
@given(geometries, demand, demand, demand)
def test_split_half_is_warp_zero(geometry, heave, pitch, roll):
    arm_x, arm_y = geometry
    forces = [0.0] * 4
    ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e8, 0.0).allocate(arm_x, arm_y, heave, pitch, roll, forces)
    # Warp-zero system written directly: rows heave, pitch, roll, warp = front couple - rear couple.
    a = [[1.0] * 4, [-x for x in arm_x], list(arm_y),
         [arm_y[0], arm_y[1], -arm_y[2], -arm_y[3]]]
    inv = [[0.0] * 4 for _ in range(4)]
    assert invert_in_place([row[:] for row in a], inv, 4)
    direct = [inv[j][0] * heave + inv[j][1] * pitch + inv[j][2] * roll for j in range(4)]
    scale = sum(map(abs, direct)) + 1e-12
    for f, g in zip(forces, direct):
        assert abs(f - g) <= 1e-9 * scale
    warp = arm_y[0] * forces[0] + arm_y[1] * forces[1] - arm_y[2] * forces[2] - arm_y[3] * forces[3]
    assert abs(warp) <= 1e-9 * sum(abs(y * f) for y, f in zip(arm_y, forces)) + 1e-12


@settings(max_examples=300, deadline=None)
@given(geometries, st.floats(0.0, 1.0), st.floats(0.0, 5.0), st.integers(0, 3), demand, demand, demand)
def test_degraded_satisfies_normal_equations(geometry, split, warp_weight, lost, heave, pitch, roll):
    arm_x, arm_y = geometry
    alloc = ForceAllocator(DESIGN_X, DESIGN_Y, split, 1e12, warp_weight)
    forces = [1.0] * 4
    assert not alloc.allocate_degraded(arm_x, arm_y, lost, heave, pitch, roll, forces)
    assert forces[lost] == 0.0
    a = [[0.0] * 4 for _ in range(4)]
    fill_allocation_matrix(arm_x, arm_y, split, a)
    rhs = (heave, pitch, roll, 0.0)
    w2 = [w * w for w in alloc.row_weights]
    weighted_residual = [w2[k] * (sum(a[k][j] * forces[j] for j in range(4)) - rhs[k]) for k in range(4)]
    for j in range(4):
        if j == lost:
            continue
        gradient = sum(a[k][j] * weighted_residual[k] for k in range(4))
        scale = sum(abs(a[k][j]) * w2[k] * (sum(abs(a[k][i] * forces[i]) for i in range(4)) + abs(rhs[k]))
                    for k in range(4))
        assert abs(gradient) <= 1e-9 * max(scale, 1e-300)
    if warp_weight == 0.0:  # three corners, three rigid-body demands: met exactly
        for residual, scale in residuals(arm_x, arm_y, split, forces, rhs)[:3]:
            assert abs(residual) <= 1e-9 * max(scale, 1e-300)


def test_degraded_warp_weight_reduces_the_split_residual():
    forces_free, forces_weighted = [0.0] * 4, [0.0] * 4
    ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e8, 0.0).allocate_degraded(DESIGN_X, DESIGN_Y, 3, -8e3, 2e3, 1e3,
                                                                        forces_free)
    ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e8, 2.0).allocate_degraded(DESIGN_X, DESIGN_Y, 3, -8e3, 2e3, 1e3,
                                                                        forces_weighted)

    def warp(f):
        return DESIGN_Y[0] * f[0] + DESIGN_Y[1] * f[1] - DESIGN_Y[2] * f[2] - DESIGN_Y[3] * f[3]
    assert abs(warp(forces_weighted)) < abs(warp(forces_free))


def test_degenerate_geometry_falls_back_to_design():
    alloc = ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e8, 0.0)
    expected, forces = [0.0] * 4, [0.0] * 4
    alloc.allocate(DESIGN_X, DESIGN_Y, -5e3, 1e3, 2e3, expected)
    no_front_track = (0.0, 0.0, 1.2, -1.2)
    assert alloc.allocate(DESIGN_X, no_front_track, -5e3, 1e3, 2e3, forces)
    assert forces == expected
    no_wheelbase = (0.2, 0.2, 0.2, 0.2)
    assert alloc.allocate(no_wheelbase, DESIGN_Y, -5e3, 1e3, 2e3, forces)
    assert forces == expected
    assert alloc.allocate(DESIGN_X, (float("nan"), -1.2, 1.2, -1.2), -5e3, 1e3, 2e3, forces)
    assert forces == expected


def test_condition_limit_triggers_fallback():
    nearly_flat = (1.2, -1.2, 1e-9, -1e-9)  # rear track 2 nm: regular but hopelessly conditioned
    forces = [0.0] * 4
    assert ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e8, 0.0).allocate(DESIGN_X, nearly_flat, 1.0, 0.0, 0.0, forces)
    assert not ForceAllocator(DESIGN_X, DESIGN_Y, 0.5, 1e12, 0.0).allocate(DESIGN_X, nearly_flat, 1.0, 0.0, 0.0,
                                                                           forces)


def test_degenerate_design_is_refused():
    with pytest.raises(ValueError):
        ForceAllocator((1.5, 1.5, 1.5, 1.5), DESIGN_Y, 0.5, 1e8, 0.0)
    with pytest.raises(ValueError):
        ForceAllocator(DESIGN_X, (1e-9, -1e-9, 1.2, -1.2), 0.5, 1e8, 0.0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10.0, 10.0), min_size=9, max_size=9))
def test_invert_3x3_is_an_inverse(values):
    m = [values[0:3], values[3:6], values[6:9]]
    inv = [[0.0] * 3 for _ in range(3)]
    if not invert_3x3([row[:] for row in m], inv):
        return
    cond = norm_1(m, 3) * norm_1(inv, 3)
    if cond > 1e8:
        return
    for i in range(3):
        for j in range(3):
            value = sum(m[i][k] * inv[k][j] for k in range(3))
            assert abs(value - (1.0 if i == j else 0.0)) <= 1e-14 * cond * 10
