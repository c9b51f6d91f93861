"""The rigid body's M(q) and bias(q, qd) as plain arithmetic on arrays, for compiled code:
numba compiles ``body_mass_bias`` into the kernels that call it (the supervisor's tracking
laws and its model at the estimate, ``supervisor.line_kernels``); this module imports no numba, so the
supervisor still imports without it. model.Planar2R / DiagonalInertia stay the reference.
"""
from __future__ import annotations

import math

import numpy as np

BODY_DIAGONAL = 0  # body_params = the n joint inertias (kg m^2, or kg for platform translations)
BODY_PLANAR_2R = 1  # body_params = PLANAR_2R_PARAMS below
PLANAR_2R_PARAMS = ("alpha_kgm2", "beta_kgm2", "delta_kgm2", "gravity_mps2", "m1_lc1_kgm", "m2_lc2_kgm", "m2_kg", "a1_m")


def pack_body(body, n: int) -> tuple[int, np.ndarray]:
    """(body_kind, body_params) of a Planar2R or DiagonalInertia (the parallel platform's
    body is one): the rigid body's arguments of the kernels."""
    from .model import Planar2R

    if isinstance(body, Planar2R):
        return BODY_PLANAR_2R, np.array([float(getattr(body, name)) for name in PLANAR_2R_PARAMS])
    # a fresh array: np.diag's read-only view would be a second numba specialization
    return BODY_DIAGONAL, np.array(np.diag(body.mass_matrix(np.zeros(n))), dtype=np.float64)


def body_mass_bias(body_kind, body_params, q, qd, m_out, bias_out):
    """The rigid body's M(q) and bias(q, qd) into m_out, bias_out, as model.Planar2R /
    DiagonalInertia compute them (the same operations in the same order)."""
    n = q.shape[0]
    if body_kind == BODY_DIAGONAL:
        for i in range(n):
            for j in range(n):
                m_out[i, j] = body_params[i] if i == j else 0.0
            bias_out[i] = 0.0
        return
    alpha, beta, dlt, g = body_params[0], body_params[1], body_params[2], body_params[3]
    c2 = math.cos(q[1])
    m12 = dlt + beta * c2
    m_out[0, 0] = alpha + 2.0 * beta * c2
    m_out[0, 1] = m12
    m_out[1, 0] = m12
    m_out[1, 1] = dlt
    h = beta * math.sin(q[1])
    bias_out[0] = -h * (2.0 * qd[0] * qd[1] + qd[1] * qd[1])
    bias_out[1] = h * qd[0] * qd[0]
    if g != 0.0:
        c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
        bias_out[0] = bias_out[0] + g * ((body_params[4] + body_params[6] * body_params[7]) * c1 + body_params[5] * c12)
        bias_out[1] = bias_out[1] + g * body_params[5] * c12
