"""Time-optimal timing of a platform path under the unidirectional (sign) constraints.

A geometric path q(s), s in [0, 1] (``mechanism.parallel_paths``), timed by s(t). With
x = s'^2 and u = s'' the motion is q' = q_s s', q'' = q_s u + q_ss x, and everything
the drives must do is affine in (u, x) at each s:

* the wrench they produce, tau = M_r(q) (q_s u + q_ss x) + c_r(q, q_s) x + tau_load(s)
  (reflected inertia and rotor Coriolis terms, quadratic in the speed, so linear in x);
* each motor's rotor share, J_m phi'' with phi'' = A^T q_s u + (A^T q_ss + (dA/ds)^T q_s) x,
  plus its friction (bounded by its value at the speed limit);
* each motor's speed, |A^T q_s| sqrt(x) <= the speed limit: an upper bound on x.

A timing is admissible when at every s some drive torques xi exist with A xi = tau and,
for every healthy line of the sign pattern S, s_i xi_i >= margin (the drive's window),
s_i (xi_i - rotor share) >= margin (the mesh stays on its preload flank), and
s_i xi_i <= headroom * max torque (the rest is for feedback). The drive torques are extra
variables, so the admissible (u, x) set at one s is the projection of a polytope: it is
computed as a convex polygon inside it (support points of the polytope in 32 directions,
all grid points in one sparse LP), and TOPP-RA (``toppra``: the controllable sets backward,
then the greedy forward pass) finds the fastest s(t) within those polygons. The polygons
are inner approximations, so the result is conservative; :func:`check_timing` verifies
the timing on the exact constraints (one LP with the drive torques).

A pattern is chosen among those feasible on the path at rest (the fastest timing wins).
``speed_factor`` f < 1 scales s' by f (the time by 1 / f): (u, x) -> f^2 (u, x) stays
admissible, since the set is convex and holds (0, 0) -- margin left for feedback.
"""
from __future__ import annotations

import bisect
import itertools
import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from redundant_hil.mechanism import parallel_paths

# A motor speed limit when the machine file gives none: 3000 rpm, a common servo rating.
DEFAULT_MAX_MOTOR_SPEED_RAD_S = 3000.0 * 2.0 * math.pi / 60.0
GRID_POINTS = 151  # grid points of the path for the reachability analysis
DIRECTIONS = 16  # support directions of each admissible (u, x) polygon
# Half-width of the triangular average that makes the time-optimal s'' continuous
# (TimedPath.smoothed); the pass grows by twice this.
SMOOTHING_S = 0.05
U_BOUND = 1.0e3  # |s''| bound (1/s^2) that keeps the LPs bounded; far above any admissible value


class TimingError(ValueError):
    """No admissible timing (no sign pattern holds the margins on the path at rest), or a bad input."""


@dataclass(frozen=True)
class TimingLimits:
    preload_margin_nm: float
    headroom: float = 0.7  # fraction of max torque the plan may use (SupervisorConfig.pattern_headroom)
    max_motor_speed_rad_s: float = DEFAULT_MAX_MOTOR_SPEED_RAD_S
    cut_force_n: float = 0.0  # a planned cutting force tangent to the path (Mao: 100 N)


@dataclass(frozen=True)
class PathCoefficients:
    """The affine coefficients of the constraints at each grid point (see the module doc)."""

    s: np.ndarray  # (N,)
    a: np.ndarray  # (N, n, k) structure matrices
    tau_u: np.ndarray  # (N, n): tau = tau_u u + tau_x x + tau_0
    tau_x: np.ndarray
    tau_0: np.ndarray
    rotor_u: np.ndarray  # (N, k): rotor inertia share = rotor_u u + rotor_x x
    rotor_x: np.ndarray
    friction_nm: np.ndarray  # (k,) friction bound at the speed limit
    x_max: np.ndarray  # (N,) speed limit on x = s'^2
    pose: np.ndarray  # (N, n)


