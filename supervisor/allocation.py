"""Torque allocation for redundantly actuated, backlash-free geared machines.

Matrix level only: no CAN, no mechanism objects -- plain arrays in, setpoints out.
This module must stay importable by the supervisor against real drives, so it
imports numpy (and cvxpy lazily, for the reference model) and nothing of
``drive/`` or ``plant/``.

Problem solved every cycle
--------------------------
With ``k`` drives, ``n`` joints, structure matrix ``A`` (n x k, may change every
cycle), healthy set ``H`` and joint-torque demand ``tau``::

    minimise    ||W (xi - xi_ref)||^2 + rho ||xi - xi_prev||^2
    subject to  A xi = tau                          (exact when attainable)
                lo <= xi <= hi

where the per-drive box ``[lo_i, hi_i]`` merges every per-drive constraint:

* sign with preload margin ``s_i xi_i >= p_i`` (``s_i`` = +1 or -1; ``s_i = 0``
  is a bidirectional drive with no sign constraint, used in degraded mode),
* torque limit ``|xi_i| <= xi_max_i``,
* rate limit ``|xi_i - xi_prev_i| <= rate_i * T`` (only when ``xi_prev`` is given
  and the rate is finite),
* failed drives ``xi_j = 0`` (``lo_j = hi_j = 0``).

If the rate window and the static (sign/limit) window do not intersect, the
sign wins: the drive is pinned to the static bound nearest to the rate window
(the smallest possible rate violation), and its index is reported in
``AllocationResult.rate_relaxed``.  A setpoint of the wrong sign is never
returned.

Infeasible demand (``tau`` outside the available torque domain
``{A xi : lo <= xi <= hi}``, a zonotope) is handled *lexicographically*, which
is exact -- no big-M penalty whose O(1/M) bias would have to be tolerated:

1. minimise ``||V (A xi - tau)||^2`` over the box (``V`` = ``torque_weights``);
   its optimal torque ``y* = A xi*`` is unique (the V-projection of ``tau`` onto
   the domain), so the set of optimal xi is ``{lo <= xi <= hi, A xi = y*}``;
2. minimise the secondary objective above on that set.

For a feasible demand ``y* = tau`` and this is the hard problem itself.

Default reference ``xi_ref`` is the *preload point*: the minimum-norm point of
the static box, ``xi_ref_i = s_i p_i`` (0 for bidirectional or failed drives).
With the default ``W = I`` the allocator therefore keeps the antagonistic
(internal, null-space) torque as small as the preload margins allow -- least
heating, most headroom -- rather than pulling to zero, which unidirectional
drives cannot reach anyway.  ``rho`` (default 0.1) adds a mild pull towards
``xi_prev`` (10 % of the pull towards ``xi_ref`` with ``W = I``): it damps
null-space chatter without making the result depend much on history; the rate
limit, not ``rho``, is the hard smoothness guarantee.  When ``xi_prev`` is
omitted it is taken equal to ``xi_ref`` and no rate limit applies.  There is
no "equality weight" to tune: the equality is exact whenever attainable
(lexicographic order), ``torque_weights`` only say which joints keep their
torque first when saturating.

Algorithms
----------
``solve`` (the per-cycle path) is exact up to floating point.  It is written
twice, with the same steps, tolerances and summation order: in this module in
plain Python float arithmetic on lists (the readable reference,
``kernel="reference"``) and compiled with numba in
:mod:`supervisor.allocation_kernel` (the default; 5-10 µs per call instead of
15-60 µs, one compiled call per solve).  Tests hold the two to 1e-12 with the
same working sets.  The compiled path caches the validated, merged bounds per
(sense, healthy) value, so the supervisor's per-cycle call costs no
validation or merging; factors of ``A`` are recomputed every call (cheaper
compiled than a cache lookup).

* ``k_H = n + 1`` healthy drives, ``n <= 3``: closed form of Chang & Tsai,
  ``xi = A+ tau + lambda mu``; the box becomes an interval on the scalar
  ``lambda``, the objective is quadratic in ``lambda`` -> clamp.  If the
  interval is empty the demand is infeasible and the general path takes over.
* otherwise (and for every infeasible demand): a dense primal active-set method
  for the box-constrained problem in scaled variables ``z = sqrt(q) (xi - c)``
  (``q = w^2 + rho``, ``c = (w^2 xi_ref + rho xi_prev) / q``) with the
  lexicographic objective ``(||Ah z - h||^2, ||z||^2)``.  Each working set
  gives a closed-form equality-constrained step through an ``n x n`` Gram
  matrix (minimum-norm least squares when the free columns cannot span
  ``R^n``); multipliers are pairs (stage 1, stage 2) compared
  lexicographically -- the M -> infinity limit of the box QP with penalty
  ``M ||Ah z - h||^2``.  Finite: the objective decreases strictly between
  working sets; a round-off guard keeps degenerate (vertex) demands from
  cycling.  Start: the unconstrained solution clipped into the box, or -- when
  the last two solves ended on the same working set (tracking) -- that working
  set (typically one sub-problem per cycle).
* reference path: factors that depend on ``A`` only (``A+``, ``mu``, scaled
  columns, Gram matrix, conditioning) are reused while ``A`` is unchanged (constant
  structure matrices of geared serial mechanisms); a pose-dependent ``A``
  simply recomputes them.
* demands larger than 1e150 are shrunk radially first: far outside the domain
  this leaves the saturated answer unchanged at float precision and keeps
  every intermediate finite.

Every result then goes through a verify-and-clip step: values are clipped into
``[lo, hi]`` (a clip into a box that lies on one side of zero cannot produce a
wrong sign); a pre-clip violation larger than round-off raises
:class:`AllocationError` (a bug, never a tolerance).

``solve_reference`` solves the same problem with cvxpy (written once with
``cp.Parameter``, DPP-compliant, parameters A, tau, xi_ref, xi_prev, lo, hi --
the healthy mask, senses and rate limits all enter through lo/hi) and
Clarabel with tight tolerances: the hard problem first; if infeasible, stage 1
(least residual over the box), then stage 2 with ``tau := A xi_stage1``.

Public API
----------
``TorqueAllocator(n, k, sense, preload_nm, max_torque_nm, rate_nm_per_s=None,
period_s=0.001, weights=None, rho=0.1, torque_weights=None, rank_tol=1e-6,
warm_start=True, kernel=None)``
    ``sense`` (k,) of +1/-1/0; ``preload_nm``, ``max_torque_nm``,
    ``rate_nm_per_s`` scalars or (k,) arrays (rate None or inf = unlimited);
    ``weights`` = diagonal of W (k,); ``torque_weights`` = diagonal of V (n,);
    ``kernel`` None (compiled unless ``$HIL_ALLOC_KERNEL=reference``),
    ``"numba"`` or ``"reference"`` (plain Python, same algorithm).

``TorqueAllocator.solve(tau_des, A, healthy=None, xi_prev=None, xi_ref=None,
sense=None, method="auto", preload_nm=None) -> AllocationResult``
    ``healthy`` (k,) bools (None = all healthy); ``sense`` overrides the
    constructor senses for this call (degraded mode passes 0 for the remaining
    drives); ``method`` = "auto" | "active_set" (skip the closed form);
    ``preload_nm`` (k,) this cycle's preload margins, never below the
    constructor's (the supervisor raises them by each rotor's own torque so the
    mesh torque keeps its sign too).

``TorqueAllocator.solve_reference(..., solver="CLARABEL", **solver_opts)`` --
    same arguments and result type, from the cvxpy model (tests, benchmark;
    ~1-2 ms per call).  ``TorqueAllocator.reference_problems`` -> the two cvxpy
    problems (main, residual).

``TorqueAllocator.box(xi_prev=None, healthy=None, sense=None, preload_nm=None) -> (lo, hi)``
    the merged per-drive bounds used by ``solve``.

``TorqueAllocator.preload_point(sense=None) -> ndarray`` -- the default xi_ref.

``AllocationResult`` (frozen): ``xi`` (k,), ``feasible`` (demand attained
    exactly), ``unallocated`` (n,) = tau - A xi, ``residual_norm`` (2-norm of
    ``unallocated``), ``binding`` = tuple of ``(index, 'lower'|'upper', reason)``
    with reason in ``'sign'`` (sign/preload bound), ``'max_torque'``, ``'rate'``
    (failed drives are not listed), ``status`` in ``'ok'``, ``'saturated'``,
    ``'not_allocatable'`` (fewer than n healthy drives or
    ``sigma_min_ratio < rank_tol``; ``xi`` is then the reference clipped into
    the box -- a safe, sign-correct hold point, the caller goes to safe stop),
    ``sigma_min_ratio`` = sigma_min / sigma_max of ``A_H`` (closed-form
    eigenvalues of ``A_H A_H^T``: accurate to ~1e-7 absolute),
    ``iterations`` (equality sub-problems solved; 1 for the closed form),
    ``rate_relaxed`` (indices), ``method`` ('closed_form', 'active_set',
    'cvxpy', 'none').

``null_space_vector(A, sense=None) -> ndarray`` -- for ``k = n + 1``: the
    unit-2-norm null vector (generalised cross product of the rows); sign chosen
    so that ``sum(sense * mu) > 0`` when ``sense`` is given, otherwise so that
    the first non-zero component is positive.  Chang & Tsai's arm gives
    ``[75, 75, 16] / norm``.

``benchmark_allocation(A, sense, preload_nm=0.0, max_torque_nm=1.0,
n_samples=200, demands="random", ...) -> dict`` -- fast path, general active
    set, the plain-Python path and cvxpy timed side by side (median/p99 µs),
    max violation, wrong signs, max difference; used by ``hil bench``.

Errors: bad input (NaN/inf, wrong sizes, negative limits, ...) raises
``ValueError`` naming the argument.  Huge but finite demands saturate.
"""
from __future__ import annotations

