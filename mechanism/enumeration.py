"""Enumeration of admissible structure-matrix patterns (Chang & Tsai; Chen).

A *pattern* is the zero / non-zero structure of an n x k structure matrix A
(rows = joints of the equivalent open-loop chain, columns = transmission lines).
Under rule R3 every column is a run of consecutive non-zeros, so a column is an
interval ``(first, last)`` of joint indices (0-based, inclusive); the first
non-zero row is the joint axis carrying the line's actuator (Chen sec. 2).

Rules (Chang & Tsai sec. 3 for k = n + 1; Chen sec. 2 / Chang & Tsai 1990 for k = n):

* R1  every row has at least two non-zeros (redundant case only);
* R2  every submatrix with one column deleted is non-singular (k > n), or A
      itself is non-singular (k = n);
* R3  the non-zeros of each column are consecutive;
* R4  patterns that differ by a column permutation are the same mechanism.

R2 is a statement about patterns, i.e. about *generic* gear ratios.  A square
pattern is generically non-singular iff its bipartite row/column graph has a
perfect matching (the determinant is a polynomial in the independent non-zero
entries, and it is not identically zero exactly when some permutation term
survives).  This is the *structural rank*; we test it with augmenting paths
(exact, no random numbers).  For k = n + 1 R2 also guarantees a null vector
with every element non-zero, and it implies R1 (a row with one non-zero goes to
zero when that column is deleted); R1 is still checked and reported.  The
entries along an R3 column are products of independent stage ratios
(Chen eq. (8)), so treating them as independent is legitimate.

Family labels follow the papers: letter ``g``, ``s``, ``e`` for an actuator on
the 1st, 2nd, 3rd joint axis, with the count as power (``g2s`` = g^2 s).  For
n >= 4 the 4th axis is ``w`` (wrist) and further axes are ``j5``, ``j6``, ...
(the papers stop at three axes).  Inside a family patterns are numbered by

1. decreasing number of non-zeros, then
2. the column lengths read in display order (columns grouped by actuator axis,
   longest first), compared lexicographically, longer first.

This reproduces Table 1 of Chang & Tsai (g3-1, g3-2, g2s-1, g2s-2) and the
numbering of Chen Fig. 5 / Fig. 6 as far as it can be read from Chen's text
(eq. (9) is g3-3, eq. (37) is g2-2, g2s-6 and gs2-3 are the six-non-zero
matrices with a structurally zero (1,3) element of A A^T, and Table I is
consistent with this order).
"""
from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "Pattern",
    "enumerate_patterns",
    "family_patterns",
    "family_counts",
    "family_label",
    "axis_letter",
    "structurally_nonsingular",
    "structural_rank",
    "pattern_of",
    "identify",
    "isotropy_compatible",
    "MAX_COMBINATIONS",
]

# Refuse enumerations larger than this many column multisets (N = 4, K = 5 is 2002).
MAX_COMBINATIONS = 2_000_000


def axis_letter(row: int) -> str:
    """Actuator-location letter for 0-based joint axis ``row``."""
    if row < 0:
        raise ValueError(f"joint axis index must be >= 0, got {row}")
    letters = "gsew"
    return letters[row] if row < len(letters) else f"j{row + 1}"


def family_label(first_rows: Iterable[int]) -> str:
    """``g2se``-style label from the actuator axes (first non-zero row of each column)."""
    counts: dict[int, int] = {}
    for r in first_rows:
        counts[int(r)] = counts.get(int(r), 0) + 1
    parts = []
    for r in sorted(counts):
        c = counts[r]
        parts.append(axis_letter(r) + (str(c) if c > 1 else ""))
    return "".join(parts)


def structural_rank(pattern: np.ndarray) -> int:
    """Maximum bipartite matching between rows and columns of a boolean pattern."""
    p = np.asarray(pattern, dtype=bool)
    if p.ndim != 2:
        raise ValueError(f"pattern must be 2-D, got shape {p.shape}")
    n, k = p.shape
    adj = [np.flatnonzero(p[i]).tolist() for i in range(n)]
    match_col = [-1] * k  # column -> row

    def augment(i: int, seen: list[bool]) -> bool:
        for j in adj[i]:
            if not seen[j]:
                seen[j] = True
                if match_col[j] < 0 or augment(match_col[j], seen):
                    match_col[j] = i
                    return True
        return False

    return sum(1 for i in range(n) if augment(i, [False] * k))


