"""Pattern enumeration against Chang & Tsai Table 1 / Table 2 and Chen Fig. 5-7, Table I."""
from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from redundant_hil.mechanism import enumeration as en


def rows(p):
    return p.rows()


def test_table1_chang_tsai_two_dof_k3():
    pats = en.enumerate_patterns(2, 3)
    assert [p.label for p in pats] == ["g3-1", "g3-2", "g2s-1", "g2s-2"]
    got = {p.label: rows(p) for p in pats}
    assert got["g3-1"] == ["# # #", "# # #"]
    assert got["g3-2"] == ["# # #", "# # 0"]
    assert got["g2s-1"] == ["# # 0", "# # #"]
    assert got["g2s-2"] == ["# # 0", "# 0 #"]


def test_chen_fig5_two_dof_k2():
    pats = en.enumerate_patterns(2, 2)
    got = {p.label: rows(p) for p in pats}
    assert list(got) == ["g2-1", "g2-2", "gs-1", "gs-2"]
    assert got["g2-1"] == ["# #", "# #"]
    assert got["g2-2"] == ["# #", "# 0"]  # Chen eq. (37): [[a11, a12], [a11 b21, 0]]
    assert got["gs-1"] == ["# 0", "# #"]
    assert got["gs-2"] == ["# 0", "0 #"]


def test_chen_fig6_thirty_three_dof_matrices():
    pats = en.enumerate_patterns(3, 3)
    assert len(pats) == 30
    assert en.family_counts(pats) == {"g3": 5, "g2s": 8, "g2e": 5, "gs2": 6, "gse": 6}
    by = {p.label: p for p in pats}
    # Chen eq. (9) is g3-3: columns [1], [1-3], [1-3]
    eq9 = np.array([[1, 1, 1], [0, 1, 1], [0, 1, 1]], dtype=bool)
    assert en.identify(eq9.astype(float)).label == "g3-3"
    # the six-non-zero matrices whose (1,3) element of A A^T vanishes structurally
    for label in ("g2s-6", "gs2-3"):
        p = by[label].matrix
        assert p.sum() == 6
        assert not np.any(p[0] & p[2])
    # diagonal is gse-6, full is g3-1
    assert rows(by["gse-6"]) == ["# 0 0", "0 # 0", "0 0 #"]
    assert by["g3-1"].matrix.all()


def test_chang_tsai_table2_three_dof_k4_families():
    pats = en.enumerate_patterns(3, 4)
    counts = en.family_counts(pats)
    assert list(counts) == ["g4", "g3s", "g3e", "g2s2", "g2se"]  # the five families of Table 2
    assert counts == {"g4": 5, "g3s": 8, "g3e": 5, "g2s2": 8, "g2se": 8}
    assert "g2se-6" in {p.label for p in pats}  # used for Fig. 4
    for p in pats:
        assert p.k == 4 and p.matrix.sum(axis=1).min() >= 2


def test_builtin_matrices_are_identified():
    arm2 = np.array([[40.96, -40.96, 0], [5.12, 0, -24]])
    assert en.identify(arm2).label == "g2s-2"  # Chang & Tsai Fig. 2 / 3 is built from g2s-2
    wrist3 = np.array([[-16.0, 16.0, 16.0, -16.0], [0.0, -24.0, 12.0, 12.0], [0.0, 0.0, 18.0, -18.0]])
    p = en.identify(wrist3)
    assert p.family == "g4"
    # column order does not matter (R4)
    assert en.identify(wrist3[:, [3, 1, 0, 2]]).label == p.label
    assert en.identify(np.array([[1.0, 0, 1], [1, 1, 0], [0, 0, 1]])) is None  # R3 violated


def _random_numeric_r2(pattern, rng, trials=3):
    n, k = pattern.shape
    for _ in range(trials):
        vals = pattern * rng.uniform(0.5, 2.0, size=pattern.shape) * rng.choice([-1, 1], size=pattern.shape)
        ok = True
        if k == n:
            ok = abs(np.linalg.det(vals)) > 1e-9
        else:
            for j in range(k):
                if np.linalg.matrix_rank(np.delete(vals, j, axis=1)) < n:
                    ok = False
        if ok:
            return True
    return False