import itertools
import math
import operator
import os
import time
import warnings
import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AllocationError",
    "AllocationResult",
    "TorqueAllocator",
    "benchmark_allocation",
    "null_space_vector",
    "STATUS_OK",
    "STATUS_SATURATED",
    "STATUS_NOT_ALLOCATABLE",
]

STATUS_OK = "ok"
STATUS_SATURATED = "saturated"
STATUS_NOT_ALLOCATABLE = "not_allocatable"

_EPS = np.finfo(float).eps
#: relative tolerance on the (scaled) torque residual below which a demand is
#: considered attained (feasible).
_FEAS_RTOL = 1e-9
#: pre-clip box violation (relative to the torque scale) tolerated as round-off.
_VIOLATION_RTOL = 1e-7
#: a Gram matrix with det < _SINGULAR_RTOL (trace/n)^n is treated as singular
#: (then a rank-revealing eigen-decomposition with cut _RANK_CUT is used).
_SINGULAR_RTOL = 1e-10
_RANK_CUT = 1e-10
#: demands larger than this (in any unit) are shrunk radially before solving:
#: far outside the domain this leaves the saturated answer unchanged at float
#: precision and keeps every intermediate finite.
_TAU_CLAMP = 1e150
# (allocation_kernel repeats these five for the compiled path; a test checks that they agree)


#: tight tolerances for the reference (the default 1e-8 gap leaves ~1e-4 of
#: freedom along flat directions of the least-squares stage).
_REFERENCE_OPTS = {
    "CLARABEL": dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
                     tol_ktratio=1e-10, max_iter=400),
}


class AllocationError(RuntimeError):
    """Internal error: a computed setpoint violated its box beyond round-off."""


@dataclass(frozen=True)
class AllocationResult:
    """Result of one allocation (see the module docstring)."""

    xi: np.ndarray
    feasible: bool
    unallocated: np.ndarray
    residual_norm: float
    binding: tuple
    status: str
    sigma_min_ratio: float
    iterations: int
    rate_relaxed: tuple = ()
    method: str = ""
    # (lo, hi): the merged per-drive bounds this solve kept xi in (N m), as
    # :meth:`TorqueAllocator.box` returns them; may be shared between results: read only.
    box_nm: tuple = ()

    @classmethod
    def _fast(cls, *values):
        """Positional constructor without the frozen-dataclass ``__init__``
        overhead (one ``__dict__`` update instead of ten guarded setattrs)."""
        obj = object.__new__(cls)
        obj.__dict__.update(zip(_RESULT_FIELDS, values))
        return obj


_RESULT_FIELDS = tuple(f.name for f in dataclasses.fields(AllocationResult))
_new_result = object.__new__     # AllocationResult without the frozen __init__ (see _fast)


# ----------------------------------------------------------------------------
# input checking
# ----------------------------------------------------------------------------

def _vector(value, size, name, *, allow_inf=False):
    """Float vector of length ``size`` (a scalar is broadcast)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    if np.isnan(arr).any() or (not allow_inf and not np.isfinite(arr).all()):
        raise ValueError(f"{name}: values must be finite, got {arr}")
    return arr


def _all_finite(values):
    """True if every float in the flat list is finite (fast path: the sum)."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def _finite_list(value, size, name):
    """Per-cycle vector input -> list of floats (no broadcasting)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    out = arr.tolist()
    if not _all_finite(out):
        raise ValueError(f"{name}: values must be finite, got {arr}")
    return out


# ----------------------------------------------------------------------------
# small dense linear algebra in plain Python (unrolled for n <= 3)
# ----------------------------------------------------------------------------

def _det3(m):
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _cofactor_null_vector(rows):
    """Generalised cross product of the n rows of an n x (n+1) matrix (n<=3).

    ``mu_i = (-1)^i det(A without column i)``; ``A mu = 0`` and
    ``||mu||^2 = det(A A^T)`` (Cauchy-Binet).
    """
    n = len(rows)
    if n == 1:
        a, b = rows[0]
        return [b, -a]
    if n == 2:
        (a0, a1, a2), (b0, b1, b2) = rows
        return [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]
    mu = []
    for i in range(4):
        minor = [[r[j] for j in range(4) if j != i] for r in rows]
        d = _det3(minor)
        mu.append(d if i % 2 == 0 else -d)
    return mu


def _sym_eigvals(g):
    """Eigenvalues (ascending) of a symmetric n x n nested list, n <= 3."""
    n = len(g)
    if n == 1:
        return [g[0][0]]
    if n == 2:
        a, b, d = g[0][0], g[0][1], g[1][1]
        m = 0.5 * (a + d)
        r = math.hypot(0.5 * (a - d), b)
        return [m - r, m + r]
    a11, a12, a13 = g[0]
    a22, a23 = g[1][1], g[1][2]
    a33 = g[2][2]
    p1 = a12 * a12 + a13 * a13 + a23 * a23
    q = (a11 + a22 + a33) / 3.0
    p2 = (a11 - q) ** 2 + (a22 - q) ** 2 + (a33 - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:
        return [q, q, q]
    p = math.sqrt(p2 / 6.0)
    b = [[(a11 - q) / p, a12 / p, a13 / p],
         [a12 / p, (a22 - q) / p, a23 / p],
         [a13 / p, a23 / p, (a33 - q) / p]]
    r = max(-1.0, min(1.0, 0.5 * _det3(b)))
    phi = math.acos(r) / 3.0
    e1 = q + 2.0 * p * math.cos(phi)
    e3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return [e3, 3.0 * q - e1 - e3, e1]


def _sigma_ratio_from_upper(u, n):
    """sigma_min / sigma_max of A from the upper triangle of its Gram A A^T.

    Closed-form eigenvalues for n = 3 (trigonometric method, no temporaries),
    :func:`_sigma_ratio_from_gram` otherwise.
    """
    if n != 3:
        return _sigma_ratio_from_gram(_sym_from_upper(u, n))
    a11, a12, a13, a22, a23, a33 = u
    q = (a11 + a22 + a33) / 3.0
    p1 = a12 * a12 + a13 * a13 + a23 * a23
    b11, b22, b33 = a11 - q, a22 - q, a33 - q
    p2 = b11 * b11 + b22 * b22 + b33 * b33 + 2.0 * p1
    if not q > 0.0:
        return 0.0
    if p2 <= 0.0:
        return 1.0                        # multiple of the identity
    p = math.sqrt(p2 / 6.0)
    # det(B) / 2 with B = (G - q I) / p
    det = (b11 * (b22 * b33 - a23 * a23) - a12 * (a12 * b33 - a23 * a13)
           + a13 * (a12 * a23 - b22 * a13))
    r = max(-1.0, min(1.0, 0.5 * det / (p * p * p)))
    phi = math.acos(r) / 3.0
    e_max = q + 2.0 * p * math.cos(phi)
    e_min = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return math.sqrt(max(e_min, 0.0) / e_max) if e_max > 0.0 else 0.0


def _sigma_ratio_from_gram(g):
    """sigma_min / sigma_max of A from its Gram matrix A A^T."""
    if len(g) <= 3:
        ev = _sym_eigvals(g)
        lo, hi = ev[0], ev[-1]
    else:
        ev = np.linalg.eigvalsh(np.asarray(g))
        lo, hi = float(ev[0]), float(ev[-1])
    if not hi > 0.0:
        return 0.0
    return math.sqrt(max(lo, 0.0) / hi)


def _sym_adjugate(g):
    """(adjugate, determinant) of a symmetric n x n nested list, n <= 3."""
    n = len(g)
    if n == 1:
        return [[1.0]], g[0][0]
    if n == 2:
        a, b, d = g[0][0], g[0][1], g[1][1]
        return [[d, -b], [-b, a]], a * d - b * b
    (a, b, c), (_, d, e), (_, _, f) = g
    c11 = d * f - e * e
    c12 = c * e - b * f
    c13 = b * e - c * d
    c22 = a * f - c * c
    c23 = b * c - a * e
    c33 = a * d - b * b
    return [[c11, c12, c13], [c12, c22, c23], [c13, c23, c33]], a * c11 + b * c12 + c * c13


def _spd_solve(g, d):
    """Solve ``g x = d`` for a symmetric positive definite nested list (any n)
    by Cholesky; None when a pivot falls below ``_SINGULAR_RTOL`` times the
    trace (numerically singular).
    """
    n = len(g)
    tr = 0.0
    for i in range(n):
        tr += g[i][i]
    if not tr > 0.0:
        return None
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = g[i][j] - sum(L[i][p] * L[j][p] for p in range(j))
            if i == j:
                if not acc > _SINGULAR_RTOL * tr:
                    return None
                L[i][i] = math.sqrt(acc)
            else:
                L[i][j] = acc / L[j][j]
    y = [0.0] * n
    for i in range(n):
        y[i] = (d[i] - sum(L[i][p] * y[p] for p in range(i))) / L[i][i]
    x = [0.0] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[p][i] * x[p] for p in range(i + 1, n))) / L[i][i]
    return x


def _solve_upper(u, d, n):
    """Solve ``G x = d``, G symmetric PSD given by its upper triangle ``u``.

    Unrolled adjugate solves for n <= 3 (the hot path): None when
    ``det(G) <= _SINGULAR_RTOL (trace/n)^n``; Cholesky (:func:`_spd_solve`)
    for larger n.
    """
    if n == 3:
        a, b, c, dd, e, f = u
        c11 = dd * f - e * e
        c12 = c * e - b * f
        c13 = b * e - c * dd
        det = a * c11 + b * c12 + c * c13
        tr = (a + dd + f) / 3.0
        if not det > _SINGULAR_RTOL * tr * tr * tr:
            return None
        c22 = a * f - c * c
        c23 = b * c - a * e
        c33 = a * dd - b * b
        d0, d1, d2 = d
        return [(c11 * d0 + c12 * d1 + c13 * d2) / det,
                (c12 * d0 + c22 * d1 + c23 * d2) / det,
                (c13 * d0 + c23 * d1 + c33 * d2) / det]
    if n == 2:
        a, b, dd = u
        det = a * dd - b * b
        tr = 0.5 * (a + dd)
        if not det > _SINGULAR_RTOL * tr * tr:
            return None
        return [(dd * d[0] - b * d[1]) / det, (a * d[1] - b * d[0]) / det]
    if n == 1:
        return [d[0] / u[0]] if u[0] > 0.0 else None
    return _spd_solve(_sym_from_upper(u, n), d)


def _dot_fn(n):
    """Dot product of two length-n sequences (unrolled for n <= 3)."""
    if n == 1:
        return lambda a, b: a[0] * b[0]
    if n == 2:
        return lambda a, b: a[0] * b[0] + a[1] * b[1]
    if n == 3:
        return lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    return lambda a, b: sum(map(operator.mul, a, b))


def _absmax(x):
    """max |x_i| of a list (0 for an empty one); faster than max(map(abs, x))."""
    return max(max(x), -min(x)) if x else 0.0


def _dotk(a, b):
    """Dot product of two sequences of any (small) length."""
    return sum(map(operator.mul, a, b))


def _axpy(y, a, x):
    """y += a * x in place (short lists)."""
    for r, xr in enumerate(x):
        y[r] += a * xr


def _axpy3(y, a, x):
    """:func:`_axpy` unrolled for length 3 (the parallel-manipulator case)."""
    y[0] += a * x[0]
    y[1] += a * x[1]
    y[2] += a * x[2]


def _outer_fn(n):
    """col -> upper triangle (row major) of ``col col^T`` (unrolled for n <= 3)."""
    if n == 1:
        return lambda c: (c[0] * c[0],)
    if n == 2:
        return lambda c: (c[0] * c[0], c[0] * c[1], c[1] * c[1])
    if n == 3:
        return lambda c: (c[0] * c[0], c[0] * c[1], c[0] * c[2],
                          c[1] * c[1], c[1] * c[2], c[2] * c[2])
    return lambda c: tuple(c[r] * c[p] for r in range(n) for p in range(r, n))


def _sym_from_upper(u, n):
    """Nested symmetric matrix from its row-major upper triangle."""
    g = [[0.0] * n for _ in range(n)]
    idx = 0
    for r in range(n):
        for p in range(r, n):
            g[r][p] = g[p][r] = u[idx]
            idx += 1
    return g


def _sigma_ratio(rows, n):
    """sigma_min / sigma_max of the n x k matrix given by its rows."""
    return _sigma_ratio_from_gram([[_dotk(ri, rk) for rk in rows] for ri in rows])


def null_space_vector(A, sense=None):
    """Unit null vector ``mu`` of an n x (n+1) structure matrix of rank n.

    Convention: ``||mu||_2 = 1``; if ``sense`` (k,) is given the sign makes
    ``sum(sense * mu) > 0`` (so increasing ``lambda`` increases preload of
    the unidirectional drives), otherwise (or on a tie) the first non-zero
    component is positive.  For Chang & Tsai's arm
    ``A = [[40.96, -40.96, 0], [5.12, 0, -24]]`` this is ``[75, 75, 16]/norm``.
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[1] != A.shape[0] + 1:
        raise ValueError(f"A: expected shape (n, n+1), got {A.shape}")
    if not np.isfinite(A).all():
        raise ValueError("A: values must be finite")
    n = A.shape[0]
    if n <= 3:
        mu = np.array(_cofactor_null_vector(A.tolist()))
    else:
        mu = np.array([(-1) ** i * np.linalg.det(np.delete(A, i, axis=1))
                       for i in range(n + 1)])
    norm = float(np.linalg.norm(mu))
    scale = float(np.abs(A).max()) if A.size else 0.0
    if not norm > 1e-12 * max(scale, 1e-300) ** n:
        raise ValueError("A: rank deficient, no unique null direction")
    mu /= norm
    flip = 0.0
    if sense is not None:
        s = _vector(sense, n + 1, "sense")
        flip = float(s @ mu)
        if abs(flip) < 1e-12:
            flip = 0.0
    if flip == 0.0:
        nz = np.flatnonzero(np.abs(mu) > 1e-12)
        flip = mu[nz[0]]
    return -mu if flip < 0 else mu


