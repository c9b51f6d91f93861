"""Compiled per-cycle path of :meth:`supervisor.allocation.TorqueAllocator.solve`.

Why: the pure-Python path (plain float lists, ``kernel="reference"``) costs
15 µs for the closed form and 40-70 µs for the active set (k = 6, a new A(q)
every cycle), most of it interpreter overhead on vectors of 2..6 elements.
This module runs the *same* algorithm -- same closed form, same start, same
working-set rules, same tolerances, same summation order -- as scalar loops in
numba.  The Python implementation in ``allocation.py`` stays the readable
reference: the tests hold the two to 1e-12 (and equal working sets and
iteration counts) on random and adversarial demands.

Entry point ``solve`` (one call per cycle) runs two steps:

``allocate``  the solve proper: input finiteness, demand clamp, closed form
              for k_H = n + 1 (n <= 3), lexicographic active set otherwise,
              warm start.  Writes the setpoints ``x`` and the working set
              ``state`` (-1 lower / +1 upper / 0 free, per drive).
``finish``    verify-and-clip of ``x`` into ``[lo, hi]`` (a separate step: it
              checks whatever ``allocate`` produced), the unallocated torque and
              its norm, and the bound detection by value when no working set is
              known (closed form with nothing pinned, hold point).

Few arguments, packed (layouts below), and the wrapper calls the compiled
entry point directly (``compiled_solve``): with caches cold -- the supervisor
runs other code between two cycles -- numba's dispatcher costs ~1 µs per
argument, more than the solve itself.  One specialization only: every array
is float64 / int64, C-contiguous (the wrapper makes sure); compiled once (or
loaded from the ``cache=True`` file in __pycache__).

Warm-start memory ``warm`` (int64, k + 2): ``warm[:k]`` the final working set
of the last active-set solve, ``FIXED`` for drives that were not movable
(``lo == hi``); ``warm[k]`` 1 when valid; ``warm[k + 1]`` 1 when the last two
active-set solves ended on the same working set (the reference's condition to
start from it).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Same constants as supervisor.allocation (which must import without numba, so it
# repeats them; tests/test_allocation_kernel.py checks that they agree).
SINGULAR_RTOL = 1e-10
RANK_CUT = 1e-10
FEAS_RTOL = 1e-9
VIOLATION_RTOL = 1e-7
TAU_CLAMP = 1e150
BIND_RTOL = 1e-12

# Return codes of ``allocate``.
BAD_A = -2
BAD_TAU = -1
NOT_ALLOCATABLE = 0
CLOSED_FORM = 1
ACTIVE_SET = 2

FIXED = 9  # warm[i]: drive i was not movable in the last active-set solve

# Layouts of the packed arguments of ``solve`` (k drives, n joints):
#   box    float64 (4, k): rows lo, hi, c (target of the secondary objective), healthy (1.0 / 0.0)
#   params float64 (2k + n + 3): q (k) = w^2 + rho, s (k) = 1/sqrt(q), v (n) torque weights,
#          then rank_tol, max_iter, warm_enabled (0.0 / 1.0)
#   iw     int64 (2k + 2): state (k), warm (k + 2, persistent)
#   out    float64 (k + n): x (k), unallocated (n)
BOX_LO, BOX_HI, BOX_C, BOX_HEALTHY = 0, 1, 2, 3


def compiled_solve():
    """``solve``'s compiled entry point for its one specialization, called
    without numba's per-call type dispatch (~10 µs with caches cold, half the
    cold-call cost).  The caller must pass exactly that specialization:
    float64 / int64 C-contiguous arrays of the layouts above and a bool --
    ``TorqueAllocator.solve`` makes sure.  Falls back to the dispatcher if
    numba's internals differ."""
    import numba

    n, k = 1, 2
    args = (np.zeros((n, k)), np.zeros(n), np.zeros((4, k)), np.zeros(params_size(n, k)),
            np.zeros(iw_size(k), np.int64), np.zeros(k + n), True)
    solve(*args)                       # compile, or load from the cache
    try:
        return solve.overloads[tuple(numba.typeof(a) for a in args)].entry_point
    except (AttributeError, KeyError):  # pragma: no cover - other numba versions
        return solve


