"""Structure-matrix analysis against Chang & Tsai eq. (16)-(25) and Chen eq. (11)-(15), (35), (37), (53)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import linprog

from redundant_hil.mechanism import analysis as an

A16 = np.array([[40.96, 40.96, 0.0], [5.12, 0.0, -24.0]])  # Chang & Tsai eq. (16)
A17 = np.array([[40.96, -40.96, 0.0], [5.12, 0.0, -24.0]])  # eq. (17), motor 2 flipped
WRIST53 = 21.023 * np.array([[0.766, 0.4545, 0.4545], [0.0, -0.7071, 0.7071], [0.0, 0.7071, 0.7071]])
JTJ35 = np.array([[0.05226, 0.01581], [0.01581, 0.03161]])
JTJ50 = np.array([[1.0, 0.0, 0.6428], [0.0, 1.0, 0.0], [0.6428, 0.0, 1.0]])


# ----------------------------------------------------------------- null space


def test_null_vectors_eq16_eq17():
    mu16 = an.null_vector(A16)
    mu17 = an.null_vector(A17)
    assert np.linalg.norm(mu17) == pytest.approx(1.0)
    assert mu17[0] > 0 and mu16[0] > 0  # first non-zero positive
    assert np.allclose(A17 @ mu17, 0, atol=1e-12)
    assert an.integer_vector(mu16) == [75, -75, 16]
    assert an.integer_vector(mu17) == [75, 75, 16]
    assert np.allclose(mu17, np.array([75, 75, 16]) / np.linalg.norm([75, 75, 16]))


def test_null_space_rref_for_two_redundant_lines():
    A = np.array([[1.0, 1.0, 1.0, 2.0], [0.0, 1.0, 2.0, 1.0]])  # k = n + 2
    N = an.null_space(A)
    assert N.shape == (4, 2)
    assert np.allclose(A @ N, 0, atol=1e-12)
    # RREF: pivots in columns 0 and 1 of N^T with a leading +1 and zeros elsewhere
    R = N.T
    assert np.allclose(R[:, :2], np.eye(2), atol=1e-12)
    assert an.null_space(np.eye(2)).shape == (2, 0)


def test_integer_vector_rejects_irrational():
    assert an.integer_vector([1.0, math.sqrt(2.0)]) is None
    assert an.integer_vector([0.5, -0.25, 0.0]) == [2, -1, 0]


# ----------------------------------------------------------------- rules


def _rule(results, name):
    return next(r for r in results if r.rule == name)


def test_rules_pass_on_eq17():
    res = an.check_rules(A17)
    assert [r.rule for r in res] == ["R1", "R2", "R3"]
    assert all(r.passed for r in res)


def test_r1_names_the_row():
    A = np.array([[1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 2.0, 0.0], [0.0, 1.0, 3.0, 1.0]])
    r1 = _rule(an.check_rules(A, joint_names=["roll", "pitch", "yaw"]), "R1")
    assert r1.passed is False and r1.failures == (1,)
    assert "row 2 (pitch)" in r1.reason and "1 non-zero" in r1.reason


def test_r2_names_the_column_also_numerically():
    # Table 1 pattern g3-1 but with numbers that make deleting column 3 singular
    A = np.array([[1.0, 2.0, 5.0], [2.0, 4.0, 1.0]])
    r2 = _rule(an.check_rules(A, line_names=["m1", "m2", "m3"]), "R2")
    assert r2.passed is False and r2.failures == (2,)
    assert "column 3 (m3)" in r2.reason
    # the R2 failure of a pattern: row 2 driven by one line only
    r2b = _rule(an.check_rules(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]])), "R2")
    assert r2b.passed is False and "column 3" in r2b.reason


def test_r3_names_column_and_gap():
    A = np.array([[1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 0.0, 1.0], [1.0, 1.0, 1.0, 0.0]])
    r3 = _rule(an.check_rules(A), "R3")
    assert r3.passed is False and r3.failures == (0, 2)
    assert "column 1 (xi1) has non-zeros in rows 1, 3 but zero in row 2" in r3.reason


def test_square_matrix_rules():
    res = an.check_rules(np.array([[1.0, 2.0], [2.0, 4.0]]))
    assert _rule(res, "R1").passed is None and _rule(res, "R2").passed is None
    assert _rule(res, "NS").passed is False


def test_preload_feasibility():
    assert an.preload_feasible(A17, [1, 1, 1])[0]
    assert an.preload_feasible(A17, [-1, -1, -1])[0]
    assert not an.preload_feasible(A17, [1, -1, 1])[0]
    assert an.preload_feasible(A16, [1, -1, 1])[0]
    ok, mu = an.preload_feasible(A16, [1, -1, 1])
    assert np.allclose(A16 @ mu, 0, atol=1e-9) and min(mu * [1, -1, 1]) == pytest.approx(1.0)
    assert an.default_senses(A16) == [1, -1, 1]
    assert not an.preload_feasible(np.eye(2), [1, 1])[0]  # k = n: no null space


# ----------------------------------------------------------------- torque domain


def _scaled_set(domain):
    return sorted((tuple(round(x, 9) for x in h.scaled()[0]), round(h.scaled()[1], 9)) for h in domain.halfspaces)


def test_eq19_torque_domain_exact():
    d = an.torque_domain(A17, [0, 0, 0], [1, 1, 1])
    expected = [  # eq. (19), first coefficient scaled to +-1
        ((1.0, 0.0), 40.96), ((-1.0, 0.0), 40.96),   # |tau1| <= 40.96
        ((0.0, 1.0), 5.12), ((0.0, -1.0), 24.0),     # -24 <= tau2 <= 5.12
        ((1.0, -8.0), 192.0), ((-1.0, 8.0), 40.96),  # -40.96 <= tau1 - 8 tau2 <= 192
    ]
    assert _scaled_set(d) == sorted(expected)
    assert d.full_dimensional and d.equalities == ()
    texts = {h.text() for h in d.halfspaces}
    assert "tau1 - 8 tau2 <= 192" in texts and "-tau2 <= 24" in texts
    for h in d.halfspaces:
        assert np.linalg.norm(h.normal) == pytest.approx(1.0)


def test_eq19_scales_with_ranges():
    xi_hat = np.array([2.0, 3.0, 0.5])
    d = an.torque_domain(A17, [0, 0, 0], xi_hat)
    expected = [
        ((1.0, 0.0), 40.96 * 2.0), ((-1.0, 0.0), 40.96 * 3.0),
        ((0.0, 1.0), 5.12 * 2.0), ((0.0, -1.0), 24.0 * 0.5),
        ((1.0, -8.0), 192.0 * 0.5), ((-1.0, 8.0), 40.96 * 3.0),
    ]
    assert _scaled_set(d) == sorted((n, round(v, 9)) for n, v in expected)


def _support_lp(domain, c):
    A_ub = np.array([h.normal for h in domain.halfspaces])
    b_ub = np.array([h.offset for h in domain.halfspaces])
    A_eq = np.array([e[0] for e in domain.equalities]) if domain.equalities else None
    b_eq = np.array([e[1] for e in domain.equalities]) if domain.equalities else None
    res = linprog(-np.asarray(c), A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                  bounds=[(None, None)] * domain.n, method="highs")
    assert res.status == 0
    return -res.fun


@pytest.mark.parametrize("seed", [0, 1])
def test_three_dof_domain_matches_zonotope_support_function(seed):
    rng = np.random.default_rng(seed)
    A = np.array([[-16.0, 16.0, 16.0, -16.0], [0.0, -24.0, 12.0, 12.0], [0.0, 0.0, 18.0, -18.0]])
    lo = np.array([0.1, 0.0, 0.2, 0.0])
    hi = np.array([1.0, 2.0, 1.5, 0.7])
    d = an.torque_domain(A, lo, hi)
    assert len(d.halfspaces) <= 2 * math.comb(4, 2)
    for _ in range(20):
        c = rng.standard_normal(3)
        exact = max(float(c @ A @ xi) for xi in np.array(np.meshgrid(*zip(lo, hi))).T.reshape(-1, 4))
        assert _support_lp(d, c) == pytest.approx(exact, rel=1e-9, abs=1e-9)
    for _ in range(50):
        assert d.contains(A @ rng.uniform(lo, hi))


def test_parallel_facet_normals_are_merged():
    # columns 1 and 2 are parallel: only 2 distinct normals in 2-D (plus the third)
    A = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, 1.0]])
    d = an.torque_domain(A, [0, 0, 0], [1, 1, 1])
    assert len(d.halfspaces) == 4


def test_failure_domains_remove_the_column():
    lo, hi = np.zeros(3), np.ones(3)
    fails = an.failure_domains(A17, lo, hi, -np.ones(3), np.ones(3))
    assert len(fails) == 3
    for j, d in enumerate(fails):
        ref = an.torque_domain(np.delete(A17, j, axis=1), -np.ones(2), np.ones(2))
        assert _scaled_set(d) == _scaled_set(ref)
        assert d.full_dimensional  # R2: single-failure tolerant
    # motor 3 failed: only lines 1, 2 -> |tau2| <= 5.12 and |tau1 - 8 tau2| <= 40.96
    assert _scaled_set(fails[2]) == sorted([((0.0, 1.0), 5.12), ((0.0, -1.0), 5.12),
                                            ((1.0, -8.0), 40.96), ((-1.0, 8.0), 40.96)])
    # with the redundant (unidirectional) bounds the failure domain misses the origin
    uni = an.failure_domains(A17, lo, hi)
    assert all(d.origin_margin() <= 1e-12 for d in uni)


def test_fatal_failure_gives_a_flat_domain():
    A = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]])  # violates R2 at column 3
    d = an.torque_domain(A, -np.ones(3), np.ones(3), failed=2)
    assert d.dimension == 1 and not d.full_dimensional
    assert len(d.equalities) == 1
    assert d.contains([1.5, 0.0]) and not d.contains([0.0, 0.5])
    assert d.origin_margin() == 0.0


def test_domain_origin_margin_and_contains():
    d = an.torque_domain(A17, [0, 0, 0], [1, 1, 1])
    assert d.contains([0.0, 0.0]) and d.contains([40.96, 5.12]) and not d.contains([41.0, 0.0])
    # the closest facet to the origin: tau1 - 8 tau2 >= -40.96 at distance 40.96 / sqrt(65)
    assert d.origin_margin() == pytest.approx(min(5.12, 40.96 / math.sqrt(65)))


def test_actuator_bounds_with_preload():
    lo, hi = an.actuator_bounds([1, -1, 0], [1.0, 2.0, 3.0], [0.1, 0.2, 0.5])
    assert lo.tolist() == [0.1, -2.0, -3.0]
    assert hi.tolist() == [1.0, -0.2, 3.0]
    with pytest.raises(ValueError, match="preload margin"):
        an.actuator_bounds([1], [1.0], [1.0])


# ----------------------------------------------------------------- sizing


def test_sizing_lp_equals_eq25_on_2dof_points():
    rng = np.random.default_rng(3)
    for _ in range(5):
        P = rng.uniform(-3, 3, size=(6, 2))
        lp = an.size_actuators(A17, P, [1, 1, 1])
        assert lp["feasible"] and lp["componentwise"]
        assert np.allclose(lp["ranges"], an.chang_tsai_eq25(A17, P), rtol=1e-7, atol=1e-9)


def test_sizing_box_is_tight_and_covers():
    P = an.box_vertices([-2.0, -1.0], [2.0, 1.0])
    res = an.size_actuators(A17, P, [1, 1, 1])
    R = np.array(res["ranges"])
    # closed form from eq. (19): R1 >= max(tau1, tau2/5.12 ... ) evaluated on the box
    assert R == pytest.approx([max(2 / 40.96, 1 / 5.12), max(2 / 40.96, (2 + 8) / 40.96), max(1 / 24, (2 + 8) / 192)])
    d = an.torque_domain(A17, np.zeros(3), R * (1 + 1e-9))
    assert all(d.contains(p) for p in P)
    for j in range(3):  # shrinking any single range loses a required point
        Rs = R.copy()
        Rs[j] *= 0.99
        d = an.torque_domain(A17, np.zeros(3), Rs)
        assert not all(d.contains(p) for p in P)


def test_sizing_with_preload_margin():
    P = an.box_vertices([1.0, 1.0])
    m = 0.05
    res = an.size_actuators(A17, P, [1, 1, 1], preload=m)
    base = an.size_actuators(A17, P, [1, 1, 1])
    assert res["feasible"] and all(r >= m for r in res["ranges"])
    assert all(a >= b - 1e-12 for a, b in zip(res["ranges"], base["ranges"]))
    lo, hi = an.actuator_bounds([1, 1, 1], np.array(res["ranges"]) * (1 + 1e-9) + 1e-12, m)
    d = an.torque_domain(A17, lo, hi)
    assert all(d.contains(p) for p in P)


def test_sizing_single_failures_closed_form():
    P = an.box_vertices([-2.0, -1.0], [2.0, 1.0])
    for j in range(3):
        res = an.size_actuators(A17, P, [0, 0, 0], failed=j)
        sub = np.delete(A17, j, axis=1)
        need = np.max(np.abs(np.linalg.solve(sub, P.T)), axis=1)
        assert res["feasible"] and res["ranges"][j] == 0.0
        assert np.allclose(np.delete(res["ranges"], j), need, rtol=1e-7)
    # keeping the preload senses after a failure cannot reach the whole box
    assert not an.size_actuators(A17, P, [1, 1, 1], failed=0)["feasible"]


def test_sizing_bidirectional_redundant_is_minimum_sum():
    P = an.box_vertices([1.0, 1.0])
    res = an.size_actuators(A17, P, [0, 0, 0])
    assert res["feasible"]
    d = an.torque_domain(A17, -np.array(res["ranges"]) * (1 + 1e-9), np.array(res["ranges"]) * (1 + 1e-9))
    assert all(d.contains(p) for p in P)


def test_eq25_one_dof_twin_gear():
    A = np.array([[-3.0, -3.0]])  # Chang & Tsai eq. (2) with Nf/N = 3; null vector [1, -1]
    As = A * np.array([1.0, -1.0])  # flip motor 2's axis so the null vector is positive
    P = np.array([[6.0], [-3.0]])
    assert an.chang_tsai_eq25(As, P) == pytest.approx([1.0, 2.0])
    assert an.size_actuators(As, P, [1, 1])["ranges"] == pytest.approx([1.0, 2.0])


# ----------------------------------------------------------------- isotropy


def test_chen_eq35_jtj():
    M = an.jtj_planar_2r(0.2286, 0.1778, math.radians(112.885))
    assert np.round(M, 5).tolist() == JTJ35.tolist()
    # and from the 2R Jacobian directly
    th1, th2, a1, a2 = 0.3, math.radians(112.885), 0.2286, 0.1778
    J = np.array([[-a1 * math.sin(th1) - a2 * math.sin(th1 + th2), -a2 * math.sin(th1 + th2)],
                  [a1 * math.cos(th1) + a2 * math.cos(th1 + th2), a2 * math.cos(th1 + th2)]])
    assert np.allclose(J.T @ J, M, atol=1e-12)


def test_chen_eq50_wrist_jtj():
    assert np.round(an.jtj_wrist(math.radians(50.0)), 4).tolist() == JTJ50.tolist()


def test_chen_eq53_isotropic_wrist():
    iso = an.isotropy(an.jtj_wrist(math.radians(50.0)), WRIST53)
    assert iso["isotropic"]
    assert iso["condition_number"] == pytest.approx(1.0, abs=1e-3)  # printed precision of eq. (53)
    assert iso["kv_min"] == pytest.approx(0.047566, rel=1e-4)  # Chen: k_v = 0.047566 m
    assert iso["kv_max"] == pytest.approx(0.047566, rel=1e-4)
    assert iso["eq13_residual"] < 1e-3


def test_chen_eq37_g2_2_two_dof_isotropic():
    # a11 = 8.89, a12 = 21.06, (b21)_1 = 2 (Chen sec. 6.2) on the eq. (35) pose
    A = np.array([[8.89, 21.06], [8.89 * 2.0, 0.0]])
    iso = an.isotropy(JTJ35, A)
    assert iso["condition_number"] == pytest.approx(1.0, abs=2e-3)
    assert iso["isotropic"]


def test_isotropy_of_arm2_is_not_isotropic_and_extremes_bound_the_ratio():
    M = JTJ35
    iso = an.isotropy(M, A17)
    assert not iso["isotropic"] and iso["condition_number"] > 1.5
    rng = np.random.default_rng(0)
    for _ in range(50):
        th = rng.standard_normal(2)
        kv = math.sqrt(th @ M @ th / (th @ A17 @ A17.T @ th))  # Chen eq. (11)
        assert iso["kv_min"] - 1e-12 <= kv <= iso["kv_max"] + 1e-12
    assert iso["condition_number"] == pytest.approx((iso["kv_max"] / iso["kv_min"]) ** 2)


def test_isotropy_errors():
    with pytest.raises(ValueError, match="symmetric"):
        an.isotropy([[1.0, 0.2], [0.0, 1.0]], A17)
    with pytest.raises(ValueError, match="rows"):
        an.isotropy(np.eye(3), A17)
    with pytest.raises(ValueError, match="full row rank"):
        an.isotropy(np.eye(2), [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])


# ----------------------------------------------------------------- input validation and report


@pytest.mark.parametrize(
    "bad,msg",
    [
        ([[1, 2], [3]], "different lengths"),
        ([], "empty"),
        ([["a", 1]], "numbers"),
        ([[float("nan"), 1.0]], "finite"),
        ([1, 2, 3], "list of rows"),
        ([[1.0], [2.0]], "K >= N"),
        ("abc", "list of rows"),
    ],
)
def test_malformed_matrices(bad, msg):
    with pytest.raises(ValueError, match=msg):
        an.check_rules(bad)


def test_wrong_sizes():
    with pytest.raises(ValueError, match="3 value"):
        an.torque_domain(A17, [0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="2 components"):
        an.size_actuators(A17, [[1.0, 2.0, 3.0]], [1, 1, 1])
    with pytest.raises(ValueError, match="senses"):
        an.size_actuators(A17, [[1.0, 2.0]], [1, 1])
    with pytest.raises(ValueError, match="k = n \\+ 1"):
        an.chang_tsai_eq25(np.eye(2), [[1.0, 1.0]])
    with pytest.raises(ValueError, match="lower bound"):
        an.torque_domain(A17, [1, 0, 0], [0, 1, 1])


def test_analyze_report_is_strict_json_and_complete():
    P = an.box_vertices([2.0, 1.0])
    rep = an.analyze(A17, max_torque=1.0, required=P, jtj=JTJ35, line_names=["m1", "m2", "m3"])
    text = json.dumps(rep, allow_nan=False)
    back = json.loads(text)
    assert back["pattern"]["label"] == "g2s-2"
    assert back["null_space"]["null_vector_integer"] == [75, 75, 16]
    assert back["admissible"] is True
    assert back["preload"]["senses"] == [1, 1, 1] and back["preload"]["feasible"]
    assert len(back["domain"]["redundant"]["halfspaces"]) == 6
    assert [f["failed"] for f in back["domain"]["failures"]] == [1, 2, 3]
    assert back["sizing"]["eq25"] == pytest.approx(back["sizing"]["redundant"]["ranges"], rel=1e-7)
    assert back["sizing"]["envelope"] == pytest.approx(
        np.max([back["sizing"]["redundant"]["ranges"]] + [f["ranges"] for f in back["sizing"]["failures"]], axis=0))
    assert "condition_number" in back["isotropy"]


def test_analyze_square_and_bad_senses():
    rep = an.analyze(np.array([[1.0, 1.0], [1.0, 0.0]]))
    assert rep["preload"]["senses"] == [0, 0] and rep["admissible"]
    assert rep["pattern"]["label"] == "g2-2"
    rep = an.analyze(A17, senses=[1, -1, 1])
    assert rep["preload"]["feasible"] is False
