"""Design analysis of structure matrices (Chang & Tsai sec. 2, 3, 5; Chen sec. 3).

Pure numpy / scipy functions on plain arrays: an n x k structure matrix ``A``
maps actuator torques xi (k) to joint torques tau = A xi (n).  Nothing here
knows about CAN, the plant or a Mechanism object; ``tools/cmd_analyze.py``
resolves a mechanism and calls these.

Conventions
-----------
* Null-space basis: for nullity 1 (k = n + 1 with rank n) the null vector ``mu``
  has unit 2-norm and its first non-zero element positive; when the ratios are
  rational with small denominators an integer-scaled copy (gcd 1, same signs) is
  also given, e.g. [75, 75, 16] for Chang & Tsai eq. (17).  For nullity > 1 the
  basis is the reduced row-echelon form of the null space (each vector has a
  leading +1 at its pivot and 0 at the other pivots), which is unique.
* Half-spaces ``normal . tau <= offset`` have unit-2-norm normals.  The
  ``text`` form scales each inequality so that its first non-zero coefficient
  is +-1 (Chang & Tsai eq. (19) style: ``tau1 - 8 tau2 <= 192``).
* Actuator bounds: ``lo <= xi <= hi``.  With preload sense s_j and margin m_j,
  a unidirectional line keeps s_j xi_j in [m_j, T_j]; s_j = 0 means [-T_j, T_j].
* A single failure of actuator j means xi_j = 0 (the line freewheels, its
  column contributes nothing).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass
from fractions import Fraction
from typing import Any, Sequence

import numpy as np
from scipy.optimize import linprog

from . import enumeration

__all__ = [
    "as_matrix",
    "matrix_rank",
    "null_space",
    "null_vector",
    "integer_vector",
    "RuleResult",
    "check_rules",
    "preload_feasible",
    "default_senses",
    "actuator_bounds",
    "HalfSpace",
    "Domain",
    "torque_domain",
    "failure_domains",
    "box_vertices",
    "size_actuators",
    "chang_tsai_eq25",
    "isotropy",
    "jtj_planar_2r",
    "jtj_wrist",
    "analyze",
]

ZERO_RTOL = 1e-12  # |a_ij| <= ZERO_RTOL * max|A| counts as a structural zero
RANK_RTOL = 1e-9  # singular values below RANK_RTOL * sigma_max count as zero


# --------------------------------------------------------------------------- input


def as_matrix(a: Any, name: str = "structure matrix", n: int | None = None, k: int | None = None) -> np.ndarray:
    """Validate and convert ``a`` to a finite 2-D float array (ValueError otherwise)."""
    if isinstance(a, np.ndarray):
        arr = a
    elif isinstance(a, (str, bytes)):
        raise ValueError(f"{name}: expected a list of rows, got a string {a!r}")
    else:
        try:
            rows = list(a)
        except TypeError:
            raise ValueError(f"{name}: expected a list of rows, got {type(a).__name__}") from None
        if not rows:
            raise ValueError(f"{name}: empty matrix")
        lengths = set()
        for r in rows:
            try:
                lengths.add(len(r))
            except TypeError:
                raise ValueError(f"{name}: expected a list of rows (a 2-D matrix), got a row {r!r}") from None
        if len(lengths) != 1:
            raise ValueError(f"{name}: rows have different lengths {sorted(lengths)}")
        for r in rows:
            for v in r:
                if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise ValueError(f"{name}: entries must be numbers, got {v!r}")
        arr = np.asarray(rows, dtype=float)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D matrix, got {arr.ndim} dimension(s)")
    if arr.size == 0:
        raise ValueError(f"{name}: empty matrix (shape {arr.shape})")
    try:
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: entries must be numbers") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: entries must be finite")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows, got {arr.shape[0]}")
    if k is not None and arr.shape[1] != k:
        raise ValueError(f"{name}: expected {k} columns, got {arr.shape[1]}")
    return arr


def _structure(a: Any) -> np.ndarray:
    A = as_matrix(a)
    n, k = A.shape
    if k < n:
        raise ValueError(
            f"structure matrix is {n}x{k}: K = {k} actuators cannot drive N = {n} joints (need K >= N)"
        )
    return A


def _vector(v: Any, size: int, name: str) -> np.ndarray:
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected {size} value(s), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite")
    return arr


def _names(names: Sequence[str] | None, count: int, prefix: str) -> list[str]:
    if names is None:
        return [f"{prefix}{i + 1}" for i in range(count)]
    names = [str(x) for x in names]
    if len(names) != count:
        raise ValueError(f"expected {count} {prefix} names, got {len(names)}")
    return names


# --------------------------------------------------------------------------- rank and null space


def _tol(A: np.ndarray, rtol: float = RANK_RTOL) -> float:
    s = np.linalg.svd(A, compute_uv=False) if A.size else np.zeros(1)
    return rtol * (float(s[0]) if s.size else 0.0)


def matrix_rank(a: Any, rtol: float = RANK_RTOL) -> int:
    A = as_matrix(a)
    s = np.linalg.svd(A, compute_uv=False)
    return int(np.sum(s > rtol * s[0])) if s[0] > 0 else 0


def _rref(M: np.ndarray, tol: float) -> np.ndarray:
    R = np.array(M, dtype=float)
    rows, cols = R.shape
    r = 0
    for c in range(cols):
        if r >= rows:
            break
        p = r + int(np.argmax(np.abs(R[r:, c])))
        if abs(R[p, c]) <= tol:
            R[r:, c] = 0.0
            continue
        R[[r, p]] = R[[p, r]]
        R[r] /= R[r, c]
        for i in range(rows):
            if i != r:
                R[i] -= R[i, c] * R[r]
        r += 1
    R[np.abs(R) <= tol] = 0.0
    return R[:r]


def null_space(a: Any, rtol: float = RANK_RTOL) -> np.ndarray:
    """Canonical null-space basis as the columns of a k x d array (see module doc)."""
    A = as_matrix(a)
    k = A.shape[1]
    u, s, vt = np.linalg.svd(A)
    rank = int(np.sum(s > rtol * s[0])) if s[0] > 0 else 0
    N = vt[rank:].T  # k x d, orthonormal
    d = N.shape[1]
    if d == 0:
        return np.zeros((k, 0))
    if d == 1:
        v = N[:, 0] / np.linalg.norm(N[:, 0])
        v[np.abs(v) <= 1e-12] = 0.0
        first = np.flatnonzero(v)[0]
        return (v if v[first] > 0 else -v).reshape(k, 1)
    return _rref(N.T, 1e-10).T


def null_vector(a: Any, rtol: float = RANK_RTOL) -> np.ndarray:
    """The unit null vector (first non-zero element positive); ValueError unless nullity is 1."""
    N = null_space(a, rtol)
    if N.shape[1] != 1:
        raise ValueError(f"null space has dimension {N.shape[1]}, not 1")
    return N[:, 0]


def integer_vector(v: Any, max_denominator: int = 1000, rtol: float = 1e-9) -> list[int] | None:
    """Integer multiple of ``v`` (gcd 1, same signs) if its ratios are simple fractions, else None."""
    v = np.asarray(v, dtype=float)
    nz = np.flatnonzero(np.abs(v) > 1e-12 * max(np.max(np.abs(v)), 1e-300))
    if nz.size == 0:
        return None
    base = v[nz[np.argmin(np.abs(v[nz]))]]
    fr = [Fraction(float(x / base)).limit_denominator(max_denominator) if i in set(nz) else Fraction(0)
          for i, x in enumerate(v)]
    lcm = 1
    for f in fr:
        lcm = lcm * f.denominator // math.gcd(lcm, f.denominator)
    ints = [int(f * lcm) for f in fr]
    g = 0
    for x in ints:
        g = math.gcd(g, abs(x))
    ints = [x // g for x in ints]
    if base < 0:
        ints = [-x for x in ints]
    w = np.asarray(ints, dtype=float)
    scale = np.dot(w, v) / np.dot(w, w)
    if scale <= 0 or np.max(np.abs(w * scale - v)) > rtol * np.max(np.abs(v)):
        return None
    if max(abs(x) for x in ints) > 10**6:
        return None
    return ints


# --------------------------------------------------------------------------- rules


@dataclass(frozen=True)
class RuleResult:
    rule: str  # "R1", "R2", "R3", "NS" (non-singular, k = n)
    title: str
    passed: bool | None  # None: does not apply to this (n, k)
    reason: str
    failures: tuple[int, ...] = ()  # offending rows (R1) or columns (R2, R3), 0-based

    def to_dict(self) -> dict:
        d = asdict(self)
        d["failures"] = [i + 1 for i in self.failures]  # 1-based like the report text
        return d


def _nonzero(A: np.ndarray, tol: float) -> np.ndarray:
    scale = float(np.max(np.abs(A)))
    return np.abs(A) > tol * max(scale, 1e-300)


def check_rules(
    a: Any,
    joint_names: Sequence[str] | None = None,
    line_names: Sequence[str] | None = None,
    zero_rtol: float = ZERO_RTOL,
    rank_rtol: float = RANK_RTOL,
) -> list[RuleResult]:
    """Rules R1, R2, R3 of Chang & Tsai at this pose, each pass/fail with the reason.

    For k = n (non-redundant, Chen) R1 and R2 do not apply; "NS" reports whether
    A itself is non-singular.  Numerical: R2 uses the singular values of the
    actual column-deleted submatrices (not just the pattern).
    """
    A = _structure(a)
    n, k = A.shape
    rows = _names(joint_names, n, "tau")
    cols = _names(line_names, k, "xi")
    nz = _nonzero(A, zero_rtol)
    sigma_max = float(np.linalg.svd(A, compute_uv=False)[0])
    out: list[RuleResult] = []

    if k > n:
        bad = [i for i in range(n) if nz[i].sum() < 2]
        if bad:
            reason = "; ".join(f"row {i + 1} ({rows[i]}) has {int(nz[i].sum())} non-zero element(s)" for i in bad)
            out.append(RuleResult("R1", "each row has at least two non-zero elements", False, reason, tuple(bad)))
        else:
            out.append(RuleResult("R1", "each row has at least two non-zero elements", True,
                                  f"every row has >= 2 non-zeros (min {int(nz.sum(axis=1).min())})"))
        bad, worst = [], []
        for j in range(k):
            sub = np.delete(A, j, axis=1)
            s = np.linalg.svd(sub, compute_uv=False)
            r = int(np.sum(s > rank_rtol * sigma_max)) if sigma_max > 0 else 0
            worst.append(float(s[n - 1]) if s.size >= n else 0.0)
            if r < n:
                bad.append((j, r))
        title = ("every column-deleted submatrix is non-singular (single-failure tolerant)" if k == n + 1
                 else "every column-deleted submatrix keeps rank n (single-failure tolerant)")
        if bad:
            reason = "; ".join(
                f"deleting column {j + 1} ({cols[j]}) leaves rank {r} < {n}: joints lose control if that actuator fails"
                for j, r in bad
            )
            out.append(RuleResult("R2", title, False, reason, tuple(j for j, _ in bad)))
        else:
            jmin = int(np.argmin(worst))
            out.append(RuleResult("R2", title, True,
                                  f"all {k} column-deleted submatrices have rank {n}; smallest singular value "
                                  f"{worst[jmin]:.6g} (deleting column {jmin + 1}, {cols[jmin]})"))
    else:
        out.append(RuleResult("R1", "each row has at least two non-zero elements", None,
                              "k = n: non-redundant drive, R1 applies to redundant (k > n) drives only"))
        out.append(RuleResult("R2", "every column-deleted submatrix is non-singular", None,
                              "k = n: no redundancy, an actuator failure always loses a DOF"))
        s = np.linalg.svd(A, compute_uv=False)
        r = int(np.sum(s > rank_rtol * sigma_max)) if sigma_max > 0 else 0
        if r == n:
            out.append(RuleResult("NS", "structure matrix is non-singular", True,
                                  f"rank {n}, smallest singular value {s[-1]:.6g}"))
        else:
            out.append(RuleResult("NS", "structure matrix is non-singular", False, f"rank {r} < {n}"))

    bad3, why = [], []
    for j in range(k):
        rr = np.flatnonzero(nz[:, j])
        if rr.size == 0:
            bad3.append(j)
            why.append(f"column {j + 1} ({cols[j]}) is all zero")
        elif rr[-1] - rr[0] + 1 != rr.size:
            gaps = sorted(set(range(rr[0], rr[-1] + 1)) - set(rr.tolist()))
            bad3.append(j)
            why.append(
                f"column {j + 1} ({cols[j]}) has non-zeros in rows {', '.join(str(x + 1) for x in rr)} "
                f"but zero in row {', '.join(str(g + 1) for g in gaps)}"
            )
    title = "non-zero elements of each column are consecutive"
    if bad3:
        out.append(RuleResult("R3", title, False, "; ".join(why), tuple(bad3)))
    else:
        out.append(RuleResult("R3", title, True, "every column is one run of consecutive joints"))
    return out


# --------------------------------------------------------------------------- preload senses and bounds


def preload_feasible(a: Any, senses: Sequence[int]) -> tuple[bool, np.ndarray | None]:
    """Is there a null vector mu with senses_j * mu_j > 0 for every unidirectional line?

    That is Chang & Tsai's condition for holding every gear mesh preloaded in its
    sense for any joint torque (xi = A+ tau + lambda mu, lambda large).  Returns
    (feasible, mu scaled so that min_j s_j mu_j = 1 over unidirectional lines).
    """
    A = _structure(a)
    n, k = A.shape
    s = np.asarray(senses, dtype=int)
    if s.shape != (k,) or np.any(~np.isin(s, (-1, 0, 1))):
        raise ValueError(f"senses: expected {k} values in {{+1, -1, 0}}, got {list(senses)}")
    uni = np.flatnonzero(s != 0)
    if uni.size == 0:
        return True, np.zeros(k)
    N = null_space(A)
    d = N.shape[1]
    if d == 0:
        return False, None
    # maximise t subject to s_j (N y)_j >= t, |y| <= 1 ; feasible iff t > 0
    c = np.zeros(d + 1)
    c[-1] = -1.0
    A_ub = np.hstack([-(s[uni, None] * N[uni]), np.ones((uni.size, 1))])
    b_ub = np.zeros(uni.size)
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(-1, 1)] * d + [(None, 1)], method="highs")
    if res.status != 0 or -res.fun <= 1e-9:
        return False, None
    mu = N @ res.x[:d]
    mu = mu / float(np.min(s[uni] * mu[uni]))
    mu[np.abs(mu) < 1e-12] = 0.0
    return True, mu


def default_senses(a: Any) -> list[int]:
    """Preload senses when none are given: sign of the null vector for k = n + 1
    (Chang & Tsai's choice of actuator axes), a feasible sign pattern for
    k > n + 1, all bidirectional (0) for k = n."""
    A = _structure(a)
    n, k = A.shape
    if k == n:
        return [0] * k
    N = null_space(A)
    if N.shape[1] == 1:
        return [int(np.sign(x)) if abs(x) > 1e-12 else 0 for x in N[:, 0]]
    # generic combination of the basis: all elements non-zero if any null vector is
    rng = np.random.default_rng(12345)
    mu = N @ rng.standard_normal(N.shape[1])
    return [int(np.sign(x)) if abs(x) > 1e-9 * np.max(np.abs(mu)) else 0 for x in mu]


def actuator_bounds(senses: Sequence[int], max_torque: Any, preload: Any = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) per actuator: s = +1 -> [m, T]; s = -1 -> [-T, -m]; s = 0 -> [-T, T]."""
    s = np.asarray(senses, dtype=int)
    if s.ndim != 1 or np.any(~np.isin(s, (-1, 0, 1))):
        raise ValueError(f"senses must be values in {{+1, -1, 0}}, got {list(senses)}")
    k = s.size
    T = _vector(max_torque, k, "max torque")
    m = _vector(preload, k, "preload margin")
    if np.any(T <= 0):
        raise ValueError(f"max torque must be > 0, got {T.tolist()}")
    if np.any(m < 0):
        raise ValueError(f"preload margin must be >= 0, got {m.tolist()}")
    bad = np.flatnonzero((s != 0) & (m >= T))
    if bad.size:
        j = int(bad[0])
        raise ValueError(f"actuator {j + 1}: preload margin {m[j]} leaves no range below max torque {T[j]}")
    lo = np.where(s > 0, m, -T)
    hi = np.where(s < 0, -m, T)
    return lo.astype(float), hi.astype(float)


# --------------------------------------------------------------------------- torque domain (zonotope facets)


@dataclass(frozen=True)
class HalfSpace:
    normal: tuple[float, ...]  # unit 2-norm
    offset: float  # normal . tau <= offset

    def scaled(self) -> tuple[tuple[float, ...], float]:
        """The inequality with its first non-zero coefficient scaled to +-1."""
        c = np.asarray(self.normal)
        i = int(np.flatnonzero(np.abs(c) > 1e-12)[0])
        f = abs(c[i])
        return tuple(float(x) for x in c / f), float(self.offset / f)

    def text(self, names: Sequence[str] | None = None) -> str:
        c, d = self.scaled()
        names = names or [f"tau{i + 1}" for i in range(len(c))]
        return f"{_linear_text(c, names)} <= {_num(d)}"


@dataclass(frozen=True)
class Domain:
    """The available joint-torque domain {A xi : lo <= xi <= hi} as an H-polytope.

    ``halfspaces``: facets; ``equalities``: (normal, value) pairs with normal.tau = value
    when the domain is flat (the generators do not span R^n, e.g. after a fatal
    failure); ``dimension`` of the affine hull.
    """

    n: int
    dimension: int
    halfspaces: tuple[HalfSpace, ...]
    equalities: tuple[tuple[tuple[float, ...], float], ...]
    center: tuple[float, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    @property
    def full_dimensional(self) -> bool:
        return self.dimension == self.n

    def contains(self, tau: Any, tol: float = 1e-9) -> bool:
        t = _vector(tau, self.n, "tau")
        scale = 1.0 + float(np.max(np.abs(t)))
        for h in self.halfspaces:
            if np.dot(h.normal, t) > h.offset + tol * scale:
                return False
        for c, v in self.equalities:
            if abs(np.dot(c, t) - v) > tol * scale:
                return False
        return True

    def origin_margin(self) -> float:
        """Radius of the largest ball about tau = 0 inside the domain (< 0: origin outside;
        0 for a flat domain containing the origin; -inf if it misses the origin's plane)."""
        if any(abs(v) > 1e-9 for _, v in self.equalities):
            return -math.inf
        if not self.full_dimensional:
            return 0.0 if all(h.offset >= -1e-9 for h in self.halfspaces) else -math.inf
        return min(h.offset for h in self.halfspaces)

    def to_dict(self, names: Sequence[str] | None = None) -> dict:
        margin = self.origin_margin()
        return {
            "dimension": self.dimension,
            "full_dimensional": self.full_dimensional,
            "lo": list(self.lo),
            "hi": list(self.hi),
            "center": list(self.center),
            "origin_margin": _finite_or_none(margin),
            "halfspaces": [
                {"normal": list(h.normal), "offset": h.offset, "scaled_normal": list(h.scaled()[0]),
                 "scaled_offset": h.scaled()[1], "text": h.text(names)}
                for h in self.halfspaces
            ],
            "equalities": [{"normal": list(c), "value": v} for c, v in self.equalities],
        }


def _num(x: float) -> str:
    if abs(x) < 5e-13:
        x = 0.0
    return f"{x:.6g}"


def _linear_text(c: Sequence[float], names: Sequence[str]) -> str:
    parts = []
    for ci, nm in zip(c, names):
        if abs(ci) <= 1e-12:
            continue
        mag = abs(ci)
        coef = "" if abs(mag - 1) < 1e-12 else f"{mag:.6g} "
        if not parts:
            parts.append(("-" if ci < 0 else "") + coef + nm)
        else:
            parts.append(("- " if ci < 0 else "+ ") + coef + nm)
    return " ".join(parts) if parts else "0"


def _canonical_sign(u: np.ndarray) -> np.ndarray:
    i = int(np.flatnonzero(np.abs(u) > 1e-9)[0])
    return u if u[i] > 0 else -u


def torque_domain(a: Any, lo: Any, hi: Any, failed: int | None = None, rtol: float = RANK_RTOL) -> Domain:
    """Facets of the zonotope {A xi : lo <= xi <= hi} (Chang & Tsai eq. (18)-(23)).

    With ``failed = j`` actuator j is removed (xi_j = 0).  The zonotope is
    c0 + sum_j [-1, 1] g_j with g_j = A_j (hi_j - lo_j)/2.  In the span of the
    generators (dimension r) every facet normal is orthogonal to r - 1 generators
    that span a hyperplane; normals from different subsets that are parallel are
    merged.  Each normal u gives the pair u.tau <= u.c0 + sum|u.g_j| and
    -u.tau <= -u.c0 + sum|u.g_j|.
    """
    A = as_matrix(a)
    n, k = A.shape
    lo = _vector(lo, k, "lower bounds").copy()
    hi = _vector(hi, k, "upper bounds").copy()
    if np.any(lo > hi):
        j = int(np.flatnonzero(lo > hi)[0])
        raise ValueError(f"actuator {j + 1}: lower bound {lo[j]} > upper bound {hi[j]}")
    if failed is not None:
        if not 0 <= failed < k:
            raise ValueError(f"failed actuator index {failed} out of range 0..{k - 1}")
        lo[failed] = hi[failed] = 0.0
    c0 = A @ ((lo + hi) / 2.0)
    G = A * ((hi - lo) / 2.0)
    scale = max(float(np.max(np.abs(A))), 1e-300) * max(float(np.max(hi - lo)), 1e-300)
    keep = np.linalg.norm(G, axis=0) > 1e-12 * scale
    G = G[:, keep]
    if G.shape[1] == 0:
        eq = tuple((tuple(float(x) for x in e), float(c0[i])) for i, e in enumerate(np.eye(n)))
        return Domain(n, 0, (), eq, tuple(c0.tolist()), tuple(lo.tolist()), tuple(hi.tolist()))
    U, s, _ = np.linalg.svd(G)
    r = int(np.sum(s > rtol * s[0]))
    Ur, W = U[:, :r], U[:, r:]
    equalities = []
    for i in range(W.shape[1]):
        w = _canonical_sign(W[:, i])
        equalities.append((tuple(float(x) for x in w), float(w @ c0)))
    Gr = Ur.T @ G  # r x m
    m = Gr.shape[1]
    normals: list[np.ndarray] = []
    if r == 1:
        normals.append(np.array([1.0]))
    else:
        for subset in itertools.combinations(range(m), r - 1):
            S = Gr[:, subset]  # r x (r-1)
            u_, s_, _ = np.linalg.svd(S)
            if s_[-1] <= rtol * s[0]:
                continue  # these generators do not span a hyperplane
            u = _canonical_sign(u_[:, -1])
            if not any(abs(abs(float(u @ v)) - 1.0) < 1e-9 for v in normals):
                normals.append(u)
    halfspaces = []
    for u in normals:
        c = Ur @ u
        c = c / np.linalg.norm(c)
        c[np.abs(c) < 1e-15] = 0.0
        reach = float(np.sum(np.abs(c @ G)))
        for sign in (1.0, -1.0):
            cn = sign * c
            halfspaces.append(HalfSpace(tuple(float(x) + 0.0 for x in cn), float(cn @ c0 + reach)))
    halfspaces.sort(key=lambda h: tuple(-round(x, 9) for x in h.scaled()[0]))
    return Domain(n, r, tuple(halfspaces), tuple(equalities), tuple(c0.tolist()), tuple(lo.tolist()),
                  tuple(hi.tolist()))


def failure_domains(
    a: Any, lo: Any, hi: Any, lo_fail: Any = None, hi_fail: Any = None
) -> list[Domain]:
    """Domain for each single failure j (xi_j = 0), the others within (lo_fail, hi_fail),
    which default to (lo, hi).  Index j of the list is the failed actuator."""
    A = as_matrix(a)
    k = A.shape[1]
    lo_f = _vector(lo if lo_fail is None else lo_fail, k, "failure lower bounds")
    hi_f = _vector(hi if hi_fail is None else hi_fail, k, "failure upper bounds")
    return [torque_domain(A, lo_f, hi_f, failed=j) for j in range(k)]


# --------------------------------------------------------------------------- actuator sizing


def box_vertices(lo: Any, hi: Any | None = None) -> np.ndarray:
    """The 2^n vertices of the box lo <= tau <= hi (hi None: the box [-lo, lo])."""
    lo = np.atleast_1d(np.asarray(lo, dtype=float))
    if hi is None:
        lo, hi = -np.abs(lo), np.abs(lo)
    hi = np.atleast_1d(np.asarray(hi, dtype=float))
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(f"box bounds must be two vectors of the same length, got {lo.shape} and {hi.shape}")
    if np.any(lo > hi):
        raise ValueError(f"box lower bound exceeds upper bound: {lo.tolist()} > {hi.tolist()}")
    if lo.size > 16:
        raise ValueError(f"box with {lo.size} dimensions has too many vertices")
    pts = np.array(list(itertools.product(*zip(lo, hi))), dtype=float)
    return np.unique(pts, axis=0)


def _sizing_lp(A, P, senses, margins, failed, objective):
    n, k = A.shape
    p = P.shape[0]
    nv = k + p * k
    rows_ub, b_ub = [], []
    bounds = [(0.0, None)] * k
    A_eq = np.zeros((p * n, nv))
    b_eq = P.reshape(-1)
    for t in range(p):
        A_eq[t * n:(t + 1) * n, k + t * k:k + (t + 1) * k] = A
        for j in range(k):
            v = k + t * k + j
            if j == failed:
                bounds.append((0.0, 0.0))
                continue
            s = senses[j]
            if s > 0:
                bounds.append((margins[j], None))
                row = np.zeros(nv); row[v] = 1.0; row[j] = -1.0; rows_ub.append(row); b_ub.append(0.0)
            elif s < 0:
                bounds.append((None, -margins[j]))
                row = np.zeros(nv); row[v] = -1.0; row[j] = -1.0; rows_ub.append(row); b_ub.append(0.0)
            else:
                bounds.append((None, None))
                for sg in (1.0, -1.0):
                    row = np.zeros(nv); row[v] = sg; row[j] = -1.0; rows_ub.append(row); b_ub.append(0.0)
    c = np.zeros(nv)
    c[:k] = objective
    res = linprog(c, A_ub=np.array(rows_ub) if rows_ub else None, b_ub=np.array(b_ub) if b_ub else None,
                  A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
    return res


def size_actuators(
    a: Any,
    required: Any,
    senses: Sequence[int],
    preload: Any = 0.0,
    failed: int | None = None,
    weights: Any = None,
) -> dict:
    """Minimum torque range of each actuator that reaches every required joint torque.

    ``required``: p x n array of joint-torque points (use :func:`box_vertices` for a
    box; covering the vertices covers the box because the domain is convex).
    Actuator j must give s_j xi_j in [m_j, R_j] (s_j = +-1) or |xi_j| <= R_j
    (s_j = 0); ``failed = j`` forces xi_j = 0.  Solved as a linear programme
    (scipy HiGHS).  First each R_j is minimised alone; if the vector of those
    minima is itself feasible it is the component-wise minimum (always the case
    for unidirectional k = n + 1 drives, where each facet of the domain involves
    a single range, Chang & Tsai eq. (23)) and ``componentwise`` is True.
    Otherwise the weighted sum of the ranges is minimised.

    Returns a dict with ``feasible``, ``ranges`` (list or None), ``componentwise``,
    ``message``.
    """
    A = _structure(a)
    n, k = A.shape
    P = np.atleast_2d(np.asarray(required, dtype=float))
    if P.ndim != 2 or P.shape[1] != n:
        raise ValueError(f"required joint torques: expected points with {n} components, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("required joint torques must be finite")
    s = [int(x) for x in senses]
    if len(s) != k or any(x not in (-1, 0, 1) for x in s):
        raise ValueError(f"senses: expected {k} values in {{+1, -1, 0}}, got {list(senses)}")
    m = _vector(preload, k, "preload margin")
    if np.any(m < 0):
        raise ValueError("preload margin must be >= 0")
    if failed is not None and not 0 <= failed < k:
        raise ValueError(f"failed actuator index {failed} out of range 0..{k - 1}")
    w = np.ones(k) if weights is None else _vector(weights, k, "weights")
    active = [j for j in range(k) if j != failed]
    mins = np.zeros(k)
    for j in active:
        obj = np.zeros(k)
        obj[j] = 1.0
        res = _sizing_lp(A, P, s, m, failed, obj)
        if res.status != 0:
            cols = np.delete(A, failed, axis=1) if failed is not None else A
            r = matrix_rank(cols) if cols.size else 0
            if r < n:
                msg = (f"with actuator {failed + 1} failed the remaining columns have rank {r} < {n}: "
                       "some joint torques are unreachable" if failed is not None else f"A has rank {r} < {n}")
            elif res.status == 2:
                msg = "no actuator torques within the sense constraints reach every required point"
            else:
                msg = f"linear programme failed: {res.message}"
            return {"feasible": False, "ranges": None, "componentwise": False, "message": msg}
        mins[j] = max(res.fun, 0.0)
    # Is the vector of minima feasible?  Fix R to it (plus a hair) and check.
    P_ok = _check_ranges(A, P, s, m, failed, mins * (1 + 1e-9) + 1e-12)
    if P_ok:
        ranges = mins
        comp = True
    else:
        obj = w.copy()
        if failed is not None:
            obj[failed] = 0.0
        res = _sizing_lp(A, P, s, m, failed, obj)
        ranges = np.maximum(res.x[:k], 0.0)
        comp = False
    ranges = np.where(np.abs(ranges) < 1e-12, 0.0, ranges)
    if failed is not None:
        ranges[failed] = 0.0
    # a unidirectional line needs at least its preload margin
    for j in active:
        if s[j] != 0:
            ranges[j] = max(ranges[j], m[j])
    return {"feasible": True, "ranges": [float(x) for x in ranges], "componentwise": comp,
            "message": "component-wise minimum" if comp else "minimum weighted sum of ranges (no component-wise minimum)"}


def _check_ranges(A, P, s, m, failed, R) -> bool:
    n, k = A.shape
    lo = np.where(np.asarray(s) > 0, m, -R)
    hi = np.where(np.asarray(s) < 0, -m, R)
    bounds = [(0.0, 0.0) if j == failed else (float(lo[j]), float(hi[j])) for j in range(k)]
    for tau in P:
        res = linprog(np.zeros(k), A_eq=A, b_eq=tau, bounds=bounds, method="highs")
        if res.status != 0:
            return False
    return True


def chang_tsai_eq25(a: Any, tau: Any) -> np.ndarray:
    """Chang & Tsai eq. (25): per actuator j, max over i != j of
    (-1)^s sum_l (-1)^(l-1) tau_l |A_ij^l| / |A^_i|, for k = n + 1 with the
    actuator axes chosen so the null vector is positive and ranges [0, R_j].
    ``tau`` may be one point or p x n points (the max over points is returned,
    never below 0)."""
    A = _structure(a)
    n, k = A.shape
    if k != n + 1:
        raise ValueError(f"eq. (25) is for k = n + 1, got n = {n}, k = {k}")
    T = np.atleast_2d(np.asarray(tau, dtype=float))
    if T.shape[1] != n:
        raise ValueError(f"tau: expected {n} components, got shape {T.shape}")
    out = np.zeros(k)
    for j in range(k):
        for i in range(k):
            if i == j:
                continue
            Ahat_i = np.delete(A, i, axis=1)
            det_i = np.linalg.det(Ahat_i)
            if abs(det_i) < 1e-300:
                raise ValueError(f"deleting column {i + 1} leaves a singular matrix: eq. (25) needs R2")
            Aij = np.delete(A, [i, j], axis=1)
            minors = np.array([
                (-1) ** l * (np.linalg.det(np.delete(Aij, l, axis=0)) if n > 1 else 1.0) for l in range(n)
            ])
            s_exp = j if i > j else j + 1  # 1-based eq. (24): s = j - 1 if i > j else j
            val = (-1) ** s_exp * (T @ minors) / det_i
            out[j] = max(out[j], float(np.max(val)))
    return out


# --------------------------------------------------------------------------- isotropy


def isotropy(jtj: Any, a: Any, tol: float = 1e-3) -> dict:
    """Chen eq. (11)-(13): generalised eigenvalues of (J^T J) v = lambda (A A^T) v.

    K_v = sqrt(lambda) is the generalised velocity ratio; its extremes are the
    square roots of the extreme eigenvalues.  ``condition_number`` is
    lambda_max / lambda_min (Chen's definition); ``kv_ratio`` = its square root.
    ``isotropic`` when condition_number - 1 <= tol (default: printed precision of
    the paper); then eq. (13) holds, A A^T = J^T J / K_v^2.
    """
    from scipy.linalg import eigh

    A = _structure(a)
    n = A.shape[0]
    M = as_matrix(jtj, "J^T J", n=n, k=n)
    if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(M))))):
        raise ValueError("J^T J must be symmetric")
    AAT = A @ A.T
    if matrix_rank(AAT) < n:
        raise ValueError("A A^T is singular: the structure matrix does not have full row rank")
    lam = eigh((M + M.T) / 2, AAT, eigvals_only=True)
    lam = np.where(np.abs(lam) < 1e-15 * max(1.0, float(np.max(np.abs(lam)))), 0.0, lam)
    if lam[0] < 0:
        raise ValueError("J^T J is not positive semi-definite")
    lmin, lmax = float(lam[0]), float(lam[-1])
    cond = math.inf if lmin <= 0 else lmax / lmin
    kv = math.sqrt(float(np.mean(lam)))
    scale = float(np.trace(M) / np.trace(AAT))
    return {
        "eigenvalues": [float(x) for x in lam],
        "kv_min": math.sqrt(lmin),
        "kv_max": math.sqrt(lmax),
        "condition_number": cond,
        "kv_ratio": math.sqrt(cond) if math.isfinite(cond) else math.inf,
        "isotropic": bool(math.isfinite(cond) and cond - 1.0 <= tol),
        "kv_mean": kv,
        # eq. (13) residual: max |(A A^T) - (J^T J)/K_v^2| relative to |A A^T|, with K_v^2 = tr(J^TJ)/tr(AA^T)
        "eq13_residual": float(np.max(np.abs(AAT - M / scale)) / np.max(np.abs(AAT))),
    }