@pytest.mark.parametrize("n,k", [(2, 2), (2, 3), (3, 3), (3, 4), (2, 4)])
def test_structural_rank_agrees_with_random_gear_ratios(n, k):
    """R2 on a pattern = generic non-singularity; matching and random entries must agree."""
    rng = np.random.default_rng(7)
    intervals = [(a, b) for a in range(n) for b in range(a, n)]
    admissible = {p.columns for p in en.enumerate_patterns(n, k)}
    seen = set()
    for combo in itertools.combinations_with_replacement(intervals, k):
        cols = tuple(sorted(combo, key=lambda c: (c[0], -(c[1] - c[0]))))
        seen.add(cols)
        m = np.zeros((n, k), dtype=bool)
        for j, (a, b) in enumerate(cols):
            m[a:b + 1, j] = True
        numeric = _random_numeric_r2(m, rng)
        if k > n:
            numeric = numeric and m.sum(axis=1).min() >= 2
        assert numeric == (cols in admissible), (cols, numeric)
    assert admissible <= seen


def test_patterns_are_distinct_up_to_column_permutation_and_satisfy_r3():
    for n, k in [(3, 3), (3, 4), (4, 4)]:
        pats = en.enumerate_patterns(n, k)
        keys = {tuple(sorted(p.columns)) for p in pats}
        assert len(keys) == len(pats)
        labels = [p.label for p in pats]
        assert len(set(labels)) == len(labels)
        for p in pats:
            for j in range(p.k):
                nz = np.flatnonzero(p.matrix[:, j])
                assert nz.size and nz[-1] - nz[0] + 1 == nz.size


def test_four_dof_is_fast_and_counts_are_stable():
    t0 = time.perf_counter()
    p44 = en.enumerate_patterns(4, 4)
    p45 = en.enumerate_patterns(4, 5)
    assert time.perf_counter() - t0 < 5.0
    assert len(p44) == 337 and len(p45) == 442
    assert en.family_counts(p45)["g5"] == 14
    assert {p.family[-1] for p in p44} >= {"w"}  # the 4th axis letter


def test_one_dof():
    assert [p.label for p in en.enumerate_patterns(1, 1)] == ["g-1"]
    assert [p.label for p in en.enumerate_patterns(1, 2)] == ["g2-1"]  # Chang & Tsai Fig. 1


@pytest.mark.parametrize("n,k,msg", [(3, 2, "K >= N"), (0, 1, "N must be >= 1"), (-1, 3, "N must be >= 1")])
def test_impossible_requests(n, k, msg):
    with pytest.raises(ValueError, match=msg):
        en.enumerate_patterns(n, k)


def test_too_large_request_is_refused():
    with pytest.raises(ValueError, match="limit"):
        en.enumerate_patterns(9, 12)


def test_labels():
    assert en.family_label([0, 0, 1, 2]) == "g2se"
    assert en.family_label([0, 1, 1]) == "gs2"
    assert en.family_label([0, 3, 4]) == "gwj5"


# Chen Table I: which k = n = 3 patterns can be made isotropic when some (J^T J)_ij vanish.
TABLE_I = {
    ("12",): {"g3-1", "g3-2", "g3-3", "g3-4", "g3-5", "g2s-1", "g2s-2", "g2s-3", "g2s-4", "g2e-1", "g2e-2"},
    ("13",): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2s-6", "g2s-8", "g2e-1", "gs2-3", "gs2-4", "gse-3"},
    ("23",): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2s-3", "g2s-5", "g2e-1", "gs2-1", "gs2-2", "gse-1"},
    ("12", "13"): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2s-6", "g2e-1", "gs2-5", "gs2-6", "gse-5"},
    ("12", "23"): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2s-3", "g2e-1"},
    ("13", "23"): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2e-1", "g2e-4", "g2e-5", "gse-4"},
    ("12", "13", "23"): {"g3-1", "g3-2", "g3-3", "g2s-1", "g2s-2", "g2e-1", "g2e-4", "gse-6"},
}
# The counting rule also admits these two, which the printed table leaves out.  Both are
# realisable: gs2-3 = [a 0 0; b c e; 0 d f] needs only cd + ef = 0 for (13),(23) = 0, and
# gs2-5 = [a 0 0; 0 c e; 0 d f] is then diagonal A A^T.  (By the row-reversal symmetry
# g <-> e they mirror g2e-4, which the table does list.)
TABLE_I_OMISSIONS = {("13", "23"): {"gs2-3"}, ("12", "13", "23"): {"gs2-5"}}


