"""Small dense algebra of the supervisor's cycle (matrices of 2..6 rows and columns).

At these sizes numpy's ``linalg`` costs ~8 µs a call, nearly all of it the Python wrapper
around LAPACK; the same LAPACK routines called from numba cost ~1-2 µs, and a
pose-dependent machine (3-RRR) makes several such calls a cycle (see supervisor.jit).
In the cycle, with the caches cold, a LAPACK call from numba costs several times that,
so the functions here are plain loops (Cholesky, Jacobi rotations) instead.
Results agree with numpy to rounding (the tests compare them); a singular system raises
``numpy.linalg.LinAlgError`` either way.
"""
from __future__ import annotations

import numpy as np

from .jit import compiled_lazily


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
def gram_eigenvalue_range(a, use, row_scale, unit_columns):
    """(smallest, largest) eigenvalue of B B^T: sigma_min^2 and sigma_max^2 of B, the
    columns of A (n x k) with ``use``, row i scaled by row_scale[i] and, with
    ``unit_columns``, each column then scaled to unit length (a zero column stays zero).
    Cyclic Jacobi rotations on the n x n Gram matrix, as loops (module docstring)."""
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
    size2 = 0.0  # |G|_F^2: rotations stop once the off-diagonal part is below 1e-15 of it
    for r in range(n):
        for s in range(n):
            size2 += g[r, s] * g[r, s]
    for _ in range(50):
        off2 = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off2 += g[p, q] * g[p, q]
        if off2 <= 1e-30 * size2:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if g[p, q] == 0.0:
                    continue
                # the rotation J (c, s) in the (p, q) plane that zeroes G[p, q] of J^T G J
                tau = (g[q, q] - g[p, p]) / (2.0 * g[p, q])
                t = 1.0 / (tau + np.sqrt(1.0 + tau * tau)) if tau >= 0.0 else -1.0 / (-tau + np.sqrt(1.0 + tau * tau))
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = t * c
                for r in range(n):
                    g_rp, g_rq = g[r, p], g[r, q]
                    g[r, p], g[r, q] = c * g_rp - s * g_rq, s * g_rp + c * g_rq
                for r in range(n):
                    g_pr, g_qr = g[p, r], g[q, r]
                    g[p, r], g[q, r] = c * g_pr - s * g_qr, s * g_pr + c * g_qr
    lo, hi = g[0, 0], g[0, 0]
    for r in range(1, n):
        lo, hi = min(lo, g[r, r]), max(hi, g[r, r])
    return lo, hi