def params_size(n, k):
    return 2 * k + n + 3


def iw_size(k):
    return 2 * k + 2


# ---------------------------------------------------------------- small dense algebra
@njit(cache=True)
def _absmax(x, m):
    """max |x[:m]| (0 for m = 0)."""
    out = 0.0
    for i in range(m):
        a = abs(x[i])
        if a > out:
            out = a
    return out


@njit(cache=True)
def _solve_sym(G, d, f, out):
    """``G[:f, :f] out = d[:f]`` for symmetric PSD G; False when numerically
    singular.  Adjugate for f <= 3 (det <= SINGULAR_RTOL (trace/f)^f is
    singular), Cholesky otherwise (pivot <= SINGULAR_RTOL trace) -- as
    ``allocation._solve_upper``.  ``out`` must not alias ``d``."""
    if f == 3:
        a, b, c = G[0, 0], G[0, 1], G[0, 2]
        dd, e, ff = G[1, 1], G[1, 2], G[2, 2]
        c11 = dd * ff - e * e
        c12 = c * e - b * ff
        c13 = b * e - c * dd
        det = a * c11 + b * c12 + c * c13
        tr = (a + dd + ff) / 3.0
        if not det > SINGULAR_RTOL * tr * tr * tr:
            return False
        c22 = a * ff - c * c
        c23 = b * c - a * e
        c33 = a * dd - b * b
        d0, d1, d2 = d[0], d[1], d[2]
        out[0] = (c11 * d0 + c12 * d1 + c13 * d2) / det
        out[1] = (c12 * d0 + c22 * d1 + c23 * d2) / det
        out[2] = (c13 * d0 + c23 * d1 + c33 * d2) / det
        return True
    if f == 2:
        a, b, dd = G[0, 0], G[0, 1], G[1, 1]
        det = a * dd - b * b
        tr = 0.5 * (a + dd)
        if not det > SINGULAR_RTOL * tr * tr:
            return False
        d0, d1 = d[0], d[1]
        out[0] = (dd * d0 - b * d1) / det
        out[1] = (a * d1 - b * d0) / det
        return True
    if f == 1:
        if G[0, 0] > 0.0:
            out[0] = d[0] / G[0, 0]
            return True
        return False
    tr = 0.0
    for i in range(f):
        tr += G[i, i]
    if not tr > 0.0:
        return False
    L = np.zeros((f, f))
    for i in range(f):
        for j in range(i + 1):
            acc = 0.0
            for p in range(j):
                acc += L[i, p] * L[j, p]
            acc = G[i, j] - acc
            if i == j:
                if not acc > SINGULAR_RTOL * tr:
                    return False
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    y = np.empty(f)
    for i in range(f):
        acc = 0.0
        for p in range(i):
            acc += L[i, p] * y[p]
        y[i] = (d[i] - acc) / L[i, i]
    for i in range(f - 1, -1, -1):
        acc = 0.0
        for p in range(i + 1, f):
            acc += L[p, i] * out[p]
        out[i] = (y[i] - acc) / L[i, i]
    return True


@njit(cache=True)
def _sigma_ratio(G, n):
    """sigma_min / sigma_max of A from its Gram matrix ``G = A A^T`` (n x n):
    closed-form eigenvalues for n <= 3 (trigonometric method for n = 3)."""
    if n == 1:
        return 1.0 if G[0, 0] > 0.0 else 0.0
    if n == 2:
        a, b, d = G[0, 0], G[0, 1], G[1, 1]
        mid = 0.5 * (a + d)
        r = math.hypot(0.5 * (a - d), b)
        lo, hi = mid - r, mid + r
    elif n == 3:
        a11, a12, a13 = G[0, 0], G[0, 1], G[0, 2]
        a22, a23, a33 = G[1, 1], G[1, 2], G[2, 2]
        q = (a11 + a22 + a33) / 3.0
        p1 = a12 * a12 + a13 * a13 + a23 * a23
        b11, b22, b33 = a11 - q, a22 - q, a33 - q
        p2 = b11 * b11 + b22 * b22 + b33 * b33 + 2.0 * p1
        if not q > 0.0:
            return 0.0
        if p2 <= 0.0:
            return 1.0                        # multiple of the identity
        p = math.sqrt(p2 / 6.0)
        det = (b11 * (b22 * b33 - a23 * a23) - a12 * (a12 * b33 - a23 * a13)
               + a13 * (a12 * a23 - b22 * a13))
        r = max(-1.0, min(1.0, 0.5 * det / (p * p * p)))
        phi = math.acos(r) / 3.0
        hi = q + 2.0 * p * math.cos(phi)
        lo = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    else:
        ev = np.linalg.eigvalsh(G.copy())
        lo, hi = ev[0], ev[n - 1]
    if not hi > 0.0:
        return 0.0
    return math.sqrt(max(lo, 0.0) / hi)