# ----------------------------------------------------------------------------
# the allocator
# ----------------------------------------------------------------------------

_NO_PINS = {}
KERNEL_ENV = "HIL_ALLOC_KERNEL"   # "reference" forces the plain-Python path
# The compiled path is imported with the first allocator that uses it: importing
# this module (the supervisor side) does not need numba.
_ak = None        # supervisor.allocation_kernel once loaded
_COMPILED = []    # [allocation_kernel.compiled_solve()]
_METHODS = {}     # allocation_kernel return code -> AllocationResult.method


def _load_kernel(required):
    """Import and load the compiled path once per process (~0.5 s: at allocator
    construction, never in a control cycle).  False when numba is missing and
    the caller did not insist on it."""
    global _ak
    if _ak is not None:
        return True
    try:
        from . import allocation_kernel
    except ImportError:
        if required:
            raise
        return False
    _COMPILED.append(allocation_kernel.compiled_solve())
    _METHODS.update({allocation_kernel.CLOSED_FORM: "closed_form",
                     allocation_kernel.ACTIVE_SET: "active_set",
                     allocation_kernel.NOT_ALLOCATABLE: "none"})
    _ak = allocation_kernel
    return True


class _Cycle:
    """Per-solve data, in plain Python lists (k <= 6: faster than numpy).

    t, tau: demand (list, array); rows, A: structure matrix (nested list,
    array), key: its bytes (cache key); lo, hi: merged box; c: target point of
    the secondary objective; rate_lo/rate_hi: bound came from the rate window
    (None without rate limit); relaxed, pin_side: drives pinned because the
    rate window missed the static box, and on which side; healthy: list of
    bools or None (all healthy); cols: healthy indices; sense: list.
    """

    __slots__ = ("t", "rows", "lo", "hi", "c", "rate_lo", "rate_hi", "relaxed",
                 "pin_side", "healthy", "sense", "cols", "key", "tau", "A",
                 "lo_a", "hi_a", "box_a", "any_fixed", "entries", "sense_a")


def _arrays_of(cyc):
    """Add the compiled path's view of a merged box to ``cyc``: ``box_a``
    (allocation_kernel's (4, k) layout: lo, hi, c, healthy), ``lo_a``, ``hi_a``
    (rows of it) and ``any_fixed`` (a healthy drive with ``lo == hi``: its
    binding entry is reported even when the working set is empty)."""
    h = cyc.healthy
    k = len(cyc.lo)
    cyc.box_a = np.array([cyc.lo, cyc.hi, cyc.c, [1.0] * k if h is None else [float(x) for x in h]],  # BOX_*
                         dtype=np.float64)
    cyc.lo_a, cyc.hi_a = cyc.box_a[0], cyc.box_a[1]
    cyc.sense_a = np.array(cyc.sense, dtype=np.float64)
    # binding entries of drive i indexed by its state: entries[i][1] at the upper
    # bound, entries[i][-1] at the lower one (what _binding reports when lo < hi)
    s, rl, rh = cyc.sense, cyc.rate_lo, cyc.rate_hi
    cyc.entries = [(None, (i, "upper", "rate" if rh is not None and rh[i] else
                           ("sign" if s[i] < 0 else "max_torque")),
                    (i, "lower", "rate" if rl is not None and rl[i] else
                     ("sign" if s[i] > 0 else "max_torque"))) for i in range(k)]
    cyc.any_fixed = any(cyc.lo[i] == cyc.hi[i] and (h is None or h[i]) for i in range(len(cyc.lo)))


def _array_key(value):
    """Hashable key of a small per-cycle argument (array or sequence)."""
    a = value if isinstance(value, np.ndarray) else np.asarray(value)
    return a.dtype.str, a.shape, a.tobytes()


