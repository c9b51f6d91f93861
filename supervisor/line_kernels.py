"""Per-line arithmetic of the cycle in one compiled call each (``jit``): after a failure the
supervisor blends bidirectional flanks into its deflection estimate and, with n lines left,
tracks with the model at the low-passed state and the motor friction fed forward: a few
dozen numpy operations on 2..6 elements, ~1 us of call overhead apiece -- most of what made
a degraded cycle longer than a redundant one. The redundant law runs through the same
kernel (no friction fed forward), so the failure's first call of it is not a cold one.
The cycle's model at the joint estimate is one call too (``reflected_inertia_bias``).
Tests hold each to its numpy formula; ``$HIL_SUPERVISOR_KERNEL=reference`` runs the numpy
path of the tracking laws (JointTracker.torque + the feed-forward) and of the model
(Mechanism.reflected_model) instead of ``tracking_torque`` and ``reflected_inertia_bias``."""
from __future__ import annotations

import math
import os

import numpy as np

from redundant_hil.mechanism.body_terms import body_mass_bias

from .control import computed_torque_terms
from .jit import compiled_lazily, kernel_helper

KERNEL_ENV = "HIL_SUPERVISOR_KERNEL"  # "reference": the numpy path of the tracking laws and the model
kernel_helper(body_mass_bias)


def kernels_selected() -> bool:
    return os.environ.get(KERNEL_ENV, "").strip().lower() != "reference"


@compiled_lazily
def blended_deflection(xi_nm, sense, bidirectional, half_gap_rad, stiffness_nm_per_rad, blend_nm):
    """Expected mesh deflection (rad) from the reported torques ``xi_nm``: a preloaded line
    on its flank, sense (half gap + |xi| / k); a bidirectional one crosses its gap as its
    torque reverses, the flank blended smoothly over +-``blend_nm`` (tanh) so that the joint
    estimate does not jump by the clearance."""
    k = xi_nm.size
    out = np.empty(k)
    for i in range(k):
        if bidirectional[i]:
            out[i] = math.tanh(xi_nm[i] / blend_nm) * half_gap_rad[i] + xi_nm[i] / stiffness_nm_per_rad[i]
        else:
            out[i] = sense[i] * half_gap_rad[i] + abs(xi_nm[i]) * sense[i] / stiffness_nm_per_rad[i]
    return out


@compiled_lazily
def failed_lines_wrench(a, applied_by_failed, fresh, torque_actual_nm):
    """The joint wrench A w that failed lines still apply while their drives stop: w_j their
    reported torque where ``applied_by_failed`` and ``fresh``, 0 elsewhere
    (``Supervisor._failed_lines_wrench``). Zero without any such line; for one, bit for bit
    numpy's ``a @ w``; for more, the products summed in line order."""
    n, k = a.shape
    out = np.zeros(n)
    for j in range(k):
        if applied_by_failed[j] and fresh[j]:
            for r in range(n):
                out[r] += a[r, j] * torque_actual_nm[j]
    return out


@kernel_helper
def friction_terms(a, qd_ref, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s):
    """Joint torque the model's motor friction takes at the joint velocity ``qd_ref``:
    A f(A^T qd), f(w) = viscous w + coulomb tanh(w / smoothing) per motor."""
    n, k = a.shape
    tau = np.zeros(n)
    for j in range(k):
        w = 0.0
        for i in range(n):
            w += a[i, j] * qd_ref[i]
        f = viscous_nms_per_rad[j] * w + coulomb_nm[j] * math.tanh(w / smoothing_rad_s)
        for i in range(n):
            tau[i] += a[i, j] * f
    return tau


friction_feedforward = compiled_lazily(friction_terms)


@kernel_helper
def reflected_terms(body_kind, body_params, rotor_inertia_kgm2, q, qd):
    """Mechanism.reflected_model of a machine with a constant A, but A: (M(q) + A J_m A^T,
    bias(q, qd)), the same operations in their order."""
    n = q.shape[0]
    m = np.empty((n, n))
    bias = np.empty(n)
    body_mass_bias(body_kind, body_params, q, qd, m, bias)
    return m + rotor_inertia_kgm2, bias


reflected_inertia_bias = compiled_lazily(reflected_terms)


@compiled_lazily
def tracking_torque(body_kind, body_params, rotor_inertia_kgm2, kp, kd, q, qd, q_ref, qd_ref, qdd_ref,
                    a, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s):
    """A tracking law of a machine with a constant A in one call: computed torque with the
    model at (q, qd) -- M(q) + A J_m A^T and the bias, as Mechanism.reflected_model -- plus
    the motor friction fed forward at qd_ref (``friction_terms``; zero coefficients for the
    redundant law). Returns (tau, accel), the operations of JointTracker.torque and
    Supervisor._motor_friction_feedforward in their order."""
    m, bias = reflected_terms(body_kind, body_params, rotor_inertia_kgm2, q, qd)
    tau, accel = computed_torque_terms(m, bias, kp, kd, q, qd, q_ref, qd_ref, qdd_ref)
    return tau + friction_terms(a, qd_ref, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s), accel
