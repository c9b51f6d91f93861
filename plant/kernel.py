"""Compiled fast path of :meth:`plant.Plant.step`: one numba kernel per control period.

Why: the numpy reference (plant.dynamics) spends ~60 us per velocity-Verlet
sub-step on array overhead for arrays of 2..4 elements. This kernel runs the
*same* equations in the *same* order with scalar loops, a whole control period
(n sub-steps) per call, including the contact bookkeeping of
``Plant._track_contact``. The numpy code stays the reference: the tests check
agreement (1e-9 relative) and the kernel's own run-to-run bit determinism.

Covered: ``LinearTransmission`` (phi = A^T q, constant A) with a
``DiagonalInertia`` or ``Planar2R`` body. Everything else (the parallel 3-RRR /
3-RPR, with a pose-dependent A(q)) uses the reference.

Compile cost: one specialization only. Every argument is passed with a fixed
dtype and layout (float64 / int64, C-contiguous) and the body kind is an int
flag rather than a separate function, so numba compiles once per process (or
loads from the ``cache=True`` file in __pycache__).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Body kinds (the ``body_kind`` argument).
BODY_DIAGONAL = 0  # body_params = the n joint inertias, kg m^2
BODY_PLANAR_2R = 1  # body_params = PLANAR_2R_PARAMS below

# Order of Planar2R's parameters in ``body_params``.
PLANAR_2R_PARAMS = ("alpha_kgm2", "beta_kgm2", "delta_kgm2", "gravity_mps2", "m1_lc1_kgm", "m2_lc2_kgm", "m2_kg", "a1_m")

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
def _accelerations(a, line, body_kind, body_params, q, qd, phi, phid, xi_rows, row, tau_ext, qdd, phidd, f):
    """Plant.accelerations for one state and the motor torques xi_rows[row], written into
    qdd, phidd, f (no allocation)."""
    n, k = a.shape
    # Mesh torque per line: dead-zone spring-damper, teeth only push.
    for i in range(k):
        h = 0.0
        hd = 0.0
        for j in range(n):
            h += a[j, i] * q[j]
            hd += a[j, i] * qd[j]
        delta = phi[i] - h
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
def integrate_period(a, line, body_kind, body_params, xi_rows_nm, tau_ext_nm, dt_s, n_substeps, t_s,
                     q, qd, phi, phid, mesh_torque_nm, contact_side, last_flank,
                     contact_losses, contact_regains, mesh_reversals, time_out_of_contact_s):
    """Velocity Verlet (kick-drift-kick) over ``n_substeps`` steps of ``dt_s``, in place.

    ``xi_rows_nm`` is (rows, k): row s holds the motor torques of sub-step s, or a
    single row held for every sub-step. Returns the advanced time t_s (accumulated
    by repeated addition of dt_s, exactly as the reference does).
    """
    n, k = a.shape
    half = 0.5 * dt_s
    qdd = np.empty(n)
    phidd = np.empty(k)
    f = np.empty(k)
    any_gap = False
    for i in range(k):
        if line[ROW_HALF_GAP, i] != 0.0:
            any_gap = True
    per_substep = xi_rows_nm.shape[0] > 1
    for s in range(n_substeps):
        row = s if per_substep else 0  # an index, not a row view: nothing allocated per sub-step
        _accelerations(a, line, body_kind, body_params, q, qd, phi, phid, xi_rows_nm, row, tau_ext_nm, qdd, phidd, f)
        for j in range(n):
            qd[j] = qd[j] + half * qdd[j]
        for i in range(k):
            phid[i] = phid[i] + half * phidd[i]
        for j in range(n):
            q[j] = q[j] + dt_s * qd[j]
        for i in range(k):
            phi[i] = phi[i] + dt_s * phid[i]
        _accelerations(a, line, body_kind, body_params, q, qd, phi, phid, xi_rows_nm, row, tau_ext_nm, qdd, phidd, f)
        for j in range(n):
            qd[j] = qd[j] + half * qdd[j]
        for i in range(k):
            phid[i] = phid[i] + half * phidd[i]
        t_s += dt_s
        # Contact bookkeeping (Plant._track_contact), on the end-of-step deflection.
        for i in range(k):
            h = 0.0
            for j in range(n):
                h += a[j, i] * q[j]
            delta = phi[i] - h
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
    return t_s
