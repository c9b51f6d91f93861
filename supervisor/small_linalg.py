"""Small dense algebra of the supervisor's cycle (matrices of 2..6 rows and columns).

At these sizes numpy's ``linalg`` costs ~8 µs a call, nearly all of it the Python wrapper
around LAPACK; the same LAPACK routines called from numba cost ~1-2 µs, and a
pose-dependent machine (3-RRR) makes several such calls a cycle (see supervisor.jit).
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
    e = y - H y and H = J (J^T J)^-1 J^T over those rows -- what y_i misses from the fit
    of the *other* rows, without refitting per row. NaN for the lines not used, and
    where 1 - h_ii <= 1e-9 (a row the others cannot predict)."""
    lines = np.flatnonzero(use)
    j = np.ascontiguousarray(a[:, lines].T)
    y_used = y[lines]
    hat = j @ np.linalg.solve(j.T @ j, j.T)
    e = y_used - hat @ y_used
    out = np.full(y.size, np.nan)
    for r in range(lines.size):
        left = 1.0 - hat[r, r]
        out[lines[r]] = e[r] / left if left > 1e-9 else np.nan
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