@njit(cache=True)
def _det3(a, b, c, d, e, f, g, h, i):
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


@njit(cache=True)
def _null_vector(A, cols, n, mu):
    """Cofactor null vector of the n x (n+1) matrix ``A[:, cols]`` (n <= 3):
    ``mu_j = (-1)^j det(A without column j)`` (``allocation._cofactor_null_vector``)."""
    if n == 1:
        mu[0] = A[0, cols[1]]
        mu[1] = -A[0, cols[0]]
        return
    if n == 2:
        a0, a1, a2 = A[0, cols[0]], A[0, cols[1]], A[0, cols[2]]
        b0, b1, b2 = A[1, cols[0]], A[1, cols[1]], A[1, cols[2]]
        mu[0] = a1 * b2 - a2 * b1
        mu[1] = a2 * b0 - a0 * b2
        mu[2] = a0 * b1 - a1 * b0
        return
    rest = np.empty(3, np.int64)
    for j in range(4):
        m = 0
        for jj in range(4):
            if jj != j:
                rest[m] = cols[jj]
                m += 1
        d = _det3(A[0, rest[0]], A[0, rest[1]], A[0, rest[2]],
                  A[1, rest[0]], A[1, rest[1]], A[1, rest[2]],
                  A[2, rest[0]], A[2, rest[1]], A[2, rest[2]])
        mu[j] = d if j % 2 == 0 else -d


# ---------------------------------------------------------------- closed form k = n + 1
@njit(cache=True)
def _closed_form(A, t, cols, G, lo, hi, c, q, n, x, state):
    """``xi = A+ tau + lambda mu`` for the n + 1 healthy drives ``cols``
    (``allocation.TorqueAllocator._closed_form``).  ``G`` = Gram of A_H.
    Returns 0 when the lambda interval is empty (infeasible demand: the active
    set takes over), 1 with ``x`` written and nothing pinned, 2 with the
    limiting drive pinned and marked in ``state``."""
    kh = n + 1
    # ginv = adj(G) / det(G)
    if n == 1:
        ginv = np.empty((1, 1))
        ginv[0, 0] = 1.0 / G[0, 0]
    elif n == 2:
        a, b, d = G[0, 0], G[0, 1], G[1, 1]
        det = a * d - b * b
        ginv = np.empty((2, 2))
        ginv[0, 0], ginv[0, 1], ginv[1, 0], ginv[1, 1] = d / det, -b / det, -b / det, a / det
    else:
        a, b, cc = G[0, 0], G[0, 1], G[0, 2]
        d, e, f = G[1, 1], G[1, 2], G[2, 2]
        c11 = d * f - e * e
        c12 = cc * e - b * f
        c13 = b * e - cc * d
        c22 = a * f - cc * cc
        c23 = b * cc - a * e
        c33 = a * d - b * b
        det = a * c11 + b * c12 + cc * c13
        ginv = np.empty((3, 3))
        ginv[0, 0], ginv[0, 1], ginv[0, 2] = c11 / det, c12 / det, c13 / det
        ginv[1, 0], ginv[1, 1], ginv[1, 2] = c12 / det, c22 / det, c23 / det
        ginv[2, 0], ginv[2, 1], ginv[2, 2] = c13 / det, c23 / det, c33 / det
    mu = np.empty(kh)
    _null_vector(A, cols, n, mu)
    mu_tol = 1e-12 * _absmax(mu, kh)
    # xp = A+ tau, A+ = A^T (A A^T)^-1 row by row
    xp = np.empty(kh)
    for j in range(kh):
        col = cols[j]
        acc = 0.0
        for r in range(n):
            ap = 0.0
            for p in range(n):
                ap += A[p, col] * ginv[r, p]
            acc += ap * t[r]
        xp[j] = acc
    lam_lo, lam_hi = -math.inf, math.inf
    i_lo = i_hi = -1
    num = den = 0.0
    for j in range(kh):
        col = cols[j]
        mj, xj = mu[j], xp[j]
        num += q[col] * mj * (c[col] - xj)
        den += q[col] * mj * mj
        if abs(mj) <= mu_tol:         # drive not in the null space: fixed by tau
            if not lo[col] <= xj <= hi[col]:
                return 0
            continue
        a_, b_ = (lo[col] - xj) / mj, (hi[col] - xj) / mj
        if mj < 0:
            a_, b_ = b_, a_
        if a_ > lam_lo:
            lam_lo, i_lo = a_, j
        if b_ < lam_hi:
            lam_hi, i_hi = b_, j
    if not lam_lo <= lam_hi:
        return 0
    lam = num / den
    pinned, from_lo = -1, False
    if lam <= lam_lo:
        lam, pinned, from_lo = lam_lo, i_lo, True
    elif lam >= lam_hi:
        lam, pinned = lam_hi, i_hi
    for j in range(kh):
        x[cols[j]] = xp[j] + lam * mu[j]
    if pinned < 0:
        return 1
    # the lower end of the lambda interval is a lower drive bound iff mu_j > 0
    col = cols[pinned]
    side = -1 if (mu[pinned] > 0) == from_lo else 1
    x[col] = lo[col] if side < 0 else hi[col]
    state[col] = side
    return 2


