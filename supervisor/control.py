"""Joint-space trajectories and the tracking law (PD with model feed-forward).

Every trajectory returns (q_ref, qd_ref, qdd_ref) at time t (s, rad, rad/s, rad/s^2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, Sequence

import numpy as np

from redundant_hil.mechanism import parallel_paths

from .jit import compiled_lazily, kernel_helper


class Trajectory(Protocol):
    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class Hold:
    q_rad: tuple[float, ...]

    def sample(self, t_s: float):
        q = np.array(self.q_rad, dtype=float)
        return q, np.zeros_like(q), np.zeros_like(q)


@dataclass(frozen=True)
class Sine:
    """q = offset + amplitude sin(2 pi f t + phase), per joint. ``ramp_s`` fades the
    amplitude in with a smooth step so the start is jerk-free."""

    offset_rad: tuple[float, ...]
    amplitude_rad: tuple[float, ...]
    frequency_hz: tuple[float, ...]
    phase_rad: tuple[float, ...] | None = None
    ramp_s: float = 0.5

    def __post_init__(self) -> None:
        sizes = {len(self.offset_rad), len(self.amplitude_rad), len(self.frequency_hz)} | (
            set() if self.phase_rad is None else {len(self.phase_rad)})
        if len(sizes) != 1:
            raise ValueError(f"Sine: offset_rad, amplitude_rad, frequency_hz (and phase_rad) need one value per joint, got lengths {sorted(sizes)}")

    @cached_property
    def _joints(self) -> tuple[tuple[float, float, float, float], ...]:
        """(offset, amplitude, angular frequency rad/s, phase) per joint, built once."""
        phase = self.phase_rad or (0.0,) * len(self.offset_rad)
        return tuple((float(o), float(a), 2 * math.pi * float(f), float(p))
                     for o, a, f, p in zip(self.offset_rad, self.amplitude_rad, self.frequency_hz, phase))

    def sample(self, t_s: float):
        # Smooth amplitude envelope e(t) (quintic step), and its derivatives. Per joint on
        # floats: a cycle's sample costs a few µs instead of twenty small numpy operations.
        e, de, dde = _quintic_step(t_s, 0.0, self.ramp_s)
        q, qd, qdd = [], [], []
        for off, amp, w, ph in self._joints:
            s, c = math.sin(w * t_s + ph), math.cos(w * t_s + ph)
            q.append(off + amp * e * s)
            qd.append(amp * (de * s + e * w * c))
            qdd.append(amp * (dde * s + 2 * de * w * c - e * w * w * s))
        return np.array(q), np.array(qd), np.array(qdd)


def _quintic_step(t: float, t0: float, duration: float) -> tuple[float, float, float]:
    """Smooth 0 -> 1 step with zero velocity and acceleration at both ends."""
    if duration <= 0.0 or t >= t0 + duration:
        return 1.0, 0.0, 0.0
    if t <= t0:
        return 0.0, 0.0, 0.0
    u = (t - t0) / duration
    s = u**3 * (10 - 15 * u + 6 * u * u)
    ds = 30 * u * u * (1 - u) ** 2 / duration
    dds = 60 * u * (1 - 3 * u + 2 * u * u) / duration**2
    return s, ds, dds


@dataclass(frozen=True)
class Quintic:
    """Point to point from q0 to q1 in ``duration_s`` starting at ``start_s``."""

    q0_rad: tuple[float, ...]
    q1_rad: tuple[float, ...]
    duration_s: float
    start_s: float = 0.0

    def sample(self, t_s: float):
        q0, q1 = np.array(self.q0_rad, float), np.array(self.q1_rad, float)
        s, ds, dds = _quintic_step(t_s, self.start_s, self.duration_s)
        return q0 + (q1 - q0) * s, (q1 - q0) * ds, (q1 - q0) * dds


CUTTING_TIMINGS = ("quintic", "time_optimal")


@dataclass(frozen=True)
class CuttingPath:
    """One pass along one of Mao's cutting paths (``mechanism.parallel_paths``: circle,
    spiral, arc, arc-full), platform orientation fixed. The path parameter is a quintic
    step s(t) from 0 to 1 over ``duration_s`` starting at ``start_s``, so the platform
    starts and stops with zero velocity and acceleration (the printed paths are
    parametrised at constant angular rate, which would start with a velocity jump)."""

    path: str
    duration_s: float
    start_s: float = 0.0
    # "time_optimal": the fastest timing the sign constraints admit, times ``speed_factor``,
    # replaces this one (``timing_law.resolve_timing``, which needs the machine's model);
    # ``duration_s`` is then not used.
    timing: str = "quintic"
    speed_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.path not in parallel_paths.ALL_PATHS:
            raise ValueError(f"path = {self.path!r}: expected one of {', '.join(parallel_paths.ALL_PATHS)}")
        if self.timing not in CUTTING_TIMINGS:
            raise ValueError(f"timing = {self.timing!r}: expected one of {', '.join(CUTTING_TIMINGS)}")
        if not 0.0 < self.speed_factor <= 1.0 or (self.timing == "quintic" and self.speed_factor != 1.0):
            raise ValueError(f"speed_factor = {self.speed_factor}: expected 0 < factor <= 1, and only with timing \"time_optimal\"")

    @property
    def end_s(self) -> float:
        """Where the motion ends (the supervisor plans its sign pattern up to here)."""
        return self.start_s + self.duration_s

    def sample(self, t_s: float):
        s, ds, dds = _quintic_step(t_s, self.start_s, self.duration_s)
        p = parallel_paths.point(self.path, s)
        return p.pose, p.dpose_ds * ds, p.d2pose_ds2 * ds * ds + p.dpose_ds * dds

    def process_wrench(self, t_s: float, force_n: float) -> np.ndarray:
        """Generalized force (f_x N, f_y N, m_z N m about the platform centre) the drives
        must produce against a cutting force of ``force_n`` tangent to the path at the
        planned point s(t) (Mao eq. (3-1), (3-3), (3-4); 100 N there)."""
        s = _quintic_step(t_s, self.start_s, self.duration_s)[0]
        return parallel_paths.point(self.path, s).tau * (force_n / parallel_paths.CUT_FORCE_N)


@dataclass(frozen=True)
class Piecewise:
    """Segments (start time, trajectory), each used from its start until the next one."""

    segments: tuple[tuple[float, Trajectory], ...]

    def sample(self, t_s: float):
        current = self.segments[0][1]
        for start, traj in self.segments:
            if t_s >= start:
                current = traj
        return current.sample(t_s)


@kernel_helper
def computed_torque_terms(m, bias, kp, kd, q, qd, q_ref, qd_ref, qdd_ref):
    """(M accel + bias, accel) with accel = qdd_ref + kp (q_ref - q) + kd (qd_ref - qd).
    M accel as a loop: numba's ``@`` calls BLAS, several times dearer at n <= 3."""
    accel = qdd_ref + kp * (q_ref - q) + kd * (qd_ref - qd)
    tau = np.empty(bias.size)
    for i in range(bias.size):
        s = 0.0
        for j in range(accel.size):
            s += m[i, j] * accel[j]
        tau[i] = s + bias[i]
    return tau, accel


