"""Non-reversing actuator torques along a cutting path (Mao ch. 3-5) beside the per-cycle QP.

For the 3-RRR / 3-RPR with six drives (``rrr3``, ``rpr3``) on Mao's circle,
spiral and arc with the 100 N tangential force (``mechanism.parallel_paths``),
static balance only, as in the dissertation:

* non-redundant solutions, base joints or second joints alone (Fig. 3.7-3.20):
  w_H = S_H^-1 F;
* the right Moore-Penrose pseudo-inverse of the 3 x 6 ARS matrix (Fig. 4.3-4.9);
* Mao's optimisation (sec. 4.7-4.8, eq. (4-12)-(4-16)): the wrench intensities of
  three "specified" joints follow w_i (1 + alpha_i sin(theta + gamma_i)) (never
  reversing for 0 < alpha < 1), the other three compensate; the nine parameters
  minimise sum tau^T tau over the path subject to the compensating torques
  keeping the sign of their first value (eq. (4-14)). The compensation is the
  solve of eq. (4-8)-(4-10), w_C = S_C^-1 (F - S_P w_P) (the same as
  [v1 v2 v3]^-1 (w_d - w_p) with v_i = S_P^-1 (-S'_2i), written without inverting
  S_P, whose conditioning does not matter then). The dissertation's printed code
  forms the particular solution as ``Wp = ARS1 * Force``, a product where the solve
  ``ARS1 \\ Force`` is meant; :func:`printed_particular_residual` shows what that
  product leaves unbalanced. Solved with scipy's SLSQP (an SQP method, as
  FMINCON's active-set algorithm) from several deterministic starts.
* the project's own per-cycle allocation: min ||xi||^2 with A xi = tau,
  s_i xi_i >= margin, |xi_i| <= xi_max at every point (cvxpy, all points in one
  problem: they are independent).

Every solution is checked against the static balance of the project's model,
A(q) xi = tau (motor torques xi, A from the inverse kinematics, not from the
screws), so the screw formulation and the solve are verified independently.
Joint units are Mao's (N m for revolute joints, N for prismatic ones); motor
units are the machine's (N m at the motor shaft).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
from scipy.optimize import minimize

from . import parallel, parallel_paths

# Mao eq. (4-13), (4-16): mean intensity (N), amplitude factor, phase (rad).
MEAN_BOUNDS_N = (5.0, 100.0)
ALPHA_BOUNDS = (0.1, 0.9)
GAMMA_BOUNDS = (0.0, math.pi)
PATH_ANGLE_SPAN = {"circle": 2 * math.pi, "spiral": 2 * math.pi, "arc": parallel_paths.ARC_END_RAD, "arc-full": 2 * math.pi}
BASE = (0, 1, 2)
MAO_ARC_SWAP = (3, 1, 2)  # sec. 5.2.4: w21, w12, w13 specified (S*_3)
SAME_SIGN_FLOOR = 1e-6  # eq. (4-14) as c / 100 >= this: no compensating torque may touch zero


@dataclass(frozen=True)
class PathStatics:
    """Everything the static force problem needs along one path."""

    machine: str
    path: str
    theta: np.ndarray  # path angle (rad), the argument of eq. (4-12)
    poses: np.ndarray  # (m, 3)
    force_base: np.ndarray  # (m, 3) wrench about the base origin (Mao's F)
    tau: np.ndarray  # (m, 3) generalized force about the platform centre
    ars: np.ndarray  # (m, 3, 6) unit ARSs about the base origin, joint order
    reciprocal: np.ndarray  # (m, 6) S'.S: joint torque per unit intensity
    structure: np.ndarray  # (m, 3, 6) the machine's A(q), motor torques -> tau
    gear_ratios: np.ndarray  # (6,) motor rad per joint unit
    joint_units: tuple[str, ...]
    line_names: tuple[str, ...]
    senses: tuple[int, ...]
    max_torque_nm: np.ndarray


def path_statics(mech, path: str, n_points: int = parallel_paths.N_POINTS) -> PathStatics:
    tr = mech.transmission
    if not isinstance(tr, parallel.ParallelTransmission) or tuple(tr.actuated) != parallel.ALL_SIX:
        raise ValueError(f"mechanism {mech.name!r}: expected a 3-RRR / 3-RPR with all six joints driven (rrr3, rpr3)")
    if path not in PATH_ANGLE_SPAN:
        raise ValueError(f"path {path!r}: expected one of {', '.join(PATH_ANGLE_SPAN)}")
    if not (isinstance(n_points, int) and n_points >= 3):
        raise ValueError(f"points: expected an integer >= 3, got {n_points!r}")
    p = parallel_paths.sample(path, n_points)
    units = ("N m",) * 3 + (("N m",) * 3 if tr.kind == "RRR" else ("N",) * 3)
    return PathStatics(
        machine=mech.name, path=path, theta=PATH_ANGLE_SPAN[path] * p.s, poses=p.poses, force_base=p.wrench_base, tau=p.tau,
        ars=np.array([tr.ars_matrix(q, about="base") for q in p.poses]),
        reciprocal=np.array([tr.reciprocal_products(q) for q in p.poses]),
        structure=np.array([tr.structure_matrix(q) for q in p.poses]), gear_ratios=tr.gear_ratios,
        joint_units=units, line_names=tuple(line.name for line in mech.lines),
        senses=tuple(line.preload_sense for line in mech.lines), max_torque_nm=mech.array("max_torque_nm"),
    )  # fmt: skip


def _solve(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.solve(m, b[..., None])[..., 0]


def from_intensities(st: PathStatics, w: np.ndarray) -> dict:
    """Joint torques, motor torques and both static-balance residuals of intensities w (m, 6)."""
    t = w * st.reciprocal
    xi = t / st.gear_ratios
    return {"w": w, "t": t, "xi": xi,
            "residual_screws": float(np.max(np.abs(np.einsum("mij,mj->mi", st.ars, w) - st.force_base))),
            "residual_model": float(np.max(np.abs(np.einsum("mij,mj->mi", st.structure, xi) - st.tau)))}


def nonredundant(st: PathStatics, joints: Sequence[int]) -> dict:
    """Only ``joints`` (three of them) driven: w_H = S_H^-1 F (Mao ch. 3)."""
    w = np.zeros((st.theta.size, 6))
    w[:, list(joints)] = _solve(st.ars[:, :, list(joints)], st.force_base)
    return from_intensities(st, w)


def pseudo_inverse(st: PathStatics) -> dict:
    """w = S^+ F, the least-norm intensities (Mao sec. 4.3)."""
    return from_intensities(st, np.einsum("mij,mj->mi", np.linalg.pinv(st.ars), st.force_base))


def printed_particular_residual(st: PathStatics, joints: Sequence[int] = BASE) -> dict:
    """The printed ``Wp = ARS1 * Force`` against the solve ``ARS1 \\ Force``: the largest static
    imbalance |S_H w_p - F| (N, N m) each leaves along the path."""
    s_h = st.ars[:, :, list(joints)]
    product = np.einsum("mij,mj->mi", s_h, st.force_base)
    solve = _solve(s_h, st.force_base)
    imbalance = lambda w: float(np.max(np.abs(np.einsum("mij,mj->mi", s_h, w) - st.force_base)))  # noqa: E731
    return {"printed_product": imbalance(product), "solve": imbalance(solve)}


def sine_intensities(theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Eq. (4-12): w_i + alpha_i w_i sin(theta + gamma_i), (m, 3); x = (w1..3, alpha1..3, gamma1..3)."""
    w, alpha, gamma = x[0:3], x[3:6], x[6:9]
    return w + alpha * w * np.sin(theta[:, None] + gamma)