# ---------------------------------------------------------------- lexicographic active set
@njit(cache=True)
def _free_columns_dot(cols, free, f, n, pi, zf):
    """zf[jj] = Ah_F[:, jj] . pi for the f free columns (zf = Ah_F^T pi)."""
    for jj in range(f):
        col = cols[free[jj]]
        acc = 0.0
        for r in range(n):
            acc += col[r] * pi[r]
        zf[jj] = acc


@njit(cache=True)
def _eqp(cols, n, free, f, d, pi, zf):
    """Equality sub-problem on the free columns (``allocation._eqp``):
    ``pi = pinv(G) d``, ``G = Ah_F Ah_F^T``, ``zf = Ah_F^T pi``.  Returns
    ``spans`` (the free columns span R^n: ``Ah_F zf = d`` exactly)."""
    if f == 0:
        for r in range(n):
            pi[r] = 0.0
        return False
    if f >= n:
        G = np.zeros((n, n))
        for jj in range(f):
            col = cols[free[jj]]
            for r in range(n):
                for p in range(r, n):
                    G[r, p] += col[r] * col[p]
        for r in range(n):
            for p in range(r):
                G[r, p] = G[p, r]
        if _solve_sym(G, d, n, pi):
            _free_columns_dot(cols, free, f, n, pi, zf)
            return True
    else:
        # fewer free columns than joints: zf = (Ah_F^T Ah_F)^-1 Ah_F^T d and
        # pi = Ah_F (Ah_F^T Ah_F)^-1 zf
        H = np.empty((f, f))
        rhs = np.empty(f)
        for a in range(f):
            ca = cols[free[a]]
            for b in range(a, f):
                cb = cols[free[b]]
                acc = 0.0
                for r in range(n):
                    acc += ca[r] * cb[r]
                H[a, b] = H[b, a] = acc
            acc = 0.0
            for r in range(n):
                acc += ca[r] * d[r]
            rhs[a] = acc
        if _solve_sym(H, rhs, f, zf):
            w = np.empty(f)
            _solve_sym(H, zf, f, w)       # same matrix: cannot be singular now
            for r in range(n):
                pi[r] = 0.0
            for jj in range(f):
                col = cols[free[jj]]
                for r in range(n):
                    pi[r] += w[jj] * col[r]
            return False
    return _eqp_pinv(cols, n, free, f, d, pi, zf)


