"""Plant dynamics: motor rotors -> meshes with backlash -> mechanism (the "mjData" side).

Equations (per transmission line i, structure matrix A(q) = (dh/dq)^T):

    delta_i  = phi_i - h_i(q)                      mesh deflection, motor-side rad
    f_i      = deadzone(delta_i, b_i) k_i + c_i d(delta_i)/dt   (0 while |delta_i| < b_i / 2)
    J_m,i phi_i'' = xi_i - f_i - v_i phi_i' - F_c,i tanh(phi_i' / w_i)
    M(q) q'' + c(q, q') + g(q) = A(q) f + tau_ext

The contact force is one-sided (teeth push, they never pull): in contact on the
positive flank f >= 0, on the negative flank f <= 0.

Integrator: fixed-step velocity Verlet (kick-drift-kick) at ``Mechanism.substep_s``.
Why: the stiff part of this system is the conservative mesh spring; Verlet is
symplectic, second order and explicit, so energy does not drift (it oscillates
at O((w dt)^2)) and stiff contact stays stable for w dt < 2 on the stiffest
mesh mode, which the built-in step keeps below 0.1. Velocity-dependent terms
(damping, friction, Coriolis) are evaluated with the latest velocity, which is
stable for c dt < 4 on the mesh damping. With a pose-dependent A(q) both grow
near a folded or short leg (the mesh seen by the light platform through large
A), so :meth:`Plant.substeps_for` gives each period more (equal) sub-steps there.
It is deterministic: pure float arithmetic in a fixed order, the sub-step count
a function of the pose at the period's start, no random numbers (sensor noise
lives in plant.sensors with its own seed).

Two implementations of :meth:`Plant.step`: this numpy code is the reference and
covers every mechanism; ``plant.kernel`` is a numba-compiled copy of the same
scheme for constant-A transmissions with a diagonal or planar-2R body and for the
3-RRR / 3-RPR parallel machines (``kernel_covers``), picked automatically (``Plant(..., kernel="reference")`` or the environment variable
``HIL_PLANT_KERNEL=reference`` forces the reference).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from redundant_hil.mechanism import DiagonalInertia, LinearTransmission, Mechanism, MechanismError, Planar2R
from redundant_hil.mechanism.body_terms import pack_body

# "reference" forces the numpy path everywhere; anything else (or unset) = automatic.
KERNEL_ENV = "HIL_PLANT_KERNEL"

# Stability of this Verlet scheme on x'' = -w^2 x - c x' (damping taken at the latest
# velocity): c h < 4 and w h < ~1.8 (scanned numerically). A step is kept at half of each.
MAX_DAMPING_RATE_STEP = 2.0  # h * largest eigenvalue of M^-1 C (mesh damping, both sides)
MAX_MODE_FREQUENCY_STEP = 1.0  # h * largest mesh-mode angular frequency


@dataclass
class PlantState:
    """Mutable simulation state of one plant (separate from the frozen Mechanism)."""

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    phi: np.ndarray
    phid: np.ndarray
    mesh_torque_nm: np.ndarray
    contact_side: np.ndarray  # +1 / -1 flank in contact, 0 inside the gap
    contact_losses: np.ndarray
    contact_regains: np.ndarray
    mesh_reversals: np.ndarray  # flank changes +1 <-> -1 (the backlash events)
    time_out_of_contact_s: np.ndarray
    last_flank: np.ndarray  # flank of the most recent contact, for counting reversals

    def copy(self) -> "PlantState":
        return PlantState(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()})

    @property
    def in_contact(self) -> np.ndarray:
        return self.contact_side != 0


class Plant:
    """Integrates a :class:`mechanism.Mechanism` with gear clearances.

    Inputs: motor torques xi (k, N m), external joint load tau_ext (n, N m).
    Outputs: the state (q, phi, velocities), mesh torques and contact statistics.
    """

    def __init__(self, mechanism: Mechanism, substep_s: float | None = None, kernel: str | None = None):
        """``kernel``: None = automatic (compiled when the mechanism is covered, unless
        $HIL_PLANT_KERNEL=reference), "reference" = numpy, "numba" = compiled or an error."""
        self.mechanism = mechanism
        self.substep_s = float(substep_s or mechanism.substep_s)
        m = mechanism
        self.n, self.k = m.n, m.k
        self._half_gap = m.array("clearance_rad") / 2.0
        self._stiffness = m.array("stiffness_nm_per_rad")
        self._damping = m.array("damping_nms_per_rad")
        self._inv_rotor = 1.0 / m.array("rotor_inertia_kgm2")
        self._viscous = m.array("viscous_friction_nms_per_rad")
        self._coulomb = m.array("coulomb_friction_nm")
        # Coulomb friction is regularised as F_c tanh(w / w_eps); w_eps is kept large
        # enough that its slope F_c / w_eps stays explicit-stable at this step.
        self._coulomb_vel = np.maximum(1e-3, 4.0 * self._coulomb * self.substep_s * self._inv_rotor)
        self._zero_k = np.zeros(self.k)
        self._constant_a = isinstance(m.transmission, LinearTransmission)
        self._fast = _fast_path(self, kernel)
        self.kernel = "reference" if self._fast is None else "numba"

    # -- state -----------------------------------------------------------------
    def initial_state(self, q0=None, xi_preload_nm=None) -> PlantState:
        """Rest state at q0. Without preload each mesh sits centred in its gap; with a
        preload xi each mesh is placed at its static deflection b/2 + xi/k (no transient)."""
        q = np.zeros(self.n) if q0 is None else np.array(q0, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"q0: expected {self.n} joint angles, got shape {q.shape}")
        phi = self.mechanism.phi(q).copy()
        xi = np.zeros(self.k) if xi_preload_nm is None else np.asarray(xi_preload_nm, dtype=float)
        phi += self.static_deflection(xi)
        side = np.sign(xi)
        return PlantState(
            t_s=0.0, q=q, qd=np.zeros(self.n), phi=phi, phid=np.zeros(self.k), mesh_torque_nm=xi.copy(),
            contact_side=side.astype(int), contact_losses=np.zeros(self.k, int),
            contact_regains=np.zeros(self.k, int), mesh_reversals=np.zeros(self.k, int),
            time_out_of_contact_s=np.zeros(self.k), last_flank=side.astype(int),
        )  # fmt: skip

    def static_deflection(self, xi_nm) -> np.ndarray:
        """Deflection at which a constant motor torque xi is balanced by its mesh: sign(xi) (b/2 + |xi|/k)."""
        xi = np.asarray(xi_nm, dtype=float)
        return np.sign(xi) * (self._half_gap + np.abs(xi) / self._stiffness)

    # -- physics ---------------------------------------------------------------
    def deflection(self, state: PlantState) -> np.ndarray:
        return state.phi - self.mechanism.phi(state.q)

    def mesh_torque(self, delta: np.ndarray, delta_rate: np.ndarray) -> np.ndarray:
        """Dead-zone spring-damper, one-sided: no torque inside |delta| < b/2."""
        over = np.abs(delta) - self._half_gap
        contact = over > 0.0
        f = np.sign(delta) * over * self._stiffness + self._damping * delta_rate
        # Teeth only push: clip to the flank's sign, zero inside the gap.
        f = np.where(delta > 0.0, np.maximum(f, 0.0), np.minimum(f, 0.0))
        return np.where(contact, f, 0.0)

    def accelerations(self, q, qd, phi, phid, xi, tau_ext):
        """(q'', phi'', mesh torque f) at one state."""
        mech = self.mechanism
        a = mech.transmission.structure_matrix(q)
        delta = phi - mech.transmission.phi(q)
        delta_rate = phid - a.T @ qd
        f = self.mesh_torque(delta, delta_rate)
        friction = self._viscous * phid + self._coulomb * np.tanh(phid / self._coulomb_vel)
        phidd = (xi - f - friction) * self._inv_rotor
        rhs = a @ f - mech.body.bias_nm(q, qd) + tau_ext
        qdd = np.linalg.solve(mech.body.mass_matrix(q), rhs)
        return qdd, phidd, f

    def substeps_for(self, q: np.ndarray, period_s: float) -> int:
        """Sub-steps for one period starting at pose q: period / substep_s, or more where
        the mechanism's meshes, seen through a pose-dependent A(q), make the mesh modes
        stiffer than ``substep_s`` integrates stably. Why: near a folded leg of the 3-RRR
        (or a short leg of the 3-RPR) A's entries grow like 1/rho, and the mesh damping
        reflected onto the 2 kg platform, A C A^T / m, like 1/rho^2: on Mao's arc it reaches
        1.3e5 /s, 12.5 per 100 us step, far past the explicit limit of 4 -- the plant itself
        went unstable there. Bounds: MAX_DAMPING_RATE_STEP, MAX_MODE_FREQUENCY_STEP, from
        the linearised (platform + rotors) system with every mesh in contact. A constant A
        keeps the modes the mechanism's substep_s was chosen for."""
        nominal = max(1, round(period_s / self.substep_s))
        if self._constant_a:
            return nominal
        if self._fast is not None:
            count = self._fast.substeps_for(q, period_s, nominal)
            if count is not None:
                return count
        mech = self.mechanism
        a = mech.transmission.structure_matrix(q)
        # The linearised system diag(M, J) x'' = -B D B^T x, B = [A; -I], has the nonzero
        # eigenvalues of D^1/2 (A^T M^-1 A + J^-1) D^1/2 (k x k), for D = damping and stiffness.
        g = a.T @ np.linalg.solve(mech.body.mass_matrix(q), a) + np.diag(self._inv_rotor)

        def largest(per_line: np.ndarray) -> float:
            r = np.sqrt(per_line)
            return float(np.linalg.eigvalsh(r[:, None] * g * r[None, :])[-1])

        return _substeps_from_rates(period_s, nominal, largest(self._damping), largest(self._stiffness))

    def step(self, state: PlantState, xi_nm, tau_ext_nm=None, n_substeps: int = 1) -> PlantState:
        """Advance ``n_substeps`` fixed steps with constant inputs (in place; returns state)."""
        if self._fast is not None:
            return self._fast.step(state, np.asarray(xi_nm, dtype=np.float64).reshape(1, self.k), tau_ext_nm, n_substeps, self.substep_s)
        return self._step_reference(state, xi_nm, tau_ext_nm, n_substeps)

    def step_period(self, state: PlantState, xi_per_substep_nm, tau_ext_nm=None, substep_s: float | None = None) -> PlantState:
        """One sub-step (of ``substep_s``, default the plant's) per row of ``xi_per_substep_nm``
        (shape (n_substeps, k)): the motor torques change every sub-step (the drives' torque
        loops), the load does not."""
        xi_rows = np.asarray(xi_per_substep_nm, dtype=np.float64)
        if xi_rows.ndim != 2 or xi_rows.shape[1] != self.k:
            raise ValueError(f"xi_per_substep_nm: expected shape (n_substeps, {self.k}), got {xi_rows.shape}")
        dt = self.substep_s if substep_s is None else float(substep_s)
        if self._fast is not None:
            return self._fast.step(state, xi_rows, tau_ext_nm, xi_rows.shape[0], dt)
        for xi in xi_rows:
            self._step_reference(state, xi, tau_ext_nm, 1, dt)
        return state

    def _step_reference(self, state: PlantState, xi_nm, tau_ext_nm=None, n_substeps: int = 1, substep_s: float | None = None) -> PlantState:
        xi = np.asarray(xi_nm, dtype=float)
        tau_ext = np.zeros(self.n) if tau_ext_nm is None else np.asarray(tau_ext_nm, dtype=float)
        dt = self.substep_s if substep_s is None else substep_s
        half = 0.5 * dt
        q, qd, phi, phid = state.q, state.qd, state.phi, state.phid
        for _ in range(n_substeps):
            qdd, phidd, _ = self.accelerations(q, qd, phi, phid, xi, tau_ext)
            qd = qd + half * qdd
            phid = phid + half * phidd
            q = q + dt * qd
            phi = phi + dt * phid
            qdd, phidd, f = self.accelerations(q, qd, phi, phid, xi, tau_ext)
            qd = qd + half * qdd
            phid = phid + half * phidd
            state.t_s += dt
            self._track_contact(state, phi - self.mechanism.phi(q), f, dt)
        state.q, state.qd, state.phi, state.phid = q, qd, phi, phid
        return state

    def _track_contact(self, state: PlantState, delta: np.ndarray, f: np.ndarray, dt: float) -> None:
        side = np.where(np.abs(delta) >= self._half_gap, np.sign(delta), 0.0).astype(int)
        if self._half_gap.any():
            was = state.contact_side != 0
            now = side != 0
            state.contact_losses += was & ~now
            state.contact_regains += ~was & now
            flipped = now & (state.last_flank != 0) & (side != state.last_flank)
            state.mesh_reversals += flipped
            state.time_out_of_contact_s += np.where(now, 0.0, dt)
        state.last_flank = np.where(side != 0, side, state.last_flank)
        state.contact_side = side
        state.mesh_torque_nm = f

    # -- energy ----------------------------------------------------------------
    def energy_j(self, state: PlantState, xi_nm=None, tau_ext_nm=None) -> float:
        """Total energy; constant motor torques and loads enter as potentials (-xi phi, -tau q)."""
        mech = self.mechanism
        delta = self.deflection(state)
        over = np.maximum(np.abs(delta) - self._half_gap, 0.0)
        kinetic = 0.5 * state.qd @ mech.mass_matrix(state.q) @ state.qd
        kinetic += 0.5 * np.sum(state.phid**2 / self._inv_rotor)
        potential = 0.5 * np.sum(self._stiffness * over**2) + mech.body.potential_energy_j(state.q)
        if xi_nm is not None:
            potential -= float(np.dot(xi_nm, state.phi))
        if tau_ext_nm is not None:
            potential -= float(np.dot(tau_ext_nm, state.q))
        return float(kinetic + potential)


