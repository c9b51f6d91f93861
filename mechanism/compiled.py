"""Compiled kinematics of the transmissions: h(q) and A(q) = (dh/dq)^T in one numba call.

One implementation for both sides of the bus: the plant kernel (plant.kernel) calls
``transmission_kernel`` at every force evaluation, and ``ParallelTransmission.phi`` /
``structure_matrix`` call it for the supervisor (its Gauss-Newton joint estimate and
A(q) every cycle). The numpy code in mechanism.parallel (``joint_coordinates``,
``joint_jacobian``) stays the readable reference; tests check agreement.

Why compiled: for 3-element arrays numpy spends ~20 us per A(q) on call overhead,
and the supervisor of a parallel machine needs a dozen per cycle.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import small_dense
from .small_dense import back_solve_in_place, cholesky_in_place, forward_solve_in_place, weighted_gram

small_dense.register_with_numba()

# Transmission kinds (``trans_kind``) and the layout of ``trans_params`` for the parallel ones.
TRANS_LINEAR = 0  # trans_params unused; ``a`` is the constant structure matrix
TRANS_RRR = 1
TRANS_RPR = 2
# trans_params of a ParallelTransmission (branch i = 0, 1, 2):
P_BASE_X, P_BASE_Y, P_GAMMA, P_REF, P_ELBOW = 0, 3, 6, 9, 12  # + i
P_LINK1, P_LINK2, P_PLATFORM_R, P_STROKE_LO, P_STROKE_HI = 15, 16, 17, 18, 19
N_TRANS_PARAMS = 20

# Return status (callers raise the reference's MechanismError).
OK = 0
OUT_OF_REACH = 1  # a 3-RRR pose with |cos q2| > 1, or a 3-RPR leg outside its stroke
SINGULAR = 2  # gauss_newton_kernel: the lines used do not span the joints


@njit(cache=True)
def _wrap(angle):
    # as mechanism.parallel._wrap: float % is floored in Python, numpy and numba alike
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, q, a_out, h_out, theta, jac):
    """A(q) into a_out (n x k) and h(q) into h_out (k); returns OK or OUT_OF_REACH.
    theta (6) and jac (6 x 3) are scratch for the parallel joint coordinates and d theta / d q.

    Parallel: mechanism.parallel.ParallelTransmission.joint_coordinates and
    joint_jacobian, one branch at a time, in the reference's operation order."""
    n, k = a_out.shape
    if trans_kind == TRANS_LINEAR:
        for i in range(k):
            h = 0.0
            for j in range(n):
                a_out[j, i] = a_const[j, i]
                h += a_const[j, i] * q[j]
            h_out[i] = h
        return OK
    r = tp[P_PLATFORM_R]
    l1, l2 = tp[P_LINK1], tp[P_LINK2]
    for b in range(3):
        ang = tp[P_GAMMA + b] + q[2]
        off_x, off_y = r * math.cos(ang), r * math.sin(ang)
        dx = q[0] + off_x - tp[P_BASE_X + b]
        dy = q[1] + off_y - tp[P_BASE_Y + b]
        r2 = dx * dx + dy * dy
        lead = math.atan2(dy, dx)
        ref = tp[P_REF + b]
        if trans_kind == TRANS_RRR:
            c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
            if abs(c2) > 1.0:
                return OUT_OF_REACH
            q2 = tp[P_ELBOW + b] * math.acos(c2)
            q1 = lead - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
            q1 = ref + _wrap(q1 - ref)
            theta[b], theta[3 + b] = q1, q2
            c1, s1, c12, s12 = math.cos(q1), math.sin(q1), math.cos(q1 + q2), math.sin(q1 + q2)
            det = l1 * l2 * math.sin(q2)
            i00 = l2 * c12 / det
            i01 = l2 * s12 / det
            i10 = -(l1 * c1 + l2 * c12) / det
            i11 = -(l1 * s1 + l2 * s12) / det
        else:  # TRANS_RPR
            rho = math.sqrt(r2)
            if rho < tp[P_STROKE_LO] or rho > tp[P_STROKE_HI]:
                return OUT_OF_REACH
            theta[b], theta[3 + b] = ref + _wrap(lead - ref), rho
            ux, uy = dx / rho, dy / rho
            i00, i01, i10, i11 = -uy / rho, ux / rho, ux, uy
        jac[b, 0], jac[b, 1] = i00, i01
        jac[3 + b, 0], jac[3 + b, 1] = i10, i11
        jac[b, 2] = -i00 * off_y + i01 * off_x
        jac[3 + b, 2] = -i10 * off_y + i11 * off_x
    for i in range(k):
        joint = actuated[i]
        h_out[i] = ratio6[joint] * theta[joint]
        for j in range(n):
            a_out[j, i] = ratio6[joint] * jac[joint, j]
    return OK


