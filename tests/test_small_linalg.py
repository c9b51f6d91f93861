"""The supervisor's compiled small algebra agrees with the same code in numpy."""
import numpy as np
import pytest

from supervisor import small_linalg


@pytest.mark.parametrize("n,k", [(2, 3), (3, 4), (3, 6)])
def test_compiled_equals_numpy(n, k):
    # numba compiles the very functions numpy runs (supervisor.jit): same results
    rng = np.random.default_rng(n * 10 + k)
    for _ in range(20):
        a = rng.normal(size=(n, k))
        j = np.ascontiguousarray(a.T)
        lo, hi = small_linalg.gram_eigenvalue_range(a)
        plo, phi = small_linalg.gram_eigenvalue_range.py_func(a)
        assert lo == pytest.approx(plo, rel=1e-9, abs=1e-12) and hi == pytest.approx(phi, rel=1e-12)
        sv = np.linalg.svd(a, compute_uv=False)
        assert np.sqrt(hi) == pytest.approx(sv[0], rel=1e-12)
        y = rng.normal(size=k)
        every = np.ones(k, bool)
        press = small_linalg.press_residuals(a, y, every)
        np.testing.assert_allclose(press, small_linalg.press_residuals.py_func(a, y, every), rtol=1e-9, atol=1e-12)
        use = every.copy()
        use[rng.integers(k)] = False  # a line left out: NaN there, the others fitted without it
        if np.count_nonzero(use) > n:
            masked = small_linalg.press_residuals(a, y, use)
            assert np.isnan(masked[~use]).all()
            np.testing.assert_allclose(masked[use], small_linalg.press_residuals(a[:, use], y[use], np.ones(k - 1, bool)), rtol=1e-12)
        if k > n + 1:  # every row predictable from the others: the identity equals refitting without it
            for i in range(k):
                others = np.arange(k) != i
                fit = np.linalg.lstsq(j[others], y[others], rcond=None)[0]
                assert press[i] == pytest.approx(y[i] - j[i] @ fit, rel=1e-8, abs=1e-10)


def test_singular_systems_raise_like_numpy():
    a = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])  # rank 1
    with pytest.raises(np.linalg.LinAlgError):
        small_linalg.press_residuals(a, np.ones(3), np.ones(3, bool))


def test_scaled_sigma_ratio_is_the_conditioning_of_the_scaled_normalised_columns():
    rng = np.random.default_rng(3)
    for k in (3, 4, 6):
        a = rng.normal(size=(3, k))
        row_scale = np.array([1.0, 1.0, 1 / 0.07])
        b = a * row_scale[:, None]
        b = b / np.linalg.norm(b, axis=0)
        sv = np.linalg.svd(b, compute_uv=False)
        assert small_linalg.scaled_sigma_ratio(a, row_scale) == pytest.approx(sv[-1] / sv[0], rel=1e-9)
        assert small_linalg.scaled_sigma_ratio.py_func(a, row_scale) == pytest.approx(sv[-1] / sv[0], rel=1e-9)
    assert small_linalg.scaled_sigma_ratio(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]), np.ones(2)) == pytest.approx(0.0, abs=1e-7)
