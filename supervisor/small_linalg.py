"""Small dense algebra of the supervisor's cycle (matrices of 2..6 rows and columns),
compiled with numba when it is installed.

Why: at these sizes numpy's ``linalg`` costs ~8 µs a call, nearly all of it the Python
wrapper around LAPACK; the same LAPACK routines called from numba cost ~1-2 µs. A
pose-dependent machine (3-RRR) makes five such calls a cycle. One source for both: the
functions below are plain numpy, and numba compiles the same code on first use (the
supervisor side imports without numba, as it must on a bench without it; then numpy
runs them). Results agree to rounding (the tests compare them); a singular system
raises ``numpy.linalg.LinAlgError`` either way.
"""
from __future__ import annotations

import numpy as np


def _gram_eigenvalue_range(a):
    """(smallest, largest) eigenvalue of A A^T: sigma_min^2 and sigma_max^2 of a wide A."""
    lam = np.linalg.eigvalsh(a @ a.T)
    return lam[0], lam[-1]


def _gauss_newton_increment(a, residual):
    """dq from the normal equations (A A^T) dq = A r, A = (d phi / d q)^T of the lines used."""
    return np.linalg.solve(a @ a.T, a @ residual)


def _hat_matrix(j):
    """Least-squares hat matrix J (J^T J)^-1 J^T of a tall Jacobian J."""
    return j @ np.linalg.solve(j.T @ j, j.T)


PLAIN = {"gram_eigenvalue_range": _gram_eigenvalue_range, "gauss_newton_increment": _gauss_newton_increment,
         "hat_matrix": _hat_matrix}


def _compile() -> None:
    """Bind the public names to the compiled functions (or the plain ones without numba)."""
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency; a bare bench may lack it
        impl = PLAIN
    else:
        impl = {name: njit(cache=True)(f) for name, f in PLAIN.items()}
    globals().update(impl)


def gram_eigenvalue_range(a):
    _compile()
    return gram_eigenvalue_range(a)


def gauss_newton_increment(a, residual):
    _compile()
    return gauss_newton_increment(a, residual)


def hat_matrix(j):
    _compile()
    return hat_matrix(j)
