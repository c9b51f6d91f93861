"""Planar parallel manipulators 3-RRR and 3-RPR with six actuated joints (Mao, 2012).

Generalized coordinates q = (x_m, y_m, psi_rad): the platform centre (centroid of
the three wrists) in the base frame {B} and the platform angle. {B} has its origin
at the centroid of the base joints, X from B3 to B1, Y towards B2 (Mao section 2.2,
eq. (A-2)); the same convention places the wrists on the platform (eq. (B-1) with
the angle offset of (A-2), so that psi = 0 puts the platform parallel to the base):

    B_i = l_B (cos g_i, sin g_i),  W_i = c + l_P (cos(g_i + psi), sin(g_i + psi)),
    g_i = -pi/6 + (i - 1) 2 pi / 3,  l_B = base_side / sqrt 3,  l_P = platform_side / sqrt 3.

Joints, in Mao's wrench-intensity order w6 = (w11, w12, w13, w21, w22, w23):
index 0..2 are the base joints of branches 1..3, index 3..5 the second joints
(elbow R for 3-RRR, prismatic P for 3-RPR); the wrists are passive.

Each actuated joint has a reducer with clearance: the line's motor coordinate is
phi = gear_ratio * joint coordinate (rad for revolute joints, m for the prismatic
ones), so h(q) = G theta(q) and A(q) = (dh/dq)^T = J(q)^T G, recomputed per call.
The generalized force tau = A xi is (f_x N, f_y N, m_z N*m about the platform
centre); a wrench given about the base origin converts with
:func:`wrench_about_origin_to_generalized`.

The associated reciprocal screws (ARS, Mao appendix C) are unit force lines
through each wrist; A's column j is G_j S'_j / (S'_j . S_j) (eq. (2-4)), which
:meth:`ParallelTransmission.ars_matrix` and :meth:`reciprocal_products` expose so
that the screw formulation can be checked against the finite-difference Jacobian.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from .model import DiagonalInertia, MechanismError, TransmissionLine

# Reducers (documented constants): 50:1 harmonic/planetary stage on every revolute
# joint; ball screw with 10 mm lead on every prismatic joint (2 pi rad per 0.01 m).
REVOLUTE_GEAR_RATIO = 50.0
LEAD_SCREW_RAD_PER_M = 2.0 * math.pi / 0.010

# Mao section 1.3.2: base side 0.6 m, platform side 0.3 m, links 0.3 m.
BASE_SIDE_M = 0.6
PLATFORM_SIDE_M = 0.3
LINK_M = 0.3
# Mao section 3.3.2: the modified prismatic joint spans 0 .. 0.6 m measured from the
# base revolute joint (a 0.6 .. 1.2 m actuator with 0.6 m overhang behind the base pin).
RPR_STROKE_M = (0.0, 0.6)

# Platform: an aluminium plate carrying a small cutting spindle, lumped as a
# rigid equilateral triangle of side 0.3 m: m = 2.0 kg, I_zz = m a^2 / 12 about
# its centroid (the triangle's polar moment). Legs are treated as massless; rotor
# inertias enter through Mechanism.reflected_mass_matrix.
PLATFORM_MASS_KG = 2.0
PLATFORM_INERTIA_KGM2 = PLATFORM_MASS_KG * PLATFORM_SIDE_M**2 / 12.0

# Assembly mode of the 3-RRR (sign of every elbow angle q2_i). With (-1, -1, -1) the
# non-redundant baselines reproduce Mao's observations (two sign changes per actuator
# on circle and spiral, base-joint ARSs near a pencil on the arc, section 3.2.4).
DEFAULT_ELBOW = (-1, -1, -1)

JOINT_NAMES = ("b1", "b2", "b3", "s1", "s2", "s3")  # base joints, then second joints
ALL_SIX = (0, 1, 2, 3, 4, 5)
BASE_ONLY = (0, 1, 2)
SECOND_ONLY = (3, 4, 5)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the planar cross product, row-wise for (m, 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@dataclass(frozen=True)
class ParallelTransmission:
    """Ideal transmission phi = h(q) of a symmetric 3-RRR or 3-RPR manipulator.

    ``kind``: "RRR" or "RPR". ``elbow`` (3-RRR only): the sign of each relative
    elbow angle q2_i, Mao's two branch modes of eq. (B-9) (+1: q2 > 0, the elbow
    lies to the right of the line B_i -> W_i; -1: to the left); IK never switches it.
    ``actuated``: indices (0..5, see JOINT_NAMES) of the joints that carry a drive,
    in line order. ``stroke_m``: admissible prismatic length (3-RPR).
    """

    kind: str = "RRR"
    elbow: tuple[int, int, int] = DEFAULT_ELBOW
    actuated: tuple[int, ...] = ALL_SIX
    base_side_m: float = BASE_SIDE_M
    platform_side_m: float = PLATFORM_SIDE_M
    link1_m: float = LINK_M
    link2_m: float = LINK_M
    stroke_m: tuple[float, float] = RPR_STROKE_M
    revolute_ratio: float = REVOLUTE_GEAR_RATIO
    prismatic_ratio_rad_per_m: float = LEAD_SCREW_RAD_PER_M

    def __post_init__(self) -> None:
        if self.kind not in ("RRR", "RPR"):
            raise MechanismError(f"transmission.kind = {self.kind!r}: expected 'RRR' or 'RPR'")
        if len(self.elbow) != 3 or any(e not in (-1, 1) for e in self.elbow):
            raise MechanismError(f"transmission.elbow = {self.elbow!r}: expected three signs +1/-1")
        act = tuple(int(i) for i in self.actuated)
        if not act or len(set(act)) != len(act) or any(not 0 <= i < 6 for i in act):
            raise MechanismError(f"transmission.actuated = {self.actuated!r}: expected distinct joint indices 0..5")
        object.__setattr__(self, "actuated", act)
        g = -math.pi / 6.0 + np.arange(3) * 2.0 * math.pi / 3.0
        l_b = self.base_side_m / math.sqrt(3.0)
        object.__setattr__(self, "_gamma", g)
        object.__setattr__(self, "_base", np.column_stack([l_b * np.cos(g), l_b * np.sin(g)]))
        # Base-joint angles are reported in (ref - pi, ref + pi] around the inward
        # direction of each branch, so h(q) is continuous over the working area.
        object.__setattr__(self, "_ref", g + math.pi)
        second = self.revolute_ratio if self.kind == "RRR" else self.prismatic_ratio_rad_per_m
        ratios = np.array([self.revolute_ratio] * 3 + [second] * 3)
        object.__setattr__(self, "_ratio6", ratios)
        object.__setattr__(self, "_ratio", ratios[list(act)])
        object.__setattr__(self, "_elbow", np.asarray(self.elbow, dtype=float))

    # -- Transmission protocol ---------------------------------------------------
    n = 3

    @property
    def k(self) -> int:
        return len(self.actuated)

    @property
    def gear_ratios(self) -> np.ndarray:
        """Motor rad per joint unit (rad or m) of each line."""
        return self._ratio.copy()

    def phi(self, q: np.ndarray) -> np.ndarray:
        return self.structure_and_phi(q)[1]

    def structure_matrix(self, q: np.ndarray) -> np.ndarray:
        """A(q) = (dh/dq)^T, 3 x k, so that tau = A xi."""
        return self.structure_and_phi(q)[0]

    def structure_and_phi(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A(q), h(q)) in one compiled call (mechanism.compiled, shared with the plant
        kernel); the same equations as :meth:`joint_coordinates` / :meth:`joint_jacobian`,
        which stay the reference. Raises MechanismError out of reach, as they do."""
        q = np.array(q, dtype=np.float64)  # a fresh writable array: one numba specialization
        a, h, _, _ = self._kernel("transmission_kernel", q, (), ((self.n, self.k), self.k, 6, (6, 3)))
        return a, h

    def rotor_terms(self, q: np.ndarray, qd: np.ndarray, rotor_inertia_kgm2: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A(q), A J_m A^T, its Coriolis terms at qd): the rotors' share of
        Mechanism.reflected_model in one compiled call."""
        q = np.array(q, dtype=np.float64)
        a, m_r, c_r = self._kernel("rotor_terms_kernel", q, (np.array(qd, dtype=np.float64), rotor_inertia_kgm2, float(step)),
                                   ((self.n, self.k), (self.n, self.n), self.n))
        return a, m_r, c_r

    def motor_rates(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
        """Mechanism.motor_rates in one compiled call."""
        q = np.array(q, dtype=np.float64)
        phid, phidd = self._kernel("motor_rates_kernel", q, (np.array(qd, dtype=np.float64), np.array(qdd, dtype=np.float64), float(step)),
                                   (self.k, self.k))
        return phid, phidd

    def pose_from_motor_angles(self, target: np.ndarray, use: np.ndarray, q_guess: np.ndarray, steps: int) -> np.ndarray:
        """Mechanism.pose_from_motor_angles in one compiled call (out of reach: the error
        names the pose the iteration had reached)."""
        (out,) = self._kernel("gauss_newton_kernel", np.array(q_guess, dtype=np.float64),
                              (np.ascontiguousarray(target, dtype=np.float64), np.ascontiguousarray(use, dtype=np.bool_), int(steps)),
                              (self.n,), where=lambda outs: outs[0])
        return out

    def _kernel(self, name: str, q: np.ndarray, inputs: tuple, out_shapes: tuple, where=None) -> list[np.ndarray]:
        """mechanism.compiled.<name>(this transmission's packed arguments, q, *inputs,
        *outputs) with fresh float64 outputs of ``out_shapes``; returns the outputs.
        Raises the reference's MechanismError out of reach (at q, or at ``where(outputs)``)
        and numpy.linalg.LinAlgError when the kernel finds the lines singular."""
        compiled, packed = self._compiled()
        outs = [np.empty(shape) for shape in out_shapes]
        status = getattr(compiled, name)(*packed, q, *inputs, *outs)
        if status == compiled.OUT_OF_REACH:
            self._out_of_reach(q if where is None else where(outs))
        if status == compiled.SINGULAR:
            raise np.linalg.LinAlgError("the lines used do not span the joints")
        return outs

    def _compiled(self):
        """(mechanism.compiled, the kernel's packed arguments for this transmission), built once."""
        packed = self.__dict__.get("_kernel_args")
        if packed is None:
            from . import compiled

            packed = (compiled, compiled.pack(self, self.n))
            object.__setattr__(self, "_kernel_args", packed)
        return packed

    def _out_of_reach(self, q: np.ndarray):
        self.joint_coordinates(q)  # raises the reference's error, which names the limit
        raise MechanismError(f"pose {q.tolist()} out of reach of the 3-{self.kind}")

    # -- geometry ----------------------------------------------------------------
    @property
    def base_points_m(self) -> np.ndarray:
        return self._base.copy()

    @property
    def platform_radius_m(self) -> float:
        return self.platform_side_m / math.sqrt(3.0)

    @property
    def conditioning_row_scale(self) -> np.ndarray:
        """Row scaling that makes A's rows commensurate (N, N, N m / platform radius):
        used by the supervisor's conditioning check, as in :func:`conditioning`."""
        return np.array([1.0, 1.0, 1.0 / self.platform_radius_m])

    def wrist_offsets_m(self, q) -> np.ndarray:
        """R(psi) p_i: wrist positions relative to the platform centre, (3, 2)."""
        a = self._gamma + q[2]
        r = self.platform_radius_m
        return np.column_stack([r * np.cos(a), r * np.sin(a)])

    def wrist_points_m(self, q) -> np.ndarray:
        return np.asarray(q[:2], dtype=float) + self.wrist_offsets_m(q)

    def _legs(self, q):
        q = np.asarray(q, dtype=float)
        offsets = self.wrist_offsets_m(q)
        d = q[:2] + offsets - self._base  # base joint -> wrist, (3, 2)
        return q, offsets, d

    def joint_coordinates(self, q) -> np.ndarray:
        """Inverse kinematics (Mao appendix B): the six joint coordinates, joint order."""
        q, _, d = self._legs(q)
        r2 = np.einsum("ij,ij->i", d, d)
        lead = np.arctan2(d[:, 1], d[:, 0])
        if self.kind == "RRR":
            l1, l2 = self.link1_m, self.link2_m
            c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
            if np.any(np.abs(c2) > 1.0):
                raise MechanismError(f"pose {q.tolist()} out of reach of the 3-RRR (cos q2 = {c2.tolist()})")
            q2 = self._elbow * np.arccos(c2)  # eq. (B-9), mode fixed per branch
            q1 = lead - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))  # eq. (B-10)
            q1 = self._ref + _wrap(q1 - self._ref)
            return np.concatenate([q1, q2])
        rho = np.sqrt(r2)  # eq. (B-13), positive root
        lo, hi = self.stroke_m
        if np.any(rho < lo) or np.any(rho > hi):
            raise MechanismError(f"pose {q.tolist()} outside the 3-RPR stroke {self.stroke_m} m (lengths {rho.tolist()})")
        q1 = self._ref + _wrap(lead - self._ref)  # eq. (B-14)
        return np.concatenate([q1, rho])

    def leg_singularity(self, q) -> np.ndarray:
        """Per leg, how far it is from a type-I (serial) singularity, where its joints lose
        a direction of the wrist: |sin q2| of a 3-RRR elbow (0 folded or stretched), a
        3-RPR leg's length over the link length (0 when the wrist reaches its base joint,
        whose angle is then undefined). (3,), dimensionless."""
        th = self.joint_coordinates(q)
        if self.kind == "RRR":
            return np.abs(np.sin(th[3:]))
        return th[3:] / LINK_M

    def joint_jacobian(self, q) -> np.ndarray:
        """d theta / d q, 6 x 3 (joint order), from the leg Jacobians: v_W = J_leg theta_dot."""
        q, offsets, d = self._legs(q)
        th = self.joint_coordinates(q)
        inv = np.empty((3, 2, 2))  # J_leg^-1 per branch
        if self.kind == "RRR":
            l1, l2 = self.link1_m, self.link2_m
            q1, q2 = th[:3], th[3:]
            c1, s1, c12, s12 = np.cos(q1), np.sin(q1), np.cos(q1 + q2), np.sin(q1 + q2)
            det = l1 * l2 * np.sin(q2)  # zero with the leg stretched or folded (type I)
            # inverse of [[-l1 s1 - l2 s12, -l2 s12], [l1 c1 + l2 c12, l2 c12]]
            inv[:, 0, 0] = l2 * c12 / det
            inv[:, 0, 1] = l2 * s12 / det
            inv[:, 1, 0] = -(l1 * c1 + l2 * c12) / det
            inv[:, 1, 1] = -(l1 * s1 + l2 * s12) / det
        else:
            rho = th[3:]
            u = d / rho[:, None]
            inv[:, 0, 0] = -u[:, 1] / rho  # theta1_dot = n . v_W / rho
            inv[:, 0, 1] = u[:, 0] / rho
            inv[:, 1, 0] = u[:, 0]  # rho_dot = u . v_W
            inv[:, 1, 1] = u[:, 1]
        # dW_i/dq = [I_2 | perp(R p_i)]: v_W = (x_dot, y_dot) + psi_dot perp(R p_i)
        jac = np.empty((6, 3))
        jac[:3, :2], jac[3:, :2] = inv[:, 0, :], inv[:, 1, :]
        jac[:3, 2] = -inv[:, 0, 0] * offsets[:, 1] + inv[:, 0, 1] * offsets[:, 0]
        jac[3:, 2] = -inv[:, 1, 0] * offsets[:, 1] + inv[:, 1, 1] * offsets[:, 0]
        return jac

    # -- screws (Mao appendix C) ------------------------------------------------
    def ars_directions(self, q) -> np.ndarray:
        """Unit force directions of the six ARSs, (6, 2); every ARS passes through its wrist."""
        q, _, d = self._legs(q)
        th = self.joint_coordinates(q)
        if self.kind == "RRR":
            a = th[:3] + th[3:]
            distal = np.column_stack([np.cos(a), np.sin(a)])  # eq. (C-5a): along E_i W_i
            back = -d / np.linalg.norm(d, axis=1)[:, None]  # eq. (C-5b): W_i -> B_i
            return np.vstack([distal, back])
        q1 = th[:3]
        normal = np.column_stack([np.cos(q1 + math.pi / 2), np.sin(q1 + math.pi / 2)])  # eq. (C-7a)
        along = np.column_stack([np.cos(q1), np.sin(q1)])  # eq. (C-7b)
        return np.vstack([normal, along])

    def ars_matrix(self, q, about: str = "platform") -> np.ndarray:
        """Unit ARS columns (f_x, f_y; m_z), 3 x 6 (joint order). ``about`` "platform":
        moments about the platform centre (generalized coordinates); "base": about
        the base origin (Mao's {B} screw coordinates)."""
        q = np.asarray(q, dtype=float)
        e = self.ars_directions(q)
        w = np.vstack([self.wrist_points_m(q)] * 2)
        arm = w - q[:2] if about == "platform" else w
        return np.vstack([e[:, 0], e[:, 1], _cross(arm, e)])

    def reciprocal_products(self, q) -> np.ndarray:
        """S'_j . S_j of each joint (Mao eq. (2-4), (2-8)): m per joint for R joints, 1 for P."""
        q = np.asarray(q, dtype=float)
        e = self.ars_directions(q)
        w = self.wrist_points_m(q)
        th = self.joint_coordinates(q)
        if self.kind == "RRR":
            elbow = self._base + self.link1_m * np.column_stack([np.cos(th[:3]), np.sin(th[:3])])
            # moment of the ARS line about the actuated joint's axis
            return np.concatenate([_cross(w - self._base, e[:3]), _cross(w - elbow, e[3:])])
        return np.concatenate([_cross(w - self._base, e[:3]), np.ones(3)])

    def wrench_intensity_to_motor_torque(self, q, w6: np.ndarray) -> np.ndarray:
        """xi = w (S'.S) / G for the actuated lines (w6 in joint order, length 6)."""
        rp = self.reciprocal_products(q)
        return (np.asarray(w6) * rp / self._ratio6)[list(self.actuated)]

    # -- forward kinematics -----------------------------------------------------
    def pose_from_joints(self, theta6: np.ndarray) -> np.ndarray:
        """Closed-form FK from all six joint coordinates (Mao eq. (A-5)..(A-9))."""
        th = np.asarray(theta6, dtype=float)
        if self.kind == "RRR":
            q1, q2 = th[:3], th[3:]
            w = self._base + self.link1_m * np.column_stack([np.cos(q1), np.sin(q1)])
            w = w + self.link2_m * np.column_stack([np.cos(q1 + q2), np.sin(q1 + q2)])
        else:
            w = self._base + th[3:, None] * np.column_stack([np.cos(th[:3]), np.sin(th[:3])])
        c = w.mean(axis=0)
        x_dir = w[0] - w[2]  # W3 -> W1 is the platform X axis rotated by psi
        psi = math.atan2(x_dir[1], x_dir[0])
        return np.array([c[0], c[1], psi])

    def forward_kinematics(self, phi: np.ndarray, q_guess, lines: Sequence[int] | None = None,
                           tol: float = 1e-13, max_iter: int = 30) -> np.ndarray:
        """Pose from the motor coordinates of the actuated lines (numerical, Gauss-Newton
        from ``q_guess``, which selects the assembly mode of a non-redundant set).
        ``lines``: use only these lines (at least 3, e.g. the healthy ones); ``phi``
        is still the full length-k vector."""
        use = list(range(self.k)) if lines is None else list(lines)
        if len(use) < 3:
            raise MechanismError(f"forward kinematics needs at least 3 lines, got {use}")
        target = np.asarray(phi, dtype=float)[use]
        q = np.array(q_guess, dtype=float)
        for _ in range(max_iter):
            r = self.phi(q)[use] - target
            step = np.linalg.lstsq(self.structure_matrix(q)[:, use].T, r, rcond=None)[0]  # dphi/dq = A^T
            q -= step
            if np.max(np.abs(step)) < tol:
                break
        else:
            raise MechanismError(f"forward kinematics did not converge from {list(q_guess)} (residual {np.max(np.abs(r)):.3g})")
        return q

    def with_actuated(self, actuated: Sequence[int]) -> "ParallelTransmission":
        return replace(self, actuated=tuple(actuated))


