"""The compiled plant kernel (plant.kernel) against the numpy reference (plant.dynamics).

Same equations, same velocity-Verlet scheme, same contact bookkeeping: over 1 s of
runs that lose and regain contact (and one circle of the parallel machines), states
agree to 1e-9 relative and the contact counters agree exactly; the kernel is
bit-identical run to run.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.plant import Plant
from redundant_hil.plant.dynamics import KERNEL_ENV

RTOL = 1e-9
PERIODS = 1000  # 1 s at 1 kHz
SUBSTEPS = 10  # plant at 10 kHz
FLOAT_FIELDS = ("q", "qd", "phi", "phid", "mesh_torque_nm", "time_out_of_contact_s")
INT_FIELDS = ("contact_side", "last_flank", "contact_losses", "contact_regains", "mesh_reversals")


def _gravity_arm2():
    """arm2 standing up (the built-in is horizontal): covers the kernel's gravity terms."""
    mech = mechanism.load("arm2")
    body = dataclasses.replace(mech.body, gravity_mps2=9.81, m1_lc1_kgm=0.02, m2_lc2_kgm=0.01, m2_kg=0.1)
    return dataclasses.replace(mech, name="arm2-gravity", body=body)


MECHANISMS = {
    "arm2": lambda: mechanism.load("arm2"),
    "wrist3": lambda: mechanism.load("wrist3"),
    "twin1": lambda: mechanism.load("twin1"),
    "arm2-gravity": _gravity_arm2,
    "arm2-no-clearance": lambda: mechanism.load("arm2").with_lines(clearance_rad=0.0),
}


def _torque_rows(mech, period: int) -> np.ndarray:
    """Per-sub-step torques: a preload plus sines that reverse every line now and then
    (so meshes lose contact, cross the gap and land on the other flank)."""
    t = (period * SUBSTEPS + np.arange(SUBSTEPS)) * 1e-4
    rated = np.array([line.rated_torque_nm for line in mech.lines])
    sense = np.array([line.preload_sense or 1 for line in mech.lines], float)
    freq_hz = 1.0 + 0.7 * np.arange(mech.k)
    return sense * rated * (0.2 + 0.5 * np.sin(2 * math.pi * np.outer(t, freq_hz)))


def _run(mech, kernel: str, per_substep: bool):
    plant = Plant(mech, kernel=kernel)
    assert plant.kernel == kernel
    q0 = np.linspace(0.1, 0.4, mech.n) + (1.0 if isinstance(mech.body, mechanism.Planar2R) else 0.0)
    state = plant.initial_state(q0, xi_preload_nm=_torque_rows(mech, 0)[0])
    tau_ext = 0.01 * np.sin(np.arange(1, mech.n + 1))
    snapshots = []
    for c in range(PERIODS):
        rows = _torque_rows(mech, c)
        if per_substep:
            plant.step_period(state, rows, tau_ext)
        else:
            plant.step(state, rows[0], tau_ext, n_substeps=SUBSTEPS)
        if c % 100 == 99:
            snapshots.append(state.copy())
    return state, snapshots


def _assert_agree(ref, fast):
    assert fast.t_s == ref.t_s
    for name in INT_FIELDS:
        assert getattr(fast, name).tolist() == getattr(ref, name).tolist(), name
    for name in FLOAT_FIELDS:
        r, f = getattr(ref, name), getattr(fast, name)
        # relative to the value, or to the field's own scale where the value crosses zero
        scale = max(float(np.max(np.abs(r))), 1e-300)
        assert np.all(np.abs(f - r) <= RTOL * np.maximum(np.abs(r), scale)), (name, r, f)


# Per-sub-step torques (the rig's path) on every mechanism; constant torques per call
# (Plant.step with n_substeps) on one of them.
CASES = [pytest.param(name, True, id=f"{name}-step_period") for name in MECHANISMS] + [pytest.param("arm2", False, id="arm2-step")]


@pytest.mark.parametrize("name, per_substep", CASES)
def test_kernel_matches_reference_over_one_second(name, per_substep):
    mech = MECHANISMS[name]()
    ref, ref_snaps = _run(mech, "reference", per_substep)
    fast, fast_snaps = _run(mech, "numba", per_substep)
    for r, f in zip(ref_snaps, fast_snaps):
        _assert_agree(r, f)
    _assert_agree(ref, fast)
    if name == "arm2-no-clearance":
        assert ref.contact_losses.sum() == 0  # no gap: nothing to lose, counters untouched
    else:
        # the comparison covered the backlash events, not just smooth contact
        assert ref.contact_losses.sum() > 0 and ref.contact_regains.sum() > 0
        assert ref.mesh_reversals.sum() > 0 and ref.time_out_of_contact_s.sum() > 0


# ---------------------------------------------------------------------------- parallel machines
PARALLEL_PERIOD_S = 0.4  # one circle (Mao 3.2.2), open loop as in tests/test_parallel_plant.py


@functools.lru_cache(maxsize=None)
def _circle_inputs(name: str):
    """Start state and per-period (load, motor torques) of the circle: computed once,
    fed to both implementations (the allocation is the slow part)."""
    from redundant_hil.mechanism import parallel_paths as pp
    from redundant_hil.mechanism.parallel import SignConstrainedQP

    mech = mechanism.load(name)
    if mech.k == 3:
        allocate = np.linalg.solve
    else:
        allocate = SignConstrainedQP(mech.k, mech.array("preload_sense"), margin_nm=0.05, xi_max_nm=3.0)
    pose, vel, _, _, f = pp.feedforward(mech, "circle", 0.0, PARALLEL_PERIOD_S, allocate)
    inputs = []
    for c in range(int(round(PARALLEL_PERIOD_S / 1e-3))):
        _, _, tau, xi, _ = pp.feedforward(mech, "circle", (c + 0.5) * 1e-3, PARALLEL_PERIOD_S, allocate)
        inputs.append((-tau, xi))
    return mech, pose, vel, f, inputs


