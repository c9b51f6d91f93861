"""Plant physics: null space, preload, gap crossing, rigid limit, energy, baselines."""
from __future__ import annotations

import math

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.plant import Plant, SensorConfig, Sensors


def null_vector(a: np.ndarray) -> np.ndarray:
    mu = np.linalg.svd(a)[2][-1]
    return mu / mu[np.argmax(np.abs(mu))]


def test_null_space_torques_move_no_joint():
    """Chang & Tsai eq. (11): torques along mu = [75, 75, 16] give A xi = 0, so loaded
    meshes do not move the arm even when the preload level changes. (Motor friction is
    off: a friction torque that is not along mu would itself move the joints.)"""
    mech = mechanism.load("arm2").with_lines(coulomb_friction_nm=0.0, viscous_friction_nms_per_rad=0.0)
    mu = np.array([75.0, 75.0, 16.0])
    assert np.allclose(mech.structure_matrix() @ mu, 0.0)
    plant = Plant(mech)
    q0 = np.array([0.3, 1.0])
    state = plant.initial_state(q0, xi_preload_nm=0.0005 * mu)
    plant.step(state, 0.002 * mu, n_substeps=5000)  # 0.5 s with a 4x preload step
    assert np.max(np.abs(state.q - q0)) < 1e-9
    assert np.max(np.abs(state.qd)) < 1e-9
    assert state.contact_losses.sum() == 0
    # The meshes did take the new preload: each carries xi_i.
    assert np.allclose(state.mesh_torque_nm, 0.002 * mu, rtol=0.05)


def test_static_preload_settles_at_half_gap_plus_torque_over_stiffness():
    mech = mechanism.load("twin1").with_lines(coulomb_friction_nm=0.0)
    plant = Plant(mech)
    xi = 0.05 * np.array([1.0, -1.0])  # antagonistic: A xi = -3 (0.05) + 3 (0.05) = 0
    state = plant.initial_state()  # meshes centred in their gaps, out of contact
    plant.step(state, xi, n_substeps=30000)  # 3 s
    line = mech.lines[0]
    expected = np.array([1.0, -1.0]) * (line.clearance_rad / 2 + 0.05 / line.stiffness_nm_per_rad)
    assert np.allclose(plant.deflection(state), expected, rtol=0, atol=1e-7)
    assert state.in_contact.all()


def test_gap_crossing_time_matches_free_flight():
    """Zero preload, torque reversal on line 1: it loses contact and crosses the gap
    b in t = sqrt(2 J b / T) under constant torque T (friction off)."""
    mech = mechanism.load("twin1").with_lines(coulomb_friction_nm=0.0, viscous_friction_nms_per_rad=0.0)
    mech = mech.with_line(1, clearance_rad=0.2)  # keep line 2 clear of the follower
    plant = Plant(mech, substep_s=2e-5)
    state = plant.initial_state()
    b = mech.lines[0].clearance_rad
    state.phi[0] += b / 2  # line 1 resting on its positive flank
    state.contact_side[0] = state.last_flank[0] = 1
    torque = -0.02
    xi = np.array([torque, 0.0])
    t_loss = t_regain = None
    while t_regain is None and state.t_s < 0.5:
        plant.step(state, xi)
        if t_loss is None and state.contact_losses[0] == 1:
            t_loss = state.t_s
        if state.contact_regains[0] == 1:
            t_regain = state.t_s
    assert t_loss is not None and t_regain is not None
    expected = math.sqrt(2 * mech.lines[0].rotor_inertia_kgm2 * b / abs(torque))
    assert abs((t_regain - t_loss) - expected) / expected < 0.02
    assert state.contact_side[0] == -1  # it landed on the other flank
    assert state.mesh_reversals[0] == 1


def test_rigid_limit_matches_mass_matrix():
    """Zero clearance, very stiff meshes, negligible rotors: q'' = M^-1 (A xi - c - g)."""
    mech = mechanism.load("arm2").with_lines(
        clearance_rad=0.0, stiffness_nm_per_rad=200.0, rotor_inertia_kgm2=2e-8,
        damping_nms_per_rad=2 * 0.7 * math.sqrt(200.0 * 2e-8), coulomb_friction_nm=0.0, viscous_friction_nms_per_rad=0.0,
    )  # fmt: skip
    plant = Plant(mech, substep_s=1e-6)
    xi = np.array([0.010, 0.002, 0.004])
    q0 = np.array([0.2, 0.9])
    state = plant.initial_state(q0, xi_preload_nm=xi)
    plant.step(state, xi, n_substeps=1000)  # let the mesh transient die out
    qd1, t1 = state.qd.copy(), state.t_s
    plant.step(state, xi, n_substeps=2000)
    measured = (state.qd - qd1) / (state.t_s - t1)
    qm = 0.5 * (q0 + state.q)
    expected = np.linalg.solve(mech.mass_matrix(qm), mech.structure_matrix() @ xi - mech.bias_nm(qm, state.qd))
    assert np.allclose(measured, expected, rtol=0.01)


