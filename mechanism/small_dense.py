"""Dense algebra on the small systems of a control cycle (2..6 unknowns), as plain loops.

numba compiles these into the kernels that call them (mechanism.compiled, plant.kernel,
supervisor.small_linalg; ``register_with_numba``): at these sizes a LAPACK call from
numba costs 1-2 µs in a tight loop and several times that in a cycle, with the caches
cold, more than these loops. As plain Python they run as written where numba is missing
(the supervisor's fallback). Arrays are float64; results go into the arguments.

numba's on-disk cache keys a kernel on its own source file only: after editing this
file, delete the callers' cached kernels (``__pycache__/*.nbi``, ``*.nbc``).
"""
from __future__ import annotations

import numpy as np


def weighted_gram(b, w, out):
    """out := B diag(w) B^T (B: n x k, w: k, out: n x n)."""
    n, k = b.shape
    for i in range(n):
        for j in range(n):
            v = 0.0
            for c in range(k):
                v += b[i, c] * w[c] * b[j, c]
            out[i, j] = v


def cholesky_in_place(m, rel_cut):
    """The lower Cholesky factor L of the symmetric positive definite m (its lower
    triangle is read), into m's lower triangle. False, m partly overwritten, when a
    pivot is <= rel_cut x the largest diagonal entry: m is singular to that tolerance."""
    n = m.shape[0]
    scale = 0.0
    for i in range(n):
        scale = max(scale, m[i, i])
    for j in range(n):
        d = m[j, j]
        for p in range(j):
            d -= m[j, p] * m[j, p]
        if not d > rel_cut * scale:  # also NaN
            return False
        m[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            v = m[i, j]
            for p in range(j):
                v -= m[i, p] * m[j, p]
            m[i, j] = v / m[j, j]
    return True


def forward_solve_in_place(lower, b):
    """b := L^-1 b for the lower triangle L of ``lower``."""
    for i in range(b.size):
        v = b[i]
        for p in range(i):
            v -= lower[i, p] * b[p]
        b[i] = v / lower[i, i]


def back_solve_in_place(lower, b):
    """b := L^-T b for the lower triangle L of ``lower``."""
    for i in range(b.size - 1, -1, -1):
        v = b[i]
        for p in range(i + 1, b.size):
            v -= lower[p, i] * b[p]
        b[i] = v / lower[i, i]


def symmetric_eigenvalue_range(g):
    """(smallest, largest) eigenvalue of the symmetric g (n x n), by cyclic Jacobi
    rotations on g in place, until its off-diagonal part is below 1e-15 of its size."""
    n = g.shape[0]
    size2 = 0.0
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


_registered = False


def register_with_numba() -> None:
    """Let numba compile calls to these functions into jitted code (once per process;
    call before the callers compile)."""
    global _registered
    if not _registered:
        from numba.extending import register_jitable

        for func in (weighted_gram, cholesky_in_place, forward_solve_in_place, back_solve_in_place, symmetric_eigenvalue_range):
            register_jitable(func)
        _registered = True
