"""Mechanism descriptions: structure matrices from tooth numbers, validation, TOML files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.mechanism import MechanismError, TransmissionLine
from redundant_hil.mechanism.builtins import arm2_structure_matrix

DATA = Path(__file__).parent / "data"


def test_arm2_reproduces_chang_tsai_eq16_and_eq17_exactly():
    assert arm2_structure_matrix(flip_motor2=False).tolist() == [[40.96, 40.96, 0.0], [5.12, 0.0, -24.0]]
    assert mechanism.load("arm2").structure_matrix().tolist() == [[40.96, -40.96, 0.0], [5.12, 0.0, -24.0]]
    a16 = arm2_structure_matrix(flip_motor2=False)
    assert np.allclose(a16 @ [75, -75, 16], 0.0) and np.allclose(mechanism.load("arm2").structure_matrix() @ [75, 75, 16], 0.0)


@pytest.mark.parametrize("name,n,k", [("twin1", 1, 2), ("arm2", 2, 3), ("arm2-direct", 2, 2), ("wrist3", 3, 4)])
def test_builtins_have_the_documented_shape_and_a_positive_null_combination(name, n, k):
    mech = mechanism.load(name)
    assert (mech.n, mech.k) == (n, k)
    assert mech.source
    a = mech.structure_matrix()
    if k > n:
        # Unidirectional feasibility: the preload directions s_i span a null vector with s_i mu_i > 0.
        mu = np.linalg.svd(a)[2][-1]
        s = mech.array("preload_sense")
        assert np.all(s * mu > 0) or np.all(s * mu < 0)
    else:
        assert all(line.preload_sense == 0 for line in mech.lines)
        assert np.linalg.matrix_rank(a) == n


def test_toml_with_tooth_numbers_matches_builtin_arm2():
    mech = mechanism.load(str(DATA / "arm2_teeth.toml"))
    assert mech.structure_matrix().tolist() == mechanism.load("arm2").structure_matrix().tolist()
    assert mech.joint_names == ("shoulder", "elbow")
    assert mech.lines[0].clearance_rad == 0.05


def test_toml_with_explicit_matrix(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('structure_matrix = [[1.0, -2.0]]\n[body]\nkind = "diagonal"\ninertia_kgm2 = [0.5]\n'
                 '[[lines]]\npreload_sense = 1\n[[lines]]\npreload_sense = 1\n')
    mech = mechanism.load_file(f)
    assert mech.structure_matrix().tolist() == [[1.0, -2.0]] and mech.name == "m"


@pytest.mark.parametrize(
    "text,key,expected",
    [
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n', "lines", "array of tables"),
        ('colour = 1\n[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\ncolumn = [1.0]\n', "top level", "unknown key"),
        ('[body]\nkind = "blob"\n[[lines]]\ncolumn = [1.0]\n', "body.kind", "expected one of"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [-1.0]\n[[lines]]\ncolumn = [1.0]\n', "body", "inertia_kgm2[0]"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\ncolumn = [1.0, 2.0]\n', "lines[0].column", "expected 1 numbers"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\ncolumn = [1.0]\nclearance_rad = -0.1\n', "lines[0]", "clearance_rad"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\nfirst_joint = 3\nstages = [[[1, 2]]]\n', "lines[0]", "first_joint"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\nfirst_joint = 1\nstages = [[[1, 0]]]\n', "lines[0]", "non-zero tooth"),
        ('[body]\nkind = "diagonal"\ninertia_kgm2 = [1.0]\n[[lines]]\ncolumn = [1.0]\nwidth = 3\n', "lines[0]", "unknown key"),
        ('[body\n', "", "not valid TOML"),
    ],
)
def test_malformed_file_names_file_key_and_expectation(tmp_path, text, key, expected):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(MechanismError) as err:
        mechanism.load_file(f)
    msg = str(err.value)
    assert str(f) in msg and key in msg and expected in msg


@pytest.mark.parametrize(
    "field,value",
    [("clearance_rad", -0.01), ("rotor_inertia_kgm2", 0.0), ("stiffness_nm_per_rad", float("nan")), ("preload_sense", 2), ("encoder_counts_per_rev", 0)],
)
def test_line_validation_names_the_field(field, value):
    with pytest.raises(MechanismError, match=field):
        TransmissionLine(name="x", **{field: value})


def test_shape_mismatch_is_rejected():
    arm = mechanism.load("arm2")
    with pytest.raises(MechanismError, match="lines"):
        mechanism.Mechanism(name="bad", transmission=arm.transmission, body=arm.body, lines=arm.lines[:2])
    with pytest.raises(MechanismError, match="unknown mechanism"):
        mechanism.load("arm7")