def compensated(st: PathStatics, x: np.ndarray, specified: Sequence[int]) -> dict:
    """Intensities with the ``specified`` joints on eq. (4-12) and the other three solving the balance."""
    spec = list(specified)
    comp = [j for j in range(6) if j not in spec]
    w = np.zeros((st.theta.size, 6))
    w[:, spec] = sine_intensities(st.theta, np.asarray(x, dtype=float))
    rest = st.force_base - np.einsum("mij,mj->mi", st.ars[:, :, spec], w[:, spec])
    w[:, comp] = _solve(st.ars[:, :, comp], rest)
    return from_intensities(st, w)


def _bounds(signs: Sequence[int]):
    lo, hi = MEAN_BOUNDS_N
    mean = [(lo, hi) if s > 0 else (-hi, -lo) for s in signs]
    return mean + [ALPHA_BOUNDS] * 3 + [GAMMA_BOUNDS] * 3


def _starts(signs: Sequence[int], count: int) -> list[np.ndarray]:
    s = np.asarray(signs, dtype=float)
    fixed = [np.r_[s * 52.5, [0.5] * 3, [math.pi / 2] * 3], np.r_[s * 20.0, [0.3] * 3, [0.5, 1.5, 2.5]],
             np.r_[s * 80.0, [0.7] * 3, [2.5, 1.5, 0.5]]]
    rng = np.random.default_rng(7)
    extra = [np.r_[s * rng.uniform(*MEAN_BOUNDS_N, 3), rng.uniform(*ALPHA_BOUNDS, 3), rng.uniform(*GAMMA_BOUNDS, 3)]
             for _ in range(max(0, count - len(fixed)))]
    return (fixed + extra)[:count]


