"""Small dense algebra of the supervisor's cycle (matrices of 2..6 rows and columns).

At these sizes numpy's ``linalg`` costs ~8 µs a call, nearly all of it the Python wrapper
around LAPACK; the same LAPACK routines called from numba cost ~1-2 µs, and a
pose-dependent machine (3-RRR) makes several such calls a cycle (see supervisor.jit).
In the cycle, with the caches cold, a LAPACK call from numba costs several times that:
``press_residuals``, called every cycle on every machine, is plain loops instead.
Results agree with numpy to rounding (the tests compare them); a singular system raises
``numpy.linalg.LinAlgError`` either way.
"""
from __future__ import annotations

import numpy as np

from .jit import compiled_lazily


@compiled_lazily
def gram_eigenvalue_range(a):
    """(smallest, largest) eigenvalue of A A^T: sigma_min^2 and sigma_max^2 of a wide A."""
    lam = np.linalg.eigvalsh(a @ a.T)
    return lam[0], lam[-1]


@compiled_lazily
def press_residuals(a, y, use):
    """Leave-one-out (PRESS) residuals of the least-squares fit of y (k) by the rows
    J_i = A[:, i]^T (A: n x k) of the lines with ``use``: e_i / (1 - h_ii), with
    e = y - J beta, beta = (J^T J)^-1 J^T y and h_ii = J_i (J^T J)^-1 J_i^T over those
    rows -- what y_i misses from the fit of the *other* rows, without refitting per row.
    NaN for the lines not used, and where 1 - h_ii <= 1e-9 (a row the others cannot
    predict). Written as loops over the n x n normal equations (Cholesky): numba's
    LAPACK calls cost more than this whole function at these sizes."""
    n, k = a.shape
    chol = np.zeros((n, n))  # J^T J, lower triangle, then its Cholesky factor L in place
    rhs = np.zeros(n)        # J^T y
    for i in range(k):
        if use[i]:
            for r in range(n):
                rhs[r] += a[r, i] * y[i]
                for c in range(r + 1):
                    chol[r, c] += a[r, i] * a[c, i]
    for c in range(n):
        pivot = chol[c, c]
        for p in range(c):
            pivot -= chol[c, p] * chol[c, p]
        if not pivot > 1e-12 * chol[c, c]:  # also NaN
            raise np.linalg.LinAlgError("the lines used do not span the joints")
        chol[c, c] = np.sqrt(pivot)
        for r in range(c + 1, n):
            s = chol[r, c]
            for p in range(c):
                s -= chol[r, p] * chol[c, p]
            chol[r, c] = s / chol[c, c]
    beta = np.empty(n)  # L z = J^T y, then L^T beta = z
    for r in range(n):
        s = rhs[r]
        for p in range(r):
            s -= chol[r, p] * beta[p]
        beta[r] = s / chol[r, r]
    for r in range(n - 1, -1, -1):
        s = beta[r]
        for p in range(r + 1, n):
            s -= chol[p, r] * beta[p]
        beta[r] = s / chol[r, r]
    out = np.full(k, np.nan)
    w = np.empty(n)
    for i in range(k):
        if use[i]:
            e = y[i]
            h_ii = 0.0  # |w|^2 with L w = J_i^T
            for r in range(n):
                e -= a[r, i] * beta[r]
                s = a[r, i]
                for p in range(r):
                    s -= chol[r, p] * w[p]
                w[r] = s / chol[r, r]
                h_ii += w[r] * w[r]
            if 1.0 - h_ii > 1e-9:
                out[i] = e / (1.0 - h_ii)
    return out


@compiled_lazily
def scaled_sigma_ratio(a, row_scale):
    """sigma_min / sigma_max of A with row i scaled by row_scale[i] and every column then
    normalised to unit length (0 for a zero matrix)."""
    b = a * row_scale.reshape(-1, 1)
    for j in range(b.shape[1]):
        b[:, j] /= np.sqrt(np.sum(b[:, j] ** 2))
    lam = np.linalg.eigvalsh(b @ b.T)
    return np.sqrt(max(lam[0], 0.0) / lam[-1]) if lam[-1] > 0 else 0.0
