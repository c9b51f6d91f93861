"""3-RRR and 3-RPR with six actuated joints (Mao 2012): kinematics, screws, statics,
non-reversing allocation, force-uncertainty detection.

Numbers measured here (default elbow mode (-1, -1, -1), 201 points per path):
* non-redundant baselines (base joints only, second joints only, both machines):
  every actuator changes sign exactly twice on the circle and on the spiral;
* the redundant minimum-norm (pseudo-inverse) solution reverses too;
* 3-RPR: the pseudo-inverse of the unit-ARS matrix hands each wrist exactly F/3;
* sign patterns (b1 b2 b3 s1 s2 s3) feasible over a whole path with |xi| <= 3 N m:
  3-RRR circle 19, spiral 18, arc 18 of 64; 3-RPR circle 25, spiral 24, arc 18;
  feasible on all three paths: 3-RRR ++++++ ++-+-+ ++-+-- +-+-++ -++++- -+-+-- --+-++ ------,
  3-RPR ++++++ +++-++ ++-+-+ ++-+-- +-+-++ -++++- -+-+-- --+-++ ---+--.
  The defaults (largest worst-case margin) are 3-RRR --+-++ and 3-RPR -+-+--.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.mechanism import MechanismError
from redundant_hil.mechanism import parallel_paths as pp
from redundant_hil.mechanism.parallel import (
    BASE_ONLY,
    DEFAULT_SENSES,
    JOINT_NAMES,
    SECOND_ONLY,
    ParallelTransmission,
    SignConstrainedQP,
    allocate_min_norm,
    allocate_path_sign_constrained,
    allocate_sign_constrained,
    conditioning,
    feasible_sign_patterns,
    force_uncertainty,
    sign_changes,
    single_failure_feasibility,
)

PATHS = {name: pp.sample(name) for name in pp.PATHS}
KINDS = ("RRR", "RPR")
XI_MAX_NM = 3.0
MARGIN_NM = 0.05  # preload margin: 5 % of the drives' rated torque


def rel_residual(a, xi, tau):
    return np.linalg.norm(a @ xi - tau) / np.linalg.norm(tau)


def test_builtins_registered_with_documented_shape():
    for kind in ("rrr3", "rpr3"):
        mech = mechanism.load(kind)
        assert (mech.n, mech.k, mech.redundancy) == (3, 6, 3)
        assert tuple(int(s) for s in mech.array("preload_sense")) == DEFAULT_SENSES[kind[:3].upper()]
        for suffix, joints in (("-base", BASE_ONLY), ("-second", SECOND_ONLY)):
            base = mechanism.load(kind + suffix)
            assert (base.k, base.transmission.actuated) == (3, joints)
            assert all(line.preload_sense == 0 for line in base.lines)  # bidirectional baseline
    body = mechanism.load("rrr3").body
    assert np.allclose(body.mass_matrix(None), np.diag([2.0, 2.0, 2.0 * 0.3**2 / 12]))


def test_geometry_matches_mao():
    tr = ParallelTransmission("RRR")
    b = tr.base_points_m
    sides = [np.linalg.norm(b[i] - b[(i + 1) % 3]) for i in range(3)]
    assert np.allclose(sides, 0.6)
    assert np.allclose(b.mean(axis=0), 0.0)
    assert abs(b[0, 1] - b[2, 1]) < 1e-15 and b[0, 0] > b[2, 0] and abs(b[1, 0]) < 1e-15  # X: B3 -> B1, Y: B2
    w = tr.wrist_points_m(np.array([0.05, -0.02, 0.3]))
    assert np.allclose([np.linalg.norm(w[i] - w[(i + 1) % 3]) for i in range(3)], 0.3)
    assert np.allclose(w.mean(axis=0), [0.05, -0.02])
    # RRR legs: |E - B| = |W - E| = 0.3 m at any pose
    q = PATHS["spiral"].poses[77]
    th = tr.joint_coordinates(q)
    e = b + 0.3 * np.column_stack([np.cos(th[:3]), np.sin(th[:3])])
    assert np.allclose(np.linalg.norm(tr.wrist_points_m(q) - e, axis=1), 0.3)


@pytest.mark.parametrize("kind", KINDS)
def test_paths_stay_in_the_working_area(kind):
    tr = ParallelTransmission(kind)
    for path in PATHS.values():
        assert len(path.poses) == 201 and np.all(path.poses[:, 2] == math.pi / 6)
        assert np.allclose(np.linalg.norm(path.tau[:, :2], axis=1), 100.0)
        assert np.allclose(path.tau[:, 2], 0.0, atol=1e-12)  # no moment about the platform centre
        th = np.array([tr.joint_coordinates(q) for q in path.poses])
        if kind == "RPR":
            assert np.all((th[:, 3:] > 0.0) & (th[:, 3:] < 0.6))
        # continuous joint coordinates (no atan2 wrap inside a path)
        assert np.max(np.abs(np.diff(th, axis=0))) < 0.3


@pytest.mark.parametrize("kind", KINDS)
def test_ik_fk_round_trip(kind):
    rng = np.random.default_rng(7)
    for actuated in ((0, 1, 2, 3, 4, 5), BASE_ONLY, SECOND_ONLY):
        tr = ParallelTransmission(kind, elbow=(-1, -1, -1), actuated=actuated)
        for path in PATHS.values():
            for q in path.poses[::20]:
                assert np.allclose(tr.pose_from_joints(tr.joint_coordinates(q)), q, atol=1e-12, rtol=0)
                guess = q + rng.normal(scale=[3e-3, 3e-3, 1e-2])
                assert np.allclose(tr.forward_kinematics(tr.phi(q), guess), q, atol=1e-10, rtol=0)
                if tr.k == 6:  # from the healthy lines only (encoder of line 2 lost)
                    phi = tr.phi(q)
                    phi[2] = np.nan
                    assert np.allclose(tr.forward_kinematics(phi, guess, lines=[0, 1, 3, 4, 5]), q, atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", ["rrr3", "rpr3", "rrr3-base", "rpr3-second"])
def test_structure_matrix_matches_finite_differences_of_h(name):
    tr = mechanism.load(name).transmission
    h = 1e-6
    for path in PATHS.values():
        for q in path.poses[::10]:
            a = tr.structure_matrix(q)
            fd = np.array([(tr.phi(q + e) - tr.phi(q - e)) / (2 * h) for e in np.eye(3) * h])
            assert np.max(np.abs(a - fd)) <= 1e-6 * np.max(np.abs(a))


@pytest.mark.parametrize("name", ["rrr3", "rpr3", "rrr3-base", "rpr3-second"])
def test_compiled_kinematics_equal_the_numpy_reference(name):
    # phi / structure_matrix run the compiled kernel shared with the plant; the numpy
    # joint_coordinates / joint_jacobian are the reference.
    tr = mechanism.load(name).transmission
    act = list(tr.actuated)
    rng = np.random.default_rng(3)
    for path in PATHS.values():
        for q in path.poses[::7] + rng.normal(scale=[2e-3, 2e-3, 5e-3], size=(len(path.poses[::7]), 3)):
            a, h = tr.structure_and_phi(q)
            np.testing.assert_allclose(h, tr.gear_ratios * tr.joint_coordinates(q)[act], rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(a, (tr.gear_ratios[:, None] * tr.joint_jacobian(q)[act]).T, rtol=1e-12, atol=1e-12)
    with pytest.raises(MechanismError, match="out of reach|outside"):
        tr.phi(np.array([5.0, 5.0, 0.0]))


@pytest.mark.parametrize("name", ["rrr3", "rpr3", "arm2"])
def test_reflected_model_is_the_three_terms_together(name):
    """One call for the control cycle: A(q), M + A J_m A^T and the bias, each as the
    numpy reference builds it."""
    mech = mechanism.load(name)
    rng = np.random.default_rng(7)
    poses = PATHS["circle"].poses[::40] if mech.n == 3 else rng.uniform(-1.0, 1.0, size=(5, mech.n))
    for q in poses:
        qd = rng.normal(scale=0.5, size=mech.n)
        a, m, bias = mech.reflected_model(q, qd)
        a_ref = mech.structure_matrix(q)
        np.testing.assert_array_equal(a, a_ref)
        m_ref = mech.mass_matrix(q) + (a_ref * mech.rotor_inertias_kgm2) @ a_ref.T
        np.testing.assert_allclose(m, m_ref, rtol=1e-13, atol=0.0)
        coriolis = 0.0 if name == "arm2" else mech.rotor_coriolis_reference_nm(q, qd)
        np.testing.assert_allclose(bias, mech.bias_nm(q, qd) + coriolis, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(bias, mech.reflected_bias_nm(q, qd))


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_compiled_rotor_coriolis_equals_the_numpy_reference(name):
    mech = mechanism.load(name)
    rng = np.random.default_rng(5)
    for q in PATHS["circle"].poses[::25]:
        qd = rng.normal(scale=[0.3, 0.3, 1.0])
        ref = mech.rotor_coriolis_reference_nm(q, qd)
        fast = mech.reflected_bias_nm(q, qd) - mech.bias_nm(q, qd)
        assert np.max(np.abs(ref)) > 1e-6  # a real term, not zero on both sides
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_compiled_motor_rates_equal_the_numpy_reference(name):
    mech = mechanism.load(name)
    rng = np.random.default_rng(6)
    for q in PATHS["circle"].poses[::25]:
        qd, qdd = rng.normal(scale=[0.3, 0.3, 1.0]), rng.normal(scale=[3.0, 3.0, 10.0])
        phid, phidd = mech.motor_rates(q, qd, qdd)
        ref_d, ref_dd = mech.motor_rates_reference(q, qd, qdd)
        np.testing.assert_allclose(phid, mech.structure_matrix(q).T @ qd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(phid, ref_d, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(phidd, ref_dd, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref_dd)))
        assert np.max(np.abs(phidd - mech.structure_matrix(q).T @ qdd)) > 1e-6  # the (dA/dt)^T qd term is there
    with pytest.raises(MechanismError):
        mech.motor_rates(np.array([5.0, 5.0, 0.0]), np.zeros(3), np.zeros(3))


@pytest.mark.parametrize("name", ["rrr3", "rpr3"])
def test_compiled_pose_from_motor_angles_equals_the_numpy_reference(name):
    mech = mechanism.load(name)
    rng = np.random.default_rng(7)
    k = mech.k
    for q in PATHS["circle"].poses[::25]:
        target = mech.phi(q) + rng.normal(scale=2e-4, size=k)  # encoder angles with a little noise
        guess = q + rng.normal(scale=[1e-3, 1e-3, 3e-3])
        for use in (np.ones(k, bool), np.arange(k) != 2, np.arange(k) < 3):
            for steps in (1, 2):
                fast = mech.pose_from_motor_angles(target, use, guess, steps)
                ref = mech.pose_from_motor_angles_reference(target, use, guess, steps)
                np.testing.assert_allclose(fast, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mech.pose_from_motor_angles(mech.phi(q), np.ones(k, bool), guess, 3), q, atol=1e-10)
    with pytest.raises(np.linalg.LinAlgError):
        mech.pose_from_motor_angles(mech.phi(q), np.arange(k) < 2, q, 1)  # two lines for three joints
    with pytest.raises(MechanismError):
        mech.pose_from_motor_angles(mech.phi(q), np.ones(k, bool), np.array([5.0, 5.0, 0.0]), 1)


@pytest.mark.parametrize("kind", KINDS)
def test_structure_matrix_is_the_scaled_ars_matrix(kind):
    """Mao eq. (2-4): column j of A is G_j S'_j / (S'_j . S_j) -- screw theory and the
    differentiated IK agree; the base-frame screws differ only by the moment transfer."""
    tr = ParallelTransmission(kind, elbow=(-1, -1, -1))
    for path in PATHS.values():
        for q in path.poses[::25]:
            s6 = tr.ars_matrix(q)
            a = tr.structure_matrix(q)
            assert np.allclose(a, s6 * (tr.gear_ratios / tr.reciprocal_products(q)), rtol=1e-12, atol=1e-9)
            assert np.allclose(np.linalg.norm(s6[:2], axis=0), 1.0)
            sb = tr.ars_matrix(q, about="base")
            assert np.allclose(sb[2], s6[2] + q[0] * s6[1] - q[1] * s6[0])
    if kind == "RPR":
        assert np.allclose(tr.reciprocal_products(PATHS["circle"].poses[0])[3:], 1.0)  # eq. (2-8)


@pytest.fixture(scope="module")
def signed_allocations():
    """Sign-constrained allocation (default senses) at every point of every path."""
    out = {}
    for kind in KINDS:
        tr = ParallelTransmission(kind)
        for name, path in PATHS.items():
            a = [tr.structure_matrix(q) for q in path.poses]
            out[kind, name] = (a, allocate_path_sign_constrained(a, path.tau, DEFAULT_SENSES[kind], MARGIN_NM, XI_MAX_NM))
    return out


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("path_name", pp.PATHS)
def test_static_balance_at_every_point(kind, path_name, signed_allocations):
    path = PATHS[path_name]
    senses = np.asarray(DEFAULT_SENSES[kind])
    a_list, xi_signed = signed_allocations[kind, path_name]
    assert xi_signed is not None and xi_signed.shape == (201, 6)
    for a, tau, xi in zip(a_list, path.tau, xi_signed):
        assert rel_residual(a, allocate_min_norm(a, tau), tau) < 1e-9
        assert rel_residual(a, xi, tau) < 1e-9
        assert np.all(senses * xi >= MARGIN_NM - 1e-9) and np.all(np.abs(xi) <= XI_MAX_NM + 1e-9)
    # per-point LP and the cvxpy QP reference agree on the balance and keep the signs
    qp = SignConstrainedQP(6, senses, MARGIN_NM, XI_MAX_NM)
    for a, tau, xi_path in list(zip(a_list, path.tau, xi_signed))[::50]:
        for xi in (qp(a, tau), allocate_sign_constrained(a, tau, senses, MARGIN_NM, XI_MAX_NM)):
            assert rel_residual(a, xi, tau) < 1e-9 and np.all(senses * xi >= MARGIN_NM - 1e-7)
        assert np.isclose(np.sum(np.abs(xi)), np.sum(np.abs(xi_path)), rtol=1e-6)  # same L1 optimum


@pytest.mark.parametrize("name", ["rrr3-base", "rrr3-second", "rpr3-base", "rpr3-second"])
@pytest.mark.parametrize("path_name", ["circle", "spiral"])
def test_non_redundant_baselines_reverse_every_actuator_twice(name, path_name):
    """Mao section 3.6.5: zero actuator output at two distinct locations on the circle and the spiral."""
    tr = mechanism.load(name).transmission
    path = PATHS[path_name]
    xi = []
    for q, tau in zip(path.poses, path.tau):
        a = tr.structure_matrix(q)
        xi.append(np.linalg.solve(a, tau))
        assert rel_residual(a, xi[-1], tau) < 1e-9
    assert sign_changes(np.array(xi)).tolist() == [2, 2, 2]


@pytest.mark.parametrize("kind", KINDS)
def test_redundant_pseudo_inverse_still_reverses(kind):
    """Mao section 4.3: the minimum-norm solution is not a same-sign solution."""
    tr = ParallelTransmission(kind, elbow=(-1, -1, -1))
    for path in PATHS.values():
        xi = np.array([allocate_min_norm(tr.structure_matrix(q), t) for q, t in zip(path.poses, path.tau)])
        assert np.any(sign_changes(xi) > 0)


def test_rpr_minimum_norm_wrench_intensities_give_each_wrist_f_over_3():
    """Both ARSs of an RPR branch pass through its wrist and are orthogonal, so the
    pseudo-inverse of the unit-ARS matrix splits a force with zero moment about the
    platform centre equally: every wrist carries exactly F/3 (REFERENCES.md)."""
    tr = ParallelTransmission("RPR")
    for path in PATHS.values():
        for q, wb, tau in zip(path.poses, path.wrench_base, path.tau):
            e = tr.ars_directions(q)
            assert np.allclose(np.einsum("ij,ij->i", e[:3], e[3:]), 0.0, atol=1e-15)
            w6 = np.linalg.pinv(tr.ars_matrix(q, about="base")) @ wb  # Mao eq. (4-2), in {B}
            per_wrist = w6[:3, None] * e[:3] + w6[3:, None] * e[3:]
            assert np.max(np.abs(per_wrist - wb[:2] / 3.0)) < 1e-9 * 100.0
            # the same intensities as motor torques balance the platform wrench
            xi = tr.wrench_intensity_to_motor_torque(q, w6)
            assert rel_residual(tr.structure_matrix(q), xi, tau) < 1e-12
    # control: the 3-RRR's ARSs of a branch are not orthogonal, its split is not F/3
    rrr = ParallelTransmission("RRR", elbow=(-1, -1, -1))
    q, wb = PATHS["circle"].poses[30], PATHS["circle"].wrench_base[30]
    w6 = np.linalg.pinv(rrr.ars_matrix(q, about="base")) @ wb
    e = rrr.ars_directions(q)
    assert np.max(np.abs(w6[:3, None] * e[:3] + w6[3:, None] * e[3:] - wb[:2] / 3.0)) > 1.0


@pytest.fixture(scope="module")
def pattern_report():
    report = {}
    for kind in KINDS:
        tr = ParallelTransmission(kind, elbow=(-1, -1, -1))
        for name, path in PATHS.items():
            res = feasible_sign_patterns(tr, path.poses, path.tau, xi_max_nm=XI_MAX_NM, min_margin_nm=1e-6)
            report[kind, name] = {r.label: r.margin_nm for r in res if r.feasible}
    return report


def test_feasible_sign_patterns_per_trajectory(pattern_report):
    counts = {key: len(v) for key, v in pattern_report.items()}
    assert counts == {("RRR", "circle"): 19, ("RRR", "spiral"): 18, ("RRR", "arc"): 18,
                      ("RPR", "circle"): 25, ("RPR", "spiral"): 24, ("RPR", "arc"): 18}  # fmt: skip
    for kind in KINDS:
        common = set.intersection(*(set(pattern_report[kind, p]) for p in pp.PATHS))
        worst = {lab: min(pattern_report[kind, p][lab] for p in pp.PATHS) for lab in common}
        best = max(worst, key=worst.get)
        default = "".join("+" if s > 0 else "-" for s in DEFAULT_SENSES[kind])
        assert best == default and worst[best] > MARGIN_NM
    assert sorted(set.intersection(*(set(pattern_report["RRR", p]) for p in pp.PATHS))) == sorted(
        ["++++++", "++-+-+", "++-+--", "+-+-++", "-++++-", "-+-+--", "--+-++", "------"])


@pytest.mark.parametrize("kind", KINDS)
def test_sign_constrained_outputs_never_reverse_on_any_path(kind, signed_allocations, pattern_report):
    s = np.asarray(DEFAULT_SENSES[kind])
    for name in pp.PATHS:
        xi = signed_allocations[kind, name][1]
        assert sign_changes(xi).tolist() == [0] * 6
        assert np.all(s * xi >= MARGIN_NM - 1e-9)
    # a pattern reported infeasible cannot be allocated: None, never a silent reversal
    tr = ParallelTransmission(kind)
    path = PATHS["circle"]
    label = next(lab for lab in ("+" * 6, "-" * 6, "+-+-+-") if lab not in pattern_report[kind, "circle"])
    senses = [1 if c == "+" else -1 for c in label]
    a = [tr.structure_matrix(q) for q in path.poses]
    assert allocate_path_sign_constrained(a, path.tau, senses, 1e-6, XI_MAX_NM) is None


def test_force_uncertainty_detection():
    # Mao section 3.2.4: on the arc the 3-RRR's base-joint ARSs nearly meet in a point
    rrr = mechanism.load("rrr3").transmission
    arc = PATHS["arc"].poses
    base = force_uncertainty(rrr, arc, lines=[0, 1, 2])
    assert base.flagged.any() and base.ratio.min() < 1e-3
    # with all six drives (and after any single failure) the same poses are well conditioned
    assert not force_uncertainty(rrr, arc).flagged.any()
    for failed in range(6):
        healthy = [i for i in range(6) if i != failed]
        assert force_uncertainty(rrr, arc, lines=healthy).ratio.min() > 0.1
    # Mao section 3.4.3 / 3.6.4: the 3-RPR home pose (edges parallel, centred) is an
    # uncertainty configuration of the prismatic set: the three legs meet at the centre
    rpr = mechanism.load("rpr3").transmission
    home = np.zeros(3)
    ratio, smin, smax = conditioning(rpr.structure_matrix(home)[:, 3:], rpr.platform_radius_m)
    assert ratio < 1e-12 and smax > 0
    assert force_uncertainty(rpr, [home], lines=[3, 4, 5]).flagged.all()
    assert conditioning(rpr.structure_matrix(home), rpr.platform_radius_m)[0] > 0.3  # six drives: fine
    # rotating the platform 30 deg (the paths' orientation) removes it (Mao 3.4.4)
    assert conditioning(rpr.structure_matrix(np.array([0, 0, math.pi / 6]))[:, 3:], rpr.platform_radius_m)[0] > 0.1


def test_single_drive_failure_leaves_a_redundant_well_conditioned_machine():
    """Five drives left (degree of redundancy 2): A_H stays well conditioned on every path;
    whether the signs can still be held depends on which drive failed. Measured with the
    default senses (margin > 0 = still backlash-free on that path), 3-RRR:
      circle: b1, s2, s3 failures keep the default senses; b2, b3, s1 do not;
      spiral: b1, b2, s3 do; after b3 or s2 fails no sign pattern of the five works."""
    tr = ParallelTransmission("RRR")
    for name, path in PATHS.items():
        cases = single_failure_feasibility(tr, path.poses, path.tau, DEFAULT_SENSES["RRR"], XI_MAX_NM)
        assert min(c.conditioning_min for c in cases) > 0.25
        ok = [JOINT_NAMES[c.failed] for c in cases if c.margin_nm > 0]
        if name == "circle":
            assert ok == ["b1", "s2", "s3"]
        if name == "spiral":
            assert ok == ["b1", "b2", "s3"]
    spiral = PATHS["spiral"]
    five = tr.with_actuated([0, 1, 3, 4, 5])  # b3 failed
    assert not any(r.feasible for r in feasible_sign_patterns(five, spiral.poses, spiral.tau, XI_MAX_NM, 1e-6))


def test_ars_moments_match_mao_appendix_c():
    """Moments d of the ARSs about the base origin, Mao eq. (C-6a) and (C-8a); for the
    lines through B_i (RRR elbow, RPR prismatic) the printed (C-6b)/(C-8b) mix point
    coordinates (typos), so the check uses the moment of the B_i W_i line, x_1 e_y - y_1 e_x."""
    for kind in KINDS:
        tr = ParallelTransmission(kind)
        b = tr.base_points_m
        for q in PATHS["spiral"].poses[::40]:
            th = tr.joint_coordinates(q)
            d = tr.ars_matrix(q, about="base")[2]
            if kind == "RRR":
                a = th[:3] + th[3:]
                e2 = b + 0.3 * np.column_stack([np.cos(th[:3]), np.sin(th[:3])])  # elbow points
                assert np.allclose(d[:3], e2[:, 0] * np.sin(a) - e2[:, 1] * np.cos(a))  # (C-6a)
            else:
                w = tr.wrist_points_m(q)
                a = th[:3] + math.pi / 2
                assert np.allclose(d[:3], w[:, 0] * np.sin(a) - w[:, 1] * np.cos(a))  # (C-8a)
            e = tr.ars_directions(q)[3:]
            assert np.allclose(d[3:], b[:, 0] * e[:, 1] - b[:, 1] * e[:, 0])