@njit(cache=True)
def _eqp_pinv(cols, n, free, f, d, pi, zf):
    """Rank-deficient fallback of :func:`_eqp` (eigen-decomposition, rank cut)."""
    G = np.zeros((n, n))
    for jj in range(f):
        col = cols[free[jj]]
        for r in range(n):
            for p in range(n):
                G[r, p] += col[r] * col[p]
    w, U = np.linalg.eigh(G)
    cut = RANK_CUT * max(w[n - 1], 1e-300)
    full = True
    for r in range(n):
        pi[r] = 0.0
    for e in range(n):
        if w[e] > cut:
            acc = 0.0
            for r in range(n):
                acc += U[r, e] * d[r]
            acc /= w[e]
            for r in range(n):
                pi[r] += U[r, e] * acc
        else:
            full = False
    _free_columns_dot(cols, free, f, n, pi, zf)
    return full


@njit(cache=True)
def _clip(z, state, free, f, zf, zl, zu):
    """z_F := zf clipped into the box, clipped ones held; True if any."""
    clipped = False
    for jj in range(f):
        i = free[jj]
        v = zf[jj]
        if v <= zl[i]:
            z[i], state[i], clipped = zl[i], -1, True
        elif v >= zu[i]:
            z[i], state[i], clipped = zu[i], 1, True
        else:
            z[i] = v
    return clipped


@njit(cache=True)
def _free_set(state, m, free):
    f = 0
    for i in range(m):
        if state[i] == 0:
            free[f] = i
            f += 1
    return f


@njit(cache=True)
def _row_dot(cols, i, v, n):
    """cols[i, :n] . v[:n], summed in index order as the reference does."""
    acc = 0.0
    for r in range(n):
        acc += cols[i, r] * v[r]
    return acc


@njit(cache=True)
def _lex_active_set(cols, h, zl, zu, n, m, z, state, pi, solved, spans, max_iter, tol1, tol_p, zscale, scale):
    """Primal active-set method for ``lexmin (||Ah z - h||^2, ||z||^2)`` over
    ``zl <= z <= zu`` (``allocation._lex_active_set``, same rules).  ``z``,
    ``state`` (held variables on their bounds) are updated in place;
    ``solved`` says that they already solve the sub-problem of this working set
    (``pi``, ``spans`` given).  Returns (spans, number of sub-problems solved)."""
    d = h.copy()                    # demand left to the free variables
    for i in range(m):
        if state[i] != 0:
            for r in range(n):
                d[r] += -z[i] * cols[i, r]
    free = np.empty(m, np.int64)
    zf = np.empty(m)
    e = np.empty(n)
    iters = 0
    pending = solved
    while iters < max_iter:
        if pending:
            pending = False
        else:
            iters += 1
            f = _free_set(state, m, free)
            spans = _eqp(cols, n, free, f, d, pi, zf)
            # step towards the sub-problem solution; stop at the first bound.
            # Round-off sized moves (|p| <= tol_p) never block (degenerate
            # vertex demands would otherwise cycle drop/re-add at alpha = 0).
            alpha, block = 1.0, -1
            for jj in range(f):
                i = free[jj]
                p = zf[jj] - z[i]
                if p < -tol_p:
                    a = (zl[i] - z[i]) / p
                elif p > tol_p:
                    a = (zu[i] - z[i]) / p
                else:
                    continue
                if a < alpha:
                    alpha, block = a, jj
            if block >= 0:
                alpha = max(alpha, 0.0)
                ib = free[block]
                side = -1 if zf[block] < z[ib] else 1
                for jj in range(f):
                    i = free[jj]
                    z[i] += alpha * (zf[jj] - z[i])
                z[ib] = zl[ib] if side < 0 else zu[ib]
                state[ib] = side
                for r in range(n):
                    d[r] += -z[ib] * cols[ib, r]
                continue
            for jj in range(f):
                i = free[jj]
                zj = zf[jj]
                z[i] = zl[i] if zj < zl[i] else (zu[i] if zj > zu[i] else zj)
        # stationary on this working set: multipliers of the held variables
        # (gradient >= 0 at a lower bound, <= 0 at an upper bound)
        tol2 = 1e-9 * (zscale + scale * _absmax(pi, n)) + 1e-300
        j = -1
        if spans:
            # Ah z = h exactly: stage-1 multipliers vanish, stage 2 decides
            best = -tol2
            for i in range(m):
                st = state[i]
                if st != 0:
                    g2 = st * (_row_dot(cols, i, pi, n) - z[i])
                    if g2 < best:
                        best, j = g2, i
        else:
            for r in range(n):
                e[r] = -h[r]
            for i in range(m):
                for r in range(n):
                    e[r] += z[i] * cols[i, r]
            best1, best2, j2 = -tol1, -tol2, -1
            for i in range(m):
                st = state[i]
                if st == 0:
                    continue
                g1 = -st * _row_dot(cols, i, e, n)
                if g1 < best1:
                    best1, j = g1, i
                elif j < 0 and g1 <= tol1:
                    g2 = st * (_row_dot(cols, i, pi, n) - z[i])
                    if g2 < best2:
                        best2, j2 = g2, i
            if j < 0:
                j = j2
        if j < 0:
            return spans, iters
        state[j] = 0
        for r in range(n):
            d[r] += z[j] * cols[j, r]
    return False, iters             # iteration limit (never observed): the caller checks