class TorqueAllocator:
    """Per-cycle torque allocator (see the module docstring for the problem).

    Parameters
    ----------
    n, k : joints and drives.
    sense : (k,) +1 / -1 (unidirectional) or 0 (bidirectional).
    preload_nm : preload margin p_i >= 0 (scalar or (k,)).
    max_torque_nm : torque limit xi_max_i > 0 (scalar or (k,)); must be >= p_i.
    rate_nm_per_s : rate limit (scalar or (k,), None/inf = unlimited), >= 0.
    period_s : control period T > 0.
    weights : diagonal of W (k,), >= 0 (default ones).
    rho : smoothness weight >= 0; ``weights**2 + rho`` must be > 0.
    torque_weights : diagonal of V (n,), > 0 (default ones): weights of the
        unallocated torque minimised when the demand is infeasible.
    rank_tol : ``sigma_min/sigma_max`` of ``A_H`` below which the demand is
        reported not allocatable.
    warm_start : start the active-set path from the previous solve's working
        set when the last two solves ended on the same one (same result,
        typically one sub-problem per cycle when tracking a trajectory).
    kernel : None (default: "numba" unless $HIL_ALLOC_KERNEL=reference),
        "numba" (:mod:`supervisor.allocation_kernel`, compiled) or
        "reference" (the same algorithm in plain Python, this module).
    """

    def __init__(self, n, k, sense, preload_nm, max_torque_nm, rate_nm_per_s=None,
                 period_s=0.001, weights=None, rho=0.1, torque_weights=None,
                 rank_tol=1e-6, warm_start=True, kernel=None):
        if int(n) != n or n < 1:
            raise ValueError(f"n: must be a positive integer, got {n!r}")
        if int(k) != k or k < 1:
            raise ValueError(f"k: must be a positive integer, got {k!r}")
        self.n, self.k = n, k = int(n), int(k)
        self.sense = self._check_sense(sense)
        self.preload = _vector(preload_nm, k, "preload_nm")
        if (self.preload < 0).any():
            raise ValueError(f"preload_nm: must be >= 0, got {self.preload}")
        self.max_torque = _vector(max_torque_nm, k, "max_torque_nm")
        if (self.max_torque <= 0).any():
            raise ValueError(f"max_torque_nm: must be > 0, got {self.max_torque}")
        if (self.preload > self.max_torque).any():
            raise ValueError("preload_nm: must not exceed max_torque_nm")
        if rate_nm_per_s is None:
            rate_nm_per_s = np.inf
        self.rate = _vector(rate_nm_per_s, k, "rate_nm_per_s", allow_inf=True)
        if (self.rate < 0).any():
            raise ValueError(f"rate_nm_per_s: must be >= 0, got {self.rate}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: must be finite and > 0, got {period_s!r}")
        self.period = float(period_s)
        self.weights = _vector(1.0 if weights is None else weights, k, "weights")
        if (self.weights < 0).any():
            raise ValueError(f"weights: must be >= 0, got {self.weights}")
        if not (math.isfinite(rho) and rho >= 0):
            raise ValueError(f"rho: must be finite and >= 0, got {rho!r}")
        self.rho = float(rho)
        self.torque_weights = _vector(1.0 if torque_weights is None else torque_weights,
                                      n, "torque_weights")
        if (self.torque_weights <= 0).any():
            raise ValueError(f"torque_weights: must be > 0, got {self.torque_weights}")
        if not (math.isfinite(rank_tol) and 0 <= rank_tol < 1):
            raise ValueError(f"rank_tol: must be in [0, 1), got {rank_tol!r}")
        self.rank_tol = float(rank_tol)

        # Secondary objective = sum_i q_i (xi_i - c_i)^2 + const with
        # q = w^2 + rho and c = (w^2 xi_ref + rho xi_prev) / q.
        w2 = self.weights ** 2
        q = w2 + self.rho
        if (q <= 0).any():
            raise ValueError("weights: weights**2 + rho must be > 0 for every drive")
        self._q = q.tolist()
        self._fw = (w2 / q).tolist()                 # c = fw xi_ref + (1 - fw) xi_prev
        self._s = (1.0 / np.sqrt(q)).tolist()        # xi = c + s z  (scaled variables)
        self._v = self.torque_weights.tolist()
        self._step = (self.rate * self.period).tolist()
        self._has_rate = any(math.isfinite(x) for x in self._step)
        self._dot = _dot_fn(n)
        self._outer = _outer_fn(n)
        self._vs = [[vr * si for vr in self._v] for si in self._s]   # V_r s_i per column
        self._uniform = len(set(self._s)) == 1 and len(set(self._v)) == 1
        self._max_iter = 10 * k + 20
        self._static_cache = {}
        self._static_box(None)
        self._ref_model = None
        self._cf_cache = (None, None)     # closed-form factors of the last A
        self._as_cache = (None, None)     # scaled columns of the last A
        self.warm_start = bool(warm_start)
        self._warm = None     # (movable drives, final working set, same as the one before)
        if kernel not in (None, "numba", "reference"):
            raise ValueError(f"kernel: expected None, 'numba' or 'reference', got {kernel!r}")
        if kernel is None:
            forced = os.environ.get(KERNEL_ENV, "").strip().lower() == "reference"
            kernel = "numba" if not forced and _load_kernel(required=False) else "reference"
        elif kernel == "numba":
            _load_kernel(required=True)
        self.kernel = kernel
        # compiled path: the same quantities as float64 arrays (allocation_kernel's
        # params layout), working set + warm-start memory, validated bounds per
        # (sense, healthy) value (see _bounds)
        self._params = np.array(self._q + self._s + self._v + [self.rank_tol, self._max_iter,
                                                                 float(self.warm_start)])
        self._iw = np.zeros(2 * k + 2, np.int64)
        self._bounds_cache = {}
        self._bounds_default = None

    # ------------------------------------------------------------------ setup
    def _check_sense(self, sense):
        s = np.asarray(sense, dtype=float)
        if s.shape != (self.k,):
            raise ValueError(f"sense: expected shape ({self.k},), got {s.shape}")
        if not ((s == 1.0) | (s == 0.0) | (s == -1.0)).all():
            raise ValueError(f"sense: values must be +1, -1 or 0, got {s}")
        return s

    def _static_box(self, sense, preload=None):
        """(lo, hi, ref, sense) lists of sign + torque limit (cached per sense; a
        per-call ``preload`` (k,) is not cached)."""
        key = None if sense is None else tuple(sense.tolist())
        hit = self._static_cache.get(key) if preload is None else None
        if hit is not None:
            return hit
        s = self.sense if sense is None else sense
        mx = self.max_torque
        p = self.preload if preload is None else np.minimum(np.maximum(preload, self.preload), mx)
        lo = np.where(s > 0, p, -mx)
        hi = np.where(s < 0, -p, mx)
        ref = s * p + 0.0      # preload point = min-norm point of the box (no -0.0)
        entry = (lo.tolist(), hi.tolist(), ref.tolist(), s.tolist())
        if preload is None and len(self._static_cache) < 64:
            self._static_cache[key] = entry
        return entry

    def preload_point(self, sense=None):
        """Default ``xi_ref``: ``s_i p_i`` (min-norm point of the static box)."""
        s = None if sense is None else self._check_sense(sense)
        return np.array(self._static_box(s)[2])

    def box(self, xi_prev=None, healthy=None, sense=None, preload_nm=None):
        """Merged per-drive bounds ``(lo, hi)`` used by :meth:`solve`."""
        if xi_prev is None and preload_nm is None:
            b = self._bounds(sense, healthy)
            return b.lo_a.copy(), b.hi_a.copy()
        cyc = _Cycle()
        self._merge_bounds(cyc, healthy, xi_prev, None, sense, preload_nm)
        return np.array(cyc.lo), np.array(cyc.hi)

    def _check_healthy(self, healthy):
        if healthy is None:
            return None
        h = np.asarray(healthy)
        if h.shape != (self.k,):
            raise ValueError(f"healthy: expected shape ({self.k},), got {h.shape}")
        if h.dtype != bool:
            if not ((h == 0) | (h == 1)).all():
                raise ValueError(f"healthy: expected booleans, got {h}")
            h = h.astype(bool)
        return None if h.all() else h.tolist()

    def _setup(self, tau, A, healthy, xi_prev, xi_ref, sense, preload_nm=None):
        """Validate the per-cycle inputs and merge every bound into [lo, hi]."""
        n, k = self.n, self.k
        tau = np.asarray(tau, dtype=float)
        t = _finite_list(tau, n, "tau_des")
        A = np.asarray(A, dtype=float)
        if A.shape != (n, k):
            raise ValueError(f"A: expected shape ({n}, {k}), got {A.shape}")
        rows = A.tolist()
        if not _all_finite(list(itertools.chain.from_iterable(rows))):
            raise ValueError("A: values must be finite")
        cyc = _Cycle()
        cyc.t = t
        cyc.tau = tau
        cyc.A = A
        cyc.rows = rows
        cyc.key = A.tobytes()
        self._merge_bounds(cyc, healthy, xi_prev, xi_ref, sense, preload_nm)
        return cyc

    def _merge_bounds(self, cyc, healthy, xi_prev, xi_ref, sense, preload_nm=None):
        """Fill ``cyc`` with the box of sign/preload, limits, rate, failures."""
        k = self.k
        preload = None if preload_nm is None else _vector(preload_nm, k, "preload_nm")
        slo, shi, sref, s = self._static_box(None if sense is None
                                             else self._check_sense(sense), preload)
        h = self._check_healthy(healthy)
        cyc.sense = s
        cyc.healthy = h
        cyc.relaxed = ()
        cyc.pin_side = _NO_PINS
        cyc.rate_lo = cyc.rate_hi = None
        ref = sref if xi_ref is None else _finite_list(xi_ref, k, "xi_ref")
        if xi_prev is None:
            lo, hi, c = slo, shi, ref
        else:
            prev = _finite_list(xi_prev, k, "xi_prev")
            fw = self._fw
            c = [fw[i] * ref[i] + (1.0 - fw[i]) * prev[i] for i in range(k)]
            lo, hi = slo, shi
            if self._has_rate:
                lo, hi = list(slo), list(shi)
                rate_lo, rate_hi = [False] * k, [False] * k
                relaxed, pins = [], {}
                for i, step in enumerate(self._step):
                    rl, rh = prev[i] - step, prev[i] + step
                    if rl > lo[i]:
                        lo[i], rate_lo[i] = rl, True
                    if rh < hi[i]:
                        hi[i], rate_hi[i] = rh, True
                    if lo[i] > hi[i]:
                        # the rate window misses the static box: sign wins, pin
                        # at the nearest static bound (smallest rate violation)
                        below = rh < slo[i]
                        lo[i] = hi[i] = slo[i] if below else shi[i]
                        rate_lo[i] = rate_hi[i] = False
                        relaxed.append(i)
                        pins[i] = -1 if below else 1
                cyc.rate_lo, cyc.rate_hi = rate_lo, rate_hi
                cyc.relaxed = tuple(relaxed)
                cyc.pin_side = pins
        if h is None:
            cyc.cols = range(k)
        else:
            lo = [lo[i] if h[i] else 0.0 for i in range(k)]
            hi = [hi[i] if h[i] else 0.0 for i in range(k)]
            c = [c[i] if h[i] else 0.0 for i in range(k)]
            cyc.cols = [i for i in range(k) if h[i]]
            cyc.relaxed = tuple(i for i in cyc.relaxed if h[i])
        cyc.lo, cyc.hi, cyc.c = lo, hi, c

    def prepare(self, sense, healthy) -> None:
        """Validate and cache the bounds of a (sense, healthy) that a later cycle will use
        (a failure's reaction, made ready at boot), so that its first solve costs no more
        than any other."""
        self._bounds(None if sense is None else np.asarray(sense), None if healthy is None else np.asarray(healthy, bool))

    def _bounds(self, sense, healthy):
        """Validated, merged bounds for ``xi_prev = xi_ref = None`` (the
        supervisor's per-cycle call), cached per (sense, healthy): a cycle
        with the same arguments costs a dict lookup instead of validation and
        merging (``_merge_bounds``)."""
        if sense is None and healthy is None and self._bounds_default is not None:
            return self._bounds_default
        key = (None if sense is None else _array_key(sense),
               None if healthy is None else _array_key(healthy))
        hit = self._bounds_cache.get(key)
        if hit is not None:
            return hit
        cyc = _Cycle()
        self._merge_bounds(cyc, healthy, None, None, sense)
        _arrays_of(cyc)
        if len(self._bounds_cache) < 64:
            self._bounds_cache[key] = cyc
        if key == (None, None):
            self._bounds_default = cyc
        return cyc

    def _with_preload(self, base, preload_nm):
        """The cached box ``base`` (``_bounds``: this sense and health) with the preload
        margins raised to ``preload_nm`` (k,) for this cycle: the sign bounds of the
        healthy unidirectional drives and their preload points move, nothing else does
        (what ``_merge_bounds`` gives, without merging the whole box again). Compiled
        path only (the box layout is allocation_kernel's)."""
        p = np.asarray(preload_nm, dtype=np.float64)
        if p.shape != (self.k,):
            p = _vector(preload_nm, self.k, "preload_nm")  # a scalar for every drive, or a clear error
        box = np.empty_like(base.box_a)
        closed = _ak.raise_preload(base.box_a, base.sense_a, p, self.preload, self.max_torque, box)
        if closed < 0:
            raise ValueError(f"preload_nm: values must be finite, got {p}")
        cyc = _Cycle()
        for name in ("sense", "healthy", "relaxed", "pin_side", "rate_lo", "rate_hi", "cols", "entries"):
            setattr(cyc, name, getattr(base, name))
        cyc.box_a, cyc.lo_a, cyc.hi_a = box, box[_ak.BOX_LO], box[_ak.BOX_HI]
        cyc.any_fixed = bool(closed)
        if cyc.any_fixed:  # _binding reads the lists
            cyc.lo, cyc.hi, cyc.c = box[_ak.BOX_LO].tolist(), box[_ak.BOX_HI].tolist(), box[_ak.BOX_C].tolist()
        return cyc

    # ------------------------------------------------------------------ solve
    def solve(self, tau_des, A, healthy=None, xi_prev=None, xi_ref=None, sense=None,
              method="auto", preload_nm=None):
        """Allocate the joint torque ``tau_des`` (n,) with structure matrix ``A``.
        ``preload_nm`` (k,): this cycle's preload margins, raised above the constructor's
        (never below), e.g. to keep the *mesh* torque loaded while a rotor accelerates."""
        if method != "auto" and method != "active_set":
            raise ValueError(f"method: expected 'auto' or 'active_set', got {method!r}")
        if self.kernel == "reference":
            return self._solve_python(tau_des, A, healthy, xi_prev, xi_ref, sense, method, preload_nm)
        # Per-cycle path: few Python operations (with caches cold -- other code
        # runs between two cycles -- each one costs), one compiled call.
        n, k = self.n, self.k
        tau = np.asarray(tau_des, dtype=np.float64)
        if tau.shape != (n,):
            raise ValueError(f"tau_des: expected shape ({n},), got {tau.shape}")
        A = np.asarray(A, dtype=np.float64)
        if A.shape != (n, k):
            raise ValueError(f"A: expected shape ({n}, {k}), got {A.shape}")
        if not (A.flags.c_contiguous and tau.flags.c_contiguous):
            A, tau = np.ascontiguousarray(A), np.ascontiguousarray(tau)
        if xi_prev is None and xi_ref is None:
            b = self._bounds(sense, healthy)
            if preload_nm is not None:  # the parallel machines' per-cycle mesh-sign margin
                b = self._with_preload(b, preload_nm)
        else:  # per-cycle bounds
            b = _Cycle()
            self._merge_bounds(b, healthy, xi_prev, xi_ref, sense, preload_nm)
            _arrays_of(b)
        out = np.empty(k + n)                           # x, unallocated
        code, iters, feasible, exceeded, n_bound, ratio, res_norm, viol = _COMPILED[0](
            A, tau, b.box_a, self._params, self._iw, out, method == "auto")
        if code < 0:
            bad = "tau_des" if code == _ak.BAD_TAU else "A"
            raise ValueError(f"{bad}: values must be finite, got {tau if bad == 'tau_des' else A}")
        x = out[:k]
        if exceeded:
            raise AllocationError(f"setpoint violates its box by {viol:g}: {x}")
        if b.any_fixed:
            binding = self._binding(b, None, self._iw[:k].tolist(), 0.0)
        elif n_bound:
            entries = b.entries
            binding = tuple([entries[i][st] for i, st in enumerate(self._iw[:k].tolist()) if st])
        else:
            binding = ()
        if code == _ak.NOT_ALLOCATABLE:
            status = STATUS_NOT_ALLOCATABLE
        else:
            status = STATUS_OK if feasible else STATUS_SATURATED
        res = _new_result(AllocationResult)
        res.__dict__.update(xi=x, feasible=feasible, unallocated=out[k:], residual_norm=res_norm,
                            binding=binding, status=status, sigma_min_ratio=ratio,
                            iterations=iters, rate_relaxed=b.relaxed, method=_METHODS[code],
                            box_nm=(b.lo_a, b.hi_a))
        return res

    def _solve_python(self, tau_des, A, healthy, xi_prev, xi_ref, sense, method, preload_nm=None):
        """:meth:`solve` in plain Python (``kernel="reference"``)."""
        cyc = self._setup(tau_des, A, healthy, xi_prev, xi_ref, sense, preload_nm)
        n = self.n
        t = cyc.t
        big = _absmax(t)
        if big > _TAU_CLAMP:
            # Beyond any physical domain: shrinking the demand radially does not
            # change the saturated answer at float precision (module docstring).
            t = [x * (_TAU_CLAMP / big) for x in t]
        kh = len(cyc.cols)
        if kh < n:
            return self._not_allocatable(cyc, 0.0)
        rows_h = cyc.rows if cyc.healthy is None else \
            [[r[j] for j in cyc.cols] for r in cyc.rows]
        if method == "auto" and kh == n + 1 and n <= 3:
            ratio, x, pinned = self._closed_form(t, rows_h, cyc)
            if ratio < self.rank_tol:
                return self._not_allocatable(cyc, ratio)
            if x is not None:
                return self._finish(cyc, x, True, pinned, ratio, 1, "closed_form")
        else:
            ratio = None
        x, feasible, state, iters, ratio = self._active_set(t, cyc, ratio, rows_h)
        if x is None:
            return self._not_allocatable(cyc, ratio)
        return self._finish(cyc, x, feasible, state, ratio, iters, "active_set")

    # -------------------------------------------------------- closed form k=n+1
    def _closed_form(self, t, rows, cyc):
        """xi = A+ tau + lambda mu for k_H = n + 1 healthy drives, n <= 3.

        ``A+ tau = A^T (A A^T)^-1 tau``, ``mu`` the cofactor null vector.  The
        box gives an interval on ``lambda``; the objective is quadratic in
        ``lambda`` -> clamp.  Returns (sigma_ratio, xi list or None, state)
        where ``xi is None`` means the interval is empty (infeasible demand)
        and ``state`` marks the drive that limits ``lambda`` (-1 lower, +1 upper).
        """
        key = (cyc.key, cyc.healthy is None or tuple(cyc.healthy))
        if self._cf_cache[0] == key:       # A unchanged (geared serial mechanisms)
            ratio, aplus, mu, mu_tol = self._cf_cache[1]
        else:
            gram = [[_dotk(ri, rk) for rk in rows] for ri in rows]
            ratio = _sigma_ratio_from_gram(gram)
            if ratio < self.rank_tol:
                return ratio, None, None
            adj, det = _sym_adjugate(gram)
            ginv = [[a / det for a in row] for row in adj]
            # A+ = A^T (A A^T)^-1, stored row by row (one row per drive)
            aplus = [[_dotk(col, gcol) for gcol in ginv] for col in zip(*rows)]
            mu = _cofactor_null_vector(rows)
            mu_tol = 1e-12 * max(map(abs, mu))
            self._cf_cache = (key, (ratio, aplus, mu, mu_tol))
        dot = self._dot
        xp = [dot(row, t) for row in aplus]
        cols = cyc.cols
        lo, hi, c, q = cyc.lo, cyc.hi, cyc.c, self._q
        lam_lo, lam_hi = -math.inf, math.inf
        i_lo = i_hi = -1
        num = den = 0.0
        for j, col in enumerate(cols):
            mj, xj = mu[j], xp[j]
            num += q[col] * mj * (c[col] - xj)
            den += q[col] * mj * mj
            if abs(mj) <= mu_tol:       # drive not in the null space: fixed by tau
                if not lo[col] <= xj <= hi[col]:
                    return ratio, None, None
                continue
            a, b = (lo[col] - xj) / mj, (hi[col] - xj) / mj
            if mj < 0:
                a, b = b, a
            if a > lam_lo:
                lam_lo, i_lo = a, j
            if b < lam_hi:
                lam_hi, i_hi = b, j
        if not lam_lo <= lam_hi:
            return ratio, None, None
        lam = num / den
        pinned, from_lo = -1, False
        if lam <= lam_lo:
            lam, pinned, from_lo = lam_lo, i_lo, True
        elif lam >= lam_hi:
            lam, pinned = lam_hi, i_hi
        x = list(c) if cyc.healthy is None else [0.0] * self.k
        for j, col in enumerate(cols):
            x[col] = xp[j] + lam * mu[j]
        state = None
        if pinned >= 0:
            # the lower end of the lambda interval is a lower drive bound iff mu_j > 0
            col = cols[pinned]
            side = -1 if (mu[pinned] > 0) == from_lo else 1
            x[col] = lo[col] if side < 0 else hi[col]
            state = [0] * self.k
            state[col] = side
        return ratio, x, state

    # ------------------------------------------------ general lexicographic path
    def _active_set(self, t, cyc, ratio, rows_h):
        """Scale the problem and run :func:`_lex_active_set` on the movable drives.

        Scaled variables ``z = (xi - c) / s``, ``s = 1/sqrt(q)``: the problem
        becomes ``lexmin (||Ah z - h||^2, ||z||^2)`` over ``zl <= z <= zu`` with
        ``Ah = V A diag(s)``, ``h = V (tau - A c)``.  Drives with ``lo == hi``
        (failed, pinned) are eliminated first.  ``ratio`` (sigma_min/sigma_max
        of A_H) is computed here from the Gram matrix of ``Ah`` when None (exact
        for uniform weights with no drive fixed); returns
        (xi, feasible, state, iterations, ratio), xi None if not allocatable.
        """
        n, k = self.n, self.k
        lo, hi, c, s = cyc.lo, cyc.hi, cyc.c, self._s
        rows = cyc.rows
        # the target point with fixed drives moved to their value, its residual
        x = list(c)
        movable = []
        for i in range(k):
            if lo[i] < hi[i]:
                movable.append(i)
            else:
                x[i] = lo[i]
        v = self._v
        h = [v[r] * (t[r] - _dotk(rows[r], x)) for r in range(n)]
        zl = [(lo[i] - c[i]) / s[i] for i in movable]
        zu = [(hi[i] - c[i]) / s[i] for i in movable]
        key = (cyc.key, tuple(movable))
        if self._as_cache[0] == key:       # A unchanged (geared serial mechanisms)
            cols, outer, g_all, ratio_all, scale = self._as_cache[1]
        else:
            cols_a = list(zip(*rows))
            vs = self._vs
            cols = [list(map(operator.mul, cols_a[i], vs[i])) for i in movable]
            outer_fn = self._outer
            outer = [outer_fn(col) for col in cols]
            g_all = list(map(sum, zip(*outer))) if outer else None
            ratio_all = None
            if self._uniform and len(movable) == len(cyc.cols):
                # uniform weights, no healthy drive fixed: cond(A_H) = cond(Ah)
                ratio_all = _sigma_ratio_from_upper(g_all, n)
            scale = max(map(abs, itertools.chain.from_iterable(cols)), default=0.0) or 1.0
            self._as_cache = (key, (cols, outer, g_all, ratio_all, scale))
        if ratio is None:
            ratio = ratio_all if ratio_all is not None else _sigma_ratio(rows_h, n)
            if ratio < self.rank_tol:
                return None, False, None, 0, ratio
        qp = _ScaledQP(cols, outer, g_all, h, zl, zu, self._dot, n, scale)
        # Warm start when the last two solves ended on the same working set
        # (tracking a trajectory); random demands use the clipped start.
        warm = self._warm
        if warm is not None and warm[0] == key[1] and warm[2]:
            z, zstate, solved = _warm_start(qp, warm[1])
            spans = False
        else:
            z, zstate, spans = _clipped_start(qp)
            solved = None
        iters = 1
        if not spans:
            z, zstate, spans, more = _lex_active_set(qp, z, zstate, solved, self._max_iter)
            iters += more
        if self.warm_start:
            stable = warm is not None and warm[0] == key[1] and warm[1] == zstate
            self._warm = (key[1], zstate, stable)
        state = [0] * k
        for j, i in enumerate(movable):
            st = zstate[j]
            if st < 0:
                x[i] = lo[i]
            elif st > 0:
                x[i] = hi[i]
            else:
                x[i] = c[i] + s[i] * z[j]
            state[i] = st
        if spans:
            feasible = True        # free columns span R^n: A xi = tau exactly
        else:
            e = [-hr for hr in h]
            for j, col in enumerate(cols):
                zj = z[j]
                for r in range(n):
                    e[r] += col[r] * zj
            hscale = _absmax(h)
            size = sum(_absmax(col) * max(abs(zl[j]), abs(zu[j]))
                       for j, col in enumerate(cols))
            feasible = _absmax(e) <= _FEAS_RTOL * (hscale + size) + 1e-300
        return x, feasible, state, iters, ratio

    # ----------------------------------------------------------- result making
    def _finish(self, cyc, x, feasible, state, ratio, iters, method, status=None,
                bind_rtol=1e-12):
        """Verify-and-clip, residual, binding constraints -> AllocationResult."""
        lo, hi = cyc.lo, cyc.hi
        viol = 0.0
        for i, xi in enumerate(x):
            if not xi >= lo[i]:           # also catches NaN
                viol = max(viol, lo[i] - xi) if xi == xi else math.inf
                x[i] = lo[i]
            elif xi > hi[i]:
                viol = max(viol, xi - hi[i])
                x[i] = hi[i]
        if viol > 0.0:
            tol = _VIOLATION_RTOL * max(max(map(abs, lo)), max(map(abs, hi)), 1e-300)
            if not viol <= tol:
                raise AllocationError(f"setpoint violates its box by {viol:g}: {x}")
        xi = np.array(x)
        unalloc = cyc.tau - cyc.A @ xi
        res_norm = math.hypot(*unalloc.tolist())
        binding = self._binding(cyc, x, state, bind_rtol)
        if status is None:
            status = STATUS_OK if feasible else STATUS_SATURATED
        return AllocationResult._fast(xi, bool(feasible), unalloc, res_norm, binding,
                                      status, float(ratio), int(iters), cyc.relaxed, method,
                                      (np.array(lo, float), np.array(hi, float)))

    def _binding(self, cyc, x, state, rtol):
        """(index, side, reason) for healthy drives at a bound.

        reason: 'rate' if the rate window set the bound, else 'sign' for the
        sign/preload bound, 'max_torque' for the torque limit.  A drive pinned
        because its rate window missed the static box (``rate_relaxed``) is
        reported at the static bound it is pinned to.
        """
        lo, hi, s, h = cyc.lo, cyc.hi, cyc.sense, cyc.healthy
        rate_lo, rate_hi = cyc.rate_lo, cyc.rate_hi
        if state is None:
            # no working set known (reference, hold point): detect from the values
            state = [0] * len(x)
            for i, xi in enumerate(x):
                tol = rtol * (abs(lo[i]) + abs(hi[i]))
                if lo[i] < hi[i]:
                    state[i] = -1 if xi <= lo[i] + tol else (1 if xi >= hi[i] - tol else 0)
        out = []
        for i, st in enumerate(state):
            if lo[i] == hi[i]:
                if h is not None and not h[i]:
                    continue              # failed drive: not a binding constraint
                st = cyc.pin_side.get(i, -1)   # pinned: report the static side
            if st < 0:
                reason = "rate" if rate_lo is not None and rate_lo[i] else \
                    ("sign" if s[i] > 0 else "max_torque")
                out.append((i, "lower", reason))
            elif st > 0:
                reason = "rate" if rate_hi is not None and rate_hi[i] else \
                    ("sign" if s[i] < 0 else "max_torque")
                out.append((i, "upper", reason))
        return tuple(out)

    def _not_allocatable(self, cyc, ratio):
        x = [min(max(ci, li), hi) for ci, li, hi in zip(cyc.c, cyc.lo, cyc.hi)]
        return self._finish(cyc, x, False, None, ratio, 0, "none",
                            status=STATUS_NOT_ALLOCATABLE)

    # ------------------------------------------------------- cvxpy reference
    def _build_reference(self):
        import cvxpy as cp

        n, k = self.n, self.k
        xi = cp.Variable(k, name="xi")
        P = {
            "A": cp.Parameter((n, k), name="A"),
            "tau": cp.Parameter(n, name="tau"),
            "ref": cp.Parameter(k, name="xi_ref"),
            "prev": cp.Parameter(k, name="xi_prev"),
            "lo": cp.Parameter(k, name="lo"),
            "hi": cp.Parameter(k, name="hi"),
        }
        box = [xi >= P["lo"], xi <= P["hi"]]
        secondary = cp.sum_squares(cp.multiply(self.weights, xi - P["ref"]))
        if self.rho > 0:
            secondary = secondary + self.rho * cp.sum_squares(xi - P["prev"])
        main = cp.Problem(cp.Minimize(secondary), [P["A"] @ xi == P["tau"]] + box)
        resid = cp.Problem(
            cp.Minimize(cp.sum_squares(cp.multiply(self.torque_weights,
                                                   P["A"] @ xi - P["tau"]))), box)
        if not (main.is_dpp() and resid.is_dpp()):
            raise AssertionError("reference model is not DPP")
        self._ref_model = (xi, P, main, resid)

    @property
    def reference_problems(self):
        """(main, residual) cvxpy problems of the reference model (DPP)."""
        if self._ref_model is None:
            self._build_reference()
        return self._ref_model[2], self._ref_model[3]

    def solve_reference(self, tau_des, A, healthy=None, xi_prev=None, xi_ref=None,
                        sense=None, solver="CLARABEL", preload_nm=None, **solver_opts):
        """Same problem solved with the cvxpy model (hard first, then 2 stages)."""
        import cvxpy as cp

        cyc = self._setup(tau_des, A, healthy, xi_prev, xi_ref, sense, preload_nm)
        n = self.n
        A = np.array(cyc.rows)
        tau = np.array(cyc.t)
        lo, hi = np.array(cyc.lo), np.array(cyc.hi)
        rows_h = cyc.rows if cyc.healthy is None else \
            [[r[j] for j in cyc.cols] for r in cyc.rows]
        ratio = _sigma_ratio(rows_h, n) if len(cyc.cols) >= n else 0.0
        if len(cyc.cols) < n or ratio < self.rank_tol:
            return self._not_allocatable(cyc, ratio)
        if self._ref_model is None:
            self._build_reference()
        xi, P, main, resid = self._ref_model
        ref = np.array(self._static_box(None if sense is None else self._check_sense(sense),
                                        None if preload_nm is None else _vector(preload_nm, self.k, "preload_nm"))[2]) \
            if xi_ref is None else np.asarray(xi_ref, float)
        if cyc.healthy is not None:
            ref = np.where(cyc.healthy, ref, 0.0)
        P["A"].value = A
        P["tau"].value = tau
        P["ref"].value = ref
        P["prev"].value = ref if xi_prev is None else np.asarray(xi_prev, float)
        P["lo"].value = lo
        P["hi"].value = hi
        opts = dict(_REFERENCE_OPTS.get(solver, {}))
        opts.update(solver_opts)

        def run(prob):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate"
                    prob.solve(solver=solver, **opts)
            except cp.error.SolverError:
                return False
            return prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and xi.value is not None

        iters = 1
        feasible = run(main)
        if feasible:
            x = xi.value
        else:
            iters = 3
            if not run(resid):
                raise AllocationError(f"reference residual stage failed: {resid.status}")
            x1 = np.minimum(np.maximum(xi.value, lo), hi)
            y = A @ x1
            V = self.torque_weights
            tscale = float(np.abs(V * tau).max()) + float(np.abs(V[:, None] * A).max()) * \
                float(np.abs(np.concatenate([lo, hi])).max())
            feasible = float(np.abs(V * (y - tau)).max()) <= 1e-7 * tscale  # boundary
            P["tau"].value = y
            x = xi.value if run(main) else x1   # optimal face may be a single point
            P["tau"].value = tau
        x = np.minimum(np.maximum(np.array(x, dtype=float), lo), hi).tolist()
        return self._finish(cyc, x, feasible, None, ratio, iters, "cvxpy", bind_rtol=1e-7)


