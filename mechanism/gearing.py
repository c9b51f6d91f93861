"""Realisable tooth numbers for the gear ratios of a structure matrix.

A structure-matrix column is a transmission line (Chen eq. (7)-(10)): its first
non-zero a_{f,k} is the train value from the motor to joint f, and each further
entry multiplies by the stage ratio (b_{f+m, f+m-1})_k. Every stage ratio is
realised by one or two spur pairs N_a / N_b with tooth numbers in
[min_teeth, max_teeth]; sense reversals are a negative tooth number (an
external mesh) and the column's overall sign is the motor axis, as in the
mechanism TOML files (``first_joint``, ``stages``, ``motor_axis``;
``mechanism.files``). The realised column follows from the rounded stages by
:func:`mechanism.model.structure_matrix_from_stages`, so the reported error is
that of the matrix the machine will have.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .model import structure_matrix_from_stages

MIN_TEETH = 12  # below this a standard 20 deg spur pinion undercuts
MAX_TEETH = 120


@dataclass(frozen=True)
class StageRatio:
    target: float
    pairs: tuple[tuple[int, int], ...]

    @property
    def ratio(self) -> float:
        r = 1.0
        for a, b in self.pairs:
            r *= a / b
        return r

    @property
    def relative_error(self) -> float:
        return self.ratio / self.target - 1.0


@lru_cache(maxsize=8)
def _singles(min_teeth: int, max_teeth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    teeth = np.arange(min_teeth, max_teeth + 1)
    a, b = np.meshgrid(teeth, teeth, indexing="ij")
    a, b = a.ravel(), b.ravel()
    r = a / b
    # one pair per ratio: the smallest gears (fewest teeth) realise it
    order = np.lexsort((a + b, r))
    r, a, b = r[order], a[order], b[order]
    keep = np.r_[True, np.diff(r) > 1e-15]
    return r[keep], a[keep], b[keep]


def realise_ratio(target: float, min_teeth: int = MIN_TEETH, max_teeth: int = MAX_TEETH, max_pairs: int = 2,
                  tolerance: float = 1e-3) -> StageRatio:
    """The spur pairs closest to |target| (one pair when it is within ``tolerance``, else the best
    of one or two pairs). ValueError when |target| is out of reach of ``max_pairs`` pairs."""
    if not (isinstance(min_teeth, int) and isinstance(max_teeth, int) and 6 <= min_teeth < max_teeth):
        raise ValueError(f"tooth numbers: expected integers 6 <= min_teeth < max_teeth, got {min_teeth}, {max_teeth}")
    if max_pairs not in (1, 2):
        raise ValueError(f"max_pairs: expected 1 or 2, got {max_pairs!r}")
    r = abs(float(target))
    span = (max_teeth / min_teeth) ** max_pairs
    if not (math.isfinite(r) and 1.0 / span <= r <= span):
        raise ValueError(f"ratio {target!r}: out of reach of {max_pairs} pair(s) with {min_teeth}..{max_teeth} teeth "
                         f"(1/{span:.4g} .. {span:.4g})")
    ratios, a, b = _singles(min_teeth, max_teeth)

    def nearest(x: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(ratios, x), 1, ratios.size - 1)
        return np.where(np.abs(ratios[i - 1] / x - 1) <= np.abs(ratios[i] / x - 1), i - 1, i)

    i1 = int(nearest(np.array([r]))[0])
    one = StageRatio(r, ((int(a[i1]), int(b[i1])),))
    if max_pairs == 1 or abs(one.relative_error) <= tolerance:
        return one
    j = nearest(r / ratios)
    err = np.abs(ratios * ratios[j] / r - 1.0)
    teeth = a + b + a[j] + b[j]
    best = int(np.lexsort((teeth, np.round(err, 12)))[0])
    two = StageRatio(r, ((int(a[best]), int(b[best])), (int(a[j[best]]), int(b[j[best]]))))
    return two if abs(two.relative_error) < abs(one.relative_error) else one


def realise_column(column, min_teeth: int = MIN_TEETH, max_teeth: int = MAX_TEETH, max_pairs: int = 2,
                   tolerance: float = 1e-3) -> dict:
    """One structure-matrix column as a transmission line: ``first_joint`` (1-based), ``motor_axis``,
    ``stages`` (tooth pairs, negative = external mesh) and the realised column with its errors."""
    col = np.asarray(column, dtype=float)
    nz = np.flatnonzero(np.abs(col) > 1e-12 * max(1.0, float(np.max(np.abs(col)))))
    if nz.size == 0:
        raise ValueError("a structure-matrix column is all zero")
    if nz[-1] - nz[0] + 1 != nz.size:
        raise ValueError(f"column {col.tolist()}: non-zeros must be consecutive joints (rule R3)")
    first = int(nz[0])
    axis = 1 if col[first] > 0 else -1
    targets = [abs(col[first])] + [col[first + m] / col[first + m - 1] for m in range(1, nz.size)]
    stages = []
    for m, t in enumerate(targets):
        sr = realise_ratio(t, min_teeth, max_teeth, max_pairs, tolerance)
        pairs = [list(p) for p in sr.pairs]
        if t < 0:
            pairs[0][0] = -pairs[0][0]
        stages.append(pairs)
    realised = axis * structure_matrix_from_stages(col.size, first, stages) + 0.0  # no -0.0
    rel = np.zeros(col.size)
    rel[nz] = realised[nz] / col[nz] - 1.0
    return {"first_joint": first + 1, "motor_axis": axis, "stages": stages, "realised": realised.tolist(),
            "relative_error": rel.tolist(), "max_relative_error": float(np.max(np.abs(rel)))}


def realise_matrix(a, **kwargs) -> dict:
    """:func:`realise_column` for every column; ``matrix`` is the realised structure matrix."""
    A = np.asarray(a, dtype=float)
    lines = [realise_column(A[:, j], **kwargs) for j in range(A.shape[1])]
    realised = np.column_stack([ln["realised"] for ln in lines])
    return {"lines": lines, "matrix": realised.tolist(),
            "max_relative_error": max(ln["max_relative_error"] for ln in lines)}