def _zero_mask(pairs):
    z = np.zeros((3, 3), dtype=bool)
    for p in pairs:
        i, j = int(p[0]) - 1, int(p[1]) - 1
        z[i, j] = z[j, i] = True
    return z


def test_chen_fig7_fifteen_isotropic_candidates():
    pats = en.enumerate_patterns(3, 3)
    ok = [p.label for p in pats if en.isotropy_compatible(p.matrix, np.zeros((3, 3), dtype=bool))]
    assert len(ok) == 15
    assert "g2s-6" not in ok and "gs2-3" not in ok  # six non-zeros but (AA^T)_13 = 0


@pytest.mark.parametrize("pairs", list(TABLE_I))
def test_chen_table1_isotropy_with_zero_elements(pairs):
    pats = en.enumerate_patterns(3, 3)
    ok = {p.label for p in pats if en.isotropy_compatible(p.matrix, _zero_mask(pairs))}
    assert ok == TABLE_I[pairs] | TABLE_I_OMISSIONS.get(pairs, set())


def test_chen_table1_omission_is_really_realisable():
    """gs2-3 with (J^T J)_13 = (J^T J)_23 = 0: solve eq. (13) explicitly."""
    from redundant_hil.mechanism.analysis import isotropy

    M = np.array([[1.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 1.0]])  # (13) = (23) = 0
    a = 1.0
    b = M[0, 1] / a
    p, q = M[1, 1] - b * b, M[2, 2]
    t = 0.4
    c, e = np.sqrt(p) * np.cos(t), np.sqrt(p) * np.sin(t)
    d, f = -np.sqrt(q) * np.sin(t), np.sqrt(q) * np.cos(t)
    A = np.array([[a, 0, 0], [b, c, e], [0, d, f]])
    assert en.identify(A).label == "gs2-3"
    assert isotropy(M, A)["condition_number"] == pytest.approx(1.0, abs=1e-12)


def test_identify_round_trip_and_family_patterns():
    for n, k in [(2, 3), (3, 3), (3, 4), (4, 5)]:
        pats = en.enumerate_patterns(n, k)
        for p in pats:
            assert en.identify(p.matrix.astype(float)) == p
        for fam in en.family_counts(pats):
            axes = [a for a, _ in next(p for p in pats if p.family == fam).columns]
            assert en.family_patterns(n, axes) == [p for p in pats if p.family == fam]


def test_identify_is_cheap_for_large_mechanisms():
    t0 = time.perf_counter()
    p = en.identify(np.triu(np.ones((7, 8))))
    assert p is not None and p.family == "g8"
    assert time.perf_counter() - t0 < 2.0


def test_hil_cli_registers_the_commands():
    cli = pytest.importorskip("redundant_hil.tools.cli")
    assert "redundant_hil.tools.cmd_analyze" in cli.COMMAND_MODULES and "redundant_hil.tools.cmd_enumerate" in cli.COMMAND_MODULES
    try:
        parser = cli.build_parser()
    except ImportError as exc:  # another team's command module is not there yet
        pytest.skip(f"hil parser cannot be built yet: {exc}")
    args = parser.parse_args(["enumerate", "--dof", "2", "--actuators", "3"])
    assert callable(args.func)