def path_coefficients(model, path: str, limits: TimingLimits, n_points: int = GRID_POINTS) -> PathCoefficients:
    """Sample ``path`` at ``n_points`` and build the constraint coefficients with ``model``
    (the supervisor's copy of the machine)."""
    s_grid = np.linspace(0.0, 1.0, n_points)
    jm = model.rotor_inertias_kgm2
    rows = []
    for s in s_grid:
        p = parallel_paths.point(path, s)
        q, q_s, q_ss = p.pose, p.dpose_ds, p.d2pose_ds2
        a, m, bias = model.reflected_model(q, q_s)  # bias at unit path speed: its x coefficient
        phid, phidd = model.motor_rates(q, q_s, q_ss)  # A^T q_s; the x coefficient of phi''
        speed = np.max(np.abs(phid))
        load = p.tau * (limits.cut_force_n / parallel_paths.CUT_FORCE_N)
        rows.append((a, m @ q_s, m @ q_ss + bias, load, jm * phid, jm * phidd,
                     (limits.max_motor_speed_rad_s / speed) ** 2 if speed > 0 else math.inf, q))
    a, tu, tx, t0, ru, rx, xm, pose = (np.array(c) for c in zip(*rows))
    friction = model.array("viscous_friction_nms_per_rad") * limits.max_motor_speed_rad_s + model.array("coulomb_friction_nm")
    return PathCoefficients(s_grid, a, tu, tx, t0, ru, rx, friction, np.minimum(xm, 1.0e6), pose)


def _polytope(c: PathCoefficients, senses: np.ndarray, lines: np.ndarray, limits: TimingLimits, max_torque: np.ndarray):
    """The constraints of every grid point in the variables (u, x, xi_lines) per point, as
    sparse (A_ub, b_ub, A_eq, b_eq, bounds) of one LP; 2 + len(lines) variables per point."""
    from scipy.sparse import block_diag, csr_matrix

    n_pts, n, _ = c.a.shape
    k = lines.size
    sv = senses.astype(float)
    eq_blocks, ub_blocks, b_eq, b_ub, bounds = [], [], [], [], []
    m = limits.preload_margin_nm
    for p in range(n_pts):
        # A xi - tau_u u - tau_x x = tau_0
        eq_blocks.append(csr_matrix(np.hstack([-c.tau_u[p][:, None], -c.tau_x[p][:, None], c.a[p][:, lines]])))
        b_eq.append(c.tau_0[p])
        # mesh: -s xi + s ru u + s rx x <= -(m + friction); drive: -s xi <= -m; s xi <= h xi_max
        ru, rx = c.rotor_u[p][lines], c.rotor_x[p][lines]
        mesh = np.hstack([(sv * ru)[:, None], (sv * rx)[:, None], -np.diag(sv)])
        drive = np.hstack([np.zeros((k, 2)), -np.diag(sv)])
        top = np.hstack([np.zeros((k, 2)), np.diag(sv)])
        ub_blocks.append(csr_matrix(np.vstack([mesh, drive, top])))
        b_ub.append(np.r_[-(m + c.friction_nm[lines]), np.full(k, -m), limits.headroom * max_torque[lines]])
        bounds += [(-U_BOUND, U_BOUND), (0.0, float(c.x_max[p]))] + [(-float(x), float(x)) for x in max_torque[lines]]
    return block_diag(ub_blocks, "csr"), np.concatenate(b_ub), block_diag(eq_blocks, "csr"), np.concatenate(b_eq), bounds