@njit(cache=True)
def _active_set(A, t, lo, hi, c, s, v, n, k, max_iter, warm, warm_enabled, x, state):
    """Scaled problem (``allocation.TorqueAllocator._active_set``) on the movable
    drives, clipped or warm start, active set, back to ``x`` and ``state``.
    Returns (feasible, iterations)."""
    mv = np.empty(k, np.int64)
    m = np.int64(0)  # not the literal 0: numba would compile the callees once more for Literal[int](0)
    for i in range(k):
        x[i] = c[i]
        if lo[i] < hi[i]:
            mv[m] = i
            m += 1
        else:
            x[i] = lo[i]
    h = np.empty(n)
    for r in range(n):
        acc = 0.0
        for i in range(k):
            acc += A[r, i] * x[i]
        h[r] = v[r] * (t[r] - acc)
    zl = np.empty(m)
    zu = np.empty(m)
    cols = np.empty((m, n))           # columns of Ah = V A diag(s), movable drives
    scale = 0.0
    for jj in range(m):
        i = mv[jj]
        zl[jj] = (lo[i] - c[i]) / s[i]
        zu[jj] = (hi[i] - c[i]) / s[i]
        for r in range(n):
            cols[jj, r] = A[r, i] * (v[r] * s[i])
            if abs(cols[jj, r]) > scale:
                scale = abs(cols[jj, r])
    if scale == 0.0:
        scale = 1.0
    hscale = _absmax(h, n)
    zscale = max(_absmax(zl, m), _absmax(zu, m))
    tol1 = 1e-10 * scale * (hscale + scale * zscale * m) + 1e-300
    tol_p = 1e-12 * (zscale + hscale / scale) + 1e-300

    # warm start when the last two solves ended on the same working set
    same_movable = warm_enabled and warm[k] == 1
    if same_movable:
        for i in range(k):
            if (warm[i] == FIXED) != (lo[i] >= hi[i]):
                same_movable = False
                break
    z = np.zeros(m)
    zstate = np.zeros(m, np.int64)
    free = np.empty(m, np.int64)
    zf = np.empty(m)
    pi = np.empty(n)
    iters = 1
    if same_movable and warm[k + 1] == 1:
        for jj in range(m):
            st = warm[mv[jj]]
            zstate[jj] = st
            z[jj] = zl[jj] if st < 0 else (zu[jj] if st > 0 else 0.0)
        d = h.copy()
        for jj in range(m):
            if zstate[jj] != 0:
                for r in range(n):
                    d[r] += -z[jj] * cols[jj, r]
        f = _free_set(zstate, m, free)
        spans = _eqp(cols, n, free, f, d, pi, zf)
        solved = not _clip(z, zstate, free, f, zf, zl, zu)
        spans, more = _lex_active_set(cols, h, zl, zu, n, m, z, zstate, pi, solved, spans,
                                      max_iter, tol1, tol_p, zscale, scale)
        iters += more
    else:
        for jj in range(m):
            free[jj] = jj
        spans = _eqp(cols, n, free, m, h, pi, zf)
        clipped = _clip(z, zstate, free, m, zf, zl, zu)
        spans = spans and not clipped
        if not spans:
            # spans (False here), not the literal False: one specialization of _lex_active_set
            spans, more = _lex_active_set(cols, h, zl, zu, n, m, z, zstate, pi, spans, spans,
                                          max_iter, tol1, tol_p, zscale, scale)
            iters += more
    if warm_enabled:
        stable = same_movable
        if stable:
            for jj in range(m):
                if warm[mv[jj]] != zstate[jj]:
                    stable = False
                    break
        for i in range(k):
            warm[i] = FIXED
        for jj in range(m):
            warm[mv[jj]] = zstate[jj]
        warm[k] = 1
        warm[k + 1] = 1 if stable else 0
    for jj in range(m):
        i = mv[jj]
        st = zstate[jj]
        state[i] = st
        if st < 0:
            x[i] = lo[i]
        elif st > 0:
            x[i] = hi[i]
        else:
            x[i] = c[i] + s[i] * z[jj]
    if spans:
        return True, iters            # free columns span R^n: A xi = tau exactly
    e = np.empty(n)
    for r in range(n):
        e[r] = -h[r]
    size = 0.0
    for jj in range(m):
        zj = z[jj]
        for r in range(n):
            e[r] += cols[jj, r] * zj
        size += _absmax(cols[jj], n) * max(abs(zl[jj]), abs(zu[jj]))
    return _absmax(e, n) <= FEAS_RTOL * (hscale + size) + 1e-300, iters