@njit(cache=True)
def rotor_coriolis_kernel(trans_kind, a_const, tp, ratio6, actuated, q, qd, jm, step, out):
    """Coriolis terms of the rotor inertia seen through A(q) into out (n):
    c_r = (dM_r/dt) qd - 1/2 d/dq (qd^T M_r qd), M_r = A diag(jm) A^T, by central
    differences of A(q) -- the formula of Mechanism.reflected_bias_nm, whose numpy
    version stays the reference. Returns OK or OUT_OF_REACH."""
    n, k = a_const.shape
    a_p, a_m = np.empty((n, k)), np.empty((n, k))
    h, theta, jac = np.empty(k), np.empty(6), np.empty((6, 3))
    qq, v_p, v_m = np.empty(n), np.empty(k), np.empty(k)
    for i in range(n):
        out[i] = 0.0
    for j in range(n):
        for i in range(n):
            qq[i] = q[i]
        qq[j] = q[j] + step
        if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, qq, a_p, h, theta, jac) != OK:
            return OUT_OF_REACH
        qq[j] = q[j] - step
        if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, qq, a_m, h, theta, jac) != OK:
            return OUT_OF_REACH
        quad = 0.0  # qd^T dM_r/dq_j qd * 2 step
        for c in range(k):
            sp, sm = 0.0, 0.0
            for i in range(n):
                sp += a_p[i, c] * qd[i]
                sm += a_m[i, c] * qd[i]
            v_p[c], v_m[c] = jm[c] * sp, jm[c] * sm  # J A^T qd at q +- step e_j
            quad += sp * v_p[c] - sm * v_m[c]
        for i in range(n):
            d = 0.0  # (dM_r/dq_j qd)_i * 2 step
            for c in range(k):
                d += a_p[i, c] * v_p[c] - a_m[i, c] * v_m[c]
            out[i] += qd[j] * d / (2.0 * step)
        out[j] -= 0.5 * quad / (2.0 * step)
    return OK


@njit(cache=True)
def rotor_terms_kernel(trans_kind, a_const, tp, ratio6, actuated, q, qd, jm, step, a_out, mr_out, c_out):
    """What the rotors add to the rigid-limit model at (q, qd), in one call: A(q) into
    a_out (n x k), M_r = A diag(jm) A^T into mr_out (n x n), and its Coriolis terms
    (rotor_coriolis_kernel) into c_out (n). Returns OK or OUT_OF_REACH."""
    n, k = a_const.shape
    h, theta, jac = np.empty(k), np.empty(6), np.empty((6, 3))
    if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, q, a_out, h, theta, jac) != OK:
        return OUT_OF_REACH
    weighted_gram(a_out, jm, mr_out)
    return rotor_coriolis_kernel(trans_kind, a_const, tp, ratio6, actuated, q, qd, jm, step, c_out)