def _linear_map(st: PathStatics, spec: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """t = t0 + L w_P at every point: the joint torques are linear in the specified intensities."""
    comp = [j for j in range(6) if j not in spec]
    inv_c = np.linalg.inv(st.ars[:, :, comp])  # (m, 3, 3)
    L = np.zeros((st.theta.size, 6, 3))
    L[:, spec, :] = np.eye(3)
    L[:, comp, :] = -inv_c @ st.ars[:, :, spec]
    w0 = np.zeros((st.theta.size, 6))
    w0[:, comp] = np.einsum("mij,mj->mi", inv_c, st.force_base)
    return w0 * st.reciprocal, L * st.reciprocal[:, :, None]


def _slsqp(st: PathStatics, signs: Sequence[int], spec: list[int], x_starts: list[np.ndarray]) -> tuple[float, np.ndarray] | None:
    """The best start's (OF / n_pts, x) meeting eq. (4-14) strictly, or None. Objective and
    constraints have exact gradients (the torques are linear in the specified intensities)."""
    comp = [j for j in range(6) if j not in spec]
    m = st.theta.size
    t0, L = _linear_map(st, spec)

    def parts(x):
        w, alpha, gamma = x[0:3], x[3:6], x[6:9]
        sg, cg = np.sin(st.theta[:, None] + gamma), np.cos(st.theta[:, None] + gamma)
        wp = w + alpha * w * sg
        dwp = np.concatenate([(1 + alpha * sg)[:, :, None] * np.eye(3), (w * sg)[:, :, None] * np.eye(3),
                              (alpha * w * cg)[:, :, None] * np.eye(3)], axis=2)  # (m, 3, 9)
        t = t0 + np.einsum("mjk,mk->mj", L, wp)
        return t, np.einsum("mjk,mkp->mjp", L, dwp)  # dt/dx (m, 6, 9)

    scale = m * 100.0
    objective = lambda x: float(np.sum(parts(x)[0] ** 2)) / scale  # noqa: E731
    objective_jac = lambda x: 2.0 * np.einsum("mj,mjp->p", *parts(x)) / scale  # noqa: E731

    def same_sign(x):  # eq. (4-14): c = w2j(1) w2j(i) >= 0, held a hair above 0 so that no torque reaches it
        t, _ = parts(x)
        return (t[0, comp] * t[1:, comp]).T.ravel() / 100.0 - SAME_SIGN_FLOOR

    def same_sign_jac(x):
        t, d = parts(x)
        tc, dc = t[:, comp], d[:, comp, :]
        jac = dc[0][None, :, :] * tc[1:, :, None] + tc[0][None, :, None] * dc[1:]
        return jac.transpose(1, 0, 2).reshape(-1, 9) / 100.0

    best = None
    for x0 in x_starts:
        res = minimize(objective, x0, jac=objective_jac, method="SLSQP", bounds=_bounds(signs),
                       constraints=[{"type": "ineq", "fun": same_sign, "jac": same_sign_jac}],
                       options={"maxiter": 300, "ftol": 1e-12})
        t = parts(res.x)[0]
        feasible = bool(np.all(t[0, comp] * t[:, comp] > 0.0))
        of = float(np.sum(t**2)) / m
        if feasible and (best is None or of < best[0]):
            best = (of, res.x)
    return best


def _subsample(st: PathStatics, every: int) -> PathStatics:
    idx = np.unique(np.r_[np.arange(0, st.theta.size, every), st.theta.size - 1])
    fields = ("theta", "poses", "force_base", "tau", "ars", "reciprocal", "structure")
    return replace(st, **{f: getattr(st, f)[idx] for f in fields})


def mao_optimise(st: PathStatics, signs: Sequence[int], specified: Sequence[int] = BASE, starts: int = 3) -> dict:
    """Mao sec. 4.7-4.8 for one sign combination of the specified intensities (e.g. (+1, +1, -1)).

    Each start is first solved on every 4th point, then refined on all of them (a start that
    fails on the subset is dropped: it has fewer constraints than the whole path). Returns
    ``converged`` (a start met every constraint of eq. (4-14)), the parameters, OF / n_pts and
    the torques of the best start; ``converged`` False is Mao's "DNC"."""
    spec = list(specified)
    x_starts = _starts(signs, starts)
    if st.theta.size > 60:
        coarse = [x for x in (_slsqp(_subsample(st, 4), signs, spec, [x0]) for x0 in x_starts) if x is not None]
        x_starts = [x for _, x in coarse]  # a start that fails on the subset (fewer constraints) fails on all
    best = _slsqp(st, signs, spec, x_starts) if x_starts else None
    if best is None:
        return {"signs": list(signs), "converged": False, "specified": spec}
    sol = compensated(st, best[1], spec)
    return {"signs": list(signs), "converged": True, "specified": spec, "x": best[1].tolist(),
            "of_per_point": best[0], "mean_abs": math.sqrt(best[0] / 6.0), **sol}


def mao_all_combinations(st: PathStatics, specified: Sequence[int] | None = None, starts: int = 3,
                         combinations: Sequence[Sequence[int]] | None = None) -> dict:
    """The 2^3 sign combinations (Mao Tables 5.1-5.6), or the given ones, and the best converged one."""
    spec = list(choose_specified(st) if specified is None else specified)
    combos = list(itertools.product((1, -1), repeat=3)) if combinations is None else [tuple(c) for c in combinations]
    results = [mao_optimise(st, signs, spec, starts) for signs in combos]
    ok = [r for r in results if r["converged"]]
    return {"specified": spec, "combinations": results, "best": min(ok, key=lambda r: r["of_per_point"]) if ok else None}


def choose_specified(st: PathStatics) -> tuple[int, ...]:
    """The base joints specified, unless the compensating (second) joints' ARSs come near a pencil
    on the path; then Mao's swap of sec. 5.2.4 (w21, w12, w13 specified)."""
    for spec in (BASE, MAO_ARC_SWAP):
        comp = [j for j in range(6) if j not in spec]
        if min(parallel.conditioning(s[:, comp])[0] for s in st.ars) > 1e-3:
            return spec
    return BASE


def per_cycle_qp(st: PathStatics, senses: Sequence[int] | None = None, margin_nm: float = 0.02,
                 xi_max_nm: np.ndarray | None = None) -> dict | None:
    """The project's allocation at every point: min ||xi||^2, A xi = tau, s xi >= margin, |xi| <= xi_max."""
    import cvxpy as cp

    s = np.asarray(st.senses if senses is None else senses, dtype=float)
    ub = st.max_torque_nm if xi_max_nm is None else np.broadcast_to(np.asarray(xi_max_nm, dtype=float), (6,))
    m = st.theta.size
    X = cp.Variable((m, 6))
    cons = [cp.sum(cp.multiply(st.structure[:, r, :], X), axis=1) == st.tau[:, r] for r in range(3)]
    cons += [cp.multiply(np.broadcast_to(s, (m, 6)), X) >= margin_nm, cp.abs(X) <= np.broadcast_to(ub, (m, 6))]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(X)), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    xi = np.array([parallel._polish(a, t, x) for a, t, x in zip(st.structure, st.tau, X.value)])
    t = xi * st.gear_ratios
    return from_intensities(st, t / st.reciprocal) | {"senses": s.astype(int).tolist(), "margin_nm": margin_nm}


