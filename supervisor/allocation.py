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
drives cannot reach anyway.  ``rho`` (default 0.1) adds smoothness against
``xi_prev``; when ``xi_prev`` is omitted it is taken equal to ``xi_ref`` and no
rate limit applies.

Algorithms
----------
``solve`` (the per-cycle path) is exact up to floating point:

* ``k_H = n + 1`` healthy drives, ``n <= 3``: closed form of Chang & Tsai,
  ``xi = A+ tau + lambda mu``; the box becomes an interval on the scalar
  ``lambda``, the objective is quadratic in ``lambda`` -> clamp.  Plain Python
  float arithmetic (faster than numpy on 3x4 arrays).  If the interval is empty
  the demand is infeasible and the general path takes over.
* otherwise (and for every infeasible demand): a dense primal active-set method
  for the box-constrained problem in scaled variables
  ``z = sqrt(q) (xi - c)`` with the lexicographic objective
  ``(||A^ z - h||^2, ||z||^2)``.  Each working set gives a closed-form
  equality-constrained step through an ``n x n`` Gram matrix (minimum-norm
  least squares when the free columns cannot span ``R^n``); multipliers are
  pairs (stage-1, stage-2) compared lexicographically.  Finite: the
  lexicographic objective decreases strictly between working sets.

Every result then goes through a verify-and-clip step: values are clipped into
``[lo, hi]`` (a clip into a box that lies on one side of zero cannot produce a
wrong sign); a pre-clip violation larger than round-off raises
:class:`AllocationError` (a bug, never a tolerance).

``solve_reference`` solves the same problem with cvxpy (written once with
``cp.Parameter``; DPP-compliant) and Clarabel: hard problem first; if
infeasible, stage 1 then stage 2 with ``tau := A xi_stage1``.

Public API
----------
``TorqueAllocator(n, k, sense, preload_nm, max_torque_nm, rate_nm_per_s=None,
period_s=0.001, weights=None, rho=0.1, torque_weights=None, rank_tol=1e-6)``
    ``sense`` (k,) of +1/-1/0; ``preload_nm``, ``max_torque_nm``,
    ``rate_nm_per_s`` scalars or (k,) arrays (rate None or inf = unlimited);
    ``weights`` = diagonal of W (k,); ``torque_weights`` = diagonal of V (n,).

``TorqueAllocator.solve(tau_des, A, healthy=None, xi_prev=None, xi_ref=None,
sense=None, method="auto") -> AllocationResult``
    ``healthy`` (k,) bools (None = all healthy); ``sense`` overrides the
    constructor senses for this call (degraded mode passes 0 for the remaining
    drives); ``method`` = "auto" | "active_set" (skip the closed form).

``TorqueAllocator.solve_reference(...)`` -- same arguments and result type,
    from the cvxpy model (tests, benchmark; ~ms per call).

``TorqueAllocator.box(xi_prev=None, healthy=None, sense=None) -> (lo, hi)``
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
    ``sigma_min_ratio`` = sigma_min / sigma_max of ``A_H``, ``iterations``,
    ``rate_relaxed`` (indices), ``method`` ('closed_form', 'active_set',
    'cvxpy', 'none').

``null_space_vector(A, sense=None) -> ndarray`` -- for ``k = n + 1``: the
    unit-2-norm null vector (generalised cross product of the rows); sign chosen
    so that ``sum(sense * mu) > 0`` when ``sense`` is given, otherwise so that
    the first non-zero component is positive.  Chang & Tsai's arm gives
    ``[75, 75, 16] / norm``.

``benchmark_allocation(A, sense, preload_nm=0.0, max_torque_nm=1.0,
n_samples=200, ...) -> dict`` -- fast path vs cvxpy side by side (median/p99
    µs, max violation, max difference); used by ``hil bench``.

Errors: bad input (NaN/inf, wrong sizes, negative limits, ...) raises
``ValueError`` naming the argument.  Huge but finite demands saturate.
"""
from __future__ import annotations

import math
import time
import warnings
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


def _finite_vector(value, size, name):
    """Fast check for the per-cycle inputs (no broadcasting)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: values must be finite, got {arr}")
    return arr