# ---------------------------------------------------------------- entry points
@njit(cache=True)
def allocate(A, tau, lo, hi, c, cols, q, s, v, auto, rank_tol, max_iter, warm, warm_enabled, x, state):
    """One solve.  ``cols``: healthy drive indices; ``q``, ``s``, ``v``:
    secondary weights ``w^2 + rho``, their ``1/sqrt``, torque weights.  Writes
    ``x`` and ``state``; returns (code, sigma_min_ratio, iterations, feasible,
    state_known) -- ``state_known`` False means ``finish`` detects the bounds
    from the values (as the reference does without a working set)."""
    n, k = A.shape
    for r in range(n):
        if not math.isfinite(tau[r]):
            return BAD_TAU, 0.0, 0, False, False
        for i in range(k):
            if not math.isfinite(A[r, i]):
                return BAD_A, 0.0, 0, False, False
    for i in range(k):
        state[i] = 0
    kh = cols.shape[0]
    if kh < n:
        for i in range(k):
            x[i] = c[i]
        return NOT_ALLOCATABLE, 0.0, 0, False, False
    t = tau.copy()
    big = _absmax(t, n)
    if big > TAU_CLAMP:
        # beyond any physical domain: shrinking radially leaves the saturated
        # answer unchanged at float precision (allocation module docstring)
        for r in range(n):
            t[r] = t[r] * (TAU_CLAMP / big)
    G = np.zeros((n, n))              # Gram of A_H -> sigma_min / sigma_max
    for r in range(n):
        for p in range(r, n):
            acc = 0.0
            for jj in range(kh):
                acc += A[r, cols[jj]] * A[p, cols[jj]]
            G[r, p] = G[p, r] = acc
    ratio = _sigma_ratio(G, n)
    if ratio < rank_tol:
        for i in range(k):
            x[i] = c[i]
        return NOT_ALLOCATABLE, ratio, 0, False, False
    if auto and kh == n + 1 and n <= 3:
        for i in range(k):
            x[i] = c[i]               # failed drives: c = lo = hi = 0
        res = _closed_form(A, t, cols, G, lo, hi, c, q, n, x, state)
        if res > 0:
            return CLOSED_FORM, ratio, 1, True, res == 2
    feasible, iters = _active_set(A, t, lo, hi, c, s, v, n, k, max_iter, warm, warm_enabled, x, state)
    return ACTIVE_SET, ratio, iters, feasible, True