def platform_body(mass_kg: float = PLATFORM_MASS_KG, inertia_kgm2: float = PLATFORM_INERTIA_KGM2) -> DiagonalInertia:
    """Rigid platform in the horizontal plane, q = (x, y, psi) of its centre of mass:
    M = diag(m, m, I_zz), no Coriolis terms (a planar body about its own centroid), no
    gravity -- a constant diagonal inertia."""
    if not (mass_kg > 0 and inertia_kgm2 > 0):
        raise MechanismError(f"platform: mass_kg and inertia_kgm2 must be > 0, got {mass_kg}, {inertia_kgm2}")
    return DiagonalInertia((float(mass_kg), float(mass_kg), float(inertia_kgm2)))


def wrench_about_origin_to_generalized(q, wrench_base) -> np.ndarray:
    """(f_x, f_y, m_z about the base origin) -> (f_x, f_y, m_z about the platform centre)."""
    f = np.asarray(wrench_base, dtype=float)
    return np.array([f[0], f[1], f[2] - (q[0] * f[1] - q[1] * f[0])])


# -- conditioning (force-uncertainty configurations, Mao chapter 3) -------------
def conditioning(a_h: np.ndarray, length_m: float = PLATFORM_SIDE_M / math.sqrt(3.0)) -> tuple[float, float, float]:
    """(sigma_min / sigma_max, sigma_min, sigma_max) of a structure (or ARS) matrix subset.

    Why the scaling: A's rows mix N and N*m and its columns mix gear ratios and
    lever arms. The moment row is divided by a characteristic length (platform
    radius) and each column is normalised, so the ratio measures only the geometry
    of the force lines: 0 when they form a pencil (meet in one point or are all
    parallel), the force-uncertainty configurations of Mao section 3.4.
    """
    a = np.array(a_h, dtype=float)
    a[2] /= length_m
    a = a / np.linalg.norm(a, axis=0)
    s = np.linalg.svd(a, compute_uv=False)
    if a.shape[1] < a.shape[0]:
        return 0.0, 0.0, float(s[0])
    return float(s[-1] / s[0]), float(s[-1]), float(s[0])