class _ScaledQP:
    """One lexicographic box QP in scaled variables (see ``_active_set``):
    ``lexmin (||Ah z - h||^2, ||z||^2)`` s.t. ``zl <= z <= zu`` (``zl < zu``).

    ``cols`` are the m columns of ``Ah`` (lists of n floats), ``outer`` their
    outer products (upper triangles), ``g_all`` the sum of those; ``scale``,
    ``tol1`` (stage-1 multipliers), ``tol_p`` (step size) are round-off
    tolerances.
    """

    __slots__ = ("cols", "outer", "g_all", "h", "zl", "zu", "dot", "axpy", "n", "m",
                 "scale", "zscale", "tol1", "tol_p")

    def __init__(self, cols, outer, g_all, h, zl, zu, dot, n, scale):
        self.cols, self.outer, self.g_all = cols, outer, g_all
        self.h, self.zl, self.zu, self.dot, self.n = h, zl, zu, dot, n
        self.axpy = _axpy3 if n == 3 else _axpy
        self.m = m = len(cols)
        self.scale = scale
        hscale = _absmax(h)
        self.zscale = zscale = max(_absmax(zl), _absmax(zu))
        self.tol1 = 1e-10 * scale * (hscale + scale * zscale * m) + 1e-300
        self.tol_p = 1e-12 * (zscale + hscale / scale) + 1e-300

    def demand_left(self, z, state):
        """d = h - Ah_W z_W: the demand left to the free variables."""
        d = list(self.h)
        cols, axpy = self.cols, self.axpy
        for i, st in enumerate(state):
            if st:
                axpy(d, -z[i], cols[i])
        return d

    def clip(self, z, state, free, zf):
        """z_F := zf clipped into the box, clipped ones held; True if any."""
        zl, zu = self.zl, self.zu
        clipped = False
        for j, i in enumerate(free):
            v = zf[j]
            if v <= zl[i]:
                z[i], state[i], clipped = zl[i], -1, True
            elif v >= zu[i]:
                z[i], state[i], clipped = zu[i], 1, True
            else:
                z[i] = v
        return clipped


