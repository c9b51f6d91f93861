"""Compiled fast path of :meth:`plant.Plant.step`: one numba kernel per control period.

Why: the numpy reference (plant.dynamics) spends 60+ us per velocity-Verlet
sub-step on array overhead for arrays of 2..6 elements (1 ms for the parallel
machines, whose A(q) comes from the inverse kinematics). This kernel runs the
*same* equations in the *same* order with scalar loops, a whole control period
(n sub-steps) per call, including the contact bookkeeping of
``Plant._track_contact``. The numpy code stays the reference: the tests check
agreement (1e-9 relative) and the kernel's own run-to-run bit determinism.

Covered transmissions (``trans_kind``):
  TRANS_LINEAR    ``LinearTransmission``: phi = A^T q, constant A
  TRANS_RRR/RPR   ``mechanism.parallel.ParallelTransmission``: phi = h(q) by the
                  inverse kinematics, A(q) = (dh/dq)^T re-evaluated at every force evaluation
Covered bodies (``body_kind``): diagonal constant inertia (``DiagonalInertia``,
the parallel platform) and ``Planar2R``.

Compile cost: one specialization only. Every argument has a fixed dtype and
layout (float64 / int64, C-contiguous) and the kinds are int flags rather than
separate functions, so numba compiles once per process (or loads the
``cache=True`` file from __pycache__).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Transmission kinds, trans_params layout and the A(q)/h(q) kernel: one implementation in
# mechanism.compiled, shared with the supervisor's model.
from redundant_hil.mechanism.body_terms import BODY_DIAGONAL, BODY_PLANAR_2R  # one definition with the supervisor's kernels
from redundant_hil.mechanism.compiled import OK, OUT_OF_REACH, transmission_kernel
from redundant_hil.mechanism.small_dense import symmetric_eigenvalue_range, weighted_gram  # compiled in (mechanism.compiled registers them)


# Rows of the (LINE_ROWS, k) line-parameter matrix.
(ROW_HALF_GAP, ROW_STIFFNESS, ROW_DAMPING, ROW_INV_ROTOR, ROW_VISCOUS, ROW_COULOMB, ROW_COULOMB_VEL) = range(7)
LINE_ROWS = 7

@njit(cache=True)
def _sign(x):
    # np.sign semantics: 0 at 0 (a mesh exactly at delta = 0 has no flank).
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def _advance(x, rate, step):
    """x += step * rate, element by element (the kicks and drifts of velocity Verlet)."""
    for i in range(x.shape[0]):
        x[i] = x[i] + step * rate[i]


@njit(cache=True)
def _accelerations(a, h, line, body_kind, body_params, q, qd, phi, phid, xi_rows, row, tau_ext, qdd, phidd, f):
    """Plant.accelerations at one state, given A(q) = a and h(q) = h, with the motor
    torques xi_rows[row]; written into qdd, phidd, f."""
    n, k = a.shape
    # Mesh torque per line: dead-zone spring-damper, teeth only push.
    for i in range(k):
        hd = 0.0
        for j in range(n):
            hd += a[j, i] * qd[j]
        delta = phi[i] - h[i]
        delta_rate = phid[i] - hd
        over = abs(delta) - line[ROW_HALF_GAP, i]
        fi = 0.0
        if over > 0.0:
            fi = _sign(delta) * over * line[ROW_STIFFNESS, i] + line[ROW_DAMPING, i] * delta_rate
            if delta > 0.0:
                fi = max(fi, 0.0)
            else:
                fi = min(fi, 0.0)
        f[i] = fi
        friction = line[ROW_VISCOUS, i] * phid[i] + line[ROW_COULOMB, i] * math.tanh(phid[i] / line[ROW_COULOMB_VEL, i])
        phidd[i] = (xi_rows[row, i] - fi - friction) * line[ROW_INV_ROTOR, i]
    # Joint side: M(q) q'' = A f - bias(q, q') + tau_ext.
    if body_kind == BODY_DIAGONAL:
        for j in range(n):  # no bias: constant, decoupled inertias
            rhs = 0.0
            for i in range(k):
                rhs += a[j, i] * f[i]
            qdd[j] = (rhs + tau_ext[j]) / body_params[j]
    else:  # BODY_PLANAR_2R
        alpha, beta, dlt = body_params[0], body_params[1], body_params[2]
        g = body_params[3]
        hs = beta * math.sin(q[1])
        bias0 = -hs * (2.0 * qd[0] * qd[1] + qd[1] * qd[1])
        bias1 = hs * qd[0] * qd[0]
        if g != 0.0:
            c1 = math.cos(q[0])
            c12 = math.cos(q[0] + q[1])
            bias0 += g * ((body_params[4] + body_params[6] * body_params[7]) * c1 + body_params[5] * c12)
            bias1 += g * body_params[5] * c12
        r0 = 0.0
        r1 = 0.0
        for i in range(k):
            r0 += a[0, i] * f[i]
            r1 += a[1, i] * f[i]
        r0 = r0 - bias0 + tau_ext[0]
        r1 = r1 - bias1 + tau_ext[1]
        c2 = math.cos(q[1])
        m11 = alpha + 2.0 * beta * c2
        m12 = dlt + beta * c2
        m22 = dlt
        det = m11 * m22 - m12 * m12  # > 0: Planar2R checks positive definiteness
        qdd[0] = (m22 * r0 - m12 * r1) / det
        qdd[1] = (m11 * r1 - m12 * r0) / det


@njit(cache=True)
def integrate_period(trans_kind, a_const, trans_params, ratio6, actuated, line, body_kind, body_params,
                     xi_rows_nm, tau_ext_nm, dt_s, n_substeps, t_s,
                     q, qd, phi, phid, mesh_torque_nm, contact_side, last_flank,
                     contact_losses, contact_regains, mesh_reversals, time_out_of_contact_s):
    """Velocity Verlet (kick-drift-kick) over ``n_substeps`` steps of ``dt_s``, in place.

    ``xi_rows_nm`` is (rows, k): row s holds the motor torques of sub-step s, or a
    single row held for every sub-step. Returns (t_s, status): the advanced time
    (accumulated by repeated addition of dt_s, exactly as the reference does) and
    OK, or OUT_OF_REACH with the state left at the failing sub-step.
    """
    n, k = a_const.shape
    half = 0.5 * dt_s
    a = np.empty((n, k))
    h = np.empty(k)
    qdd = np.empty(n)
    phidd = np.empty(k)
    f = np.empty(k)
    theta = np.empty(6)
    jac = np.empty((6, 3))
    any_gap = False
    for i in range(k):
        if line[ROW_HALF_GAP, i] != 0.0:
            any_gap = True
    per_substep = xi_rows_nm.shape[0] > 1
    for s in range(n_substeps):
        row = s if per_substep else 0  # an index, not a row view: nothing allocated per sub-step
        if transmission_kernel(trans_kind, a_const, trans_params, ratio6, actuated, q, a, h, theta, jac) != OK:
            return t_s, OUT_OF_REACH
        _accelerations(a, h, line, body_kind, body_params, q, qd, phi, phid, xi_rows_nm, row, tau_ext_nm, qdd, phidd, f)
        _advance(qd, qdd, half)
        _advance(phid, phidd, half)
        _advance(q, qd, dt_s)
        _advance(phi, phid, dt_s)
        if transmission_kernel(trans_kind, a_const, trans_params, ratio6, actuated, q, a, h, theta, jac) != OK:
            return t_s, OUT_OF_REACH
        _accelerations(a, h, line, body_kind, body_params, q, qd, phi, phid, xi_rows_nm, row, tau_ext_nm, qdd, phidd, f)
        _advance(qd, qdd, half)
        _advance(phid, phidd, half)
        t_s += dt_s
        # Contact bookkeeping (Plant._track_contact) on the end-of-step deflection; h is
        # still h(q) of the end-of-step q (the last kick changes velocities only).
        for i in range(k):
            delta = phi[i] - h[i]
            side = int(_sign(delta)) if abs(delta) >= line[ROW_HALF_GAP, i] else 0
            if any_gap:
                was = contact_side[i] != 0
                now = side != 0
                if was and not now:
                    contact_losses[i] += 1
                if now and not was:
                    contact_regains[i] += 1
                if now and last_flank[i] != 0 and side != last_flank[i]:
                    mesh_reversals[i] += 1
                if not now:
                    time_out_of_contact_s[i] += dt_s
            if side != 0:
                last_flank[i] = side
            contact_side[i] = side
            mesh_torque_nm[i] = f[i]
    return t_s, OK


@njit(cache=True)
def _largest_scaled_eigenvalue(g, per_line):
    """Largest eigenvalue of diag(r) g diag(r), r = sqrt(per_line) (Plant.substeps_for's ``largest``)."""
    k = g.shape[0]
    scaled = np.empty((k, k))
    for i in range(k):
        ri = math.sqrt(per_line[i])
        for j in range(k):
            scaled[i, j] = ri * g[i, j] * math.sqrt(per_line[j])
    return symmetric_eigenvalue_range(scaled)[1]


@njit(cache=True)
def mesh_mode_rates(trans_kind, a_const, trans_params, ratio6, actuated, line, inv_mass, q):
    """The two eigenvalue bounds of :meth:`plant.Plant.substeps_for` at pose q, for a body
    with a constant diagonal inertia (1 / inv_mass): the largest eigenvalue of
    D^1/2 (A^T M^-1 A + J^-1) D^1/2 for D = the mesh damping (the damping rate) and for
    D = the mesh stiffness (the squared mode frequency). Returns (rate, omega_sq), or
    (-1, -1) when q is out of reach."""
    n, k = a_const.shape
    a = np.empty((n, k))
    h = np.empty(k)
    theta = np.empty(6)
    jac = np.empty((6, 3))
    if transmission_kernel(trans_kind, a_const, trans_params, ratio6, actuated, q, a, h, theta, jac) != OK:
        return -1.0, -1.0
    g = np.empty((k, k))
    weighted_gram(a.T, inv_mass, g)  # A^T M^-1 A
    for i in range(k):
        g[i, i] += line[ROW_INV_ROTOR, i]
    return _largest_scaled_eigenvalue(g, line[ROW_DAMPING]), _largest_scaled_eigenvalue(g, line[ROW_STIFFNESS])
