"""Design synthesis of geared machines: Chen sec. 5-6 and Chang & Tsai sec. 6.

Pure numpy / scipy on plain arrays (and, for the dynamics coefficients, a
:class:`mechanism.Mechanism`).

Chen (acceleration capacity and isotropy)
-----------------------------------------
* :func:`optimal_kv` -- the generalized velocity ratio K_v that maximises the
  acceleration capacity: eq. (33) for n = 2, the positive root of the cubic
  eq. (44)-(45) for n = 3 (any n numerically, by minimising Q of eq. (28)).
* :func:`acceleration_capacity` -- eq. (26).
* :func:`isotropic_matrix` -- a structure matrix of a given zero/non-zero
  pattern with E U E^T = J^T J (eq. (13) with A = E / K_v, eq. (16)); when the
  pattern has more unknowns than eq. (13) has equations the free choices are
  spent on the worst single-failure conditioning (smallest sigma_min/sigma_max
  of a column-deleted submatrix), which keeps rule R2 as far from failing as
  the pattern allows.
* :func:`chen_6_2`, :func:`chen_6_3` -- the paper's worked examples recomputed
  from its printed inputs, with the printed values beside them.

Chang & Tsai (actuator sizing from end-effector specifications)
---------------------------------------------------------------
With the null vector made positive (senses s: A' = A diag(s)), line j's range
must cover, for every other line i held at its lower bound, the torque that
line j then takes: xi_j = c_ij . tau with c_ij the row of (A'_-i)^-1 for line j
(eq. (21)-(25); c_ij is orthogonal to the other columns and c_ij . A'_j = 1).
A preload margin p_i on the line held low adds p_i mu_j / mu_i. With the
joint torques of eq. (13), tau_l = G_l^T alpha + v^T P_l v + f_l, the three
terms of eq. (27) are maximised over the specification ellipsoids of eq. (14):
eq. (38) a_s sqrt(F^T W_a^-1 F), eq. (44) v_s^2 lambda_max(W_v^-1 H), eq. (30) g.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from scipy.linalg import eigh
from scipy.optimize import minimize, minimize_scalar

from . import analysis, enumeration

__all__ = [
    "optimal_kv",
    "kv_cubic",
    "acceleration_capacity",
    "isotropic_matrix",
    "failure_conditioning",
    "chen_6_2",
    "chen_6_3",
    "eq25_rows",
    "dynamics_coefficients",
    "size_from_specs",
]

CHEN_INPUT_INERTIA_KGM2 = 8.79e-6  # Chen sec. 6.2 / 6.3: inertia of each input link


# --------------------------------------------------------------------------- Chen: K_v


def _spd(m: Any, name: str, n: int | None = None) -> np.ndarray:
    M = analysis.as_matrix(m, name, n=n, k=n)
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-9, atol=1e-15):
        raise ValueError(f"{name}: expected a symmetric matrix")
    if np.min(np.linalg.eigvalsh(M)) <= 0:
        raise ValueError(f"{name}: expected a positive-definite matrix, eigenvalues {np.linalg.eigvalsh(M).tolist()}")
    return M


def kv_cubic(mp: Any, delta: Any) -> dict:
    """Chen eq. (40)-(45) for n = 3: det(M_p + Delta / x) = det M_p + a/x + b/x^2 + det Delta / x^3
    (x = K_v^2) and the cubic x^3 + b1 x^2 + b2 x + b3 = 0 whose positive root is optimal.

    a = sum_ij cof(M_p)_ij delta_ij and b = sum_ij cof(Delta)_ij rho_ij: the exact expansion of the
    determinant. The printed eq. (41a)/(41b) pair the rho's with the cofactors of M_i and the
    delta's with those of M_p, i.e. with a and b exchanged; ``kv_printed_labels`` is the root with
    that exchange, reported so the difference can be seen."""
    Mp, D = _spd(mp, "M_p", 3), _spd(delta, "Delta", 3)
    cof = lambda X: np.linalg.inv(X).T * np.linalg.det(X)  # noqa: E731
    a = float(np.sum(cof(Mp) * D))
    b = float(np.sum(cof(D) * Mp))
    dmp, dd = float(np.linalg.det(Mp)), float(np.linalg.det(D))

    def root(a_, b_):
        r = np.roots([1.0, a_ / (3 * dmp), -b_ / (3 * dmp), -dd / dmp])
        pos = [z.real for z in r if abs(z.imag) < 1e-12 * max(1.0, abs(z)) and z.real > 0]
        return math.sqrt(max(pos)) if pos else math.nan

    return {"a": a, "b": b, "det_mp": dmp, "det_delta": dd,
            "beta": [a / (3 * dmp), -b / (3 * dmp), -dd / dmp],
            "kv": root(a, b), "kv_printed_labels": root(b, a)}


def optimal_kv(jtj: Any, mp: Any, inertia_kgm2: float | Sequence[float]) -> dict:
    """K_v maximising the acceleration capacity A.C. = det(J^T J) / Q, Q = K_v^n det(M_p + Delta / K_v^2),
    Delta = l_m J^T J (eq. (20)-(24) with the isotropy of eq. (13); l_m the geometric mean of the
    input-link inertias, eq. (21)). n = 2: eq. (33) K_v^4 = l_m^2 det(J^T J) / det(M_p); n = 3: the
    cubic eq. (44); otherwise Q is minimised numerically. ``method`` says which was used."""
    JtJ = _spd(jtj, "J^T J")
    n = JtJ.shape[0]
    Mp = _spd(mp, "M_p", n)
    inertia = np.atleast_1d(np.asarray(inertia_kgm2, dtype=float))
    if inertia.size == 0 or np.any(~np.isfinite(inertia)) or np.any(inertia <= 0):
        raise ValueError(f"input-link inertia: expected values > 0, got {inertia.tolist()}")
    lm = float(np.exp(np.mean(np.log(inertia))))
    delta = lm * JtJ
    if n == 2:
        kv = (lm**2 * np.linalg.det(JtJ) / np.linalg.det(Mp)) ** 0.25
        method = "eq. (33)"
    elif n == 3:
        kv = kv_cubic(Mp, delta)["kv"]
        method = "eq. (44)"
    else:
        q = lambda lk: n * lk + math.log(np.linalg.det(Mp + delta * math.exp(-2 * lk)))  # noqa: E731
        res = minimize_scalar(q, bounds=(-20, 5), method="bounded", options={"xatol": 1e-12})
        kv, method = math.exp(res.x), "min Q (numerical)"
    return {"kv": float(kv), "lm": lm, "delta": delta.tolist(), "method": method}


def acceleration_capacity(jtj: Any, a: Any, m: Any) -> float:
    """Chen eq. (26): [det(J^T J) det(A A^T)]^(1/2) / det(M)."""
    JtJ = _spd(jtj, "J^T J")
    A = analysis.as_matrix(a, n=JtJ.shape[0])
    return float(math.sqrt(np.linalg.det(JtJ) * np.linalg.det(A @ A.T)) / np.linalg.det(_spd(m, "M", JtJ.shape[0])))


# --------------------------------------------------------------------------- Chen: isotropic gear ratios


def failure_conditioning(a: Any) -> float:
    """Worst sigma_min / sigma_max over the column-deleted submatrices (k > n), or of A itself (k = n)."""
    A = np.asarray(a, dtype=float)
    n, k = A.shape
    subs = [np.delete(A, j, axis=1) for j in range(k)] if k > n else [A]
    worst = math.inf
    for s in subs:
        sv = np.linalg.svd(s, compute_uv=False)
        worst = min(worst, float(sv[n - 1] / sv[0]) if sv[0] > 0 and sv.size >= n else 0.0)
    return worst


def _pattern(pattern: Any, n: int) -> np.ndarray:
    if isinstance(pattern, str):
        for k in (n, n + 1, n + 2):
            for p in enumeration.enumerate_patterns(n, k):
                if p.label == pattern:
                    return np.asarray(p.matrix, dtype=bool)
        raise ValueError(f"pattern {pattern!r}: no admissible {n}-DOF pattern with that label (see `hil enumerate --dof {n}`)")
    P = np.asarray(pattern)
    if P.ndim != 2 or P.shape[0] != n or not np.all(np.isin(P, (0, 1))):
        raise ValueError(f"pattern: expected {n} rows of 0/1 entries (or a label such as 'g2s-2'), got {pattern!r}")
    return P.astype(bool)


def isotropic_matrix(jtj: Any, pattern: Any, u: Sequence[float] | None = None, starts: int = 6) -> dict:
    """E with the zero/non-zero ``pattern`` and E U E^T = J^T J (Chen eq. (13)/(16), K_v = 1).

    Signs follow Chen's Axiom 4 (each column's first non-zero positive). Equations n(n+1)/2,
    unknowns = non-zeros; with fewer unknowns the isotropy cannot be reached (ValueError, Axiom 1),
    with more the free choices maximise :func:`failure_conditioning`. Solved with SLSQP from
    ``starts`` deterministic starting points; the best solution meeting eq. (13) to 1e-9 wins."""
    JtJ = _spd(jtj, "J^T J")
    n = JtJ.shape[0]
    P = _pattern(pattern, n)
    k = P.shape[1]
    U = np.ones(k) if u is None else np.asarray(u, dtype=float)
    if U.shape != (k,) or np.any(U <= 0):
        raise ValueError(f"U: expected {k} positive inertia ratios, got {list(np.atleast_1d(U))}")
    rows, cols = np.nonzero(P)
    m = rows.size
    iu = np.triu_indices(n)
    if m < iu[0].size:
        raise ValueError(f"pattern has {m} non-zeros but eq. (13) has {iu[0].size} equations: "
                         "isotropy cannot be reached with it (Chen Axiom 1)")
    scale = float(np.max(np.abs(JtJ)))

    def build(x):
        E = np.zeros((n, k))
        E[rows, cols] = x
        return E

    def eq13(x):
        E = build(x)
        return ((E * U) @ E.T - JtJ)[iu] / scale

    redundant = m > iu[0].size
    objective = (lambda x: -failure_conditioning(build(x))) if redundant else (lambda x: 0.0)
    rng = np.random.default_rng(2024)
    best = None
    for s in range(starts):
        x0 = rng.uniform(0.2, 1.0, m) * math.sqrt(scale) * rng.choice((-1.0, 1.0), m)
        res = minimize(objective, x0, method="SLSQP", constraints=[{"type": "eq", "fun": eq13}],
                       options={"maxiter": 150, "ftol": 1e-13})
        r = float(np.max(np.abs(eq13(res.x))))
        if r > 1e-9 or np.any(np.abs(res.x) < 1e-9 * math.sqrt(scale)):
            continue
        score = failure_conditioning(build(res.x))
        if best is None or score > best[0] + 1e-9:
            best = (score, res.x, r)
    if best is None:
        raise ValueError("no solution of eq. (13) with this pattern: isotropy cannot be reached at this pose "
                         "(Chen Axiom 2: a zero of J^T J needs the matching zero in E E^T)")
    E = build(best[1])
    for j in range(k):  # Axiom 4: the first non-zero of each column positive
        first = np.flatnonzero(P[:, j])[0]
        if E[first, j] < 0:
            E[:, j] = -E[:, j]
    return {"matrix": E.tolist(), "pattern": P.astype(int).tolist(), "eq13_residual": best[2],
            "failure_conditioning": best[0], "free_choices": int(m - iu[0].size)}


# --------------------------------------------------------------------------- Chen: worked examples


def chen_6_2() -> dict:
    """Chen sec. 6.2: 2R arm, a1 = 0.2286 m, a2 = 0.1778 m, theta2 = 112.885 deg, pattern g2-2,
    input links 8.79e-6 kg m^2, M_p of eq. (36). Returns printed and recomputed values."""
    jtj_exact = analysis.jtj_planar_2r(0.2286, 0.1778, math.radians(112.885))
    jtj = np.array([[0.05226, 0.01581], [0.01581, 0.03161]])  # eq. (35) as printed
    mp = np.array([[958.0, 29.4], [29.4, 107.0]]) * 1e-4  # eq. (36)
    lm = CHEN_INPUT_INERTIA_KGM2
    kv = optimal_kv(jtj, mp, lm)["kv"]
    iso = isotropic_matrix(jtj, [[1, 1], [1, 0]])
    E = np.asarray(iso["matrix"])
    a11, a12, b21 = E[0, 0], E[0, 1], E[1, 0] / E[0, 0]
    printed_kv = 0.003128
    # What a single input would have to be for eq. (33) to give the printed K_v.
    ratio4 = (printed_kv / kv) ** 4
    a = E / kv
    return {
        "inputs": {"a1_m": 0.2286, "a2_m": 0.1778, "theta2_deg": 112.885, "input_inertia_kgm2": lm,
                   "jtj_printed": jtj.tolist(), "jtj_from_eq14": jtj_exact.tolist(), "mp_kgm2": mp.tolist()},
        "kv_m": {"printed": printed_kv, "recomputed": kv, "difference": printed_kv - kv,
                 "relative": printed_kv / kv - 1.0},
        "a11": {"printed": 8.89, "recomputed": a11, "recomputed_cm": 100 * a11},
        "a12": {"printed": 21.06, "recomputed": a12, "recomputed_cm": 100 * a12},
        "b21": {"printed": 2.0, "recomputed": b21},
        "structure_matrix": a.tolist(),
        "structure_matrix_printed_kv": (E / printed_kv).tolist(),
        "eq13_residual": iso["eq13_residual"],
        "kv_inverse": {"input_inertia_for_printed_kv": lm * math.sqrt(ratio4),
                       "det_mp_for_printed_kv": float(np.linalg.det(mp)) / ratio4,
                       "det_jtj_for_printed_kv": float(np.linalg.det(jtj)) * ratio4},
        "acceleration_capacity": {
            f"{f:g} K_v": acceleration_capacity(jtj, E / (f * kv), mp + lm * (E / (f * kv)) @ (E / (f * kv)).T)
            for f in (0.8, 1.0, 1.25)},
    }


def chen_6_3() -> dict:
    """Chen sec. 6.3: the wrist at theta2 = 50 deg, g = 1, Delta of eq. (51), M_p of eq. (52).
    The printed M_p(1,3) = 1513279 (1e-7 kg m^2) makes M_p indefinite; 15132.79 (a lost decimal
    point) is positive definite and gives the printed K_v = 0.047566."""
    delta = np.array([[0.0879, 0.0, 0.0565], [0.0, 0.0879, 0.0], [0.0565, 0.0, 0.0879]]) * 1e-4
    mp_read = np.array([[42534.31, 0.0, 15132.79], [0.0, 74922.9, 0.0], [15132.79, 0.0, 15666.62]]) * 1e-7
    mp_printed = mp_read.copy()
    mp_printed[0, 2] = mp_printed[2, 0] = 1513279e-7
    cubic = kv_cubic(mp_read, delta)
    jtj = analysis.jtj_wrist(math.radians(50.0))
    delta_eq20 = CHEN_INPUT_INERTIA_KGM2 * jtj
    return {
        "kv_m": {"printed": 0.047566, "recomputed": cubic["kv"], "difference": 0.047566 - cubic["kv"]},
        "kv_with_printed_eq41_labels": cubic["kv_printed_labels"],
        "mp_printed_13_eigenvalues": np.linalg.eigvalsh(mp_printed).tolist(),
        "mp_13_read_as": 15132.79e-7,
        "delta_from_eq20": delta_eq20.tolist(),
        "delta_eq51_max_difference": float(np.max(np.abs(delta_eq20 - delta))),
        "cubic": cubic,
    }


# --------------------------------------------------------------------------- Chang & Tsai: sizing


def eq25_rows(a: Any, senses: Sequence[int]) -> dict:
    """For k = n + 1 with preload senses s: the rows c_ij (line j's torque when line i is held at its
    lower bound, per unit of joint torque) and the positive null vector mu of A diag(s).
    Returns {"c": array (k, k, n) with c[i, j] (zero for i == j), "mu": (k,)}."""
    A = analysis.as_matrix(a)
    n, k = A.shape
    if k != n + 1:
        raise ValueError(f"eq. (25) sizing is for k = n + 1 lines, got n = {n}, k = {k}")
    s = np.asarray(senses, dtype=float)
    if s.shape != (k,) or np.any(np.abs(s) != 1):
        raise ValueError(f"senses: expected {k} values +1/-1, got {list(senses)}")
    ok, mu = analysis.preload_feasible(A, [int(x) for x in s])
    if not ok:
        raise ValueError(f"senses {list(senses)}: no null vector with these signs, the lines cannot all stay preloaded")
    Ap = A * s
    mu = s * mu  # null vector of A' = A diag(s), all > 0
    c = np.zeros((k, k, n))
    for i in range(k):
        sub = np.delete(Ap, i, axis=1)
        if abs(np.linalg.det(sub)) < 1e-12 * max(1.0, float(np.max(np.abs(A)))) ** n:
            raise ValueError(f"deleting column {i + 1} leaves a singular matrix: sizing needs rule R2")
        inv = np.linalg.inv(sub)
        others = [j for j in range(k) if j != i]
        for r, j in enumerate(others):
            c[i, j] = inv[r]
    return {"c": c, "mu": mu}


def dynamics_coefficients(mech, q: Sequence[float], jacobian=None, ext_force: Sequence[float] | None = None,
                          step: float = 1e-6) -> dict:
    """Chang & Tsai eq. (13) at pose q: tau_l = G_l^T alpha + v^T P_l v + f_l for end-effector
    acceleration alpha and velocity v, with the rigid-limit inertia of the mechanism (body plus
    the rotors seen through A, ``Mechanism.reflected_model``). ``jacobian(q)`` is the end-effector
    Jacobian (default: the body's ``jacobian`` if it has one, else the identity: joint-space
    specifications). ``ext_force``: a process force the end effector applies (f gains J^T F).
    Returns G (n x n, column l = G_l), P (n, n, n) and f (n)."""
    q = np.asarray(q, dtype=float)
    n = mech.n
    if jacobian is None:
        jacobian = getattr(mech.body, "jacobian", None) or (lambda _q: np.eye(n))
    J = np.asarray(jacobian(q), dtype=float)
    if J.shape != (n, n):
        raise ValueError(f"jacobian: expected {n} x {n}, got {J.shape}")
    Jinv = np.linalg.inv(J)
    zero = np.zeros(n)
    M = mech.reflected_model(q, zero)[1]
    g = mech.reflected_model(q, zero)[2]

    def quad(v):  # the part of tau quadratic in v: -M J^-1 Jdot qd + c(q, qd)
        qd = Jinv @ v
        jdot_qd = (np.asarray(jacobian(q + step * qd)) - np.asarray(jacobian(q - step * qd))) @ qd / (2 * step)
        return -M @ Jinv @ jdot_qd + (mech.reflected_model(q, qd)[2] - g)

    P = np.zeros((n, n, n))
    e = np.eye(n)
    diag = [quad(e[a]) for a in range(n)]
    for a in range(n):
        P[:, a, a] = diag[a]
        for b in range(a + 1, n):
            off = (quad(e[a] + e[b]) - diag[a] - diag[b]) / 2.0
            P[:, a, b] = P[:, b, a] = off
    f = g + (J.T @ np.asarray(ext_force, dtype=float) if ext_force is not None else 0.0)
    return {"G": (M @ Jinv).T, "P": P, "f": np.asarray(f, dtype=float), "jacobian": J}


def _spec_terms(G, P, f, c, a_s, v_s, Wa_inv, Wv):
    F = G @ c  # eq. (28)
    H = np.tensordot(c, P, axes=(0, 0))  # eq. (29)
    acc = a_s * math.sqrt(max(float(F @ Wa_inv @ F), 0.0))  # eq. (38)
    lam = eigh((H + H.T) / 2, Wv, eigvals_only=True)
    return acc, float(lam[-1]) * v_s**2, float(lam[0]) * v_s**2, float(c @ f)  # eq. (44) max and min, eq. (30)


def size_from_specs(a: Any, senses: Sequence[int], specs: Sequence[dict], accel: float, speed: float,
                    w_accel: Any = None, w_speed: Any = None, preload: Any = 0.0) -> dict:
    """Chang & Tsai sec. 6: line ranges for end-effector specifications alpha^T W_a alpha <= a_s^2,
    v^T W_v v <= v_s^2 at each pose of ``specs`` (dicts from :func:`dynamics_coefficients`).

    ``redundant``: per line the eq. (38) + (44) + (30) sum, maximised over the line held low and over
    the poses, plus the preload term. ``failures``: with line j lost the other n lines are the unique
    solution, each |xi| bounded by the same three maxima (bidirectional). ``envelope``: the largest."""
    A = analysis.as_matrix(a)
    n, k = A.shape
    if not specs:
        raise ValueError("specifications: expected at least one pose")
    for name, v in (("acceleration", accel), ("velocity", speed)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} magnitude: expected a number >= 0, got {v!r}")
    Wa = np.eye(n) if w_accel is None else _spd(w_accel, "acceleration weighting W_a", n)
    Wv = np.eye(n) if w_speed is None else _spd(w_speed, "velocity weighting W_v", n)
    Wa_inv = np.linalg.inv(Wa)
    p = analysis._vector(preload, k, "preload margin")
    rows = eq25_rows(A, senses)
    c, mu = rows["c"], rows["mu"]
    red = np.zeros(k)
    terms: list[dict] = [dict() for _ in range(k)]
    for j in range(k):
        for i in range(k):
            if i == j:
                continue
            for t, sp in enumerate(specs):
                acc, vmax, _, grav = _spec_terms(sp["G"], sp["P"], sp["f"], c[i, j], accel, speed, Wa_inv, Wv)
                pre = float(p[i] * mu[j] / mu[i])
                total = float(acc + vmax + grav + pre)
                if total > red[j] or not terms[j]:
                    red[j] = total
                    terms[j] = {"held_low": i, "pose": t, "eq38_acceleration": acc, "eq44_velocity": vmax,
                                "eq30_position": grav, "preload": pre, "total": total}
        red[j] = max(red[j], float(p[j]))
    failures = []
    for j in range(k):
        keep = [i for i in range(k) if i != j]
        inv = np.linalg.inv(A[:, keep])
        need = np.zeros(k)
        for r, line in enumerate(keep):
            for sp in specs:
                acc, vmax, vmin, grav = _spec_terms(sp["G"], sp["P"], sp["f"], inv[r], accel, speed, Wa_inv, Wv)
                need[line] = max(need[line], acc + max(vmax + grav, -(vmin + grav)))
        failures.append({"failed": j, "ranges": need.tolist()})
    envelope = np.max(np.vstack([red] + [f["ranges"] for f in failures]), axis=0)
    return {"redundant": red.tolist(), "terms": terms, "failures": failures, "envelope": envelope.tolist(),
            "null_vector": mu.tolist()}