def pack(tr, n: int):
    """(trans_kind, A or a placeholder of A's shape, trans_params, ratio6, actuated): the
    arguments of ``transmission_kernel`` for a LinearTransmission or ParallelTransmission."""
    from .model import LinearTransmission
    from .parallel import ParallelTransmission

    if isinstance(tr, LinearTransmission):
        a = np.array(tr.structure_matrix(np.zeros(n)), dtype=np.float64)  # own, writable copy (one specialization)
        return TRANS_LINEAR, a, np.zeros(N_TRANS_PARAMS), np.zeros(6), np.zeros(a.shape[1], np.int64)
    assert isinstance(tr, ParallelTransmission)
    p = np.zeros(N_TRANS_PARAMS)
    # The transmission's own derived constants (base points, branch angles, angle
    # references, gear ratios), so the kernel cannot drift from them.
    p[P_BASE_X:P_BASE_X + 3] = tr._base[:, 0]
    p[P_BASE_Y:P_BASE_Y + 3] = tr._base[:, 1]
    p[P_GAMMA:P_GAMMA + 3] = tr._gamma
    p[P_REF:P_REF + 3] = tr._ref
    p[P_ELBOW:P_ELBOW + 3] = tr._elbow
    p[P_LINK1], p[P_LINK2] = tr.link1_m, tr.link2_m
    p[P_PLATFORM_R] = tr.platform_radius_m
    p[P_STROKE_LO], p[P_STROKE_HI] = tr.stroke_m
    kind = TRANS_RRR if tr.kind == "RRR" else TRANS_RPR
    a_shape = np.zeros((n, tr.k))  # only its shape is used: A(q) is computed in the kernel
    return kind, a_shape, p, np.array(tr._ratio6, dtype=np.float64), np.array(tr.actuated, dtype=np.int64)


@njit(cache=True)
def motor_rates_kernel(trans_kind, a_const, tp, ratio6, actuated, q, qd, qdd, step, phid, phidd):
    """Motor speeds and accelerations of a joint motion (q, qd, qdd) into phid, phidd (k):
    phid = A^T qd, phidd = A^T qdd + (dA/dt)^T qd, dA/dt by a central difference of A(q)
    along qd -- the formula of Mechanism.motor_rates_reference. Returns OK or OUT_OF_REACH."""
    n, k = a_const.shape
    a, a_p, a_m = np.empty((n, k)), np.empty((n, k)), np.empty((n, k))
    h, theta, jac = np.empty(k), np.empty(6), np.empty((6, 3))
    qq = np.empty(n)
    if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, q, a, h, theta, jac) != OK:
        return OUT_OF_REACH
    for i in range(n):
        qq[i] = q[i] + step * qd[i]
    if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, qq, a_p, h, theta, jac) != OK:
        return OUT_OF_REACH
    for i in range(n):
        qq[i] = q[i] - step * qd[i]
    if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, qq, a_m, h, theta, jac) != OK:
        return OUT_OF_REACH
    for c in range(k):
        v, acc, da = 0.0, 0.0, 0.0
        for i in range(n):
            v += a[i, c] * qd[i]
            acc += a[i, c] * qdd[i]
            da += (a_p[i, c] - a_m[i, c]) * qd[i]
        phid[c] = v
        phidd[c] = acc + da / (2.0 * step)
    return OK


@njit(cache=True)
def gauss_newton_kernel(trans_kind, a_const, tp, ratio6, actuated, q, target, use, steps, out):
    """``steps`` Gauss-Newton steps from q toward h_use(q) = target_use (least squares over
    the lines with ``use``), on the normal equations (A_use A_use^T) dq = A_use r, into out
    (n) -- Mechanism.pose_from_motor_angles_reference's iteration. Returns OK, OUT_OF_REACH,
    or SINGULAR (the lines used do not span the joints)."""
    n, k = a_const.shape
    a, h = np.empty((n, k)), np.empty(k)
    theta, jac = np.empty(6), np.empty((6, 3))
    m, rhs = np.empty((n, n)), np.empty(n)
    for i in range(n):
        out[i] = q[i]
    for _ in range(steps):
        if transmission_kernel(trans_kind, a_const, tp, ratio6, actuated, out, a, h, theta, jac) != OK:
            return OUT_OF_REACH
        for i in range(n):
            rhs[i] = 0.0
            for j in range(n):
                m[i, j] = 0.0
            for c in range(k):
                if use[c]:
                    rhs[i] += a[i, c] * (target[c] - h[c])
                    for j in range(n):
                        m[i, j] += a[i, c] * a[j, c]
        if not cholesky_in_place(m, 1e-14):  # a pivot that small: the lines lost a direction
            return SINGULAR
        forward_solve_in_place(m, rhs)
        back_solve_in_place(m, rhs)  # (A A^T) dq = A r
        for i in range(n):
            out[i] += rhs[i]
    return OK