def summary(st: PathStatics, sol: dict) -> dict:
    """Per line: sign changes, peak |xi| (motor N m) and |t| (joint units), the least mesh torque on
    the side the line keeps (its preload margin; <= 0 where it reverses); OF / n_pts and residuals."""
    xi, t = sol["xi"], sol["t"]
    changes = parallel.sign_changes(xi)
    side = np.sign(np.sum(xi, axis=0))
    return {
        "sign_changes": changes.tolist(),
        "peak_motor_nm": np.max(np.abs(xi), axis=0).tolist(),
        "peak_joint": np.max(np.abs(t), axis=0).tolist(),
        "least_preload_nm": np.min(side * xi, axis=0).tolist(),
        "of_per_point": float(np.sum(t**2)) / t.shape[0],
        "residual_model": sol["residual_model"],
        "residual_screws": sol["residual_screws"],
    }


def compare(mech, path: str, n_points: int = parallel_paths.N_POINTS, starts: int = 3, margin_nm: float = 0.02,
            combinations: Sequence[Sequence[int]] | None = None) -> dict:
    """All five solutions on one path, with their summaries (the table of ``hil design mao``)."""
    st = path_statics(mech, path, n_points)
    mao = mao_all_combinations(st, starts=starts, combinations=combinations)
    qp = per_cycle_qp(st, margin_nm=margin_nm)
    sols = {"base_only": nonredundant(st, BASE), "second_only": nonredundant(st, (3, 4, 5)),
            "pseudo_inverse": pseudo_inverse(st)}
    if mao["best"] is not None:
        sols["mao_optimised"] = mao["best"]
    if qp is not None:
        sols["per_cycle_qp"] = qp
    table = {
        "combination": ["".join("+" if s > 0 else "-" for s in r["signs"]) for r in mao["combinations"]],
        "of_per_point": [r.get("of_per_point") for r in mao["combinations"]],
        "mean_abs": [r.get("mean_abs") for r in mao["combinations"]],
    }
    return {"statics": st, "solutions": sols, "summaries": {k: summary(st, v) for k, v in sols.items()},
            "mao_table": table, "specified": mao["specified"], "printed_code": printed_particular_residual(st),
            "qp_feasible": qp is not None}
