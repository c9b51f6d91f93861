"""Small dense algebra of the supervisor's cycle (matrices of 2..6 rows and columns).

At these sizes numpy's ``linalg`` costs ~8 µs a call, nearly all of it the Python wrapper
around LAPACK. The same LAPACK routines called from numba cost ~1-2 µs in a tight loop
and several times that in a cycle, with the caches cold; a pose-dependent machine (3-RRR)
would make several such calls a cycle. So these functions are loops, on the factorisations
of mechanism.small_dense, compiled as one call each (supervisor.jit). Results agree with
numpy to rounding (the tests compare them); a singular system raises
``numpy.linalg.LinAlgError`` either way.
"""
from __future__ import annotations

import numpy as np

from redundant_hil.mechanism.small_dense import back_solve_in_place, cholesky_in_place, forward_solve_in_place, symmetric_eigenvalue_range

from .jit import compiled_lazily


@compiled_lazily
def press_residuals(a, y, use):
    """Leave-one-out (PRESS) residuals of the least-squares fit of y (k) by the rows
    J_i = A[:, i]^T (A: n x k) of the lines with ``use``: e_i / (1 - h_ii), with
    e = y - J beta, beta = (J^T J)^-1 J^T y and h_ii = J_i (J^T J)^-1 J_i^T over those
    rows -- what y_i misses from the fit of the *other* rows, without refitting per row.
    NaN for the lines not used, and where 1 - h_ii <= 1e-9 (a row the others cannot
    predict). Loops over the n x n normal equations (Cholesky, mechanism.small_dense)."""
    n, k = a.shape
    chol = np.zeros((n, n))  # J^T J (lower triangle), then its Cholesky factor L in place
    beta = np.zeros(n)       # J^T y, then (J^T J)^-1 J^T y
    for i in range(k):
        if use[i]:
            for r in range(n):
                beta[r] += a[r, i] * y[i]
                for c in range(r + 1):
                    chol[r, c] += a[r, i] * a[c, i]
    if not cholesky_in_place(chol, 1e-12):
        raise np.linalg.LinAlgError("the lines used do not span the joints")
    forward_solve_in_place(chol, beta)
    back_solve_in_place(chol, beta)
    out = np.full(k, np.nan)
    w = np.empty(n)
    for i in range(k):
        if use[i]:
            e = y[i]
            for r in range(n):
                e -= a[r, i] * beta[r]
                w[r] = a[r, i]
            forward_solve_in_place(chol, w)  # h_ii = |L^-1 J_i^T|^2
            left = 1.0 - np.sum(w * w)
            if left > 1e-9:
                out[i] = e / left
    return out


@compiled_lazily
def gram_eigenvalue_range(a, use, row_scale, unit_columns):
    """(smallest, largest) eigenvalue of B B^T: sigma_min^2 and sigma_max^2 of B, the
    columns of A (n x k) with ``use``, row i scaled by row_scale[i] and, with
    ``unit_columns``, each column then scaled to unit length (a zero column stays zero).
    Jacobi rotations on the n x n Gram matrix (mechanism.small_dense)."""
    n, k = a.shape
    g = np.zeros((n, n))
    col = np.empty(n)
    for c in range(k):
        if not use[c]:
            continue
        norm2 = 0.0
        for r in range(n):
            col[r] = row_scale[r] * a[r, c]
            norm2 += col[r] * col[r]
        w = 1.0 / norm2 if unit_columns and norm2 > 0.0 else 1.0
        for r in range(n):
            for s in range(n):
                g[r, s] += w * col[r] * col[s]
    return symmetric_eigenvalue_range(g)