def structurally_nonsingular(pattern: np.ndarray) -> bool:
    """True when the square pattern is non-singular for generic non-zero entries."""
    p = np.asarray(pattern, dtype=bool)
    if p.ndim != 2 or p.shape[0] != p.shape[1]:
        raise ValueError(f"expected a square pattern, got shape {p.shape}")
    return structural_rank(p) == p.shape[0]


@dataclass(frozen=True)
class Pattern:
    """One admissible pattern; ``columns`` are (first, last) row intervals in display order."""

    n: int
    columns: tuple[tuple[int, int], ...]
    family: str
    index: int  # 1-based number inside the family

    @property
    def k(self) -> int:
        return len(self.columns)

    @property
    def label(self) -> str:
        return f"{self.family}-{self.index}"

    @property
    def matrix(self) -> np.ndarray:
        """Boolean n x k pattern."""
        return _columns_to_matrix(self.n, self.columns)

    @property
    def nonzeros(self) -> int:
        return sum(b - a + 1 for a, b in self.columns)

    def rows(self) -> list[str]:
        """The pattern drawn as the papers do: '#' non-zero, '0' zero."""
        m = self.matrix
        return [" ".join("#" if v else "0" for v in row) for row in m]

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "family": self.family,
            "index": self.index,
            "nonzeros": self.nonzeros,
            "actuator_axes": [a + 1 for a, _ in self.columns],
            "columns": [[a + 1, b + 1] for a, b in self.columns],
            "pattern": self.matrix.astype(int).tolist(),
        }


def _columns_to_matrix(n: int, columns: Sequence[tuple[int, int]]) -> np.ndarray:
    m = np.zeros((n, len(columns)), dtype=bool)
    for j, (a, b) in enumerate(columns):
        m[a : b + 1, j] = True
    return m


