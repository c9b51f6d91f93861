"""`hil analyze` and `hil enumerate`: output, JSON schema, exit codes."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from redundant_hil.tools import cmd_analyze, cmd_enumerate


def run(argv, capsys):
    parser = argparse.ArgumentParser(prog="hil")
    sub = parser.add_subparsers(dest="command")
    sub.required = True
    cmd_analyze.register(sub)
    cmd_enumerate.register(sub)
    args = parser.parse_args(argv)
    rc = args.func(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


A17 = "[[40.96,-40.96,0],[5.12,0,-24]]"


def test_enumerate_text_table1(capsys):
    rc, out, err = run(["enumerate", "--dof", "2", "--actuators", "3"], capsys)
    assert rc == 0 and err == ""
    assert "4 admissible" in out
    for label in ("g3-1", "g3-2", "g2s-1", "g2s-2"):
        assert label in out
    assert "[# 0 #]" in out


def test_enumerate_json_chen_thirty(capsys):
    rc, out, _ = run(["enumerate", "--dof", "3", "--actuators", "3", "--json"], capsys)
    data = json.loads(out)
    assert rc == 0 and data["count"] == 30
    assert data["families"] == {"g3": 5, "g2s": 8, "g2e": 5, "gs2": 6, "gse": 6}
    first = data["patterns"][0]
    assert first["label"] == "g3-1" and first["pattern"] == [[1, 1, 1]] * 3
    assert set(first) >= {"label", "family", "index", "nonzeros", "actuator_axes", "columns", "pattern"}


def test_enumerate_json_table2(capsys):
    rc, out, _ = run(["enumerate", "-n", "3", "-k", "4", "--json"], capsys)
    assert list(json.loads(out)["families"]) == ["g4", "g3s", "g3e", "g2s2", "g2se"]


@pytest.mark.parametrize("argv,msg", [
    (["enumerate", "--dof", "3", "--actuators", "2"], "K >= N"),
    (["enumerate", "--dof", "0", "--actuators", "2"], "N must be >= 1"),
])
def test_enumerate_errors(argv, msg, capsys):
    rc, out, err = run(argv, capsys)
    assert rc == 2 and out == "" and msg in err and "Traceback" not in err


def test_enumerate_non_integer_is_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        run(["enumerate", "--dof", "two", "--actuators", "3"], capsys)
    assert exc.value.code == 2


def test_analyze_matrix_text_eq19(capsys):
    rc, out, err = run(["analyze", "--matrix", A17], capsys)
    assert rc == 0, err
    assert "~ [75, 75, 16]" in out
    assert "g2s-2" in out
    assert "tau1 - 8 tau2 <= 192" in out and "-tau1 + 8 tau2 <= 40.96" in out
    assert "tau2 <= 5.12" in out and "-tau2 <= 24" in out
    assert out.count("PASS") == 3


def test_analyze_matrix_json(capsys):
    rc, out, _ = run(["analyze", "--matrix", A17, "--require-box", "2,1", "--jtj",
                      "[[0.05226,0.01581],[0.01581,0.03161]]", "--json"], capsys)
    data = json.loads(out)
    assert rc == 0
    assert data["n"] == 2 and data["k"] == 3
    assert data["null_space"]["null_vector_integer"] == [75, 75, 16]
    assert {r["rule"]: r["passed"] for r in data["rules"]} == {"R1": True, "R2": True, "R3": True}
    assert len(data["domain"]["failures"]) == 3
    assert data["sizing"]["redundant"]["componentwise"] is True
    assert data["sizing"]["eq25"] == pytest.approx(data["sizing"]["redundant"]["ranges"], rel=1e-7)
    assert data["isotropy"]["source"] == "--jtj"


def test_analyze_wrist53_isotropic(capsys):
    m = "[[16.1036,9.5550,9.5550],[0,-14.8654,14.8654],[0,14.8654,14.8654]]"
    rc, out, _ = run(["analyze", "--matrix", m, "--jtj", "[[1,0,0.6428],[0,1,0],[0.6428,0,1]]", "--json"], capsys)
    iso = json.loads(out)["isotropy"]
    assert rc == 0 and iso["isotropic"] and iso["condition_number"] == pytest.approx(1.0, abs=1e-3)


def test_analyze_options(capsys):
    rc, out, _ = run(["analyze", "--matrix", A17, "--range", "1,2,0.5", "--preload", "0.1",
                      "--sense", "+,+,+", "--failure-bounds", "same", "--require-points", "[[0.5,0.1],[-0.5,-0.2]]",
                      "--json"], capsys)
    data = json.loads(out)
    assert rc == 0
    assert data["domain"]["redundant"]["lo"] == [0.1, 0.1, 0.1]
    assert data["domain"]["redundant"]["hi"] == [1.0, 2.0, 0.5]
    assert data["domain"]["failure_bounds"] == "same"
    assert len(data["sizing"]["required_points"]) == 2


def test_analyze_builtin_mechanism(capsys):
    mechanism = pytest.importorskip("mechanism")
    if not hasattr(mechanism, "load"):
        pytest.skip("mechanism.load not available")
    rc, out, err = run(["analyze", "arm2", "--pose", "0,112.885deg", "--json"], capsys)
    assert rc == 0, err
    data = json.loads(out)
    assert data["pattern"]["label"] == "g2s-2"
    assert data["preload"]["source"] == "mechanism lines" and data["preload"]["feasible"]
    # J^T J from the 2R Jacobian at theta2 = 112.885 deg is Chen eq. (35)
    assert np.allclose(data["isotropy"]["jtj"], [[0.05226, 0.01581], [0.01581, 0.03161]], atol=1e-5)


@pytest.mark.parametrize("argv,msg", [
    (["analyze", "--matrix", "[[1,2],[3]]"], "different lengths"),
    (["analyze", "--matrix", "[[1,2"], "not valid JSON"),
    (["analyze", "--matrix", "[[1],[2]]"], "K >= N"),
    (["analyze", "--matrix", '[["x",1]]'], "numbers"),
    (["analyze", "--matrix", "[]"], "empty"),
    (["analyze"], "give a mechanism"),
    (["analyze", "--matrix", A17, "--pose", "1,2,3"], "--pose"),
    (["analyze", "--matrix", A17, "--range", "1,2"], "--range"),
    (["analyze", "--matrix", A17, "--range", "-1"], "> 0"),
    (["analyze", "--matrix", A17, "--sense", "+,x,+"], "--sense"),
    (["analyze", "--matrix", A17, "--require-box", "1"], "--require-box"),
    (["analyze", "--matrix", A17, "--jtj", "[[1,0],[0,1],[0,0]]"], "--jtj"),
    (["analyze", "--matrix", A17, "--preload", "5"], "preload margin"),
    (["analyze", "no-such-mechanism"], "no-such-mechanism"),
    (["analyze", "missing/file.toml"], "not found"),
])
def test_analyze_errors_exit_2(argv, msg, capsys):
    rc, out, err = run(argv, capsys)
    assert rc == 2
    assert msg in err and err.startswith("hil analyze: error:")
    assert out == ""