def _substeps_from_rates(period_s: float, nominal: int, rate: float, omega_sq: float) -> int:
    """Sub-steps per period for the largest mesh damping rate and squared mode frequency
    (non-decreasing in both)."""
    omega = math.sqrt(max(omega_sq, 0.0))
    h_max = min(MAX_DAMPING_RATE_STEP / rate if rate > 0 else math.inf, MAX_MODE_FREQUENCY_STEP / omega if omega > 0 else math.inf)
    return max(nominal, math.ceil(period_s / h_max))


# Relative error allowed between the compiled (Jacobi, mechanism.small_dense) and the
# reference (LAPACK) eigenvalues of substeps_for: both are within ~1e-15 of the largest
# eigenvalue of a PSD matrix (Jacobi stops at an off-diagonal part 1e-15 of the matrix);
# a sub-step count that this much could change goes to the reference.
_MODE_RATE_TOLERANCE = 1e-9


# -- compiled fast path ----------------------------------------------------------
def kernel_covers(mechanism: Mechanism) -> bool:
    """True when plant.kernel implements this mechanism: a constant-A transmission with a
    diagonal or 2R body, or a 3-RRR / 3-RPR with its platform (or a diagonal) body."""
    from redundant_hil.mechanism.parallel import ParallelTransmission

    tr, body = mechanism.transmission, mechanism.body
    if isinstance(tr, LinearTransmission):
        return isinstance(body, (DiagonalInertia, Planar2R))
    return isinstance(tr, ParallelTransmission) and isinstance(body, DiagonalInertia)


