"""Cutting trajectories and loads of Mao (2012) section 3.2, in {B} (see mechanism.parallel).

All paths keep the platform angle fixed at pi/6 (30 deg ccw) and apply a 100 N
cutting force tangent to the path. ``wrench_base`` is the wrench the manipulator
applies, as printed (eq. (3-1), (3-3), (3-4)): (f_x, f_y; m_z = -y f_x + x f_y about
the base origin, i.e. zero moment about the platform centre). The generalized
force the drives must produce is ``tau`` = (f_x, f_y, 0); in the plant the tool
load acts on the platform as tau_ext = -tau.

* circle: centre (0.1, 0.1) m, radius 0.05 m, theta 0 .. 2 pi.
* spiral: rho = 0.02 e^{beta cot 75deg} m about (-0.1, 0.1) m, beta 0 .. 2 pi,
  force along (cos(beta + 75deg), sin(beta + 75deg)).
* arc: radius 0.2 m about the base origin, theta 0 .. 2 rad ("arc-full": 0 .. 2 pi,
  Mao section 3.6.5).

Parameter s in [0, 1] maps linearly to theta or beta; 201 points by default.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .parallel import wrench_about_origin_to_generalized

PLATFORM_ANGLE_RAD = math.pi / 6.0
CUT_FORCE_N = 100.0
N_POINTS = 201
CIRCLE_CENTRE_M = (0.1, 0.1)
CIRCLE_RADIUS_M = 0.05
SPIRAL_CENTRE_M = (-0.1, 0.1)
SPIRAL_A_M = 0.02
SPIRAL_PHI_RAD = math.radians(75.0)
ARC_RADIUS_M = 0.2
ARC_END_RAD = 2.0
PATHS = ("circle", "spiral", "arc")
ALL_PATHS = PATHS + ("arc-full",)


@dataclass(frozen=True)
class PathPoint:
    """One point: pose q, its first and second derivatives wrt s, and the load."""

    s: float
    pose: np.ndarray  # (x_m, y_m, psi_rad)
    dpose_ds: np.ndarray
    d2pose_ds2: np.ndarray
    wrench_base: np.ndarray  # (f_x N, f_y N, m_z N*m about the base origin)

    @property
    def tau(self) -> np.ndarray:
        """Generalized force to be produced by the drives, (f_x, f_y, m_z about the platform centre)."""
        return wrench_about_origin_to_generalized(self.pose, self.wrench_base)


def point(name: str, s: float) -> PathPoint:
    s = float(s)
    if name in ("circle", "arc", "arc-full"):
        if name == "circle":
            centre, r, span = CIRCLE_CENTRE_M, CIRCLE_RADIUS_M, 2.0 * math.pi
        else:
            centre, r, span = (0.0, 0.0), ARC_RADIUS_M, ARC_END_RAD if name == "arc" else 2.0 * math.pi
        th = span * s
        c, si = math.cos(th), math.sin(th)
        xy = np.array([centre[0] + r * c, centre[1] + r * si])
        d1 = r * span * np.array([-si, c])
        d2 = -r * span**2 * np.array([c, si])
        f = CUT_FORCE_N * np.array([-si, c])  # eq. (3-1), (3-4): along the motion
    elif name == "spiral":
        k = 1.0 / math.tan(SPIRAL_PHI_RAD)
        span = 2.0 * math.pi
        b = span * s
        rho = SPIRAL_A_M * math.exp(k * b)
        c, si = math.cos(b), math.sin(b)
        xy = np.array([SPIRAL_CENTRE_M[0] + rho * c, SPIRAL_CENTRE_M[1] + rho * si])
        d1 = rho * span * np.array([k * c - si, k * si + c])
        d2 = rho * span**2 * np.array([(k * k - 1) * c - 2 * k * si, (k * k - 1) * si + 2 * k * c])
        f = CUT_FORCE_N * np.array([math.cos(b + SPIRAL_PHI_RAD), math.sin(b + SPIRAL_PHI_RAD)])  # eq. (3-3)
    else:
        raise ValueError(f"unknown path {name!r}: expected one of {', '.join(ALL_PATHS)}")
    pose = np.array([xy[0], xy[1], PLATFORM_ANGLE_RAD])
    m_z = -xy[1] * f[0] + xy[0] * f[1]
    return PathPoint(s=s, pose=pose, dpose_ds=np.array([d1[0], d1[1], 0.0]), d2pose_ds2=np.array([d2[0], d2[1], 0.0]),
                     wrench_base=np.array([f[0], f[1], m_z]))


@dataclass(frozen=True)
class Path:
    name: str
    s: np.ndarray
    poses: np.ndarray  # (N, 3)
    wrench_base: np.ndarray  # (N, 3)
    tau: np.ndarray  # (N, 3) generalized forces to produce


def sample(name: str, n_points: int = N_POINTS) -> Path:
    pts = [point(name, s) for s in np.linspace(0.0, 1.0, n_points)]
    return Path(
        name=name, s=np.array([p.s for p in pts]), poses=np.array([p.pose for p in pts]),
        wrench_base=np.array([p.wrench_base for p in pts]), tau=np.array([p.tau for p in pts]),
    )  # fmt: skip


def at_time(name: str, t_s: float, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous time: (pose, velocity, acceleration, tau) with s = t / period (clipped to [0, 1])."""
    s = min(max(t_s / period_s, 0.0), 1.0)
    p = point(name, s)
    moving = 0.0 < t_s / period_s < 1.0 or t_s == 0.0
    rate = 1.0 / period_s if moving else 0.0
    return p.pose, p.dpose_ds * rate, p.d2pose_ds2 * rate * rate, p.tau


def feedforward(mech, name: str, t_s: float, period_s: float, allocate, dt_s: float = 1.0e-4):
    """Open-loop drive torques that move ``mech`` (a parallel mechanism) along a path.

    The mesh torques f must satisfy A f = tau + M q'' (the tool load tau_ext = -tau
    acts on the platform); ``allocate(A, wrench)`` picks f (np.linalg.solve for a
    baseline, a sign-constrained allocator for the redundant machine). The motor
    adds its rotor inertia and friction: xi = f + J_m phi'' + v phi' + F_c tanh(phi'/w),
    with phi(t) = h(q(t)) differentiated numerically (step ``dt_s``).
    Returns (pose, velocity, tau, xi, f).
    """
    pose, vel, acc, tau = at_time(name, t_s, period_s)
    a = mech.transmission.structure_matrix(pose)
    f = allocate(a, tau + mech.mass_matrix(pose) @ acc)
    if f is None:
        raise ValueError(f"allocation infeasible on {name!r} at t = {t_s} s")
    phi = [mech.phi(at_time(name, t_s + d, period_s)[0]) for d in (-dt_s, 0.0, dt_s)]
    phid = (phi[2] - phi[0]) / (2.0 * dt_s)
    phidd = (phi[2] - 2.0 * phi[1] + phi[0]) / dt_s**2
    jm, visc, coul = (mech.array(k) for k in ("rotor_inertia_kgm2", "viscous_friction_nms_per_rad", "coulomb_friction_nm"))
    xi = f + jm * phidd + visc * phid + coul * np.tanh(phid / 1.0e-3)
    return pose, vel, tau, xi, f