def _support_points(c, senses, lines, limits, max_torque, directions: np.ndarray) -> np.ndarray | None:
    """For every grid point p and direction d_{p,j} (shape (N, J, 2)), the point of the
    admissible (u, x) set farthest along it: (N, J, 2). One LP: the copies are independent.
    None when some grid point has no admissible (u, x) at all."""
    from scipy.optimize import linprog
    from scipy.sparse import block_diag

    a_ub, b_ub, a_eq, b_eq, bounds = _polytope(c, senses, lines, limits, max_torque)
    n_pts, n_dir = directions.shape[:2]
    nv = a_ub.shape[1] // n_pts
    # J copies of the whole polytope; the objective of copy j at point p is -d_{p,j} . (u, x).
    cost = np.zeros((n_dir, n_pts, nv))
    cost[:, :, 0] = -directions[:, :, 0].T
    cost[:, :, 1] = -directions[:, :, 1].T
    res = linprog(cost.ravel(), A_ub=block_diag([a_ub] * n_dir, "csr"), b_ub=np.tile(b_ub, n_dir),
                  A_eq=block_diag([a_eq] * n_dir, "csr"), b_eq=np.tile(b_eq, n_dir), bounds=bounds * n_dir, method="highs-ds")
    if res.status != 0:
        return None
    x = res.x.reshape(n_dir, n_pts, nv)[:, :, :2]
    return np.transpose(x, (1, 0, 2))