def _clipped_start(qp):
    """Start point: the unconstrained minimum-norm solution clipped into the box,
    clipped variables held at their bound.  Returns (z, state, spans); if
    nothing was clipped z is already optimal and ``spans`` tells whether
    ``Ah z = h`` holds exactly.
    """
    m, n, dot = qp.m, qp.n, qp.dot
    free = list(range(m))
    pi = _solve_upper(qp.g_all, qp.h, n) if m >= n else None
    if pi is not None:
        zf, spans = [dot(col, pi) for col in qp.cols], True
    else:
        pi, zf, spans = _eqp(qp, free, qp.h)
    z = [0.0] * m
    state = [0] * m
    clipped = qp.clip(z, state, free, zf)
    return z, state, spans and not clipped


def _warm_start(qp, prev_state):
    """Start from the working set of the previous solve (tracking: the active
    set rarely changes from one cycle to the next).

    Solves the sub-problem of that working set, clips into the box and holds
    what had to be clipped.  Returns (z, state, solved) with ``solved =
    (pi, spans)`` when nothing was clipped (z then solves the sub-problem).
    """
    zl, zu = qp.zl, qp.zu
    state = list(prev_state)
    z = [zl[i] if st < 0 else (zu[i] if st > 0 else 0.0) for i, st in enumerate(state)]
    free = [i for i, st in enumerate(state) if not st]
    pi, zf, spans = _eqp(qp, free, qp.demand_left(z, state))
    clipped = qp.clip(z, state, free, zf)
    return z, state, None if clipped else (pi, spans)


