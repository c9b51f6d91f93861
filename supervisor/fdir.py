"""Fault detection and isolation from CAN measurements alone.

Detectors (each debounced, each names the actuator it isolates):

* ``silent``        TPDO missing on ``silent_cycles`` consecutive SYNCs (power loss).
                    If two or more drives miss the same SYNC the bus is suspected,
                    not a drive: no isolation (a single-failure assumption), counted.
* ``drive_fault``   EMCY with a device error code (classes 0x2..0x7), or the
                    statusword fault bit, or a heartbeat/NMT state that is not
                    operational.
* ``torque_stuck``  reported torque actual (0x6077) departs from the commanded
                    torque passed through the drive's known torque-loop lag.
* ``encoder_frozen`` a motor encoder does not move for ``frozen_cycles`` while the
                    other lines (redundant: they alone determine q) say it should
                    have moved by more than ``frozen_counts``.
* ``torque_loss``   generalized-momentum observer: r -> A f_actual - A xi_reported.
                    A line that silently delivers no torque leaves a residual along
                    -A_j xi_j; the line whose column explains r best, with the sign
                    of a loss, is isolated. Debounced over ``torque_cycles``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import compiled_lazily


@dataclass(frozen=True)
class FdirConfig:
    silent_cycles: int = 3
    torque_stuck_quanta: float = 3.0  # threshold in units of 0x6077's resolution (1 per mille of rated torque) ...
    torque_stuck_step_fraction: float = 0.05  # ... plus this share of the last command step (slew-limited loops)
    torque_stuck_cycles: int = 2
    frozen_cycles: int = 6
    frozen_counts: float = 30.0
    observer_gain_per_s: float = 100.0
    torque_residual_threshold: float = 0.25  # relative: |r| / |A| per unit line torque, see TorqueResidual
    torque_residual_floor: float = 0.008  # floor of the threshold, as a fraction of sigma_max(A) x mean max drive torque
    torque_cycles: int = 8
    fit_tolerance: float = 0.35  # max relative misfit of r to one column
    min_conditioning: float = 0.1  # sigma_min / sigma_max of A(q) below which a pose-dependent machine stops (force-uncertainty pose)
    # sigma_min / sigma_max of the remaining columns after a failure below which degraded
    # tracking is refused: only near rank loss (arm2 without m3, 0.06, is tracked).
    min_remainder_conditioning: float = 0.02


@dataclass(frozen=True)
class Detection:
    line: int
    kind: str
    cycle: int
    detail: str


class SilenceDetector:
    def __init__(self, k: int, cycles: int):
        self.missing = np.zeros(k, int)
        self.cycles = cycles
        self.bus_suspect_cycles = 0

    def update(self, fresh: np.ndarray, healthy: np.ndarray) -> list[int]:
        missing_now = healthy & ~fresh
        if not missing_now.any():  # the common cycle: every healthy drive answered
            self.missing[:] = 0
            return []
        if missing_now.sum() >= 2:
            # Several drives silent on the same SYNC: a bus problem, not one actuator.
            self.bus_suspect_cycles += 1
            return []
        self.missing = np.where(missing_now, self.missing + 1, 0)
        return [int(i) for i in np.flatnonzero(self.missing >= self.cycles)]


# Rows of the per-line detector state (``update_line_detectors``), one column per line.
STUCK_CYCLES, FROZEN_CYCLES, FROZEN_FROM_COUNTS, FROZEN_MOTION_COUNTS, PREVIOUS_COUNTS = range(5)
LINE_STATE_ROWS = 5


@compiled_lazily
def update_line_detectors(live, torque_nm, expected_nm, expected_before_nm, applied_nm, quantum_nm,
                          predicted_counts, counts, state, limits):
    """One SYNC of the ``torque_stuck`` and ``encoder_frozen`` debounce counters, for the
    lines with ``live`` (fresh TPDO, healthy, no measurement gap); ``state`` (rows above)
    is updated in place. Returns how many counters are at their threshold (0: nothing to
    report).

    Torque stuck: the reported torque departs from the lagged command (as expected now, or
    one SYNC ago) by more than ``limits[0]`` TPDO quanta plus ``limits[1]`` x the last
    command step; ``limits[2]`` cycles in a row. Encoder frozen: the counts stand still
    while the other lines predict (``predicted_counts``, NaN: no prediction) that the
    shaft moved, for ``limits[3]`` cycles and by more than ``limits[4]`` counts."""
    alarms = 0
    for i in range(live.size):
        if not live[i]:
            continue
        err = min(abs(torque_nm[i] - expected_nm[i]), abs(torque_nm[i] - expected_before_nm[i]))
        limit = limits[0] * quantum_nm[i] + limits[1] * abs(applied_nm[i] - expected_before_nm[i])
        state[STUCK_CYCLES, i] = state[STUCK_CYCLES, i] + 1.0 if err > limit else 0.0
        if state[STUCK_CYCLES, i] >= limits[2]:
            alarms += 1
        predicted = predicted_counts[i]
        if not math.isnan(predicted):
            if counts[i] == state[PREVIOUS_COUNTS, i]:
                if state[FROZEN_CYCLES, i] == 0.0:
                    state[FROZEN_FROM_COUNTS, i] = predicted
                state[FROZEN_CYCLES, i] += 1.0
                state[FROZEN_MOTION_COUNTS, i] = max(state[FROZEN_MOTION_COUNTS, i], abs(predicted - state[FROZEN_FROM_COUNTS, i]))
            else:
                state[FROZEN_CYCLES, i] = 0.0
                state[FROZEN_MOTION_COUNTS, i] = 0.0
            if state[FROZEN_CYCLES, i] >= limits[3] and state[FROZEN_MOTION_COUNTS, i] > limits[4]:
                alarms += 1
        state[PREVIOUS_COUNTS, i] = counts[i]
    return alarms


class TorqueLagModel:
    """The drive's torque loop as the supervisor knows it from the datasheet:
    first-order lag; the value expected in the TPDO sampled at a SYNC."""

    def __init__(self, k: int, bandwidth_hz: float, period_s: float):
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * bandwidth_hz * period_s)
        self.expected = np.zeros(k)
        self.applied = np.zeros(k)  # command made effective at the last SYNC
        self.history = [np.zeros(k), np.zeros(k)]  # TPDO values expected now and one SYNC ago

    def sync(self) -> tuple[np.ndarray, np.ndarray]:
        """Advance to a new SYNC: the torque expected in this SYNC's TPDO and in the
        previous one (a TPDO that arrives one period late must not look stuck)."""
        previous = self.expected.copy()
        self.expected = self.expected + self.alpha * (self.applied - self.expected)
        self.history = [previous, self.history[0]]
        return self.history[0], self.history[1]

    def command(self, xi_nm: np.ndarray) -> None:
        self.applied = xi_nm.copy()


class MomentumObserver:
    """r' = K (p' - (tau - bias + M' qd)), p = M(q) qd: r estimates the joint torque
    that the model does not explain (first-order filtered with bandwidth K)."""

    def __init__(self, n: int, gain_per_s: float, period_s: float):
        self.gain = gain_per_s
        self.period = period_s
        self.r = np.zeros(n)
        self.integral = np.zeros(n)
        self.p0: np.ndarray | None = None
        self.m_prev: np.ndarray | None = None

    def reset(self) -> None:
        self.p0 = None

    def update(self, m: np.ndarray, qd: np.ndarray, tau: np.ndarray, bias: np.ndarray) -> np.ndarray:
        if self.p0 is None or self.m_prev is None:
            self.p0, self.m_prev = m @ qd, m
            self.integral[:] = 0.0
            self.r[:] = 0.0
            return self.r
        self.r = momentum_observer_step(m, self.m_prev, qd, tau, bias, self.r, self.integral, self.p0, self.gain, self.period)
        self.m_prev = m
        return self.r


@compiled_lazily
def momentum_observer_step(m, m_prev, qd, tau, bias, r, integral, p0, gain, period):
    """One period of MomentumObserver: ``integral`` += (tau - bias + M' qd + r) T (in place),
    returns the new r = K (M qd - p0 - integral); M' qd by the difference of M over the period."""
    mdot_qd = (m - m_prev) @ qd / period
    integral += (tau - bias + mdot_qd + r) * period
    return gain * (m @ qd - p0 - integral)


def isolate_by_column(r: np.ndarray, a: np.ndarray, candidates: list[int], xi: np.ndarray, sense: np.ndarray, tol: float):
    """Which line's column explains the residual r as missing torque?

    Returns (line, alpha, misfit) for the best candidate, or None. alpha is the
    torque error of that line (r = alpha A_j); a loss has sign(alpha) = -sign(xi_j)."""
    best = None
    rn = float(np.linalg.norm(r))
    if rn == 0.0:
        return None
    for j in candidates:
        col = a[:, j]
        alpha = float(col @ r) / float(col @ col)
        misfit = float(np.linalg.norm(r - alpha * col)) / rn
        push = sense[j] if sense[j] != 0 else math.copysign(1.0, xi[j]) if xi[j] != 0 else 0.0
        if push * alpha >= 0:  # adds torque in the drive's own direction: not a loss
            misfit += 1.0
        if best is None or misfit < best[2]:
            best = (j, alpha, misfit)
    return best if best[2] <= tol else None
