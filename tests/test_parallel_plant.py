"""3-RRR / 3-RPR in the plant: open-loop feedforward runs along the circle (Mao 3.2.2).

Open loop on purpose (no pose feedback): the drives get the static allocation plus
inertia and friction feedforward, so what the meshes do is the allocation's doing.
A loaded parallel machine is open-loop unstable (A(q) turns with the pose), so the
runs are short: one circle in 0.4 s.
"""
from __future__ import annotations

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.mechanism import parallel_paths as pp
from redundant_hil.mechanism.parallel import SignConstrainedQP
from redundant_hil.plant import Plant

PERIOD_S = 0.4
CONTROL_DT_S = 1.0e-3
SUBSTEP_S = 2.0e-4  # 5x below the rotor-mesh period limit; keeps the runs short


def run_circle(mech, allocate):
    plant = Plant(mech, substep_s=SUBSTEP_S)
    n_sub = int(round(CONTROL_DT_S / plant.substep_s))
    pose, vel, _, _, f = pp.feedforward(mech, "circle", 0.0, PERIOD_S, allocate)
    state = plant.initial_state(pose, xi_preload_nm=f)  # meshes loaded, no start transient
    state.qd = vel.copy()
    state.phid = mech.structure_matrix(pose).T @ vel
    worst_pose_error = 0.0
    for i in range(int(round(PERIOD_S / CONTROL_DT_S))):
        _, _, tau, xi, _ = pp.feedforward(mech, "circle", (i + 0.5) * CONTROL_DT_S, PERIOD_S, allocate)
        plant.step(state, xi, -tau, n_substeps=n_sub)
        want = pp.at_time("circle", state.t_s, PERIOD_S)[0]
        worst_pose_error = max(worst_pose_error, float(np.max(np.abs(state.q - want))))
    return state, worst_pose_error


@pytest.mark.parametrize("name", ["rrr3-base", "rrr3-second", "rpr3-base", "rpr3-second"])
def test_non_redundant_baselines_lose_contact_on_every_line(name):
    mech = mechanism.load(name)
    assert mech.k == 3 and all(line.preload_sense == 0 for line in mech.lines)
    state, err = run_circle(mech, np.linalg.solve)
    assert err < 0.05  # it did follow the circle (5 cm radius) in open loop
    # every drive reverses twice on the circle: each mesh crosses its gap
    assert np.all(state.contact_losses >= 2), state.contact_losses
    assert np.all(state.mesh_reversals >= 2), state.mesh_reversals
    assert np.all(state.time_out_of_contact_s > 0.0)


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_redundant_sign_constrained_drive_keeps_every_mesh_in_contact(name):
    mech = mechanism.load(name)
    qp = SignConstrainedQP(mech.k, mech.array("preload_sense"), margin_nm=0.05, xi_max_nm=3.0)
    state, err = run_circle(mech, qp)
    assert err < 2e-3
    assert state.contact_losses.sum() == 0 and state.mesh_reversals.sum() == 0
    assert np.all(state.contact_side == mech.array("preload_sense"))


def _preloaded_rest_at_closest_arc_pose(mech):
    """The arc's pose where wrist 2 passes closest (14.7 mm) to base joint B2, at rest,
    every mesh preloaded by internal torques (A xi = 0) on its default flank."""
    ss = np.linspace(0.0, 1.0, 401)
    tr = mech.transmission
    gap = [np.linalg.norm(tr.wrist_points_m(pp.point("arc", s).pose)[1] - tr.base_points_m[1]) for s in ss]
    q = pp.point("arc", ss[int(np.argmin(gap))]).pose
    null = np.linalg.svd(mech.structure_matrix(q))[2][3:].T
    xi = null @ np.linalg.lstsq(null, 0.1 * mech.array("preload_sense"), rcond=None)[0]
    return q, xi, min(gap)


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_more_substeps_where_a_short_leg_stiffens_the_mesh_modes(name):
    """Near the folded (3-RRR) / short (3-RPR) leg on Mao's arc the mesh damping seen by
    the 2 kg platform through A(q) ~ 1/rho is 1.3e5 /s: at the nominal 100 us step the
    explicit Verlet scheme (stable for c h < 4) diverges from a preloaded rest by itself;
    with Plant.substeps_for (c h <= 2, w h <= 1) it stays at rest. Elsewhere, and for a
    constant A, the nominal count is kept."""
    mech = mechanism.load(name)
    q, xi, gap_m = _preloaded_rest_at_closest_arc_pose(mech)
    assert 0.0146 < gap_m < 0.0147
    plant = Plant(mech)
    nominal = round(2e-3 / plant.substep_s)
    assert plant.substeps_for(pp.point("circle", 0.3).pose, 2e-3) == nominal == 20
    arm = mechanism.load("arm2")
    assert Plant(arm).substeps_for(np.zeros(2), 1e-3) == 10
    n = plant.substeps_for(q, 2e-3)
    assert 80 <= n <= 140  # 94 (rrr3) here; up to 126 elsewhere along the arc
    for substeps, stays in ((nominal, False), (n, True)):
        state = plant.initial_state(q, xi_preload_nm=xi)
        state.qd = np.array([1e-4, -1e-4, 0.0])  # a small kick
        try:
            for _ in range(10):  # 20 ms
                plant.step_period(state, np.tile(xi, (substeps, 1)), None, 2e-3 / substeps)
            held = bool(np.max(np.abs(state.q - q)) < 1e-5 and state.contact_losses.sum() == 0)
        except mechanism.MechanismError:  # driven out of reach
            held = False
        assert held is stays, (substeps, state.q - q)


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_compiled_substep_count_equals_the_reference(name):
    """The compiled mesh-mode eigenvalues (plant.kernel.mesh_mode_rates) give the same
    sub-step count as the numpy reference along the arc and the circle, and hand over to
    the reference (None) out of reach."""
    mech = mechanism.load(name)
    fast, reference = Plant(mech), Plant(mech, kernel="reference")
    assert fast.kernel == "numba"
    counts = set()
    for path in ("arc", "circle"):
        for s in np.linspace(0.0, 1.0, 101):
            q = pp.point(path, s).pose
            n = fast.substeps_for(q, 2e-3)
            assert n == reference.substeps_for(q, 2e-3), (path, s)
            counts.add(n)
    assert min(counts) == 20 and max(counts) > 80
    assert fast._fast.substeps_for(np.array([5.0, 5.0, 0.0]), 2e-3, 20) is None