def _lex_active_set(qp, z, state, solved, max_iter):
    """Primal active-set method for the lexicographic box QP ``qp``.

    Working set = variables held at a bound (``state`` -1 lower / +1 upper).
    For a working set the free variables solve the equality sub-problem of
    :func:`_eqp` (exact ``Ah z = h`` when the free columns span R^n, else
    minimum-norm least squares).  A held variable may leave the working set
    when its multiplier -- the gradient ``M g1 + g2`` of the penalty objective
    ``M ||Ah z - h||^2 + ||z||^2`` for M -> infinity, i.e. the pair
    ``(g1, g2) = ((Ah^T e)_i, z_i - (Ah^T pi)_i)`` compared lexicographically --
    has the wrong sign.  Starts from a box-feasible ``z`` whose held entries
    (``state``) sit on their bounds; ``solved = (pi, spans)`` says that ``z``
    already solves the sub-problem of that working set (go straight to the
    multiplier test).  Returns (z, state, spans, number of sub-problems solved).
    """
    cols, h, zl, zu, dot, m, axpy = qp.cols, qp.h, qp.zl, qp.zu, qp.dot, qp.m, qp.axpy
    tol1, tol_p, zscale, scale = qp.tol1, qp.tol_p, qp.zscale, qp.scale
    z, state = list(z), list(state)
    d = qp.demand_left(z, state)      # kept up to date as the working set changes
    iters = 0
    spans = False
    pending = solved
    while iters < max_iter:
        if pending is not None:
            # z already solves the sub-problem of this working set (warm start)
            (pi, spans), pending = pending, None
        else:
            iters += 1
            free = [i for i in range(m) if not state[i]]
            pi, zf, spans = _eqp(qp, free, d)
            # step towards the sub-problem solution; stop at the first bound.
            # Round-off sized moves (|p| <= tol_p) never block: a variable whose
            # sub-problem value sits on its bound stays free there (degenerate
            # vertex demands would otherwise cycle drop/re-add at alpha = 0).
            alpha, block = 1.0, -1
            for j, i in enumerate(free):
                p = zf[j] - z[i]
                if p < -tol_p:
                    a = (zl[i] - z[i]) / p
                elif p > tol_p:
                    a = (zu[i] - z[i]) / p
                else:
                    continue
                if a < alpha:
                    alpha, block = a, j
            if block >= 0:
                alpha = max(alpha, 0.0)
                ib = free[block]
                side = -1 if zf[block] < z[ib] else 1
                for j, i in enumerate(free):
                    z[i] += alpha * (zf[j] - z[i])
                z[ib] = zl[ib] if side < 0 else zu[ib]
                state[ib] = side
                axpy(d, -z[ib], cols[ib])
                continue
            for j, i in enumerate(free):
                zj = zf[j]
                z[i] = zl[i] if zj < zl[i] else (zu[i] if zj > zu[i] else zj)
        # stationary on this working set: multipliers of the held variables;
        # the gradient must be >= 0 at a lower bound, <= 0 at an upper bound
        tol2 = 1e-9 * (zscale + scale * _absmax(pi)) + 1e-300
        j = -1
        if spans:
            # Ah z = h exactly: stage-1 multipliers vanish, stage 2 decides
            best = -tol2
            for i, st in enumerate(state):
                if st:
                    g2 = st * (dot(cols[i], pi) - z[i])
                    if g2 < best:
                        best, j = g2, i
        else:
            e = [-x for x in h]
            for i in range(m):
                axpy(e, z[i], cols[i])
            best1, best2, j2 = -tol1, -tol2, -1
            for i, st in enumerate(state):
                if not st:
                    continue
                g1 = -st * dot(cols[i], e)
                if g1 < best1:
                    best1, j = g1, i
                elif j < 0 and g1 <= tol1:
                    g2 = st * (dot(cols[i], pi) - z[i])
                    if g2 < best2:
                        best2, j2 = g2, i
            if j < 0:
                j = j2
        if j < 0:
            break
        state[j] = 0
        axpy(d, z[j], cols[j])
    else:
        spans = False      # iteration limit (never observed): let the caller check
    return z, state, spans, iters