# Flag below 1/50: there the force lines are close to a pencil and the drive torques
# for a given wrench grow ~1/ratio (the 3-RRR base set on the arc reaches ~1e-4;
# every six- or five-drive set on the paths stays above 0.25).
NEAR_SINGULAR_RATIO = 0.02


@dataclass(frozen=True)
class SingularityReport:
    ratio: np.ndarray  # sigma_min / sigma_max per pose
    flagged: np.ndarray  # ratio below the threshold
    threshold: float
    worst_index: int


def force_uncertainty(transmission: ParallelTransmission, poses, lines: Sequence[int] | None = None,
                      threshold: float = NEAR_SINGULAR_RATIO) -> SingularityReport:
    """Conditioning of A_H (H = ``lines`` of the transmission, default all) along poses;
    poses with sigma_min / sigma_max < threshold are flagged near-singular."""
    cols = list(range(transmission.k)) if lines is None else list(lines)
    ratio = np.array([conditioning(transmission.structure_matrix(q)[:, cols], transmission.platform_radius_m)[0] for q in poses])
    return SingularityReport(ratio=ratio, flagged=ratio < threshold, threshold=threshold, worst_index=int(np.argmin(ratio)))


# -- allocation reference (static balance) ----------------------------------------
def allocate_min_norm(a: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Moore-Penrose minimum-norm solution of A xi = tau (may reverse sign)."""
    return np.linalg.pinv(a) @ tau


def _polish(a: np.ndarray, tau: np.ndarray, xi: np.ndarray) -> np.ndarray:
    # LP/QP solvers meet equalities to ~1e-9 absolute; one min-norm correction step
    # brings the static-balance residual to round-off without touching the signs.
    return xi + np.linalg.pinv(a) @ (tau - a @ xi)


def allocate_sign_constrained(a: np.ndarray, tau: np.ndarray, senses: Sequence[int], margin_nm: float | np.ndarray,
                              xi_max_nm: float | np.ndarray | None = None, method: str = "lp") -> np.ndarray | None:
    """xi with A xi = tau and s_i xi_i >= margin_i (least total |xi| for "lp", least
    ||xi||^2 for "qp" via cvxpy). None when infeasible."""
    s = np.asarray(senses, dtype=float)
    k = a.shape[1]
    margin = np.broadcast_to(np.asarray(margin_nm, dtype=float), (k,))
    upper = np.full(k, np.inf) if xi_max_nm is None else np.broadcast_to(np.asarray(xi_max_nm, dtype=float), (k,))
    if method == "lp":
        from scipy.optimize import linprog

        # substitute y = s * xi: minimise sum y, A diag(s) y = tau, margin <= y <= xi_max
        res = linprog(np.ones(k), A_eq=a * s, b_eq=tau, bounds=list(zip(margin, upper)), method="highs")
        if res.status != 0:
            return None
        xi = s * res.x
    elif method == "qp":
        import cvxpy as cp

        x = cp.Variable(k)
        cons = [a @ x == tau, cp.multiply(s, x) >= margin]
        if xi_max_nm is not None:
            cons.append(cp.abs(x) <= upper)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(x)), cons)
        prob.solve(solver=cp.CLARABEL)
        if prob.status not in ("optimal", "optimal_inaccurate"):
            return None
        xi = np.asarray(x.value)
    else:
        raise ValueError(f"method = {method!r}: expected 'lp' or 'qp'")
    return _polish(a, tau, xi)


class SignConstrainedQP:
    """Reference allocator for repeated solves: min ||xi||^2 s.t. A xi = tau,
    s_i xi_i >= margin, |xi_i| <= xi_max, written once in cvxpy with parameters (DPP).
    Why a QP: its solution is continuous in (A, tau), so a trajectory gets smooth
    torques (an LP jumps between vertices and excites the rotor-mesh modes)."""

    def __init__(self, k: int, senses: Sequence[int], margin_nm: float, xi_max_nm: float):
        import cvxpy as cp

        self._a = cp.Parameter((3, k))
        self._tau = cp.Parameter(3)
        self._x = cp.Variable(k)
        s = np.asarray(senses, dtype=float)
        cons = [self._a @ self._x == self._tau, cp.multiply(s, self._x) >= margin_nm, cp.abs(self._x) <= xi_max_nm]
        self._prob = cp.Problem(cp.Minimize(cp.sum_squares(self._x)), cons)

    def __call__(self, a: np.ndarray, tau: np.ndarray) -> np.ndarray | None:
        import cvxpy as cp

        self._a.value, self._tau.value = a, tau
        self._prob.solve(solver=cp.CLARABEL)
        if self._prob.status not in ("optimal", "optimal_inaccurate"):
            return None
        return _polish(a, tau, np.asarray(self._x.value))


def sign_changes(values: np.ndarray) -> np.ndarray:
    """Number of sign reversals along axis 0 (exact zeros are skipped)."""
    v = np.asarray(values, dtype=float)
    out = []
    for col in v.reshape(len(v), -1).T:
        nz = np.sign(col[col != 0.0])
        out.append(int(np.count_nonzero(nz[1:] != nz[:-1])))
    return np.array(out)


@dataclass(frozen=True)
class PatternResult:
    senses: tuple[int, ...]
    feasible: bool
    margin_nm: float  # largest uniform s_i xi_i margin over the whole trajectory within xi_max

    @property
    def label(self) -> str:
        return "".join("+" if s > 0 else "-" for s in self.senses)


def _block_equalities(a_stack: np.ndarray, senses: np.ndarray, extra_cols: int):
    """Sparse block-diagonal [A_1 S, ..., A_m S | 0] for m independent points (y = S xi)."""
    from scipy.sparse import coo_matrix

    m, n, k = a_stack.shape
    rows = np.broadcast_to((np.arange(m)[:, None, None] * n + np.arange(n)[None, :, None]), (m, n, k))
    cols = np.broadcast_to((np.arange(m)[:, None, None] * k + np.arange(k)[None, None, :]), (m, n, k))
    data = (a_stack * senses).ravel()
    return coo_matrix((data, (rows.ravel(), cols.ravel())), shape=(m * n, m * k + extra_cols)).tocsr()


def pattern_margin(a_list: Sequence[np.ndarray], tau_list: Sequence[np.ndarray], senses: Sequence[int],
                   xi_max_nm: float | np.ndarray) -> float:
    """max t s.t. A_p xi_p = tau_p, t <= s_i xi_ip, |xi_ip| <= xi_max at every point p
    (one sparse LP). ``xi_max_nm``: a scalar or one bound per point and line, (m, k).
    Returns -inf when the equalities cannot be met within xi_max."""
    from scipy.optimize import linprog
    from scipy.sparse import coo_matrix

    s = np.asarray(senses, dtype=float)
    a_stack = np.asarray(a_list, dtype=float)
    m, _, k = a_stack.shape
    nv = m * k
    a_eq = _block_equalities(a_stack, s, 1)
    r = np.arange(nv)
    a_ub = coo_matrix((np.r_[-np.ones(nv), np.ones(nv)], (np.r_[r, r], np.r_[r, np.full(nv, nv)])), shape=(nv, nv + 1))
    c = np.zeros(nv + 1)
    c[-1] = -1.0
    ub = np.broadcast_to(np.asarray(xi_max_nm, dtype=float), (m, k)).ravel()
    bounds = np.column_stack([-np.r_[ub, ub.max()], np.r_[ub, ub.max()]])
    res = linprog(c, A_ub=a_ub.tocsr(), b_ub=np.zeros(nv), A_eq=a_eq, b_eq=np.ravel(tau_list),
                  bounds=bounds, method="highs")  # fmt: skip
    return float(res.x[-1]) if res.status == 0 else -math.inf


def allocate_path_sign_constrained(a_list: Sequence[np.ndarray], tau_list: Sequence[np.ndarray], senses: Sequence[int],
                                   margin_nm: float, xi_max_nm: float) -> np.ndarray | None:
    """allocate_sign_constrained ("lp") for every point of a trajectory in one sparse LP
    (the points are independent, so this is the same per-point optimum, much faster).
    Returns (m, k) torques or None when some point is infeasible."""
    from scipy.optimize import linprog

    s = np.asarray(senses, dtype=float)
    a_stack = np.asarray(a_list, dtype=float)
    m, _, k = a_stack.shape
    res = linprog(np.ones(m * k), A_eq=_block_equalities(a_stack, s, 0), b_eq=np.ravel(tau_list),
                  bounds=(margin_nm, xi_max_nm), method="highs")  # fmt: skip
    if res.status != 0:
        return None
    xi = s * res.x.reshape(m, k)
    return np.array([_polish(a, t, x) for a, t, x in zip(a_stack, tau_list, xi)])


def feasible_sign_patterns(transmission: ParallelTransmission, poses, wrenches, xi_max_nm: float,
                           min_margin_nm: float = 0.0, screen_points: int = 9) -> list[PatternResult]:
    """Every sign pattern of the k lines with its best uniform preload margin over a
    trajectory (poses, generalized wrenches tau = A xi to be produced). A pattern is
    feasible when that margin is > min_margin_nm. Patterns failing on a few screening
    points are rejected without the full-trajectory LP."""
    a_list = [transmission.structure_matrix(q) for q in poses]
    tau_list = [np.asarray(t, dtype=float) for t in wrenches]
    idx = np.unique(np.linspace(0, len(a_list) - 1, screen_points).astype(int))
    results = []
    for senses in itertools.product((1, -1), repeat=transmission.k):
        t = pattern_margin([a_list[i] for i in idx], [tau_list[i] for i in idx], senses, xi_max_nm)
        if t > min_margin_nm:
            t = pattern_margin(a_list, tau_list, senses, xi_max_nm)
        results.append(PatternResult(senses=tuple(senses), feasible=bool(t > min_margin_nm), margin_nm=t))
    return results


@dataclass(frozen=True)
class FailureCase:
    failed: int  # line index that dropped out
    margin_nm: float  # best uniform margin with the remaining lines' current senses
    feasible_patterns: tuple[str, ...] | None  # all feasible patterns of the five (None: not searched)
    conditioning_min: float  # worst sigma_min / sigma_max of A_H along the path


def single_failure_feasibility(transmission: ParallelTransmission, poses, wrenches, senses: Sequence[int],
                               xi_max_nm: float, search_patterns: bool = False) -> list[FailureCase]:
    """For each single drive failure: can the remaining k - 1 lines (degree of redundancy
    k - 1 - 3) still hold their signs over the path, and how well conditioned is A_H."""
    a_list = [transmission.structure_matrix(q) for q in poses]
    out = []
    for j in range(transmission.k):
        keep = [i for i in range(transmission.k) if i != j]
        kept = [a[:, keep] for a in a_list]
        margin = pattern_margin(kept, wrenches, [senses[i] for i in keep], xi_max_nm)
        patterns = None
        if search_patterns:
            sub = transmission.with_actuated([transmission.actuated[i] for i in keep])
            patterns = tuple(r.label for r in feasible_sign_patterns(sub, poses, wrenches, xi_max_nm, 1e-6) if r.feasible)
        cond = min(conditioning(a, transmission.platform_radius_m)[0] for a in kept)
        out.append(FailureCase(failed=j, margin_nm=margin, feasible_patterns=patterns, conditioning_min=cond))
    return out


# -- mechanisms ----------------------------------------------------------------------
# Drive line for these machines: a larger servo than SERVO_LINE (0.6 N*m-class joint
# loads through 50:1), stiffer first stage; same 0.05 rad motor-side clearance.
def parallel_line(name: str, preload_sense: int) -> TransmissionLine:
    from .builtins import SERVO_LINE, _mesh_damping  # lazy: builtins imports this module

    return replace(
        SERVO_LINE, name=name, preload_sense=preload_sense, stiffness_nm_per_rad=20.0,
        rotor_inertia_kgm2=5.0e-5, damping_nms_per_rad=_mesh_damping(20.0, 5.0e-5),
        rated_torque_nm=1.0, max_torque_nm=3.0,
    )  # fmt: skip


# Default preload senses (joint order b1 b2 b3 s1 s2 s3), chosen with
# feasible_sign_patterns as the pattern feasible on circle, spiral and arc with the
# largest worst-case margin (see tests/test_parallel.py for the report).
DEFAULT_SENSES = {"RRR": (-1, -1, 1, -1, 1, 1), "RPR": (-1, 1, -1, 1, -1, -1)}


def parallel_mechanism(kind: str, actuated: Sequence[int] = ALL_SIX, senses: Sequence[int] | None = None,
                       elbow: tuple[int, int, int] = DEFAULT_ELBOW, name: str | None = None):
    from .model import Mechanism

    tr = ParallelTransmission(kind=kind, elbow=elbow, actuated=tuple(actuated))
    redundant = len(tr.actuated) > 3
    if senses is None:
        senses = [DEFAULT_SENSES[kind][j] for j in tr.actuated] if redundant else [0] * len(tr.actuated)
    lines = tuple(parallel_line(JOINT_NAMES[j], int(s)) for j, s in zip(tr.actuated, senses))
    label = {ALL_SIX: "", BASE_ONLY: "-base", SECOND_ONLY: "-second"}.get(tr.actuated, "")
    return Mechanism(
        name=name or f"{kind.lower()}3{label}",
        transmission=tr,
        body=platform_body(),
        lines=lines,
        joint_names=("x", "y", "psi"),
        substep_s=1.0e-4,
        source=f"Mao (2012) 3-{kind} planar PM, base 0.6 m, platform 0.3 m"
        + (", links 0.3 m" if kind == "RRR" else ", prismatic stroke 0..0.6 m (section 3.3.2)")
        + f"; actuated joints {[JOINT_NAMES[j] for j in tr.actuated]}",
    )


def rrr3():
    return parallel_mechanism("RRR")


def rrr3_base():
    return parallel_mechanism("RRR", BASE_ONLY)


def rrr3_second():
    return parallel_mechanism("RRR", SECOND_ONLY)


def rpr3():
    return parallel_mechanism("RPR")


def rpr3_base():
    return parallel_mechanism("RPR", BASE_ONLY)


def rpr3_second():
    return parallel_mechanism("RPR", SECOND_ONLY)