computed_torque = compiled_lazily(computed_torque_terms)


class JointTracker:
    """tau = M(q) (qdd_ref + Kp e + Kd e' + Ki int e) + bias(q, qd): computed torque with
    the supervisor's own model (which may differ from the plant's). The integral term
    (off by default) takes out steady loads the model does not know, e.g. a cutting
    force; it is clamped to ``integral_limit_rad_s`` x Ki (anti-windup)."""

    def __init__(self, model, kp_per_s2: Sequence[float], kd_per_s: Sequence[float], ki_per_s3: Sequence[float] | None = None,
                 period_s: float = 1e-3, integral_limit_rad_s: float = 0.05):
        self.model = model
        self.kp = np.asarray(kp_per_s2, float)
        self.kd = np.asarray(kd_per_s, float)
        self.ki = np.zeros_like(self.kp) if ki_per_s3 is None else np.asarray(ki_per_s3, float)
        self.period_s = period_s
        self.integral_limit = integral_limit_rad_s
        self.integral = np.zeros_like(self.kp)  # int (q_ref - q) dt, rad s
        self.accel = np.zeros_like(self.kp)
        self._scaled: dict[float, tuple] = {}  # gain scale -> scaled gains (gains)

    def torque(self, q, qd, q_ref, qd_ref, qdd_ref, gain_scale: float = 1.0, m=None, bias=None) -> np.ndarray:
        """``gain_scale`` s scales the loop to kp s^2, kd s, ki s^3 (same shape, s x bandwidth).
        ``m`` / ``bias``: the model's inertia and bias at (q, qd), when the caller has them."""
        kp, kd, ki = self.gains(gain_scale)
        if m is None or bias is None:  # the model at (q, qd), where the caller has not evaluated it
            _, model_m, model_bias = self.model.reflected_model(q, qd)
            m = model_m if m is None else m
            bias = model_bias if bias is None else bias
        tau, accel = computed_torque(m, bias, kp, kd, q, qd, q_ref, qd_ref, qdd_ref)
        if ki is not None:
            self.integral = np.clip(self.integral + (q_ref - q) * self.period_s, -self.integral_limit, self.integral_limit)
            integral_accel = ki * self.integral
            accel = accel + integral_accel
            tau = tau + m @ integral_accel
        self.accel = accel  # the commanded joint acceleration: the supervisor needs the rotors' share of it
        return tau

    def prepare(self, *gain_scales: float) -> None:
        """Build the gains of these scales now (a reaction's, at boot), not in its cycle."""
        for scale in gain_scales:
            self.gains(scale)

    @property
    def has_integral(self) -> bool:
        return bool(self.ki.any())

    def gains(self, gain_scale: float):
        """(s^2 kp, s kd, s^3 ki or None when there is no integral action), built once per scale."""
        gains = self._scaled.get(gain_scale)
        if gains is None:
            ki = gain_scale**3 * self.ki if self.ki.any() else None
            gains = self._scaled[gain_scale] = (gain_scale**2 * self.kp, gain_scale * self.kd, ki)
        return gains

    def damping_torque(self, q, qd) -> np.ndarray:
        """Braking torque used during a safe stop: drive the joint velocities to zero."""
        return self.model.reflected_mass_matrix(q) @ (-self.kd * qd)