# ----------------------------------------------------------------------------
# small dense linear algebra in plain Python (n <= 3)
# ----------------------------------------------------------------------------

def _det2(a, b, c, d):
    return a * d - b * c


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


def _sym_inverse(g):
    """Inverse of a symmetric positive definite n x n nested list (n <= 3)."""
    n = len(g)
    if n == 1:
        return [[1.0 / g[0][0]]]
    if n == 2:
        a, b, d = g[0][0], g[0][1], g[1][1]
        det = a * d - b * b
        return [[d / det, -b / det], [-b / det, a / det]]
    (a, b, c), (_, d, e), (_, _, f) = g
    c11 = d * f - e * e
    c12 = c * e - b * f
    c13 = b * e - c * d
    c22 = a * f - c * c
    c23 = b * c - a * e
    c33 = a * d - b * b
    det = a * c11 + b * c12 + c * c13
    return [[c11 / det, c12 / det, c13 / det],
            [c12 / det, c22 / det, c23 / det],
            [c13 / det, c23 / det, c33 / det]]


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
    """

    def __init__(self, n, k, sense, preload_nm, max_torque_nm, rate_nm_per_s=None,
                 period_s=0.001, weights=None, rho=0.1, torque_weights=None,
                 rank_tol=1e-6):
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
        # q = w^2 + rho, c = (w^2 xi_ref + rho xi_prev) / q.
        w2 = self.weights ** 2
        self._q = w2 + self.rho
        if (self._q <= 0).any():
            raise ValueError("weights: weights**2 + rho must be > 0 for every drive")
        self._fw = w2 / self._q            # c = fw * xi_ref + (1 - fw) * xi_prev
        self._s = 1.0 / np.sqrt(self._q)   # z = (xi - c) / s
        self._q_list = self._q.tolist()
        self._fw_list = self._fw.tolist()
        self._rate_step = self.rate * self.period
        self._has_rate = bool(np.isfinite(self._rate_step).any())
        self._static_cache = {}
        self._static_box(None)   # fill the cache for the constructor senses
        self._ref_model = None
        self._last_working = None

    # ------------------------------------------------------------------ setup
    def _check_sense(self, sense):
        s = np.asarray(sense, dtype=float)
        if s.shape != (self.k,):
            raise ValueError(f"sense: expected shape ({self.k},), got {s.shape}")
        if not np.isin(s, (-1.0, 0.0, 1.0)).all():
            raise ValueError(f"sense: values must be +1, -1 or 0, got {s}")
        return s

    def _static_box(self, sense):
        """(lo, hi, ref) of sign + torque limit for a sense vector (cached)."""
        key = None if sense is None else tuple(sense.tolist())
        hit = self._static_cache.get(key)
        if hit is not None:
            return hit
        s = self.sense if sense is None else sense
        mx, p = self.max_torque, self.preload
        lo = np.where(s > 0, p, -mx)
        hi = np.where(s < 0, -p, mx)
        ref = s * p                       # preload point: min-norm point of the box
        ref = ref + 0.0                   # no negative zeros
        entry = (lo, hi, ref)
        if len(self._static_cache) < 64:
            self._static_cache[key] = entry
        return entry

    def preload_point(self, sense=None):
        """Default ``xi_ref``: ``s_i p_i`` (min-norm point of the static box)."""
        s = None if sense is None else self._check_sense(sense)
        return self._static_box(s)[2].copy()

    def box(self, xi_prev=None, healthy=None, sense=None):
        """Merged per-drive bounds ``(lo, hi)`` used by :meth:`solve`."""
        s = None if sense is None else self._check_sense(sense)
        h = self._check_healthy(healthy)
        prev = None if xi_prev is None else _finite_vector(xi_prev, self.k, "xi_prev")
        lo, hi, _, _, _ = self._bounds(s, h, prev)
        return lo.copy(), hi.copy()

    def _check_healthy(self, healthy):
        if healthy is None:
            return None
        h = np.asarray(healthy)
        if h.shape != (self.k,):
            raise ValueError(f"healthy: expected shape ({self.k},), got {h.shape}")
        if h.dtype != bool:
            if not np.isin(h, (0, 1)).all():
                raise ValueError(f"healthy: expected booleans, got {h}")
            h = h.astype(bool)
        return None if h.all() else h

    def _bounds(self, sense, healthy, xi_prev):
        """lo, hi, ref, rate-bound flags, rate-relaxed indices."""
        lo, hi, ref = self._static_box(sense)
        rate_lo = rate_hi = None
        relaxed = ()
        if xi_prev is not None and self._has_rate:
            step = self._rate_step
            rlo = xi_prev - step
            rhi = xi_prev + step
            rate_lo = rlo > lo
            rate_hi = rhi < hi
            lo = np.maximum(lo, rlo)
            hi = np.minimum(hi, rhi)
            empty = lo > hi
            if empty.any():
                # Sign (static box) wins: pin at the static bound nearest to
                # the rate window; that is the smallest rate violation.
                slo, shi, _ = self._static_box(sense)
                pin = np.where(rhi < slo, slo, shi)
                lo = np.where(empty, pin, lo)
                hi = np.where(empty, pin, hi)
                rate_lo = rate_lo & ~empty
                rate_hi = rate_hi & ~empty
                relaxed = tuple(int(i) for i in np.flatnonzero(empty))
        if healthy is not None:
            lo = np.where(healthy, lo, 0.0)
            hi = np.where(healthy, hi, 0.0)
            ref = np.where(healthy, ref, 0.0)
            relaxed = tuple(i for i in relaxed if healthy[i])
        return lo, hi, ref, (rate_lo, rate_hi), relaxed

    def _parse(self, tau_des, A, healthy, xi_prev, xi_ref, sense):
        n, k = self.n, self.k
        tau = _finite_vector(tau_des, n, "tau_des")
        A = np.asarray(A, dtype=float)
        if A.shape != (n, k):
            raise ValueError(f"A: expected shape ({n}, {k}), got {A.shape}")
        if not np.isfinite(A).all():
            raise ValueError("A: values must be finite")
        s = None if sense is None else self._check_sense(sense)
        h = self._check_healthy(healthy)
        prev = None if xi_prev is None else _finite_vector(xi_prev, k, "xi_prev")
        lo, hi, ref, rate_flags, relaxed = self._bounds(s, h, prev)
        if xi_ref is not None:
            ref = _finite_vector(xi_ref, k, "xi_ref")
            if h is not None:
                ref = np.where(h, ref, 0.0)
        if prev is None:
            c = ref
        else:
            c = self._fw * ref + (1.0 - self._fw) * prev
        return tau, A, s, h, lo, hi, c, rate_flags, relaxed

    # ------------------------------------------------------------------ solve
    def solve(self, tau_des, A, healthy=None, xi_prev=None, xi_ref=None, sense=None,
              method="auto"):
        """Allocate the joint torque ``tau_des`` (n,) with structure matrix ``A``."""
        if method not in ("auto", "active_set"):
            raise ValueError(f"method: expected 'auto' or 'active_set', got {method!r}")
        tau, A, s, h, lo, hi, c, rate_flags, relaxed = self._parse(
            tau_des, A, healthy, xi_prev, xi_ref, sense)
        n = self.n
        if h is None:
            cols = None
            kh = self.k
        else:
            cols = np.flatnonzero(h)
            kh = len(cols)
        if kh < n:
            return self._not_allocatable(tau, A, lo, hi, c, 0.0, rate_flags, s, h, relaxed)

        if method == "auto" and kh == n + 1 and n <= 3:
            out = self._closed_form(tau, A, cols, lo, hi, c)
            ratio = out[0]
            if ratio < self.rank_tol:
                return self._not_allocatable(tau, A, lo, hi, c, ratio, rate_flags, s,
                                             h, relaxed)
            if out[1] is not None:
                _, xi, at_lo, at_hi = out
                return self._finish(tau, A, xi, lo, hi, True, at_lo, at_hi, ratio, 0,
                                    "closed_form", rate_flags, s, h, relaxed)
        else:
            AH = A if cols is None else A[:, cols]
            G = AH @ AH.T
            ratio = _sigma_ratio_from_gram(G.tolist())
            if ratio < self.rank_tol:
                return self._not_allocatable(tau, A, lo, hi, c, ratio, rate_flags, s,
                                             h, relaxed)
        xi, feasible, at_lo, at_hi, iters = self._active_set(tau, A, lo, hi, c)
        return self._finish(tau, A, xi, lo, hi, feasible, at_lo, at_hi, ratio, iters,
                            "active_set", rate_flags, s, h, relaxed)

    # -------------------------------------------------------- closed form k=n+1
    def _closed_form(self, tau, A, cols, lo, hi, c):
        """xi = A+ tau + lambda mu for k_H = n + 1 (plain float arithmetic).

        Returns (sigma_ratio, xi or None, at_lo mask or None, at_hi mask or None);
        ``xi is None`` means the lambda interval is empty (infeasible demand).
        """
        rows = A.tolist() if cols is None else A[:, cols].tolist()
        t = tau.tolist()
        n = len(rows)
        m = n + 1
        gram = [[sum(ri[j] * rk[j] for j in range(m)) for rk in rows] for ri in rows]
        ratio = _sigma_ratio_from_gram(gram)
        if ratio < self.rank_tol:
            return ratio, None, None, None
        ginv = _sym_inverse(gram)
        v = [sum(ginv[i][j] * t[j] for j in range(n)) for i in range(n)]
        xp = [sum(rows[i][j] * v[i] for i in range(n)) for j in range(m)]
        mu = _cofactor_null_vector(rows)
        if cols is None:
            lo_l, hi_l, c_l, q_l = lo.tolist(), hi.tolist(), c.tolist(), self._q_list
        else:
            lo_l, hi_l, c_l = lo[cols].tolist(), hi[cols].tolist(), c[cols].tolist()
            q_l = [self._q_list[j] for j in cols.tolist()]
        mu_tol = 1e-12 * max(abs(x) for x in mu)
        lam_lo, lam_hi = -math.inf, math.inf
        i_lo = i_hi = -1
        num = den = 0.0
        for j in range(m):
            mj, xj = mu[j], xp[j]
            num += q_l[j] * mj * (c_l[j] - xj)
            den += q_l[j] * mj * mj
            if abs(mj) <= mu_tol:
                if not lo_l[j] <= xj <= hi_l[j]:
                    return ratio, None, None, None
                continue
            a = (lo_l[j] - xj) / mj
            b = (hi_l[j] - xj) / mj
            if mj < 0:
                a, b = b, a
            if a > lam_lo:
                lam_lo, i_lo = a, j
            if b < lam_hi:
                lam_hi, i_hi = b, j
        if not lam_lo <= lam_hi:
            return ratio, None, None, None
        lam = num / den
        pinned, from_lo = -1, False
        if lam <= lam_lo:
            lam, pinned, from_lo = lam_lo, i_lo, True
        elif lam >= lam_hi:
            lam, pinned = lam_hi, i_hi
        x = [xp[j] + lam * mu[j] for j in range(m)]
        at_lo = at_hi = None
        if pinned >= 0:
            # snap the limiting drive exactly onto its bound: the lower end of
            # the lambda interval is a lower drive bound when mu_j > 0
            jp = pinned
            on_lower = (mu[jp] > 0) == from_lo
            x[jp] = lo_l[jp] if on_lower else hi_l[jp]
            mask = np.zeros(self.k, dtype=bool)
            mask[jp if cols is None else int(cols[jp])] = True
            at_lo, at_hi = (mask, None) if on_lower else (None, mask)
        if cols is None:
            xi = np.array(x)
        else:
            xi = np.zeros(self.k)
            xi[cols] = x
        return ratio, xi, at_lo, at_hi

    # ------------------------------------------------ general lexicographic path
    def _active_set(self, tau, A, lo, hi, c):
        """Lexicographic box-constrained QP by a primal active-set method.

        Scaled variables z = (xi - c) / s with s = 1/sqrt(q):
            lexmin ( ||Ah z - h||^2 , ||z||^2 )   s.t.  zl <= z <= zu,
        Ah = V A diag(s), h = V (tau - A c).
        Working set = drives held at a bound.  For a working set the
        free-variable step is the minimum-norm least-squares solution
        z_F = Ah_F^T pinv(G) d, G = Ah_F Ah_F^T, d = h - Ah_W z_W (exact
        equality when G is non-singular).  Multiplier of a held drive i:
        (g1_i, g2_i) = ((Ah^T e)_i, z_i - (Ah^T pinv(G) d)_i), e = Ah z - h,
        compared lexicographically (the gradient of the penalty objective
        M ||Ah z - h||^2 + ||z||^2 for M -> infinity, ordered by powers of M).
        """
        s = self._s
        V = self.torque_weights
        Ah = (V[:, None] * A) * s
        h = V * (tau - A @ c)
        zl = (lo - c) / s
        zu = (hi - c) / s
        fixed = zl >= zu
        zu = np.where(fixed, zl, zu)
        k = self.k
        scale = float(np.abs(Ah).max()) or 1.0
        hscale = float(np.abs(h).max())
        zscale = float(max(np.abs(zl).max(), np.abs(zu).max()))
        tol_z = 1e-12 * (zscale + hscale / scale + 1e-300)

        # Start: clip the unconstrained (all-free) solution; hold the clipped ones.
        z, at_lo, at_hi = self._start_point(Ah, h, zl, zu, fixed)
        iters = 0
        max_iter = 10 * k + 20
        while True:
            iters += 1
            if iters > max_iter:
                raise AllocationError("active-set iteration limit exceeded")
            held = at_lo | at_hi
            free = ~held
            d = h - Ah[:, held] @ z[held]
            AF = Ah[:, free]
            G = AF @ AF.T
            pi = _psd_solve(G, d, scale)
            zF_new = AF.T @ pi
            p = zF_new - z[free]
            if np.abs(p).max(initial=0.0) > tol_z:
                # step towards the sub-problem solution, stop at the first bound
                zf = z[free]
                lof, hif = zl[free], zu[free]
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.where(p < 0, (lof - zf) / p,
                                     np.where(p > 0, (hif - zf) / p, np.inf))
                j = int(np.argmin(ratio))
                alpha = float(ratio[j])
                fidx = np.flatnonzero(free)
                if alpha >= 1.0:
                    z[fidx] = zF_new
                    continue
                alpha = max(alpha, 0.0)
                z[fidx] = zf + alpha * p
                jj = fidx[j]
                if p[j] < 0:
                    z[jj] = zl[jj]
                    at_lo[jj] = True
                else:
                    z[jj] = zu[jj]
                    at_hi[jj] = True
                continue
            # stationary on this working set: check the held drives' multipliers
            e = Ah @ z - h
            g1 = Ah.T @ e
            g2 = z - Ah.T @ pi
            tol1 = 1e-10 * scale * (float(np.abs(e).max()) + scale * zscale + hscale) + 1e-300
            tol2 = 1e-9 * (zscale + float(np.abs(z).max()) + scale * float(np.abs(pi).max())) + 1e-300
            # wrong sign: at lower needs grad >= 0, at upper grad <= 0
            sgn = np.where(at_lo, 1.0, -1.0)
            g1s, g2s = sgn * g1, sgn * g2
            cand = held & ~fixed
            bad1 = cand & (g1s < -tol1)
            if bad1.any():
                j = int(np.argmin(np.where(bad1, g1s, np.inf)))
            else:
                bad2 = cand & (np.abs(g1s) <= tol1) & (g2s < -tol2)
                if not bad2.any():
                    break
                j = int(np.argmin(np.where(bad2, g2s, np.inf)))
            at_lo[j] = at_hi[j] = False

        xi = c + s * z
        xi[at_lo] = lo[at_lo]
        xi[at_hi] = hi[at_hi]
        e = Ah @ z - h
        feasible = float(np.abs(e).max()) <= _FEAS_RTOL * (hscale + scale * zscale + 1e-300)
        return xi, feasible, at_lo, at_hi, iters

    def _start_point(self, Ah, h, zl, zu, fixed):
        held = fixed
        free = ~held
        AF = Ah[:, free]
        d = h - Ah[:, held] @ zl[held]
        scale = float(np.abs(Ah).max()) or 1.0
        pi = _psd_solve(AF @ AF.T, d, scale)
        z = zl.copy()
        z[free] = AF.T @ pi
        z = np.minimum(np.maximum(z, zl), zu)
        at_lo = (z <= zl)
        at_hi = (z >= zu) & ~at_lo
        return z, at_lo, at_hi

    # ----------------------------------------------------------- result making
    def _finish(self, tau, A, xi, lo, hi, feasible, at_lo, at_hi, ratio, iters, method,
                rate_flags, sense, healthy, relaxed, status=None, bind_rtol=1e-12):
        """Verify-and-clip, residual, binding constraints -> AllocationResult."""
        if not np.isfinite(xi).all():
            raise AllocationError(f"non-finite setpoint {xi}")
        viol = max(float((lo - xi).max()), float((xi - hi).max()))
        if viol > 0.0:
            tol = _VIOLATION_RTOL * (float(np.abs(hi).max()) + float(np.abs(lo).max()))
            if viol > tol:
                raise AllocationError(f"setpoint violates its box by {viol:g}")
            xi = np.minimum(np.maximum(xi, lo), hi)
        unalloc = tau - A @ xi
        m = float(np.abs(unalloc).max())
        res_norm = m * float(np.linalg.norm(unalloc / m)) if m > 0 else 0.0
        binding = self._binding(xi, lo, hi, at_lo, at_hi, rate_flags, sense, healthy,
                                relaxed, bind_rtol)
        if status is None:
            status = STATUS_OK if feasible else STATUS_SATURATED
        xi.flags.writeable = False
        unalloc.flags.writeable = False
        return AllocationResult(xi, bool(feasible), unalloc, res_norm, binding, status,
                                float(ratio), int(iters), relaxed, method)

    def _binding(self, xi, lo, hi, at_lo, at_hi, rate_flags, sense, healthy, relaxed,
                 bind_rtol):
        """(index, side, reason) for drives at a bound (failed drives omitted).

        reason: 'rate' if the rate window set the bound, else 'sign' for the
        sign/preload bound, 'max_torque' for the torque limit.  A drive pinned
        because its rate window missed the static box (``rate_relaxed``) is
        reported at the static bound it is pinned to.
        """
        tl = bind_rtol * (np.abs(lo) + np.abs(hi)) + 1e-300
        lo_hit = xi <= lo + tl
        hi_hit = xi >= hi - tl
        if at_lo is not None:
            lo_hit |= at_lo
        if at_hi is not None:
            hi_hit |= at_hi
        idx = np.flatnonzero(lo_hit | hi_hit)
        if idx.size == 0:
            return ()
        s = self.sense if sense is None else sense
        slo = self._static_box(sense)[0]
        rate_lo, rate_hi = rate_flags
        out = []
        for i in idx.tolist():
            if healthy is not None and not healthy[i]:
                continue
            if i in relaxed:
                lower = lo[i] == slo[i]
            else:
                lower = bool(lo_hit[i])
            if lower:
                by_rate = rate_lo is not None and bool(rate_lo[i])
                reason = "rate" if by_rate else ("sign" if s[i] > 0 else "max_torque")
                out.append((i, "lower", reason))
            else:
                by_rate = rate_hi is not None and bool(rate_hi[i])
                reason = "rate" if by_rate else ("sign" if s[i] < 0 else "max_torque")
                out.append((i, "upper", reason))
        return tuple(out)

    def _not_allocatable(self, tau, A, lo, hi, c, ratio, rate_flags, sense, healthy,
                         relaxed):
        xi = np.minimum(np.maximum(c, lo), hi)
        return self._finish(tau, A, xi, lo, hi, False, None, None, ratio, 0, "none",
                            rate_flags, sense, healthy, relaxed,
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
        assert main.is_dpp() and resid.is_dpp()
        self._ref_model = (xi, P, main, resid)

    @property
    def reference_problems(self):
        """(main, residual) cvxpy problems of the reference model (DPP)."""
        if self._ref_model is None:
            self._build_reference()
        return self._ref_model[2], self._ref_model[3]

    def solve_reference(self, tau_des, A, healthy=None, xi_prev=None, xi_ref=None,
                        sense=None, solver="CLARABEL", **solver_opts):
        """Same problem solved with the cvxpy model (hard first, then 2 stages)."""
        import cvxpy as cp

        tau, A, s, h, lo, hi, c, rate_flags, relaxed = self._parse(
            tau_des, A, healthy, xi_prev, xi_ref, sense)
        n = self.n
        AH = A if h is None else A[:, h]
        ratio = _sigma_ratio_from_gram((AH @ AH.T).tolist()) if AH.shape[1] >= n else 0.0
        if AH.shape[1] < n or ratio < self.rank_tol:
            return self._not_allocatable(tau, A, lo, hi, c, ratio, rate_flags, s, h, relaxed)
        if self._ref_model is None:
            self._build_reference()
        xi, P, main, resid = self._ref_model
        ref = self._static_box(s)[2] if xi_ref is None else np.asarray(xi_ref, float)
        if h is not None:
            ref = np.where(h, ref, 0.0)
        prev = ref if xi_prev is None else np.asarray(xi_prev, float)
        P["A"].value = A
        P["tau"].value = tau
        P["ref"].value = ref
        P["prev"].value = prev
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
        if not feasible:
            iters += 2
            if not run(resid):
                raise AllocationError(f"reference residual stage failed: {resid.status}")
            x1 = np.minimum(np.maximum(xi.value, lo), hi)
            y = A @ x1
            V = self.torque_weights
            tscale = float(np.abs(V * tau).max()) + float(np.abs(V[:, None] * A).max()) * \
                float(np.abs(np.concatenate([lo, hi])).max())
            if float(np.abs(V * (y - tau)).max()) <= 1e-7 * tscale:
                feasible = True       # solver ambiguity at the boundary
            P["tau"].value = y
            if not run(main):
                xi_out = x1           # optimal face is (numerically) a point
            else:
                xi_out = xi.value
            P["tau"].value = tau
        else:
            xi_out = xi.value
        xi_out = np.minimum(np.maximum(np.array(xi_out, dtype=float), lo), hi)
        return self._finish(tau, A, xi_out, lo, hi, feasible, None, None, ratio, iters,
                            "cvxpy", rate_flags, s, h, relaxed, bind_rtol=1e-7)


def _psd_solve(G, d, scale):
    """pinv(G) d for a small symmetric PSD Gram matrix G (n x n).

    Cholesky when G is well conditioned, otherwise an eigen-decomposition
    with a rank cut (minimum-norm least squares).
    """
    n = G.shape[0]
    if n == 0:
        return d
    tr = float(np.trace(G))
    if tr <= 0.0:
        return np.zeros_like(d)
    try:
        L = np.linalg.cholesky(G)
        diag = np.diag(L)
        if float(diag.min()) ** 2 > 1e-10 * tr:
            y = np.linalg.solve(L, d)
            return np.linalg.solve(L.T, y)
    except np.linalg.LinAlgError:
        pass
    w, U = np.linalg.eigh(G)
    cut = 1e-10 * float(w[-1])
    inv = np.where(w > cut, 1.0 / np.where(w > cut, w, 1.0), 0.0)
    return U @ (inv * (U.T @ d))


# ----------------------------------------------------------------------------
# benchmark
# ----------------------------------------------------------------------------

def benchmark_allocation(A, sense, preload_nm=0.0, max_torque_nm=1.0, n_samples=200,
                         infeasible_fraction=0.3, rate_nm_per_s=None, period_s=0.001,
                         seed=0, solver="CLARABEL", **allocator_kwargs):
    """Time the fast path against cvxpy side by side on random demands.

    Demands: ``A xi`` for xi uniform in the static box (feasible) and, for a
    fraction ``infeasible_fraction``, the same pushed 1.5..4x away from the
    domain centre (mostly infeasible).  Returns a dict with median/p99 µs of
    ``solve`` (``fast_*``), of ``solve(method='active_set')`` (``active_set_*``,
    the general path; equal to the fast path unless k = n + 1), and of the
    cvxpy reference (``cvxpy_*``), the speed-up of the medians, the maximum box
    violation of the fast path (exactly 0 after repair) and the maximum
    relative difference from the reference.
    """
    A = np.asarray(A, dtype=float)
    n, k = A.shape
    alloc = TorqueAllocator(n, k, sense, preload_nm, max_torque_nm,
                            rate_nm_per_s=rate_nm_per_s, period_s=period_s,
                            **allocator_kwargs)
    rng = np.random.default_rng(seed)
    lo, hi = alloc.box()
    centre = A @ (0.5 * (lo + hi))
    demands = []
    for i in range(n_samples):
        tau = A @ rng.uniform(lo, hi)
        if rng.random() < infeasible_fraction:
            tau = centre + rng.uniform(1.5, 4.0) * (tau - centre)
        demands.append(tau)
    alloc.solve(demands[0], A)
    alloc.solve_reference(demands[0], A, solver=solver)
    t_fast, t_as, t_ref = [], [], []
    max_viol = 0.0
    max_diff = 0.0
    n_feasible = 0
    wrong_sign = 0
    clock = time.perf_counter_ns
    s = alloc.sense
    for tau in demands:
        t0 = clock()
        r = alloc.solve(tau, A)
        t1 = clock()
        ra = alloc.solve(tau, A, method="active_set")
        t2 = clock()
        rr = alloc.solve_reference(tau, A, solver=solver)
        t3 = clock()
        t_fast.append(t1 - t0)
        t_as.append(t2 - t1)
        t_ref.append(t3 - t2)
        max_viol = max(max_viol, float((lo - r.xi).max()), float((r.xi - hi).max()),
                       float((lo - ra.xi).max()), float((ra.xi - hi).max()))
        wrong_sign += int(((s * r.xi) < 0).any() or ((s * ra.xi) < 0).any())
        denom = 1.0 + float(np.abs(rr.xi).max())
        max_diff = max(max_diff, float(np.abs(r.xi - rr.xi).max()) / denom,
                       float(np.abs(ra.xi - rr.xi).max()) / denom)
        n_feasible += int(r.feasible)

    def stats(ts):
        a = np.asarray(ts, dtype=float) / 1e3
        return float(np.median(a)), float(np.percentile(a, 99))

    fm, fp = stats(t_fast)
    am, ap = stats(t_as)
    cm, cp99 = stats(t_ref)
    return {
        "n": n, "k": k, "n_samples": n_samples, "n_feasible": n_feasible,
        "fast_median_us": fm, "fast_p99_us": fp,
        "active_set_median_us": am, "active_set_p99_us": ap,
        "cvxpy_median_us": cm, "cvxpy_p99_us": cp99,
        "speedup_median": cm / fm if fm > 0 else math.inf,
        "max_violation": max(max_viol, 0.0),
        "wrong_sign_count": wrong_sign,
        "max_rel_diff": max_diff,
        "closed_form_applies": k == n + 1 and n <= 3,
        "solver": solver,
    }