@njit(cache=True)
def finish(A, tau, lo, hi, x, state, state_known, unalloc):
    """Verify-and-clip ``x`` into ``[lo, hi]`` (NaN -> lo), unallocated torque
    ``tau - A x``, bound detection by value when ``state`` is not known.
    Returns (pre-clip violation, it exceeds round-off, residual 2-norm)."""
    n, k = A.shape
    viol = 0.0
    bound = 1e-300
    for i in range(k):
        xi = x[i]
        if not xi >= lo[i]:           # also catches NaN
            viol = max(viol, lo[i] - xi) if xi == xi else math.inf
            x[i] = lo[i]
        elif xi > hi[i]:
            viol = max(viol, xi - hi[i])
            x[i] = hi[i]
        bound = max(bound, abs(lo[i]), abs(hi[i]))
    bad = viol > 0.0 and not viol <= VIOLATION_RTOL * bound
    if not state_known:
        for i in range(k):
            tol = BIND_RTOL * (abs(lo[i]) + abs(hi[i]))
            st = 0
            if lo[i] < hi[i]:
                if x[i] <= lo[i] + tol:
                    st = -1
                elif x[i] >= hi[i] - tol:
                    st = 1
            state[i] = st
    big = 0.0
    for r in range(n):
        acc = 0.0
        for i in range(k):
            acc += A[r, i] * x[i]
        u = tau[r] - acc
        unalloc[r] = u
        big = max(big, abs(u))
    norm = 0.0
    if big > 0.0:
        for r in range(n):
            norm += (unalloc[r] / big) ** 2
        norm = big * math.sqrt(norm)
    return viol, bad, norm


@njit(cache=True)
def solve(A, tau, box, params, iw, out, auto):
    """``allocate`` then ``finish`` on the packed arguments (layouts above).
    Returns (code, iterations, feasible, violation exceeds round-off, number of
    drives at a bound in ``state``, sigma_min_ratio, residual norm, violation)."""
    n, k = A.shape
    lo, hi, c, healthy = box[BOX_LO], box[BOX_HI], box[BOX_C], box[BOX_HEALTHY]
    kh = 0
    for i in range(k):
        if healthy[i] != 0.0:
            kh += 1
    cols = np.empty(kh, np.int64)
    kh = 0
    for i in range(k):
        if healthy[i] != 0.0:
            cols[kh] = i
            kh += 1
    q, s, v = params[:k], params[k:2 * k], params[2 * k:2 * k + n]
    rank_tol = params[2 * k + n]
    max_iter = int(params[2 * k + n + 1])
    warm_enabled = params[2 * k + n + 2] != 0.0
    state, warm = iw[:k], iw[k:]
    x, unalloc = out[:k], out[k:]
    code, ratio, iters, feasible, known = allocate(A, tau, lo, hi, c, cols, q, s, v, auto, rank_tol,
                                                   max_iter, warm, warm_enabled, x, state)
    if code < 0:
        return code, 0, False, False, 0, 0.0, 0.0, 0.0
    viol, bad, norm = finish(A, tau, lo, hi, x, state, known, unalloc)
    n_bound = 0
    for i in range(k):
        if state[i] != 0:
            n_bound += 1
    return code, iters, feasible, bad, n_bound, ratio, norm, viol


@njit(cache=True)
def raise_preload(box, sense, preload, base_preload, max_torque, out):
    """``out`` (the box layout) = ``box`` with the preload margin of every healthy
    unidirectional drive raised to ``preload`` (clamped to [base_preload, max_torque]):
    its sign bound and its preload point (the target c) move, nothing else does -- what
    TorqueAllocator._merge_bounds gives for that preload. Returns -1 when ``preload`` is
    not finite, else 1 when a healthy drive's box closed (lo == hi), else 0."""
    k = box.shape[1]
    for i in range(k):
        if not math.isfinite(preload[i]):
            return -1
    closed = 0
    for i in range(k):
        for r in range(4):
            out[r, i] = box[r, i]
        if box[BOX_HEALTHY, i] > 0.0:
            p = min(max(preload[i], base_preload[i]), max_torque[i])
            s = sense[i]
            if s > 0:
                out[BOX_LO, i] = p
            elif s < 0:
                out[BOX_HI, i] = -p
            out[BOX_C, i] = s * p + 0.0  # + 0.0: no -0.0, as _static_box
            if out[BOX_LO, i] == out[BOX_HI, i]:
                closed = 1
    return closed
