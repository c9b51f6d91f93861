"""Design synthesis: Chen sec. 6.2/6.3, Chang & Tsai sec. 6, Mao ch. 4-5, tooth numbers, `hil design`."""
from __future__ import annotations

import argparse
import json
import math
import tomllib

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.mechanism import analysis, design, gearing, nonreversing, synthesis
from redundant_hil.tools import cmd_design


def run(argv, capsys):
    parser = argparse.ArgumentParser(prog="hil")
    sub = parser.add_subparsers(dest="command")
    cmd_design.register(sub)
    rc = parser.parse_args(argv).func(parser.parse_args(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


# ---------------------------------------------------------------------------- Chen


def test_chen_6_2_numbers():
    r = synthesis.chen_6_2()
    # eq. (33) with the printed inputs: 0.003213 m; the paper prints 0.003128 (2.6 % lower)
    assert r["kv_m"]["recomputed"] == pytest.approx(0.003213, abs=5e-7)
    assert r["kv_m"]["relative"] == pytest.approx(-0.0265, abs=5e-4)
    # a11, a12 are the isotropic second-stage ratios in cm (8.89, 21.06 within the printed rounding)
    assert r["a11"]["recomputed_cm"] == pytest.approx(8.89, abs=0.005)
    assert r["a12"]["recomputed_cm"] == pytest.approx(21.06, abs=0.005)
    assert r["b21"]["recomputed"] == pytest.approx(2.0, abs=1e-3)
    A = np.asarray(r["structure_matrix"])
    kv = r["kv_m"]["recomputed"]
    jtj = np.asarray(r["inputs"]["jtj_printed"])
    np.testing.assert_allclose(A @ A.T, jtj / kv**2, rtol=1e-9)  # eq. (13)
    ac = list(r["acceleration_capacity"].values())
    assert ac[1] > ac[0] and ac[1] > ac[2]  # K_v of eq. (33) maximises eq. (26)


def test_chen_6_3_cubic_and_erratum():
    r = synthesis.chen_6_3()
    assert r["kv_m"]["recomputed"] == pytest.approx(0.047566, abs=1e-6)
    assert min(r["mp_printed_13_eigenvalues"]) < 0  # the printed 1513279 is not an inertia matrix
    assert r["delta_eq51_max_difference"] < 1e-9  # eq. (51) is l_m J^T J (eq. (20))
    assert abs(r["kv_with_printed_eq41_labels"] - 0.047566) > 0.1


def test_optimal_kv_minimises_q_for_n3():
    mp = np.array([[3.0, 0.2, 0.1], [0.2, 2.0, 0.0], [0.1, 0.0, 1.5]]) * 1e-2
    jtj = analysis.jtj_wrist(math.radians(50.0))
    kv = synthesis.optimal_kv(jtj, mp, 1e-5)["kv"]
    q = lambda k: k**3 * np.linalg.det(mp + 1e-5 * jtj / k**2)  # noqa: E731, eq. (28)
    assert q(kv) < q(kv * 0.97) and q(kv) < q(kv * 1.03)


def test_isotropic_redundant_pattern():
    jtj = analysis.jtj_planar_2r(0.2286, 0.1778, math.radians(112.885))
    r = synthesis.isotropic_matrix(jtj, "g2s-2")
    E = np.asarray(r["matrix"])
    np.testing.assert_allclose(E @ E.T, jtj, atol=1e-10)
    assert r["free_choices"] == 1 and r["failure_conditioning"] > 0.2
    assert all(x == 1 for x in analysis.default_senses(E * np.sign(analysis.null_vector(E))))


def test_isotropy_unreachable_pattern_is_an_error():
    with pytest.raises(ValueError, match="Axiom"):
        synthesis.isotropic_matrix(np.eye(3) + 0.2, [[1, 0, 0], [0, 1, 0], [0, 0, 1]])


# ---------------------------------------------------------------------------- tooth numbers


def test_tooth_numbers_reproduce_arm2():
    r = gearing.realise_matrix(mechanism.load("arm2").structure_matrix())
    assert r["max_relative_error"] < 1e-12
    assert r["lines"][0]["stages"][0] == [[96, 15], [96, 15]]


def test_tooth_number_rounding_error_is_reported():
    s = gearing.realise_ratio(65.546)
    assert abs(s.relative_error) < 1e-3 and len(s.pairs) == 2
    assert all(12 <= t <= 120 for p in s.pairs for t in p)
    with pytest.raises(ValueError, match="out of reach"):
        gearing.realise_ratio(500.0)


# ---------------------------------------------------------------------------- Chang & Tsai sec. 6


def _arm2_specs(elbows=(112.885, 100.0)):
    arm = mechanism.load("arm2")
    return arm, [synthesis.dynamics_coefficients(arm, [0.0, math.radians(e)]) for e in elbows]


def test_eq13_coefficients_match_the_dynamics():
    arm, (sp, _) = _arm2_specs()
    q = np.array([0.0, math.radians(112.885)])
    rng = np.random.default_rng(1)
    v, alpha = rng.normal(size=2), rng.normal(size=2)
    J = arm.body.jacobian(q)
    qd = np.linalg.solve(J, v)
    h = 1e-6
    jdot = (arm.body.jacobian(q + h * qd) - arm.body.jacobian(q - h * qd)) / (2 * h)
    qdd = np.linalg.solve(J, alpha - jdot @ qd)
    _, m, bias = arm.reflected_model(q, qd)
    tau = m @ qdd + bias
    tau13 = sp["G"].T @ alpha + np.array([v @ sp["P"][l] @ v for l in range(2)]) + sp["f"]
    np.testing.assert_allclose(tau13, tau, rtol=1e-6, atol=1e-9)


def test_eq25_rows_match_chang_tsai_eq25():
    A = mechanism.load("arm2").structure_matrix()
    c = synthesis.eq25_rows(A, [1, 1, 1])["c"]
    taus = np.random.default_rng(3).normal(size=(20, 2)) * 5
    mine = np.maximum(np.max([[taus @ c[i, j] for i in range(3) if i != j] for j in range(3)], axis=(1, 2)), 0.0)
    np.testing.assert_allclose(mine, analysis.chang_tsai_eq25(A, taus), rtol=1e-12)


def test_spec_sizing_covers_sampled_specs_and_is_tight_for_acceleration():
    arm, specs = _arm2_specs()
    A = arm.structure_matrix()
    a_s, v_s, p = 2.0, 0.3, 0.01
    r = synthesis.size_from_specs(A, [1, 1, 1], specs, a_s, v_s, preload=p)
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    dirs = np.column_stack([np.cos(ang), np.sin(ang)])
    pts = [sp["G"].T @ (a_s * da) + np.array([(v_s * dv) @ sp["P"][l] @ (v_s * dv) for l in range(2)])
           for sp in specs for da in dirs for dv in dirs[::4]]
    lp = analysis.size_actuators(A, np.array(pts), [1, 1, 1], p)
    assert np.all(np.asarray(lp["ranges"]) <= np.asarray(r["redundant"]) + 1e-9)  # the sum of maxima covers
    acc_only = synthesis.size_from_specs(A, [1, 1, 1], specs[:1], a_s, 0.0)
    fine = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    pts = [specs[0]["G"].T @ (a_s * da) for da in np.column_stack([np.cos(fine), np.sin(fine)])]
    lp = analysis.size_actuators(A, np.array(pts), [1, 1, 1], 0.0)
    np.testing.assert_allclose(lp["ranges"], acc_only["redundant"], rtol=1e-3)  # eq. (38) is the maximum


def test_cli_chen_and_chang_tsai(capsys):
    rc, out, err = run(["design", "chen", "--json"], capsys)
    data = json.loads(out)
    assert rc == 0 and data["section_6_2"]["kv_m"]["printed"] == 0.003128
    rc, out, _ = run(["design", "chang-tsai", "--poses", "112.885,100", "--preload", "0.02", "--json"], capsys)
    data = json.loads(out)
    assert rc == 0 and len(data["redundant"]) == 3 and all(x > 0.02 for x in data["redundant"])
    rc, out, err = run(["design", "chang-tsai", "--poses", "a,b"], capsys)
    assert rc == 2 and "--poses" in err


# ---------------------------------------------------------------------------- Mao


@pytest.fixture(scope="module")
def rrr3_circle():
    return nonreversing.path_statics(mechanism.load("rrr3"), "circle", n_points=41)


def test_mao_static_balance_and_printed_product(rrr3_circle):
    st = rrr3_circle
    for sol in (nonreversing.pseudo_inverse(st), nonreversing.nonredundant(st, (0, 1, 2))):
        assert sol["residual_model"] < 1e-9 and sol["residual_screws"] < 1e-9
    r = nonreversing.printed_particular_residual(st)
    assert r["solve"] < 1e-9 and r["printed_product"] > 10.0  # ARS1 * Force is not a balance
    assert np.all(nonreversing.nonredundant(st, (0, 1, 2))["xi"][:, :3].std(axis=0) > 0)
    from redundant_hil.mechanism.parallel import sign_changes

    assert list(sign_changes(nonreversing.nonredundant(st, (0, 1, 2))["xi"][:, :3])) == [2, 2, 2]
    assert list(sign_changes(nonreversing.pseudo_inverse(st)["xi"])) == [2] * 6


def test_mao_optimised_never_reverses(rrr3_circle):
    st = rrr3_circle
    r = nonreversing.mao_optimise(st, (-1, -1, 1), starts=3)
    assert r["converged"]
    xi = r["xi"]
    assert np.all(xi * np.sign(xi[0]) > 0)  # every actuator keeps the sign of its first value
    assert r["residual_model"] < 1e-9
    lo, hi = nonreversing.MEAN_BOUNDS_N
    x = np.asarray(r["x"])
    assert np.all((np.abs(x[:3]) >= lo - 1e-9) & (np.abs(x[:3]) <= hi + 1e-9))
    qp = nonreversing.per_cycle_qp(st)
    assert qp is not None and qp["residual_model"] < 1e-9
    assert np.min(np.asarray(qp["senses"]) * qp["xi"]) >= 0.02 - 1e-9


def test_cli_mao_plot(tmp_path, capsys):
    rc, out, err = run(["design", "mao", "rpr3", "--path", "circle", "--points", "31", "--starts", "1", "--signs", "+++",
                        "--plots", str(tmp_path)], capsys)
    assert rc == 0, err
    png = tmp_path / "rpr3_circle.png"
    assert png.exists() and png.read_bytes()[:4] == b"\x89PNG"
    assert "sign changes" in out


# ---------------------------------------------------------------------------- tasks


def test_task_errors_name_file_and_key(tmp_path):
    data = tomllib.loads(design.example_task_toml())
    data["mechanism"]["a1_m"] = -1
    with pytest.raises(design.TaskError, match=r"t\.toml: mechanism\.a1_m"):
        design.parse_task(data, "t.toml")
    data = tomllib.loads(design.example_task_toml())
    data["spec"]["bogus"] = 1
    with pytest.raises(design.TaskError, match=r"\[spec\] unknown key"):
        design.parse_task(data, "t.toml")
    with pytest.raises(design.TaskError, match="not found"):
        design.load_task(tmp_path / "missing.toml")


def test_task_design_and_mechanism_file(tmp_path):
    task = design.parse_task(tomllib.loads(design.example_task_toml()), "example.toml")
    d = design.synthesise(task)
    assert d["isotropy"]["condition_number"] < 1.001  # tooth numbers keep eq. (13) to 1e-3
    assert d["teeth"]["max_relative_error"] < 1e-3
    path = tmp_path / "m.toml"
    path.write_text(d["mechanism_toml"])
    mech = mechanism.load(str(path))
    np.testing.assert_allclose(mech.structure_matrix(), d["matrix"], rtol=1e-12)
    assert analysis.preload_feasible(mech.structure_matrix(), [1, 1, 1])[0]
    assert all(t >= r for t, r in zip(mech.array("max_torque_nm"), d["required_nm"]))
    assert all(t >= 2.0 * e - 1e-12 for t, e in zip(mech.array("max_torque_nm"), d["sizing"]["envelope"]))


def test_designed_machine_holds_in_closed_loop(tmp_path):
    from redundant_hil.tools import design_check

    task = design.parse_task(tomllib.loads(design.example_task_toml().replace("duration_s = 3.0", "duration_s = 2.2")
                                           .replace("fault_at_s = 1.5", "fault_at_s = 1.2")), "example.toml")
    d = design.synthesise(task)
    r = design_check.verify(task, d, tmp_path, cases_to_run=("baseline", "power_loss_m3"))  # the CLI runs all four
    assert set(r["cases"]) == {"baseline", "power_loss_m3"}
    assert r["trajectory"]["peak_speed_mps"] <= task["spec"]["speed"]
    assert r["trajectory"]["peak_acceleration_mps2"] <= task["spec"]["accel"]
    for case, c in r["cases"].items():
        assert c["passed"], (case, c)
        assert sum(c["contact_losses_before_fault"].values()) == 0
        assert max(c["peak_torque_fraction"]) < 1.0
