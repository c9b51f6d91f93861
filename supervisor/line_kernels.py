"""Per-line arithmetic of the degraded cycle in one compiled call each (``jit``): after a
failure the supervisor blends bidirectional flanks into its deflection estimate and feeds
the motor friction forward, a dozen numpy operations on 2..6 elements, ~1 us of call
overhead apiece -- most of what made a degraded cycle longer than a redundant one."""
from __future__ import annotations

import math

import numpy as np

from .jit import compiled_lazily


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
def friction_feedforward(a, qd_ref, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s):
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