def jtj_planar_2r(a1: float, a2: float, theta2: float) -> np.ndarray:
    """Chen eq. (14): J^T J of the planar 2R arm (independent of theta1)."""
    c2 = math.cos(theta2)
    return np.array([[a1 * a1 + a2 * a2 + 2 * a1 * a2 * c2, a2 * (a2 + a1 * c2)], [a2 * (a2 + a1 * c2), a2 * a2]])


def jtj_wrist(theta2: float, alpha1: float = math.pi / 2, alpha2: float = -math.pi / 2) -> np.ndarray:
    """Chen eq. (15): J^T J of the 3-DOF wrist (angular velocity Jacobian)."""
    ca1, ca2, sa1, sa2 = math.cos(alpha1), math.cos(alpha2), math.sin(alpha1), math.sin(alpha2)
    m13 = ca1 * ca2 - math.cos(theta2) * sa1 * sa2
    M = np.array([[1.0, ca1, m13], [ca1, 1.0, ca2], [m13, ca2, 1.0]])
    M[np.abs(M) < 1e-15] = 0.0
    return M


# --------------------------------------------------------------------------- full report


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def analyze(
    a: Any,
    senses: Sequence[int] | None = None,
    max_torque: Any = 1.0,
    preload: Any = 0.0,
    failure_bounds: str = "bidirectional",
    required: Any = None,
    jtj: Any = None,
    joint_names: Sequence[str] | None = None,
    line_names: Sequence[str] | None = None,
) -> dict:
    """Everything :mod:`tools.cmd_analyze` prints, as a JSON-ready dict (see docs/analysis.md).

    ``failure_bounds``: "bidirectional" (after a failure backlash control is lost
    anyway, the remaining actuators use [-T, T]) or "same" (keep the redundant
    mode's sense-constrained bounds).
    """
    A = _structure(a)
    n, k = A.shape
    joints = _names(joint_names, n, "tau")
    lines = _names(line_names, k, "xi")
    if failure_bounds not in ("bidirectional", "same"):
        raise ValueError(f"failure_bounds must be 'bidirectional' or 'same', got {failure_bounds!r}")
    rank = matrix_rank(A)
    N = null_space(A)
    report: dict[str, Any] = {
        "n": n,
        "k": k,
        "redundancy": k - n,
        "joints": joints,
        "lines": lines,
        "matrix": A.tolist(),
        "rank": rank,
        "null_space": {
            "dimension": int(N.shape[1]),
            "basis": N.T.tolist(),
            "convention": ("unit 2-norm, first non-zero element positive" if N.shape[1] == 1
                           else "reduced row-echelon form (leading +1 at each pivot)" if N.shape[1] > 1
                           else "none (trivial null space)"),
        },
    }
    if N.shape[1] == 1:
        mu = N[:, 0]
        report["null_space"]["null_vector"] = mu.tolist()
        report["null_space"]["null_vector_integer"] = integer_vector(mu)
        report["null_space"]["all_nonzero"] = bool(np.all(np.abs(mu) > 1e-9))
    pat = enumeration.identify(A, ZERO_RTOL)
    report["pattern"] = {
        "rows": [" ".join("#" if v else "0" for v in row) for row in enumeration.pattern_of(A, ZERO_RTOL)],
        "label": pat.label if pat else None,
        "family": pat.family if pat else None,
    }
    rules = check_rules(A, joints, lines)
    report["rules"] = [r.to_dict() for r in rules]
    report["admissible"] = all(r.passed is not False for r in rules)

    if senses is None:
        senses = default_senses(A)
        sense_source = ("default (sign of the null vector)" if k == n + 1 else
                        "default (signs of a generic null vector)" if k > n else "default (bidirectional, k = n)")
    else:
        sense_source = "given"
    senses = [int(x) for x in senses]
    if len(senses) != k:
        raise ValueError(f"senses: expected {k} values, got {len(senses)}")
    ok, mu_s = preload_feasible(A, senses)
    report["preload"] = {
        "senses": senses,
        "source": sense_source,
        "feasible": ok,
        "preload_null_vector": None if mu_s is None else mu_s.tolist(),
        "note": ("all lines bidirectional (sense 0): no preload is held" if not any(senses) else
                 "a null vector with s_j mu_j > 0 exists: every unidirectional line can stay preloaded"
                 if ok else "no null vector matches these senses: the lines cannot all stay preloaded"),
    }
    T = _vector(max_torque, k, "max torque")
    m = _vector(preload, k, "preload margin")
    lo, hi = actuator_bounds(senses, T, m)
    red = torque_domain(A, lo, hi)
    if failure_bounds == "bidirectional":
        lo_f, hi_f = -T, T
    else:
        lo_f, hi_f = lo, hi
    fails = failure_domains(A, lo, hi, lo_f, hi_f)
    report["domain"] = {
        "max_torque": T.tolist(),
        "preload_margin": m.tolist(),
        "failure_bounds": failure_bounds,
        "redundant": red.to_dict(joints),
        "failures": [dict(failed=j + 1, line=lines[j], **d.to_dict(joints)) for j, d in enumerate(fails)],
    }
    if required is not None:
        P = np.atleast_2d(np.asarray(required, dtype=float))
        fail_senses = [0] * k if failure_bounds == "bidirectional" else senses
        fail_margin = np.zeros(k) if failure_bounds == "bidirectional" else m
        red_size = size_actuators(A, P, senses, m)
        sizing = {
            "required_points": P.tolist(),
            "redundant": red_size,
            "failures": [dict(failed=j + 1, line=lines[j], **size_actuators(A, P, fail_senses, fail_margin, failed=j))
                         for j in range(k)],
        }
        cases = [red_size] + sizing["failures"]
        if all(c["feasible"] for c in cases):
            sizing["envelope"] = [float(max(c["ranges"][j] for c in cases)) for j in range(k)]
        else:
            sizing["envelope"] = None
        if k == n + 1 and all(x > 0 for x in senses) and not np.any(m):
            try:
                sizing["eq25"] = chang_tsai_eq25(A, P).tolist()
            except ValueError:
                sizing["eq25"] = None
        report["sizing"] = sizing
    if jtj is not None:
        iso = isotropy(jtj, A)
        iso = {key: (_finite_or_none(v) if isinstance(v, float) else v) for key, v in iso.items()}
        iso["jtj"] = as_matrix(jtj, "J^T J").tolist()
        report["isotropy"] = iso
    return report