def _fast_path(plant: Plant, kernel: str | None) -> "_FastStep | None":
    if kernel not in (None, "reference", "numba"):
        raise ValueError(f"kernel = {kernel!r}: expected None, 'reference' or 'numba'")
    if kernel == "reference" or (kernel is None and os.environ.get(KERNEL_ENV, "").strip().lower() == "reference"):
        return None
    if not kernel_covers(plant.mechanism):
        if kernel == "numba":
            raise ValueError(f"kernel='numba': mechanism {plant.mechanism.name!r} is not covered (see plant.kernel: "
                             "linear or 3-RRR/3-RPR transmission, diagonal, platform or 2R body)")
        return None
    try:
        return _FastStep(plant)
    except ImportError:  # numba missing or broken: automatic mode degrades to the reference
        if kernel == "numba":
            raise
        return None


class _FastStep:
    """Packs a Plant's parameters once, in the fixed dtypes of the single compiled
    specialization of plant.kernel.integrate_period, and runs it on a PlantState."""

    def __init__(self, plant: Plant):
        from redundant_hil.mechanism import compiled

        from . import kernel  # imported here: numba's import is not free and only this path needs it

        self._integrate = kernel.integrate_period
        self.plant = plant
        mech = plant.mechanism
        self.trans_kind, self.a, self.trans_params, self.ratio6, self.actuated = compiled.pack(mech.transmission, plant.n)
        line = np.empty((kernel.LINE_ROWS, plant.k))
        line[kernel.ROW_HALF_GAP] = plant._half_gap
        line[kernel.ROW_STIFFNESS] = plant._stiffness
        line[kernel.ROW_DAMPING] = plant._damping
        line[kernel.ROW_INV_ROTOR] = plant._inv_rotor
        line[kernel.ROW_VISCOUS] = plant._viscous
        line[kernel.ROW_COULOMB] = plant._coulomb
        line[kernel.ROW_COULOMB_VEL] = plant._coulomb_vel
        self.line = line
        self.body_kind, self.body_params = pack_body(mech.body, plant.n)
        self._out_of_reach = kernel.OUT_OF_REACH
        self._zero_n = np.zeros(plant.n)
        # substeps_for of a pose-dependent A with a constant diagonal body, compiled
        self._mode_rates = None
        if self.body_kind == kernel.BODY_DIAGONAL and not plant._constant_a:
            self._mode_rates = kernel.mesh_mode_rates
            self._inv_mass = 1.0 / self.body_params
        self._warm_up(plant.n, plant.k)

    def _warm_up(self, n: int, k: int) -> None:
        """Load (or compile) the kernel now with a zero-step call: the first call costs
        ~0.3 s even from the on-disk cache and must not land in the first control period.
        (Plain zero arrays, no PlantState: a parallel machine's zero pose may be out of reach.)"""
        f, i = np.zeros(k), np.zeros(k, np.int64)
        self._integrate(
            self.trans_kind, self.a, self.trans_params, self.ratio6, self.actuated, self.line, self.body_kind,
            self.body_params, np.zeros((1, k)), self._zero_n, float(self.plant.substep_s), 0, 0.0,
            np.zeros(n), np.zeros(n), f.copy(), f.copy(), f.copy(), i.copy(), i.copy(), i.copy(), i.copy(), i.copy(), f.copy(),
        )  # fmt: skip
        if self._mode_rates is not None:
            self._mode_rates(self.trans_kind, self.a, self.trans_params, self.ratio6, self.actuated, self.line, self._inv_mass, np.zeros(n))

    def substeps_for(self, q: np.ndarray, period_s: float, nominal: int) -> int | None:
        """Plant.substeps_for from the compiled eigenvalues, or None where they cannot settle
        it exactly: no compiled path for this plant, q out of reach (the reference raises its
        error), or a count that the rounding difference to the reference's LAPACK call could
        change (the eigenvalues a relative _MODE_RATE_TOLERANCE either way give two counts)."""
        if self._mode_rates is None:
            return None
        rate, omega_sq = self._mode_rates(self.trans_kind, self.a, self.trans_params, self.ratio6, self.actuated,
                                          self.line, self._inv_mass, np.ascontiguousarray(q, dtype=np.float64))  # fmt: skip
        if rate < 0.0:
            return None
        low, high = 1.0 - _MODE_RATE_TOLERANCE, 1.0 + _MODE_RATE_TOLERANCE
        fewest = _substeps_from_rates(period_s, nominal, rate * low, omega_sq * low)
        most = _substeps_from_rates(period_s, nominal, rate * high, omega_sq * high)
        return fewest if fewest == most else None

    def step(self, state: PlantState, xi_rows: np.ndarray, tau_ext_nm, n_substeps: int, substep_s: float) -> PlantState:
        # Position/velocity/flank/torque arrays are replaced by new ones (as the reference
        # does: callers may hold the old arrays); the counters are updated in place.
        f64, i64 = np.float64, np.int64
        q = np.array(state.q, dtype=f64)
        qd = np.array(state.qd, dtype=f64)
        phi = np.array(state.phi, dtype=f64)
        phid = np.array(state.phid, dtype=f64)
        mesh = np.array(state.mesh_torque_nm, dtype=f64)
        side = np.array(state.contact_side, dtype=i64)
        flank = np.array(state.last_flank, dtype=i64)
        losses = _inplace(state.contact_losses, i64)
        regains = _inplace(state.contact_regains, i64)
        reversals = _inplace(state.mesh_reversals, i64)
        out_s = _inplace(state.time_out_of_contact_s, f64)
        tau_ext = self._zero_n if tau_ext_nm is None else np.ascontiguousarray(tau_ext_nm, dtype=f64)
        t_s, status = self._integrate(
            self.trans_kind, self.a, self.trans_params, self.ratio6, self.actuated, self.line, self.body_kind,
            self.body_params, np.ascontiguousarray(xi_rows), tau_ext, float(substep_s), int(n_substeps),
            float(state.t_s), q, qd, phi, phid, mesh, side, flank, losses, regains, reversals, out_s,
        )  # fmt: skip
        if status == self._out_of_reach:
            # the reference's own error for this pose (it names the pose and the limit)
            self.plant.mechanism.transmission.phi(q)
            raise MechanismError(f"pose {q.tolist()} out of reach of {self.plant.mechanism.name!r}")
        state.t_s = t_s
        state.q, state.qd, state.phi, state.phid = q, qd, phi, phid
        state.mesh_torque_nm, state.contact_side, state.last_flank = mesh, side, flank
        state.contact_losses, state.contact_regains, state.mesh_reversals = losses, regains, reversals
        state.time_out_of_contact_s = out_s
        return state


def _inplace(array, dtype) -> np.ndarray:
    """The array itself when the kernel can update it in place, else a converted copy."""
    if isinstance(array, np.ndarray) and array.dtype == dtype and array.flags.c_contiguous and array.flags.writeable:
        return array
    return np.array(array, dtype=dtype)