def test_energy_is_conserved_without_damping_or_friction():
    mech = mechanism.load("arm2").with_lines(damping_nms_per_rad=0.0, coulomb_friction_nm=0.0, viscous_friction_nms_per_rad=0.0)
    plant = Plant(mech)
    xi = 0.04 * null_vector(mech.structure_matrix())
    state = plant.initial_state([0.1, 1.2], xi_preload_nm=xi)
    state.qd[:] = [0.4, -0.6]  # free oscillation on loaded meshes
    state.phid[:] = mech.structure_matrix().T @ state.qd
    e0 = plant.energy_j(state, xi)
    scale = plant.energy_j(state) - 0.0  # kinetic + elastic at start (no work potential)
    worst = 0.0
    for _ in range(100):  # 10 s
        plant.step(state, xi, n_substeps=1000)
        worst = max(worst, abs(plant.energy_j(state, xi) - e0))
    assert state.contact_losses.sum() == 0
    assert worst / scale < 1e-3


def test_chen_eq35_jacobian_product():
    body = mechanism.load("arm2").body
    j = body.jacobian(np.array([0.4, math.radians(112.885)]))
    assert np.allclose(j.T @ j, [[0.05226, 0.01581], [0.01581, 0.03161]], atol=6e-6)


def test_chen_eq36_inertia_at_design_pose():
    m = mechanism.load("arm2").mass_matrix([0.0, math.radians(112.885)])
    assert np.allclose(m, [[958e-4, 29.4e-4], [29.4e-4, 107e-4]], rtol=1e-9)


def _sine_torque(t: float) -> np.ndarray:
    return np.array([0.8 * math.sin(2 * math.pi * 1.0 * t), 0.3 * math.sin(2 * math.pi * 1.5 * t + 0.4)])


def _run_open_loop(mech, allocate, seconds=2.0):
    plant = Plant(mech)
    state = plant.initial_state([0.0, 1.0], xi_preload_nm=allocate(_sine_torque(0.0)))
    sign_changes = np.zeros(mech.k, int)
    prev = allocate(_sine_torque(0.0))
    for c in range(int(seconds / 1e-3)):  # 1 kHz torque updates, plant at 10 kHz
        xi = allocate(_sine_torque(c * 1e-3))
        sign_changes += np.sign(xi) * np.sign(prev) < 0
        prev = xi
        plant.step(state, xi, n_substeps=10)
    return state, sign_changes


def test_redundant_allocation_keeps_every_mesh_in_contact_and_baseline_does_not():
    arm2 = mechanism.load("arm2")
    a = arm2.structure_matrix()
    pinv, mu = np.linalg.pinv(a), null_vector(a)
    lam = 0.12  # large enough that A+ tau + lambda mu > 0 for the whole sine

    def redundant(tau):
        return pinv @ tau + lam * mu

    state, changes = _run_open_loop(arm2, redundant)
    assert changes.sum() == 0
    assert state.contact_losses.tolist() == [0, 0, 0]
    assert state.mesh_reversals.tolist() == [0, 0, 0]

    direct = mechanism.load("arm2-direct")
    inv = np.linalg.inv(direct.structure_matrix())
    state, changes = _run_open_loop(direct, lambda tau: inv @ tau)
    assert (changes > 0).all()
    # Every torque reversal opens the gap and lands on the other flank.
    assert (state.contact_losses >= changes).all()
    assert (state.mesh_reversals >= changes).all()


def test_same_inputs_give_bit_identical_results():
    mech = mechanism.load("wrist3")
    runs = []
    for _ in range(2):
        plant = Plant(mech)
        state = plant.initial_state([0.1, -0.2, 0.3])
        for c in range(200):
            plant.step(state, 0.02 * np.array([1.0, 0.5 + 0.5 * math.sin(c / 20), 1.0, 0.7]), n_substeps=10)
        runs.append(np.concatenate([state.q, state.qd, state.phi, state.phid]).tobytes())
    assert runs[0] == runs[1]


def test_encoders_quantize_and_noise_is_seeded():
    mech = mechanism.load("arm2")
    plant = Plant(mech)
    state = plant.initial_state([0.5, -0.25])
    exact = Sensors(mech).motor_counts(state)
    cpr = mech.lines[0].encoder_counts_per_rev
    assert np.array_equal(exact, np.floor(state.phi * cpr / (2 * math.pi)).astype(np.int64))
    noisy1 = Sensors(mech, SensorConfig(motor_noise_counts=2.0, seed=7)).motor_counts(state)
    noisy2 = Sensors(mech, SensorConfig(motor_noise_counts=2.0, seed=7)).motor_counts(state)
    assert np.array_equal(noisy1, noisy2) and not np.array_equal(noisy1, exact)
    joints = Sensors(mech, SensorConfig(joint_counts_per_rev=1 << 20)).joint_angles_rad(state)
    assert np.allclose(joints, state.q, atol=2 * math.pi / (1 << 20))
    assert Sensors(mech).joint_angles_rad(state) is None


def test_bad_state_input_is_rejected():
    plant = Plant(mechanism.load("arm2"))
    with pytest.raises(ValueError, match="q0"):
        plant.initial_state([0.0, 0.0, 0.0])