def _eqp(qp, free, d):
    """Equality sub-problem on the free columns ``Ah_F``.

    Returns ``(pi, z_F, spans)`` with ``pi = pinv(G) d``, ``G = Ah_F Ah_F^T``,
    ``z_F = Ah_F^T pi`` (the minimum-norm least-squares solution of
    ``Ah_F z_F = d``) and ``spans`` = the free columns span R^n (then
    ``Ah_F z_F = d`` holds exactly).
    """
    n, dot, cols = qp.n, qp.dot, qp.cols
    f = len(free)
    if f == 0:
        return [0.0] * n, [], False
    if f >= n:
        outer = qp.outer
        pi = _solve_upper(list(map(sum, zip(*[outer[i] for i in free]))), d, n)
        if pi is not None:
            return pi, [dot(cols[i], pi) for i in free], True
    else:
        # fewer free columns than joints: z_F = (Ah_F^T Ah_F)^-1 Ah_F^T d and
        # pi = Ah_F (Ah_F^T Ah_F)^-1 z_F
        fc = [cols[i] for i in free]
        hup = [dot(fc[a], fc[b]) for a in range(f) for b in range(a, f)]
        u = _solve_upper(hup, [dot(col, d) for col in fc], f)
        if u is not None:
            w = _solve_upper(hup, u, f)
            pi = [0.0] * n
            for wj, col in zip(w, fc):
                _axpy(pi, wj, col)
            return pi, u, False
    return _eqp_pinv(cols, free, d)


def _eqp_pinv(cols, free, d):
    """Rank-deficient fallback of :func:`_eqp` (eigen-decomposition, rank cut)."""
    AF = np.array([cols[i] for i in free]).T
    G = AF @ AF.T
    w, U = np.linalg.eigh(G)
    keep = w > _RANK_CUT * max(float(w[-1]), 1e-300)
    inv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    pi = U @ (inv * (U.T @ np.asarray(d)))
    return pi.tolist(), (AF.T @ pi).tolist(), bool(keep.all())


# ----------------------------------------------------------------------------
# benchmark
# ----------------------------------------------------------------------------

def benchmark_allocation(A, sense, preload_nm=0.0, max_torque_nm=1.0, n_samples=200,
                         demands="random", infeasible_fraction=0.3, seed=0,
                         solver="CLARABEL", block=25, **allocator_kwargs):
    """Time the fast path against cvxpy side by side; check exactness.

    ``A``: an (n, k) structure matrix, or a sequence of ``n_samples`` of them
    (pose-dependent A, e.g. a parallel manipulator along its path -- then no
    per-A factor can be reused between solves).
    ``demands``: ``"random"`` -- independent demands ``A xi`` with xi uniform
    in the box, a fraction ``infeasible_fraction`` of them pushed 1.5..4x away
    from the domain centre (mostly infeasible); ``"trajectory"`` -- a smooth
    1 kHz path: each drive on its own sinusoid inside its box, the resulting
    torque scaled by 1.15 about the domain centre (mostly feasible, with
    saturated stretches); or an explicit (n_samples, n) array.
    Solves are timed one by one with ``time.perf_counter_ns``, in blocks of
    ``block`` samples alternating fast path / general active set / the same
    algorithm in plain Python (``kernel="reference"``) / cvxpy, so machine
    noise hits all of them alike.  The first fast-path solve of each block runs
    with caches cold (after ``block`` cvxpy solves): 1/``block`` of the
    samples (4 % by default), so the p99 is a cold-cache time.  Each method keeps one allocator for the whole run (as
    the supervisor does: warm start and caches apply; with random demands the
    warm start rarely triggers).  Other keyword arguments go to
    :class:`TorqueAllocator`.

    Returns a dict: ``fast_median_us``/``fast_p99_us`` (``solve``, closed
    form when k = n + 1), ``closed_form_*`` (the fast-path solves that the
    closed form answered; None if none), ``active_set_*``
    (``solve(method="active_set")``), ``python_*`` (``solve`` with
    ``kernel="reference"``), ``cvxpy_*`` (``solve_reference``),
    ``speedup_median`` (cvxpy / fast), ``speedup_vs_python_median``,
    ``max_violation`` (box, after repair; must be 0.0), ``wrong_sign_count``,
    ``max_rel_diff`` (max |xi - xi_cvxpy| / (1 + max |xi_cvxpy|) over the
    three fast paths), ``max_rel_diff_python`` (compiled vs plain Python),
    ``n_feasible``, ``methods`` (counts of the path taken by ``solve``),
    ``mean_iterations``.
    """
    As = np.asarray(A, dtype=float)
    if As.ndim == 2:
        As = np.broadcast_to(As, (n_samples,) + As.shape)
    if As.shape[0] != n_samples:
        raise ValueError(f"A: expected (n, k) or ({n_samples}, n, k), got {As.shape}")
    n, k = As.shape[1:]
    make = lambda **kw: TorqueAllocator(n, k, sense, preload_nm, max_torque_nm,  # noqa: E731
                                        **allocator_kwargs, **kw)
    fast, general, ref = make(), make(), make()
    python = make(kernel="reference")
    rng = np.random.default_rng(seed)
    lo, hi = fast.box()
    taus = _benchmark_demands(As, lo, hi, n_samples, demands, infeasible_fraction, rng)
    fast.solve(taus[0], As[0])                       # warm-up (imports, compiled code)
    python.solve(taus[0], As[0])
    ref.solve_reference(taus[0], As[0], solver=solver)
    clock = time.perf_counter_ns
    # method -> (times, results); each timed one solve at a time, block by block
    solvers = {
        "fast": lambda i: fast.solve(taus[i], As[i]),
        "general": lambda i: general.solve(taus[i], As[i], method="active_set"),
        "python": lambda i: python.solve(taus[i], As[i]),
        "cvxpy": lambda i: ref.solve_reference(taus[i], As[i], solver=solver),
    }
    runs = {name: ([], []) for name in solvers}
    for b0 in range(0, n_samples, block):
        for name, solve in solvers.items():
            times, results = runs[name]
            for i in range(b0, min(b0 + block, n_samples)):
                t0 = clock()
                r = solve(i)
                times.append(clock() - t0)
                results.append(r)
    (t_fast, res_fast), (t_gen, res_gen), (t_py, res_py), (t_ref, res_ref) = runs.values()
    s = fast.sense
    max_viol = 0.0
    wrong_sign = 0
    max_diff = max_diff_py = 0.0
    methods = {}
    for rf, rg, rp, rr in zip(res_fast, res_gen, res_py, res_ref):
        max_diff_py = max(max_diff_py, float(np.abs(rf.xi - rp.xi).max()) /
                          (1.0 + float(np.abs(rp.xi).max())))
        for r in (rf, rg, rp):
            max_viol = max(max_viol, float((lo - r.xi).max()), float((r.xi - hi).max()))
            wrong_sign += int(((s * r.xi) < 0).any())
            denom = 1.0 + float(np.abs(rr.xi).max())
            max_diff = max(max_diff, float(np.abs(r.xi - rr.xi).max()) / denom)
        methods[rf.method] = methods.get(rf.method, 0) + 1

    def stats(ts):
        if not len(ts):
            return None, None
        a = np.asarray(ts, dtype=float) / 1e3
        return float(np.median(a)), float(np.percentile(a, 99))

    fm, fp = stats(t_fast)
    am, ap = stats(t_gen)
    pm, pp = stats(t_py)
    cm, cp99 = stats(t_ref)
    xm, xp = stats([t for t, r in zip(t_fast, res_fast) if r.method == "closed_form"])
    return {
        "n": int(n), "k": int(k), "n_samples": int(n_samples),
        "demands": demands if isinstance(demands, str) else "explicit",
        "n_feasible": sum(r.feasible for r in res_fast),
        "fast_median_us": fm, "fast_p99_us": fp,
        "closed_form_median_us": xm, "closed_form_p99_us": xp,
        "active_set_median_us": am, "active_set_p99_us": ap,
        "python_median_us": pm, "python_p99_us": pp,
        "cvxpy_median_us": cm, "cvxpy_p99_us": cp99,
        "speedup_median": cm / fm if fm > 0 else math.inf,
        "speedup_vs_python_median": pm / fm if fm > 0 else math.inf,
        "max_violation": max(max_viol, 0.0),
        "wrong_sign_count": wrong_sign,
        "max_rel_diff": max_diff,
        "max_rel_diff_python": max_diff_py,
        "methods": methods,
        "mean_iterations": float(np.mean([r.iterations for r in res_fast])),
        "solver": solver,
    }


def _benchmark_demands(As, lo, hi, n_samples, demands, infeasible_fraction, rng):
    n = As.shape[1]
    if not isinstance(demands, str):
        taus = np.asarray(demands, dtype=float)
        if taus.shape != (n_samples, n):
            raise ValueError(f"demands: expected shape ({n_samples}, {n}), got {taus.shape}")
        return taus
    mid = 0.5 * (lo + hi)
    if demands == "random":
        taus = np.empty((n_samples, n))
        for i in range(n_samples):
            centre = As[i] @ mid
            tau = As[i] @ rng.uniform(lo, hi)
            if rng.random() < infeasible_fraction:
                tau = centre + rng.uniform(1.5, 4.0) * (tau - centre)
            taus[i] = tau
        return taus
    if demands == "trajectory":
        # every drive on its own sinusoid inside its box -> a feasible demand,
        # then 15 % larger about the domain centre -> saturated stretches
        k = As.shape[2]
        t = np.arange(n_samples) * 1e-3
        freqs = 0.3 + 0.4 * np.arange(k)
        phase = rng.uniform(0, 2 * np.pi, k)
        xi = mid + 0.5 * (hi - lo) * np.sin(2 * np.pi * freqs * t[:, None] + phase)
        centre = np.einsum("sij,j->si", As, mid)
        return centre + 1.15 * (np.einsum("sij,sj->si", As, xi) - centre)
    raise ValueError(f"demands: expected 'random', 'trajectory' or an array, got {demands!r}")