def _run_circle(name: str, kernel: str):
    mech, pose, vel, f, inputs = _circle_inputs(name)
    plant = Plant(mech, kernel=kernel)
    state = plant.initial_state(pose, xi_preload_nm=f)
    state.qd = vel.copy()
    state.phid = mech.structure_matrix(pose).T @ vel
    for tau_ext, xi in inputs:
        plant.step(state, xi, tau_ext, n_substeps=SUBSTEPS)
    return state


@pytest.mark.parametrize("name", ["rrr3", "rrr3-base", "rpr3-base"])
def test_parallel_kernel_matches_reference_on_the_circle(name):
    ref, fast = _run_circle(name, "reference"), _run_circle(name, "numba")
    _assert_agree(ref, fast)
    if ref.contact_losses.size == 3:  # the non-redundant baselines reverse every drive on the circle
        assert (ref.contact_losses >= 2).all() and (ref.mesh_reversals >= 2).all()


def test_parallel_out_of_reach_raises_the_reference_error():
    mech = mechanism.load("rrr3")
    for kernel in ("reference", "numba"):
        plant = Plant(mech, kernel=kernel)
        state = plant.initial_state([0.1, 0.1, 0.5235987755982988])
        state.q = np.array([2.0, 2.0, 0.0])  # far outside the 0.3 m links' reach
        with pytest.raises(mechanism.MechanismError, match="out of reach"):
            plant.step(state, np.zeros(mech.k))


def test_kernel_is_bit_deterministic():
    mech = mechanism.load("arm2")
    runs = []
    for _ in range(2):
        state, _ = _run(mech, "numba", per_substep=True)
        runs.append(b"".join(getattr(state, f).tobytes() for f in FLOAT_FIELDS + INT_FIELDS))
    assert runs[0] == runs[1]


def test_step_period_reference_equals_one_step_per_row():
    mech = mechanism.load("wrist3")
    a, b = Plant(mech, kernel="reference"), Plant(mech, kernel="reference")
    sa, sb = a.initial_state([0.1, 0.2, 0.3]), b.initial_state([0.1, 0.2, 0.3])
    rows = _torque_rows(mech, 3)
    a.step_period(sa, rows)
    for xi in rows:
        b.step(sb, xi)
    assert np.concatenate([sa.q, sa.phid]).tobytes() == np.concatenate([sb.q, sb.phid]).tobytes()
    with pytest.raises(ValueError, match="xi_per_substep_nm"):
        a.step_period(sa, rows[:, :2])


@dataclasses.dataclass(frozen=True)
class _UserBody:
    """A rigid body the kernel does not know (any RigidBody protocol implementation)."""

    n: int = 2

    def mass_matrix(self, q):
        return np.eye(2)

    def bias_nm(self, q, qd):
        return np.zeros(2)

    def potential_energy_j(self, q):
        return 0.0


def test_kernel_selection(monkeypatch):
    monkeypatch.delenv(KERNEL_ENV, raising=False)
    for name in ("arm2", "wrist3", "twin1", "rrr3", "rpr3-base"):
        assert Plant(mechanism.load(name)).kernel == "numba", name
    user = dataclasses.replace(mechanism.load("arm2"), body=_UserBody())
    assert Plant(user).kernel == "reference"  # not covered: the reference runs it
    with pytest.raises(ValueError, match="not covered"):
        Plant(user, kernel="numba")
    with pytest.raises(ValueError, match="kernel"):
        Plant(mechanism.load("arm2"), kernel="fortran")
    monkeypatch.setenv(KERNEL_ENV, "reference")
    assert Plant(mechanism.load("arm2")).kernel == "reference"
    assert Plant(mechanism.load("arm2"), kernel="numba").kernel == "numba"  # an explicit choice wins


def test_step_returns_fresh_state_arrays():
    """Like the reference, a step replaces q, qd, phi, phid (callers may keep old ones)."""
    plant = Plant(mechanism.load("arm2"), kernel="numba")
    state = plant.initial_state([0.0, 1.0])
    q_before = state.q
    kept = q_before.copy()
    plant.step(state, [0.05, -0.05, 0.02], n_substeps=10)
    assert state.q is not q_before and np.array_equal(q_before, kept)


def test_one_compiled_specialization():
    """Every call site passes the same dtypes and layouts, so numba compiles once."""
    from redundant_hil.plant import kernel

    plant = Plant(mechanism.load("twin1"), kernel="numba")
    state = plant.initial_state()
    plant.step(state, [0.01, -0.01])
    plant.step_period(state, np.zeros((3, 2)), [0.0])
    plant.step(state, np.array([1, -1]), n_substeps=2)  # int input is converted, not re-specialized
    rrr3 = Plant(mechanism.load("rrr3"), kernel="numba")  # the parallel machines share it too
    rrr3.step(rrr3.initial_state([0.1, 0.1, 0.5]), np.zeros(6))
    assert len(kernel.integrate_period.signatures) == 1
