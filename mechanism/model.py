"""Frozen mechanism descriptions (the "mjModel" of the project).

A :class:`Mechanism` is immutable data: generalized coordinates q (n), transmission
lines (k), the ideal transmission phi = h(q) with its structure matrix
A(q) = (dh/dq)^T (n x k, so that tau = A(q) xi), the rigid-body model
M(q) q'' + c(q, q') + g(q) = tau, and per line the drive-train parameters.
Simulation state lives elsewhere (plant.PlantState); the supervisor keeps its
own copy of a description (possibly with parameter errors).

Sign and unit conventions
-------------------------
* q in rad (revolute joints), phi in motor-shaft rad, xi in motor N*m.
* A[j, i] = d phi_i / d q_j: motor radians per joint radian of line i.
* Deflection of line i: delta_i = phi_i - h_i(q), motor-side rad.
* ``clearance_rad`` is the *total* circumferential backlash of the line referred
  to the motor shaft, split symmetrically: the mesh carries no torque while
  |delta_i| < clearance_rad / 2 (dead-zone model, Nordin & Gutman).
* ``preload_sense`` s_i: +1 or -1 for a unidirectional drive that must keep
  s_i * xi_i > 0 at all times (its mesh never reverses); 0 for a bidirectional
  drive (a non-redundant baseline or a degraded configuration).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from fractions import Fraction
from functools import cached_property
from typing import Protocol, Sequence

import numpy as np


class MechanismError(ValueError):
    """A mechanism description is inconsistent; the message names the field."""


def _positive(owner: str, name: str, value: float, allow_zero: bool = False) -> float:
    value = float(value)
    ok = value >= 0.0 if allow_zero else value > 0.0
    if not math.isfinite(value) or not ok:
        need = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise MechanismError(f"{owner}.{name} = {value!r}: expected {need}")
    return value


@dataclass(frozen=True)
class TransmissionLine:
    """One drive train: motor -> gears (with backlash) -> joints.

    Units are in the names. Clearance, stiffness, damping and friction are all
    referred to the motor shaft.
    """

    name: str
    preload_sense: int = 1
    clearance_rad: float = 0.05
    stiffness_nm_per_rad: float = 5.0
    damping_nms_per_rad: float = 1.5e-3
    rotor_inertia_kgm2: float = 1.0e-5
    viscous_friction_nms_per_rad: float = 1.0e-5
    coulomb_friction_nm: float = 1.0e-3
    encoder_counts_per_rev: int = 16384
    rated_torque_nm: float = 0.1
    max_torque_nm: float = 0.3

    def __post_init__(self) -> None:
        owner = f"line {self.name!r}"
        if self.preload_sense not in (-1, 0, 1):
            raise MechanismError(f"{owner}.preload_sense = {self.preload_sense!r}: expected -1, 0 or +1")
        _positive(owner, "clearance_rad", self.clearance_rad, allow_zero=True)
        _positive(owner, "stiffness_nm_per_rad", self.stiffness_nm_per_rad)
        _positive(owner, "damping_nms_per_rad", self.damping_nms_per_rad, allow_zero=True)
        _positive(owner, "rotor_inertia_kgm2", self.rotor_inertia_kgm2)
        _positive(owner, "viscous_friction_nms_per_rad", self.viscous_friction_nms_per_rad, allow_zero=True)
        _positive(owner, "coulomb_friction_nm", self.coulomb_friction_nm, allow_zero=True)
        _positive(owner, "rated_torque_nm", self.rated_torque_nm)
        _positive(owner, "max_torque_nm", self.max_torque_nm)
        if int(self.encoder_counts_per_rev) != self.encoder_counts_per_rev or self.encoder_counts_per_rev < 1:
            raise MechanismError(f"{owner}.encoder_counts_per_rev = {self.encoder_counts_per_rev!r}: expected a positive integer")

    @property
    def unidirectional(self) -> bool:
        return self.preload_sense != 0


class Transmission(Protocol):
    """Ideal (rigid, backlash-free) transmission phi = h(q)."""

    n: int
    k: int

    def phi(self, q: np.ndarray) -> np.ndarray: ...

    def structure_matrix(self, q: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class LinearTransmission:
    """Geared serial mechanisms: phi = A^T q with a constant structure matrix A."""

    matrix: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        a = np.asarray(self.matrix, dtype=float)
        if a.ndim != 2 or a.size == 0:
            raise MechanismError(f"transmission.matrix: expected a non-empty n x k matrix, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise MechanismError("transmission.matrix: entries must be finite numbers")
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_at", np.ascontiguousarray(a.T))

    @property
    def n(self) -> int:
        return self._a.shape[0]

    @property
    def k(self) -> int:
        return self._a.shape[1]

    def phi(self, q: np.ndarray) -> np.ndarray:
        return self._at @ q

    def structure_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        return self._a


class RigidBody(Protocol):
    """Mechanism dynamics M(q) q'' + bias(q, q') = tau (bias = Coriolis + gravity)."""

    n: int

    def mass_matrix(self, q: np.ndarray) -> np.ndarray: ...

    def bias_nm(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...

    def potential_energy_j(self, q: np.ndarray) -> float: ...


@dataclass(frozen=True)
class DiagonalInertia:
    """Decoupled joints with constant inertia (gear followers, wrists near their home pose)."""

    inertia_kgm2: tuple[float, ...]

    def __post_init__(self) -> None:
        for j, value in enumerate(self.inertia_kgm2):
            _positive("body", f"inertia_kgm2[{j}]", value)
        object.__setattr__(self, "_m", np.diag(np.asarray(self.inertia_kgm2, dtype=float)))
        object.__setattr__(self, "_zero", np.zeros(len(self.inertia_kgm2)))

    @property
    def n(self) -> int:
        return len(self.inertia_kgm2)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return self._m

    def bias_nm(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return self._zero

    def potential_energy_j(self, q: np.ndarray) -> float:
        return 0.0


@dataclass(frozen=True)
class Planar2R:
    """Planar two-link revolute arm (the equivalent open-loop chain of Chen section 6.2).

    Inertia parameters in the standard lumped form, with q2 the relative elbow angle:
    M11 = alpha + 2 beta cos q2, M12 = delta + beta cos q2, M22 = delta, where
    alpha = I1 + I2 + m1 lc1^2 + m2 (a1^2 + lc2^2), beta = m2 a1 lc2, delta = I2 + m2 lc2^2.
    ``gravity_mps2`` acts along -y of the arm's plane (0 for a horizontal arm);
    ``m1_lc1_kgm`` and ``m2_lc2_kgm`` are the first mass moments used for gravity.
    """

    a1_m: float
    a2_m: float
    alpha_kgm2: float
    beta_kgm2: float
    delta_kgm2: float
    gravity_mps2: float = 0.0
    m1_lc1_kgm: float = 0.0
    m2_lc2_kgm: float = 0.0
    m2_kg: float = 0.0

    def __post_init__(self) -> None:
        _positive("body", "a1_m", self.a1_m)
        _positive("body", "a2_m", self.a2_m)
        _positive("body", "delta_kgm2", self.delta_kgm2)
        _positive("body", "beta_kgm2", self.beta_kgm2, allow_zero=True)
        # M(q) must be positive definite for every q2: det = alpha delta - delta^2 - beta^2 cos^2 > 0.
        if self.alpha_kgm2 * self.delta_kgm2 - self.delta_kgm2**2 - self.beta_kgm2**2 <= 0.0:
            raise MechanismError(
                "body.alpha_kgm2: expected alpha*delta - delta^2 - beta^2 > 0 "
                f"(positive-definite mass matrix), got alpha={self.alpha_kgm2}, beta={self.beta_kgm2}, delta={self.delta_kgm2}"
            )

    n = 2

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        c2 = math.cos(q[1])
        m12 = self.delta_kgm2 + self.beta_kgm2 * c2
        return np.array([[self.alpha_kgm2 + 2.0 * self.beta_kgm2 * c2, m12], [m12, self.delta_kgm2]])

    def bias_nm(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        h = self.beta_kgm2 * math.sin(q[1])
        c = (-h * (2.0 * qd[0] * qd[1] + qd[1] * qd[1]), h * qd[0] * qd[0])
        if self.gravity_mps2 == 0.0:
            return np.array(c)
        g = self.gravity_mps2
        c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
        g1 = g * ((self.m1_lc1_kgm + self.m2_kg * self.a1_m) * c1 + self.m2_lc2_kgm * c12)
        g2 = g * self.m2_lc2_kgm * c12
        return np.array((c[0] + g1, c[1] + g2))

    def potential_energy_j(self, q: np.ndarray) -> float:
        if self.gravity_mps2 == 0.0:
            return 0.0
        s1, s12 = math.sin(q[0]), math.sin(q[0] + q[1])
        return self.gravity_mps2 * ((self.m1_lc1_kgm + self.m2_kg * self.a1_m) * s1 + self.m2_lc2_kgm * s12)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """End-effector (x, y) Jacobian of the 2R arm."""
        s1, c1 = math.sin(q[0]), math.cos(q[0])
        s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
        return np.array(
            [[-self.a1_m * s1 - self.a2_m * s12, -self.a2_m * s12], [self.a1_m * c1 + self.a2_m * c12, self.a2_m * c12]]
        )


@dataclass(frozen=True)
class Mechanism:
    """An immutable mechanism: transmission, rigid body, lines, integrator step.

    ``substep_s`` is the fixed step of the plant integrator for this mechanism
    (chosen so that the stiffest mesh mode is resolved; see plant.dynamics).
    """

    name: str
    transmission: LinearTransmission
    body: RigidBody
    lines: tuple[TransmissionLine, ...]
    joint_names: tuple[str, ...] = ()
    substep_s: float = 1.0e-4
    source: str = ""

    def __post_init__(self) -> None:
        if not self.lines:
            raise MechanismError(f"mechanism {self.name!r}.lines: expected at least one transmission line")
        object.__setattr__(self, "lines", tuple(self.lines))
        n, k = self.transmission.n, self.transmission.k
        if self.body.n != n:
            raise MechanismError(
                f"mechanism {self.name!r}.body: has {self.body.n} coordinates but the structure matrix has n = {n} rows"
            )
        if len(self.lines) != k:
            raise MechanismError(
                f"mechanism {self.name!r}.lines: {len(self.lines)} lines but the structure matrix has k = {k} columns"
            )
        names = [line.name for line in self.lines]
        if len(set(names)) != len(names):
            raise MechanismError(f"mechanism {self.name!r}.lines: line names must be unique, got {names}")
        if not self.joint_names:
            object.__setattr__(self, "joint_names", tuple(f"q{j + 1}" for j in range(n)))
        elif len(self.joint_names) != n:
            raise MechanismError(f"mechanism {self.name!r}.joint_names: expected {n} names, got {len(self.joint_names)}")
        _positive(f"mechanism {self.name!r}", "substep_s", self.substep_s)
        a = self.transmission.structure_matrix(np.zeros(n))
        for i, col in enumerate(a.T):
            if not np.any(col):
                raise MechanismError(f"mechanism {self.name!r}.lines[{i}] ({names[i]!r}): its structure-matrix column is all zero")

    @property
    def n(self) -> int:
        return self.transmission.n

    @property
    def k(self) -> int:
        return self.transmission.k

    @property
    def redundancy(self) -> int:
        """Degree of actuation redundancy k - n."""
        return self.k - self.n

    def structure_matrix(self, q: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        q = np.zeros(self.n) if q is None else np.asarray(q, dtype=float)
        return self.transmission.structure_matrix(q)

    def phi(self, q: np.ndarray) -> np.ndarray:
        return self.transmission.phi(np.asarray(q, dtype=float))

    def structure_and_phi(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A(q), h(q)) together: one compiled call for a parallel machine."""
        q = np.asarray(q, dtype=float)
        both = getattr(self.transmission, "structure_and_phi", None)
        if both is not None:
            return both(q)
        return self.transmission.structure_matrix(q), self.transmission.phi(q)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return self.body.mass_matrix(np.asarray(q, dtype=float))

    def bias_nm(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return self.body.bias_nm(np.asarray(q, dtype=float), np.asarray(qd, dtype=float))

    def reflected_mass_matrix(self, q: np.ndarray, a: np.ndarray | None = None) -> np.ndarray:
        """Rigid-limit inertia M(q) + A J_m A^T (rotor inertias seen at the joints);
        ``a``: A(q) when the caller has it already."""
        if isinstance(self.transmission, LinearTransmission):
            return self.mass_matrix(q) + self.constant_rotor_inertia_kgm2
        a = self.structure_matrix(q) if a is None else a
        return self.mass_matrix(q) + (a * self.rotor_inertias_kgm2) @ a.T

    @cached_property
    def constant_rotor_inertia_kgm2(self) -> np.ndarray:
        """A J_m A^T of a linear transmission (pose independent), built once."""
        a = self.structure_matrix()
        return (a * self.rotor_inertias_kgm2) @ a.T

    def reflected_bias_nm(self, q: np.ndarray, qd: np.ndarray, step: float = 1e-6) -> np.ndarray:
        """Rigid-limit bias of :meth:`reflected_mass_matrix`: body bias plus the Coriolis
        terms of the rotor inertia seen through a pose-dependent A(q),
        c_r = (dM_r/dt) qd - 1/2 d/dq (qd^T M_r qd), by central differences (zero for a
        linear transmission, whose M_r is constant)."""
        return self.reflected_model(q, qd, step)[2]

    def reflected_model(self, q: np.ndarray, qd: np.ndarray, step: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A(q), :meth:`reflected_mass_matrix`, :meth:`reflected_bias_nm`) at (q, qd)
        together, as a control cycle needs them: for a parallel machine the rotors' share
        of all three is one compiled call (``rotor_terms``)."""
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        m, bias = self.mass_matrix(q), self.bias_nm(q, qd)
        if isinstance(self.transmission, LinearTransmission):
            return self.transmission.structure_matrix(q), m + self.constant_rotor_inertia_kgm2, bias
        compiled = getattr(self.transmission, "rotor_terms", None)
        if compiled is not None:
            a, m_r, c_r = compiled(q, qd, self.rotor_inertias_kgm2, step)
            return a, m + m_r, bias + c_r
        a = self.structure_matrix(q)
        return a, m + (a * self.rotor_inertias_kgm2) @ a.T, bias + self.rotor_coriolis_reference_nm(q, qd, step)

    def rotor_coriolis_reference_nm(self, q: np.ndarray, qd: np.ndarray, step: float = 1e-6) -> np.ndarray:
        """The rotor Coriolis terms of :meth:`reflected_bias_nm` in numpy (the reference)."""
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        jm = self.rotor_inertias_kgm2
        c = np.zeros(self.n)
        for j in range(self.n):
            dq = np.zeros(self.n)
            dq[j] = step
            a_p, a_m = self.structure_matrix(q + dq), self.structure_matrix(q - dq)
            d_mr = ((a_p * jm) @ a_p.T - (a_m * jm) @ a_m.T) / (2 * step)
            c += qd[j] * (d_mr @ qd)
            c[j] -= 0.5 * qd @ d_mr @ qd
        return c

    def motor_rates(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """(phid, phidd): motor speeds and accelerations of the joint motion (q, qd, qdd),
        phid = A^T qd and phidd = A^T qdd + (dA/dt)^T qd (the second term by a central
        difference along qd; zero for a linear transmission). One compiled call for a
        parallel machine; ``motor_rates_reference`` is the numpy version."""
        if isinstance(self.transmission, LinearTransmission):
            a = self.transmission.structure_matrix()
            return a.T @ np.asarray(qd, float), a.T @ np.asarray(qdd, float)
        compiled = getattr(self.transmission, "motor_rates", None)
        if compiled is not None:
            return compiled(q, qd, qdd, step)
        return self.motor_rates_reference(q, qd, qdd, step)

    def motor_rates_reference(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`motor_rates` in numpy (the reference)."""
        q, qd, qdd = (np.asarray(v, dtype=float) for v in (q, qd, qdd))
        a = self.structure_matrix(q)
        a_p, a_m = self.structure_matrix(q + step * qd), self.structure_matrix(q - step * qd)
        return a.T @ qd, a.T @ qdd + ((a_p - a_m).T @ qd) / (2.0 * step)

    def pose_from_motor_angles(self, target: np.ndarray, use: np.ndarray, q_guess: np.ndarray, steps: int) -> np.ndarray:
        """The joint pose whose motor angles h(q) of the lines with ``use`` fit ``target``
        (rad, per line) in least squares: ``steps`` Gauss-Newton steps from ``q_guess`` on the
        normal equations (one step is exact for a linear transmission). Raises MechanismError
        out of the model's reach, numpy.linalg.LinAlgError when the lines do not span the
        joints. One compiled call for a parallel machine; the numpy version is
        ``pose_from_motor_angles_reference``."""
        compiled = getattr(self.transmission, "pose_from_motor_angles", None)
        if compiled is not None:
            return compiled(target, use, q_guess, steps)
        return self.pose_from_motor_angles_reference(target, use, q_guess, steps)

    def pose_from_motor_angles_reference(self, target: np.ndarray, use: np.ndarray, q_guess: np.ndarray, steps: int) -> np.ndarray:
        """:meth:`pose_from_motor_angles` in numpy (the reference)."""
        q = np.array(q_guess, dtype=float)
        target = np.asarray(target, dtype=float)[use]
        for _ in range(steps):
            a, h = self.structure_and_phi(q)
            a = a[:, use]
            q += np.linalg.solve(a @ a.T, a @ (target - h[use]))
        return q

    @cached_property
    def rotor_inertias_kgm2(self) -> np.ndarray:
        """J_m per line (kg m^2), built once: the reflected inertia needs it every cycle."""
        return self.array("rotor_inertia_kgm2")

    def array(self, field_name: str) -> np.ndarray:
        """Per-line parameter as an array, e.g. ``mech.array('clearance_rad')``."""
        return np.array([getattr(line, field_name) for line in self.lines], dtype=float)

    def gear_ratio(self, line: int) -> float:
        """Overall reduction of a line: largest |d phi_i / d q_j| at q = 0."""
        return float(np.max(np.abs(self.structure_matrix()[:, line])))

    def with_lines(self, **changes) -> "Mechanism":
        """Copy with the same change applied to every line (e.g. clearance_rad=0)."""
        return replace(self, lines=tuple(replace(line, **changes) for line in self.lines))

    def with_line(self, index: int, **changes) -> "Mechanism":
        lines = list(self.lines)
        lines[index] = replace(lines[index], **changes)
        return replace(self, lines=tuple(lines))

    def subset(self, lines: Sequence[int], name: str | None = None) -> "Mechanism":
        """The mechanism driven by a subset of its lines (e.g. a non-redundant baseline)."""
        a = self.structure_matrix()
        cols = list(lines)
        matrix = tuple(tuple(float(v) for v in row) for row in a[:, cols])
        return replace(
            self,
            name=name or f"{self.name}[{','.join(str(c) for c in cols)}]",
            transmission=LinearTransmission(matrix),
            lines=tuple(self.lines[c] for c in cols),
        )


def structure_matrix_from_stages(
    n: int, first_joint: int, stages: Sequence[Sequence[Sequence[float]]], where: str = "line"
) -> np.ndarray:
    """Structure-matrix column of one transmission line from its tooth numbers (Chen eq. (7)-(10)).

    ``first_joint`` (0-based) is the joint axis the motor sits on. ``stages[m]``
    lists the gear pairs [N_a, N_b] met between joint first_joint+m-1 and joint
    first_joint+m (stage 0: motor to the first joint); each pair contributes the
    ratio r = N_a / N_b, negative teeth encode a sense reversal (external mesh).
    Entry j of the column is the product of all ratios up to joint j (eq. (8)):
    a_{j+1,k} = a_{j,k} (b_{j+1,j})_k; joints beyond the line get 0.
    """
    if not 0 <= first_joint < n:
        raise MechanismError(f"{where}.first_joint = {first_joint + 1}: expected 1..{n}")
    if not stages or first_joint + len(stages) > n:
        raise MechanismError(f"{where}.stages: expected 1..{n - first_joint} stages from joint {first_joint + 1}, got {len(stages)}")
    col = np.zeros(n)
    ratio = Fraction(1)  # exact tooth-number arithmetic: 96/15 * 96/15 is 40.96, not 40.96000000000001
    for m, stage in enumerate(stages):
        if not stage:
            raise MechanismError(f"{where}.stages[{m}]: expected at least one gear pair [N_driving, N_driven]")
        for pair in stage:
            if len(pair) != 2 or any(not isinstance(t, (int, float)) or t == 0 for t in pair):
                raise MechanismError(f"{where}.stages[{m}]: gear pair {pair!r} must be two non-zero tooth numbers [N_a, N_b]")
            ratio *= Fraction(pair[0]) / Fraction(pair[1])
        col[first_joint + m] = float(ratio)
    return col