def _display_order(columns: Iterable[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
    # Grouped by actuator axis (g first), longest line first inside a group.
    return tuple(sorted(columns, key=lambda c: (c[0], -(c[1] - c[0]))))


def _check_sizes(n: int, k: int) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise ValueError(f"number of DOF must be an integer, got {n!r}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"number of actuators must be an integer, got {k!r}")
    if n < 1:
        raise ValueError(f"number of DOF N must be >= 1, got {n}")
    if k < n:
        raise ValueError(
            f"K = {k} actuators cannot drive N = {n} joints: a structure matrix needs K >= N "
            "(K = N non-redundant, K = N + 1 redundant backlash-free)"
        )


def _admissible(n: int, k: int, m: np.ndarray) -> bool:
    if k == n:
        return structurally_nonsingular(m)
    # R1: every row has >= 2 non-zeros.
    if np.any(m.sum(axis=1) < 2):
        return False
    # R2: every column-deleted submatrix has full structural rank n
    # (for k = n + 1: is square and non-singular).
    for j in range(k):
        if structural_rank(np.delete(m, j, axis=1)) < n:
            return False
    return True


def _inner_key(cols):
    lengths = tuple(b - a + 1 for a, b in cols)
    return (-sum(lengths), tuple(-x for x in lengths), cols)


def _family_key(cols):  # more actuators near the base first: g3 before g2s before gs2 ...
    return tuple(sorted(a for a, _ in cols))


def _number(found, n: int) -> list[Pattern]:
    found = sorted(found, key=lambda c: (_family_key(c), _inner_key(c)))
    out: list[Pattern] = []
    counter: dict[str, int] = {}
    for cols in found:
        fam = family_label(a for a, _ in cols)
        counter[fam] = counter.get(fam, 0) + 1
        out.append(Pattern(n=n, columns=cols, family=fam, index=counter[fam]))
    return out


@functools.lru_cache(maxsize=64)
def _enumerate_cached(n: int, k: int) -> tuple[Pattern, ...]:
    intervals = [(a, b) for a in range(n) for b in range(a, n)]
    total = math.comb(len(intervals) + k - 1, k)
    if total > MAX_COMBINATIONS:
        raise ValueError(
            f"N = {n}, K = {k} has {total} column multisets to check (limit {MAX_COMBINATIONS}); "
            "choose a smaller N or K"
        )
    found = []
    for combo in itertools.combinations_with_replacement(intervals, k):
        cols = _display_order(combo)
        if _admissible(n, k, _columns_to_matrix(n, cols)):
            found.append(cols)
    return tuple(_number(found, n))


def enumerate_patterns(n: int, k: int) -> list[Pattern]:
    """All admissible patterns of an n-DOF mechanism with k transmission lines.

    k = n: Chen's non-redundant rules (R3, non-singular, R4).  k = n + 1: Chang &
    Tsai R1-R4.  k > n + 1 uses the same R1-R4 with R2 read as "every
    column-deleted submatrix keeps rank n" (still single-failure tolerant; the
    papers do not treat this case).  Results are grouped by family (ordered by
    the actuator axes, e.g. g3 < g2s < g2e < gs2 < gse) and numbered within it.
    """
    _check_sizes(n, k)
    return list(_enumerate_cached(int(n), int(k)))


def family_patterns(n: int, actuator_axes: Sequence[int]) -> list[Pattern]:
    """The admissible patterns of one family, given the actuator axis (0-based first
    row) of every line.  Same numbering as :func:`enumerate_patterns`, but only the
    family's column multisets are generated, so it stays cheap for large n."""
    k = len(actuator_axes)
    _check_sizes(n, k)
    axes = sorted(int(a) for a in actuator_axes)
    if axes and (axes[0] < 0 or axes[-1] >= n):
        raise ValueError(f"actuator axes must be in 0..{n - 1}, got {axes}")
    per_axis: dict[int, int] = {}
    for a in axes:
        per_axis[a] = per_axis.get(a, 0) + 1
    choices = [
        list(itertools.combinations_with_replacement([(a, b) for b in range(a, n)], c))
        for a, c in sorted(per_axis.items())
    ]
    total = math.prod(len(c) for c in choices)
    if total > MAX_COMBINATIONS:
        raise ValueError(f"family has {total} column multisets to check (limit {MAX_COMBINATIONS})")
    found = []
    for parts in itertools.product(*choices):
        cols = _display_order(c for part in parts for c in part)
        if _admissible(n, k, _columns_to_matrix(n, cols)):
            found.append(cols)
    return _number(found, n)


def family_counts(patterns: Sequence[Pattern]) -> dict[str, int]:
    """Number of patterns per family, in enumeration order."""
    counts: dict[str, int] = {}
    for p in patterns:
        counts[p.family] = counts.get(p.family, 0) + 1
    return counts


def pattern_of(matrix: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Boolean non-zero pattern of a numeric matrix (|a| > tol * max|A|)."""
    a = np.asarray(matrix, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"structure matrix must be 2-D, got shape {a.shape}")
    scale = float(np.max(np.abs(a))) if a.size else 0.0
    return np.abs(a) > tol * max(scale, 1e-300)


def identify(matrix: np.ndarray, tol: float = 1e-9) -> Pattern | None:
    """The admissible pattern (label) a numeric structure matrix belongs to, or None.

    Only when every column satisfies R3 and the pattern is admissible for its
    (n, k); columns may be in any order (R4).
    """
    p = pattern_of(matrix, tol)
    n, k = p.shape
    if n < 1 or k < n:
        return None
    cols = []
    for j in range(k):
        rows = np.flatnonzero(p[:, j])
        if rows.size == 0 or rows[-1] - rows[0] + 1 != rows.size:
            return None
        cols.append((int(rows[0]), int(rows[-1])))
    key = _display_order(cols)
    if not _admissible(n, k, _columns_to_matrix(n, key)):
        return None
    try:
        candidates = family_patterns(n, [a for a, _ in key])
    except ValueError:
        return None
    for pat in candidates:
        if pat.columns == key:
            return pat
    return None


def isotropy_compatible(pattern: np.ndarray, jtj_zero: np.ndarray) -> bool:
    """Chen Axioms 1 and 2 for a k = n pattern: can some gear ratios make A A^T ∝ J^T J?

    ``jtj_zero[i, j]`` is True where (J^T J)_ij = 0 at the design point.  For each
    off-diagonal pair (i, j) let c_ij be the number of columns that reach both
    rows i and j.  A non-zero (J^T J)_ij needs c_ij >= 1; a zero one needs
    c_ij = 0 (structurally zero) or c_ij >= 2 (cancelling lines, "special gear
    ratio relations").  The number of non-zeros (unknowns) must be at least the
    number of equations of Chen eq. (13): n(n+1)/2 minus the structurally zero
    pairs.  This is the counting argument of the paper, a necessary condition.
    """
    p = np.asarray(pattern, dtype=bool)
    z = np.asarray(jtj_zero, dtype=bool)
    n = p.shape[0]
    if z.shape != (n, n):
        raise ValueError(f"jtj_zero must be {n}x{n}, got shape {z.shape}")
    equations = n * (n + 1) // 2
    for i in range(n):
        for j in range(i + 1, n):
            c = int(np.sum(p[i] & p[j]))
            if z[i, j] or z[j, i]:
                if c == 1:
                    return False
                if c == 0:
                    equations -= 1
            elif c == 0:
                return False
    return int(p.sum()) >= equations