def _polygon_constraints(points: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes n . (u, x) <= g of the convex hull of support points that come in
    counter-clockwise order of their directions; (DIRECTIONS, 2) normals, padded with 0 <= 1."""
    normals = np.zeros((len(points), 2))
    offsets = np.ones(len(points))
    pts = points / scale
    distinct = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - distinct[-1]) > 1e-9 and np.linalg.norm(p - distinct[0]) > 1e-9:
            distinct.append(p)
    if len(distinct) < 3:
        return normals, offsets  # degenerate: handled by the x bound (only rest is admissible)
    for j, (p, q) in enumerate(zip(distinct, distinct[1:] + distinct[:1])):
        nrm = np.array([q[1] - p[1], p[0] - q[0]])  # outward normal of a ccw edge
        nrm /= np.linalg.norm(nrm)
        normals[j] = nrm / scale
        offsets[j] = nrm @ p
    return normals, offsets


def admissible_box(c: PathCoefficients, senses, lines, limits: TimingLimits, max_torque) -> np.ndarray | None:
    """Per grid point the extreme admissible points along +u, -u, +x, -x: (N, 4, 2); None
    when the pattern is infeasible somewhere. Column (2, 1) is the maximum x (the
    maximum velocity curve)."""
    axes = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    return _support_points(c, np.asarray(senses, int), np.asarray(lines, int), limits, max_torque,
                           np.broadcast_to(axes, (c.s.size, 4, 2)))


def admissible_polygons(c: PathCoefficients, senses, lines, limits: TimingLimits, max_torque,
                        box: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Per grid point the half-planes (normals (N, J, 2), offsets (N, J)) of a convex
    polygon inside the admissible (u, x) set; None when the pattern is infeasible somewhere.
    ``box``: :func:`admissible_box`, when the caller has it."""
    senses, lines = np.asarray(senses, int), np.asarray(lines, int)
    box = admissible_box(c, senses, lines, limits, max_torque) if box is None else box
    if box is None:
        return None
    span = np.stack([box[:, 0, 0] - box[:, 1, 0], box[:, 2, 1] - box[:, 3, 1]], axis=1)
    span = np.maximum(span, 1e-9)
    theta = np.linspace(0.0, 2.0 * math.pi, DIRECTIONS, endpoint=False)
    unit = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    directions = unit[None, :, :] / span[:, None, :]  # directions in the box-scaled plane
    pts = _support_points(c, senses, lines, limits, max_torque, directions)
    if pts is None:
        return None
    normals, offsets = zip(*(_polygon_constraints(pts[p], span[p]) for p in range(c.s.size)))
    return np.array(normals), np.array(offsets)


def duration_bound_s(c: PathCoefficients, box: np.ndarray) -> float:
    """A lower bound on any admissible pass: the time along the maximum velocity curve."""
    sd = np.sqrt(np.maximum(box[:, 2, 1], 0.0))
    return float(np.sum(2.0 * np.diff(c.s) / np.maximum(sd[:-1] + sd[1:], 1e-12)))


class _PolygonConstraint:
    """The polygons as a toppra canonical linear constraint a u + b x + c <= 0."""

    def __new__(cls, normals: np.ndarray, offsets: np.ndarray, x_max: np.ndarray):
        from toppra.constraint import DiscretizationType, LinearConstraint
        from toppra.constraint.linear_constraint import canlinear_colloc_to_interpolate

        class Polygons(LinearConstraint):
            def __init__(self):
                super().__init__()
                self.identical = True
                # Both ends of each segment: (u_i, x_i) at s_i and (u_i, x_i + 2 ds u_i) at s_i+1,
                # since s'' = u_i holds over the whole segment.
                self.discretization_type = DiscretizationType.Interpolation

            def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
                j = normals.shape[1]
                xbound = np.column_stack([np.zeros(x_max.size), x_max])
                a, b, c, f, g = canlinear_colloc_to_interpolate(normals[:, :, 0], normals[:, :, 1], -offsets, np.eye(j),
                                                                np.zeros(j), None, None, gridpoints, identical=True)[:5]
                return a, b, c, f, g, None, xbound

        return Polygons()


def _toppra_path(path: str):
    from toppra.interpolator import AbstractGeometricPath

    class PlatformPath(AbstractGeometricPath):
        def __call__(self, ss, order=0):
            ss = np.atleast_1d(np.asarray(ss, float))
            attr = ("pose", "dpose_ds", "d2pose_ds2")[order]
            return np.array([getattr(parallel_paths.point(path, s), attr) for s in ss])

        @property
        def dof(self):
            return 3

        @property
        def path_interval(self):
            return np.array([0.0, 1.0])

    return PlatformPath()


def fastest_profile(c: PathCoefficients, senses, lines, limits: TimingLimits, max_torque,
                    box: np.ndarray | None = None) -> np.ndarray | None:
    """Path speeds s' at the grid points (0 at both ends) of the fastest admissible timing
    for one sign pattern, or None when the pattern admits none."""
    import toppra.algorithm

    # toppra notes at WARNING each retry it makes on a grid point just infeasible (the speed
    # cut by 0.1 %, then solved): its own business. A timing it cannot find comes back as
    # None, which the caller reports with the cause.
    logging.getLogger("toppra").setLevel(logging.ERROR)
    poly = admissible_polygons(c, senses, lines, limits, max_torque, box)
    if poly is None:
        return None
    algo = toppra.algorithm.TOPPRA([_PolygonConstraint(*poly, c.x_max)], _toppra_path("circle"), gridpoints=c.s,
                                   solver_wrapper="seidel")
    sd = algo.compute_parameterization(0.0, 0.0)[1]
    if sd is None or not np.all(np.isfinite(sd)):
        return None
    return np.sqrt(np.maximum(sd * sd, 0.0)) if sd.ndim == 1 else None


def static_patterns(c: PathCoefficients, lines, limits: TimingLimits, max_torque) -> list[tuple[int, ...]]:
    """The sign patterns of ``lines`` that hold every margin on the path at rest (u = x = 0)."""
    from redundant_hil.mechanism.parallel import pattern_margin

    lines = np.asarray(lines, int)
    a = [ap[:, lines] for ap in c.a]
    out = []
    for senses in itertools.product((1, -1), repeat=lines.size):
        sv = np.asarray(senses, float)
        d = c.friction_nm[lines]  # the mesh margin at rest: friction bound (no rotor inertia share)
        shifted = [t - ap @ (sv * d) for ap, t in zip(a, c.tau_0)]
        if pattern_margin(a, shifted, sv, limits.headroom * max_torque[lines] - d) >= limits.preload_margin_nm:
            out.append(senses)
    return out


@dataclass(frozen=True)
class TimedPath:
    """One pass along a platform path with the timing s(t) given by path speeds at grid
    points; constant s'' between them (exact: s'^2 is linear in s there). Starts at
    ``start_s``; same interface as ``control.CuttingPath``."""

    path: str
    s_grid: tuple[float, ...]
    sd: tuple[float, ...]
    start_s: float = 0.0
    senses: tuple[int, ...] | None = None  # the pattern the timing was made for
    label: str = "time_optimal"

    def __post_init__(self) -> None:
        s, sd = np.asarray(self.s_grid), np.asarray(self.sd)
        if s.size < 2 or s.size != sd.size or np.any(np.diff(s) <= 0) or np.any(sd < 0):
            raise TimingError("TimedPath: s_grid must increase, with one path speed >= 0 per grid point")
        if np.any((sd[:-1] + sd[1:]) <= 0):
            raise TimingError("TimedPath: the path speed may not be zero at two neighbouring grid points")
        dt = 2.0 * np.diff(s) / (sd[:-1] + sd[1:])
        object.__setattr__(self, "_t", np.r_[0.0, np.cumsum(dt)])
        object.__setattr__(self, "_u", (sd[1:] ** 2 - sd[:-1] ** 2) / (2.0 * np.diff(s)))

    @property
    def duration_s(self) -> float:
        return float(self._t[-1])

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def scaled(self, speed_factor: float) -> "TimedPath":
        """The same timing with every path speed times ``speed_factor`` (duration / factor)."""
        if not 0.0 < speed_factor <= 1.0:
            raise TimingError(f"speed_factor = {speed_factor}: expected 0 < factor <= 1")
        return TimedPath(self.path, self.s_grid, tuple(float(v) * speed_factor for v in self.sd), self.start_s, self.senses, self.label)

    def smoothed(self, window_s: float, step_s: float = 1.0e-3) -> "TimedPath":
        """This timing with s(t) averaged over a triangular window of half-width
        ``window_s`` (two moving averages): s'' becomes continuous (the time-optimal s''
        jumps between its bounds, and each jump is a step of every drive's torque), the
        pass longer by 2 ``window_s``, still from rest to rest. Not admissible by
        construction: :func:`check_smoothed` verifies it."""
        n_pad = int(math.ceil(2 * window_s / step_s)) + 1
        t = np.arange(-n_pad, int(math.ceil(self.duration_s / step_s)) + n_pad + 1) * step_s + self.start_s
        s = np.array([self.path_state(ti)[0] for ti in t])
        box = np.ones(max(int(round(window_s / step_s)), 1))
        kernel = np.convolve(box, box)
        kernel /= kernel.sum()
        smooth = np.convolve(s, kernel, mode="same")
        rate = np.gradient(smooth, step_s)
        inside = np.flatnonzero((smooth > 1e-12) & (smooth < 1 - 1e-12))
        smooth = np.r_[0.0, smooth[inside], 1.0]
        sd = np.r_[0.0, np.maximum(rate[inside], 1e-9), 0.0]
        keep = np.r_[True, np.diff(smooth) > 1e-12]  # a strictly increasing grid
        smooth, sd = smooth[keep], sd[keep]
        return TimedPath(self.path, tuple(smooth.tolist()), tuple(sd.tolist()), self.start_s, self.senses, self.label + " smoothed")

    def path_state(self, t_s: float) -> tuple[float, float, float]:
        """(s, s', s'') at time t_s."""
        t = t_s - self.start_s
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        if t >= self._t[-1]:
            return 1.0, 0.0, 0.0
        i = min(bisect.bisect_right(self._t, t) - 1, len(self._u) - 1)
        tau = t - self._t[i]
        u = float(self._u[i])
        sd0 = self.sd[i]
        return self.s_grid[i] + sd0 * tau + 0.5 * u * tau * tau, sd0 + u * tau, u

    def sample(self, t_s: float):
        s, sd, sdd = self.path_state(t_s)
        p = parallel_paths.point(self.path, s)
        return p.pose, p.dpose_ds * sd, p.d2pose_ds2 * sd * sd + p.dpose_ds * sdd

    def process_wrench(self, t_s: float, force_n: float) -> np.ndarray:
        """As ``CuttingPath.process_wrench``, at the planned point s(t)."""
        return parallel_paths.point(self.path, self.path_state(t_s)[0]).tau * (force_n / parallel_paths.CUT_FORCE_N)


@dataclass(frozen=True)
class TimingResult:
    trajectory: TimedPath  # the fastest timing (speed factor 1)
    senses: tuple[int, ...]  # of all k lines (failed ones 0)
    durations_s: dict  # pattern label -> its fastest pass (s), for the patterns timed (the others' bound was slower)
    margin_nm: float  # exact check of the fastest timing (check_timing)


def check_timing(c: PathCoefficients, sd: np.ndarray, senses, lines, limits: TimingLimits, max_torque) -> float:
    """Largest uniform slack (N m) of every sign, mesh and torque constraint of the
    timing with speeds ``sd`` at the grid points, on the exact constraints with the drive
    torques as variables (one LP, maximising the slack). >= 0: admissible; -inf: infeasible."""
    sd = np.asarray(sd, float)
    x = sd * sd
    u_seg = (x[1:] - x[:-1]) / (2.0 * np.diff(c.s))
    if np.any(x > c.x_max * (1 + 1e-9)):
        return -math.inf
    # s'' = u_i over segment i: check it at both of its ends.
    return min(_slack(c, np.r_[u_seg, u_seg[-1]], x, senses, lines, limits, max_torque),
               _slack(c, np.r_[u_seg[0], u_seg], x, senses, lines, limits, max_torque))


def _slack(c, u, x, senses, lines, limits, max_torque) -> float:
    """Largest uniform slack of the constraints with (u, x) fixed per grid point."""
    from scipy.optimize import linprog
    from scipy.sparse import csr_matrix, hstack

    a_ub, b_ub, a_eq, b_eq, bounds = _polytope(c, np.asarray(senses, int), np.asarray(lines, int), limits, max_torque)
    nv = a_ub.shape[1] // c.s.size
    fixed = np.zeros(a_ub.shape[1], bool)
    fixed[0::nv] = True
    fixed[1::nv] = True
    val = np.zeros(a_ub.shape[1])
    val[0::nv], val[1::nv] = u, x
    free = ~fixed
    a_ubf, a_eqf = a_ub[:, free], a_eq[:, free]
    b_ubf, b_eqf = b_ub - a_ub[:, fixed] @ val[fixed], b_eq - a_eq[:, fixed] @ val[fixed]
    # max t s.t. A_ub y + t <= b_ub
    a_t = hstack([a_ubf, csr_matrix(np.ones((a_ubf.shape[0], 1)))], "csr")
    a_e = hstack([a_eqf, csr_matrix((a_eqf.shape[0], 1))], "csr")
    bnds = [b for b, f in zip(bounds, free) if f] + [(None, None)]
    cost = np.zeros(a_t.shape[1])
    cost[-1] = -1.0
    res = linprog(cost, A_ub=a_t, b_ub=b_ubf, A_eq=a_e, b_eq=b_eqf, bounds=bnds, method="highs")
    return float(res.x[-1]) if res.status == 0 else -math.inf


def check_path_timing(c: PathCoefficients, trajectory: TimedPath, lines, limits: TimingLimits, max_torque) -> float:
    """:func:`check_timing` of any TimedPath (e.g. a smoothed one) at the grid points of
    ``c``: its s' and s'' interpolated there, the pattern ``trajectory.senses``."""
    s_t, sd_t = np.asarray(trajectory.s_grid), np.asarray(trajectory.sd)
    u_t = np.r_[trajectory._u, trajectory._u[-1]]
    sd, u = np.interp(c.s, s_t, sd_t), np.interp(c.s, s_t, u_t)
    senses = np.asarray(trajectory.senses, int)[np.asarray(lines, int)]
    if np.any(sd * sd > c.x_max * (1 + 1e-9)):
        return -math.inf
    return _slack(c, u, sd * sd, senses, lines, limits, max_torque)


def time_optimal(model, path: str, limits: TimingLimits, healthy: Sequence[bool] | None = None,
                 senses: Sequence[int] | None = None, n_points: int = GRID_POINTS) -> TimingResult:
    """The fastest admissible pass along ``path`` for ``model`` with the lines in
    ``healthy`` (default all), over the sign patterns feasible at rest (or the one given
    in ``senses``, k entries). Raises TimingError when none admits a timing."""
    if path not in parallel_paths.ALL_PATHS:
        raise TimingError(f"path = {path!r}: expected one of {', '.join(parallel_paths.ALL_PATHS)}")
    healthy = np.ones(model.k, bool) if healthy is None else np.asarray(healthy, bool)
    lines = np.flatnonzero(healthy)
    if lines.size <= model.n:
        raise TimingError(f"{lines.size} healthy lines for {model.n} joints: no preload (sign) pattern to time for")
    max_torque = model.array("max_torque_nm")
    c = path_coefficients(model, path, limits, n_points)
    if senses is not None:
        candidates = [tuple(int(v) for v in np.asarray(senses)[lines])]
    else:
        candidates = static_patterns(c, lines, limits, max_torque)
    best, durations = None, {}
    # The patterns in order of their bound on the pass (maximum velocity curve); a pattern
    # whose bound is no faster than the best timing found cannot win.
    boxes = [(cand, admissible_box(c, cand, lines, limits, max_torque)) for cand in candidates]
    ranked = sorted(((duration_bound_s(c, b), cand, b) for cand, b in boxes if b is not None), key=lambda r: r[0])
    for bound, cand, box in ranked:
        if best is not None and bound >= best[0].duration_s:
            break
        sd = fastest_profile(c, cand, lines, limits, max_torque, box)
        if sd is None or np.any((sd[:-1] + sd[1:]) <= 0):
            continue
        traj = TimedPath(path, tuple(c.s.tolist()), tuple(sd.tolist()), senses=cand)
        label = "".join("+" if v > 0 else "-" for v in cand)
        durations[label] = traj.duration_s
        if best is None or traj.duration_s < best[0].duration_s:
            best = (traj, cand, sd)
    if best is None:
        why = "no sign pattern holds the margins on the path at rest" if not candidates else \
            f"none of the {len(candidates)} patterns feasible at rest admits a timing"
        raise TimingError(f"no admissible timing of {path!r} with lines {lines.tolist()}: {why}")
    traj, cand, sd = best
    full = np.zeros(model.k, int)
    full[lines] = cand
    margin = check_timing(c, sd, cand, lines, limits, max_torque)
    return TimingResult(TimedPath(path, traj.s_grid, traj.sd, senses=tuple(full.tolist())), tuple(full.tolist()), durations, margin)


def quintic_unit_speeds(s_grid: np.ndarray) -> np.ndarray:
    """Path speeds s' at ``s_grid`` of the quintic rest-to-rest step of duration 1 s
    (``control.CuttingPath``'s timing): s' / T for a pass of T seconds."""
    w = np.linspace(0.0, 1.0, 20001)
    s_of_w = w**3 * (10 - 15 * w + 6 * w * w)
    w_at = np.interp(s_grid, s_of_w, w)
    return 30.0 * w_at**2 * (1.0 - w_at) ** 2


def uniform_scaling_duration(model, path: str, limits: TimingLimits, senses, unit_speeds: np.ndarray,
                             durations_s: Sequence[float], n_points: int = GRID_POINTS) -> float | None:
    """Brute force over uniform time scalings of one timing: the shortest pass ``T`` of
    ``durations_s`` for which the path speeds ``unit_speeds / T`` at the grid points (a
    timing of 1 s, e.g. :func:`quintic_unit_speeds` or a TimedPath's speeds times its
    duration) are admissible with the pattern ``senses`` (of all lines; 0 = failed line),
    on the exact constraints (:func:`check_timing`); None when none is."""
    lines = np.flatnonzero(np.asarray(senses) != 0)
    c = path_coefficients(model, path, limits, n_points)
    max_torque = model.array("max_torque_nm")
    cand = np.asarray(senses, int)[lines]
    for T in sorted(durations_s):
        if check_timing(c, np.asarray(unit_speeds, float) / T, cand, lines, limits, max_torque) >= 0.0:
            return T
    return None


def resolve_timing(trajectory, model, preload_margin_nm: float, headroom: float = 0.7, cut_force_n: float = 0.0):
    """A ``control.CuttingPath`` of timing "time_optimal" becomes its fastest admissible
    :class:`TimedPath` for ``model`` (all lines healthy) times its speed factor; any other
    trajectory is returned as it is."""
    if getattr(trajectory, "timing", None) != "time_optimal":
        return trajectory
    limits = TimingLimits(preload_margin_nm=preload_margin_nm, headroom=headroom, cut_force_n=cut_force_n)
    best = _cached_time_optimal(model, trajectory.path, limits)
    t = best.trajectory.smoothed(SMOOTHING_S).scaled(trajectory.speed_factor)
    return TimedPath(t.path, t.s_grid, t.sd, trajectory.start_s, best.senses, f"time_optimal x{trajectory.speed_factor:g}")


_TIMINGS: dict = {}


def _cached_time_optimal(model, path: str, limits: TimingLimits) -> TimingResult:
    """:func:`time_optimal`, once per (model, path, limits) in a process (mechanisms are
    immutable data; a campaign loads the same scenario many times)."""
    key = (repr(model), path, limits)
    if key not in _TIMINGS:
        _TIMINGS[key] = time_optimal(model, path, limits)
    return _TIMINGS[key]


@dataclass(frozen=True)
class SlowedDown:
    """``base`` re-timed from ``from_s`` on (trajectory clock): its clock sigma(t) runs at
    rate 1 until then, then changes to ``rate`` over ``ramp_s`` (quintic blend, so the
    reference stays smooth) and keeps it. q(t) = base(sigma(t)),
    q' = base'(sigma) sigma', q'' = base''(sigma) sigma'^2 + base'(sigma) sigma''."""

    base: object
    from_s: float
    rate: float
    ramp_s: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 < self.rate <= 1.0 or self.ramp_s <= 0.0:
            raise ValueError(f"SlowedDown: rate = {self.rate}, ramp_s = {self.ramp_s}: expected 0 < rate <= 1, ramp_s > 0")

    def clock(self, t_s: float) -> tuple[float, float, float]:
        """(sigma, sigma', sigma'') at t_s."""
        t0, r, T = self.from_s, self.rate, self.ramp_s
        if t_s <= t0:
            return t_s, 1.0, 0.0
        w = min((t_s - t0) / T, 1.0)
        e = w**3 * (10 - 15 * w + 6 * w * w)
        integral = T * (2.5 * w**4 - 3 * w**5 + w**6) + max(t_s - t0 - T, 0.0)
        de = 30 * w * w * (1 - w) ** 2 / T if w < 1.0 else 0.0
        return t0 + (t_s - t0) + (r - 1.0) * integral, 1.0 + (r - 1.0) * e, (r - 1.0) * de

    def time_at(self, sigma: float) -> float:
        """The time t at which sigma(t) = ``sigma`` (sigma is increasing)."""
        if sigma <= self.from_s:
            return sigma
        lo, hi = self.from_s, self.from_s + self.ramp_s + (sigma - self.from_s) / self.rate + 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.clock(mid)[0] < sigma else (lo, mid)
        return 0.5 * (lo + hi)

    @property
    def end_s(self):
        end = getattr(self.base, "end_s", None)
        return None if end is None else self.time_at(end)

    def sample(self, t_s: float):
        sigma, rate, accel = self.clock(t_s)
        q, qd, qdd = self.base.sample(sigma)
        return q, qd * rate, qdd * rate * rate + qd * accel

    def process_wrench(self, t_s: float, force_n: float) -> np.ndarray:
        return self.base.process_wrench(self.clock(t_s)[0], force_n)
