"""Tests of supervisor.allocation: fast path vs the cvxpy reference, exactness,
degraded mode, bad input.  No timing assertions (see benchmark_allocation)."""
import dataclasses
import itertools

import numpy as np
import pytest

from redundant_hil.supervisor.allocation import (
    STATUS_NOT_ALLOCATABLE,
    STATUS_OK,
    STATUS_SATURATED,
    AllocationError,
    AllocationResult,
    TorqueAllocator,
    benchmark_allocation,
    null_space_vector,
)

ARM = np.array([[40.96, -40.96, 0.0], [5.12, 0.0, -24.0]])
TWIN = np.array([[-3.0, -3.0]])
WRIST = np.array([[-16.0, 16.0, 16.0, -16.0], [0.0, -24.0, 12.0, 12.0],
                  [0.0, 0.0, 18.0, -18.0]])

RTOL = 1e-6


def random_3x6(rng):
    """Random 3x6 structure matrix with a strictly positive null direction
    (so that all-positive unidirectional drives can be preloaded)."""
    while True:
        A = rng.normal(size=(3, 6))
        # make the all-ones-ish vector lie in the null space: fix the last column
        v = rng.uniform(0.5, 1.5, size=6)
        A[:, 5] = -(A[:, :5] @ v[:5]) / v[5]
        sv = np.linalg.svd(A, compute_uv=False)
        if sv[-1] / sv[0] > 0.05:
            return A * 10.0


def make(A, sense, preload=0.05, max_torque=1.0, **kw):
    n, k = A.shape
    return TorqueAllocator(n, k, sense, preload, max_torque, **kw)


def assert_exact(al, r, A, tau, **box_kw):
    """Box (hence sign) satisfied exactly; result self-consistent."""
    lo, hi = al.box(**box_kw)
    assert isinstance(r, AllocationResult)
    assert np.all(r.xi >= lo) and np.all(r.xi <= hi), (r.xi, lo, hi)
    s = al.sense if box_kw.get("sense") is None else np.asarray(box_kw["sense"])
    healthy = box_kw.get("healthy")
    h = np.ones(al.k, bool) if healthy is None else np.asarray(healthy, bool)
    uni = (s != 0) & h
    assert np.all(s[uni] * r.xi[uni] >= al.preload[uni]), "wrong sign / preload lost"
    np.testing.assert_allclose(r.unallocated, tau - A @ r.xi, rtol=0, atol=1e-12 * (1 + np.abs(tau).max()))
    assert r.residual_norm == pytest.approx(np.linalg.norm(r.unallocated), rel=1e-12, abs=1e-300)
    if r.feasible:
        assert r.status == STATUS_OK
        assert r.residual_norm <= 1e-8 * (1 + np.abs(tau).max())
    else:
        assert r.status in (STATUS_SATURATED, STATUS_NOT_ALLOCATABLE)


def cross_check(al, A, tau, **kw):
    """Fast path (auto and forced active set) against the cvxpy reference."""
    ref = al.solve_reference(tau, A, **kw)
    scale = 1.0 + np.abs(ref.xi).max()
    box_kw = {key: kw[key] for key in ("xi_prev", "healthy", "sense") if key in kw}
    for method in ("auto", "active_set"):
        r = al.solve(tau, A, method=method, **kw)
        assert_exact(al, r, A, tau, **box_kw)
        diff = np.abs(r.xi - ref.xi).max() / scale
        assert diff <= RTOL, (method, tau, r.xi, ref.xi, diff)
        # unallocated torque agrees as well (relative to the demand size)
        tscale = 1.0 + np.abs(tau).max() + np.abs(A).max()
        assert np.abs(r.unallocated - ref.unallocated).max() <= 10 * RTOL * tscale
    return r, ref


MECHS = {
    "arm": (ARM, [1, 1, 1]),
    "twin": (TWIN, [1, -1]),
    "wrist": (WRIST, [1, 1, 1, 1]),
}


def random_demands(A, lo, hi, rng, count, spread=3.0):
    centre = A @ (0.5 * (lo + hi))
    out = []
    for i in range(count):
        tau = A @ rng.uniform(lo, hi)
        if i % 2:
            tau = centre + rng.uniform(1.2, spread) * (tau - centre)
        out.append(tau)
    return out


# ---------------------------------------------------------------- basics

def test_null_space_vector_conventions():
    mu = null_space_vector(ARM)
    np.testing.assert_allclose(mu, np.array([75, 75, 16]) / np.linalg.norm([75, 75, 16]),
                               rtol=1e-12)
    np.testing.assert_allclose(null_space_vector(WRIST), 0.5 * np.ones(4), rtol=1e-12)
    np.testing.assert_allclose(null_space_vector(TWIN), [1 / np.sqrt(2), -1 / np.sqrt(2)])
    # with senses: sum(s * mu) > 0
    mu = null_space_vector(TWIN, sense=[-1, 1])
    assert (np.array([-1, 1]) @ mu) > 0
    np.testing.assert_allclose(ARM @ null_space_vector(ARM), 0, atol=1e-12)
    # Chang & Tsai eq. (16) before the axis flip: [75, -75, 16]
    mu16 = null_space_vector([[40.96, 40.96, 0], [5.12, 0, -24]])
    np.testing.assert_allclose(mu16 * np.linalg.norm([75, 75, 16]), [75, -75, 16], rtol=1e-12)
    with pytest.raises(ValueError, match="A"):
        null_space_vector(np.ones((2, 2)))
    with pytest.raises(ValueError, match="rank"):
        null_space_vector([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])


def test_reference_is_dpp():
    al = make(WRIST, [1, 1, 1, 1])
    main, resid = al.reference_problems
    assert main.is_dpp() and resid.is_dpp()
    assert len(main.parameters()) == 6


def test_closed_form_matches_paper_structure():
    """xi = A+ tau + lambda mu with the preload point as reference."""
    al = make(ARM, [1, 1, 1], preload=0.05, rho=0.0)
    tau = np.array([10.0, -3.0])
    r = al.solve(tau, ARM)
    assert r.method == "closed_form" and r.feasible
    part = np.linalg.pinv(ARM) @ tau
    mu = null_space_vector(ARM)
    lam = (r.xi - part) @ mu
    np.testing.assert_allclose(r.xi, part + lam * mu, atol=1e-12)
    # minimal preload: the smallest drive sits exactly on its margin
    assert np.min(r.xi) == 0.05
    assert any(b[2] == "sign" for b in r.binding)


@pytest.mark.parametrize("name", sorted(MECHS))
def test_random_feasible_and_infeasible_vs_reference(name):
    A, sense = MECHS[name]
    al = make(A, sense, preload=0.05, max_torque=1.0)
    lo, hi = al.box()
    rng = np.random.default_rng(1)
    n_feas = n_inf = 0
    for tau in random_demands(A, lo, hi, rng, 40):
        r, ref = cross_check(al, A, tau)
        n_feas += r.feasible
        n_inf += not r.feasible
        if not r.feasible:
            assert r.status == STATUS_SATURATED and r.binding
    assert n_feas >= 10 and n_inf >= 5


def test_random_3x6_vs_reference():
    rng = np.random.default_rng(2)
    for trial in range(4):
        A = random_3x6(rng)
        sense = [1] * 6
        al = make(A, sense, preload=rng.uniform(0.0, 0.1, 6),
                  max_torque=rng.uniform(0.8, 2.0, 6), weights=rng.uniform(0.5, 2, 6))
        lo, hi = al.box()
        for tau in random_demands(A, lo, hi, rng, 12):
            cross_check(al, A, tau)
        # also with mixed senses (no preload direction needed for the check)
        al2 = make(A, [1, -1, 1, 0, -1, 1], preload=0.02)
        lo2, hi2 = al2.box()
        for tau in random_demands(A, lo2, hi2, rng, 6):
            cross_check(al2, A, tau)


# ------------------------------------------------- adversarial demands

@pytest.mark.parametrize("name", ["arm", "wrist", "twin", "rrr"])
def test_vertices_and_edges_of_the_domain(name):
    rng = np.random.default_rng(3)
    if name == "rrr":
        A, sense = random_3x6(rng), [1] * 6
    else:
        A, sense = MECHS[name]
    al = make(A, sense, preload=0.1, max_torque=1.0)
    lo, hi = al.box()
    k = A.shape[1]
    verts = list(itertools.product(*zip(lo, hi)))
    rng.shuffle(verts)
    for v in verts[:12]:
        v = np.array(v)
        tau = A @ v
        r, _ = cross_check(al, A, tau)
        assert r.residual_norm <= 1e-9 * (1 + np.abs(tau).max())
        # on an edge: one drive free in its range
        e = v.copy()
        j = rng.integers(k)
        e[j] = rng.uniform(lo[j], hi[j])
        cross_check(al, A, A @ e)
        # just outside the vertex
        cross_check(al, A, tau * (1 + 1e-3) + 1e-3)


def test_near_singular_A():
    al = make(ARM, [1, 1, 1], preload=0.05)
    A = ARM.copy()
    A[1] = A[0] / 8 + np.array([1e-3, -1e-3, 2e-3])  # rows almost parallel
    rng = np.random.default_rng(4)
    lo, hi = al.box()
    for tau in random_demands(A, lo, hi, rng, 10):
        r, _ = cross_check(al, A, tau)
        assert 0 < r.sigma_min_ratio < 1e-3
    # exactly singular: not allocatable, a clear status, no blow-up
    A[1] = A[0] / 8
    for method in ("auto", "active_set"):
        r = al.solve([1.0, 0.1], A, method=method)
        assert r.status == STATUS_NOT_ALLOCATABLE and not r.feasible
        assert r.sigma_min_ratio < 1e-6
        assert np.all(r.xi >= lo) and np.all(r.xi <= hi)


def test_tight_rate_limits_vs_reference():
    rng = np.random.default_rng(5)
    for A, sense in [MECHS["arm"], MECHS["wrist"], (random_3x6(rng), [1] * 6)]:
        al = make(A, sense, preload=0.05, max_torque=1.0, rate_nm_per_s=50.0,
                  period_s=0.001)  # 0.05 Nm per cycle
        lo, hi = al.box()
        for _ in range(10):
            prev = rng.uniform(lo, hi)
            tau = A @ np.clip(prev + rng.normal(scale=0.05, size=A.shape[1]), lo, hi)
            r, ref = cross_check(al, A, tau, xi_prev=prev)
            assert np.all(np.abs(r.xi - prev) <= 0.05 + 1e-15)
            if not r.feasible:
                assert any(b[2] == "rate" for b in r.binding)


def test_rate_window_outside_sign_box_is_relaxed_sign_wins():
    """After degraded mode a drive may sit at a negative torque; back in
    redundant mode its rate window misses [p, max]: sign wins, rate relaxed."""
    al = make(ARM, [1, 1, 1], preload=0.05, max_torque=1.0, rate_nm_per_s=10.0)
    prev = np.array([0.3, -0.5, 0.3])  # drive 1 negative
    lo, hi = al.box(xi_prev=prev)
    assert lo[1] == hi[1] == 0.05
    tau = ARM @ np.array([0.3, 0.05, 0.3])
    for method in ("auto", "active_set"):
        r = al.solve(tau, ARM, xi_prev=prev, method=method)
        assert r.rate_relaxed == (1,)
        assert r.xi[1] == 0.05 and np.all(r.xi >= 0.05)
        assert (1, "lower", "sign") in r.binding
    cross_check(al, ARM, tau, xi_prev=prev)
    # above the limit (e.g. limit lowered): pinned at max torque
    prev = np.array([0.3, 1.5, 0.3])
    r = al.solve(tau, ARM, xi_prev=prev)
    assert r.xi[1] == 1.0 and (1, "upper", "max_torque") in r.binding and r.rate_relaxed == (1,)


def test_failed_lines_vs_reference():
    rng = np.random.default_rng(6)
    A6 = random_3x6(rng)
    cases = [(WRIST, [1, 1, 1, 1], [True, True, True, True]),
             (A6, [1] * 6, [True, False, True, True, True, True]),       # k_H = 5
             (A6, [1] * 6, [True, False, True, False, True, True])]      # k_H = 4
    for A, sense, healthy in cases:
        al = make(A, sense)
        lo, hi = al.box(healthy=healthy)
        for tau in random_demands(A, lo, hi, rng, 10):
            r, _ = cross_check(al, A, tau, healthy=healthy)
            failed = ~np.asarray(healthy)
            assert np.all(r.xi[failed] == 0.0)
            assert all(healthy[b[0]] for b in r.binding)


def test_degraded_mode_bidirectional_unique_solution():
    """|H| = n: xi_H = A_H^-1 tau, allowed to reverse sign with s_i = 0."""
    al = make(WRIST, [1, 1, 1, 1], preload=0.05, max_torque=2.0)
    healthy = [True, True, False, True]
    sense = [0, 0, 0, 0]
    cols = [0, 1, 3]
    rng = np.random.default_rng(7)
    reversed_seen = False
    for _ in range(20):
        tau = rng.normal(size=3) * 10
        r = al.solve(tau, WRIST, healthy=healthy, sense=sense)
        exact = np.linalg.solve(WRIST[:, cols], tau)
        if np.abs(exact).max() <= 2.0:
            assert r.feasible and r.status == STATUS_OK
            np.testing.assert_allclose(r.xi[cols], exact, rtol=1e-10, atol=1e-12)
            reversed_seen |= bool((exact < 0).any())
        else:
            assert r.status == STATUS_SATURATED
        assert r.xi[2] == 0.0
        cross_check(al, WRIST, tau, healthy=healthy, sense=sense)
    assert reversed_seen
    # the twin with one drive left: n = 1, k_H = 1
    tw = make(TWIN, [1, -1])
    r = tw.solve([1.5], TWIN, healthy=[True, False], sense=[0, 0])
    assert r.feasible and r.xi[0] == pytest.approx(-0.5) and r.xi[1] == 0.0
    # without switching to bidirectional the sign constraint saturates instead
    r = tw.solve([1.5], TWIN, healthy=[True, False])
    assert not r.feasible and r.xi[0] == 0.05


def test_fewer_than_n_healthy_is_not_allocatable():
    al = make(WRIST, [1, 1, 1, 1])
    r = al.solve([1.0, 2.0, 3.0], WRIST, healthy=[True, False, False, True])
    assert r.status == STATUS_NOT_ALLOCATABLE and not r.feasible
    assert r.xi[1] == r.xi[2] == 0.0 and np.all(r.xi[[0, 3]] >= 0.05)
    np.testing.assert_allclose(r.unallocated, [1.0, 2.0, 3.0] - WRIST @ r.xi)
    # rank-deficient healthy subset of size n (columns 1 and 2 of the arm span R^2,
    # but wrist columns 0,1,3 with a zero row do not)
    A = WRIST.copy()
    A[2] = 0.0
    r = al.solve([1.0, 2.0, 0.0], A)
    assert r.status == STATUS_NOT_ALLOCATABLE and r.sigma_min_ratio < 1e-7


# --------------------------------------------- Chang & Tsai domain, eq. (19)

def in_domain_19(t1, t2):
    return (abs(t1) <= 40.96 and -24 <= t2 <= 5.12 and -40.96 <= t1 - 8 * t2 <= 192)


def test_chang_tsai_eq19_domain():
    al = TorqueAllocator(2, 3, [1, 1, 1], 0.0, 1.0)
    centre = ARM @ np.full(3, 0.5)
    # boundary distance along a direction, from the six inequalities
    G = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, -8], [-1, 8]], float)
    b = np.array([40.96, 40.96, 5.12, 24, 192, 40.96])
    rng = np.random.default_rng(8)
    angles = np.concatenate([rng.uniform(0, 2 * np.pi, 40), np.linspace(0, 2 * np.pi, 12)])
    for ang in angles:
        d = np.array([np.cos(ang), np.sin(ang)])
        slack = b - G @ centre
        rate = G @ d
        smax = np.min(slack[rate > 0] / rate[rate > 0])
        inside = centre + (1 - 1e-6) * smax * d
        outside = centre + (1 + 1e-6) * smax * d
        assert in_domain_19(*inside) and not in_domain_19(*outside)
        for method in ("auto", "active_set"):
            ri = al.solve(inside, ARM, method=method)
            ro = al.solve(outside, ARM, method=method)
            assert ri.feasible and ri.status == STATUS_OK, (ang, method)
            assert not ro.feasible and ro.status == STATUS_SATURATED, (ang, method)
            assert ro.residual_norm <= 2e-6 * smax + 1e-9
            assert np.all(ri.xi >= 0) and np.all(ri.xi <= 1)
            assert np.all(ro.xi >= 0) and np.all(ro.xi <= 1)
    # the six vertices are attained exactly
    for v in itertools.product((0, 1), repeat=3):
        tau = ARM @ np.array(v, float)
        assert in_domain_19(*(tau * (1 - 1e-12)))
        assert al.solve(tau, ARM).feasible


def test_infeasible_unallocated_is_the_projection():
    """Saturated result: A xi is the closest attainable torque."""
    al = TorqueAllocator(2, 3, [1, 1, 1], 0.0, 1.0)
    rng = np.random.default_rng(9)
    for _ in range(10):
        tau = rng.normal(size=2) * 100
        r = al.solve(tau, ARM)
        assert not r.feasible
        y = ARM @ r.xi
        # no box point gets closer (check against random box points)
        pts = ARM @ rng.uniform(0, 1, size=(3, 2000))
        assert r.residual_norm <= np.min(np.linalg.norm(pts - tau[:, None], axis=0)) + 1e-9
        assert np.linalg.norm(tau - y) == pytest.approx(r.residual_norm)


def test_torque_weights_change_the_saturation():
    a1 = TorqueAllocator(2, 3, [1, 1, 1], 0.0, 1.0)
    a2 = TorqueAllocator(2, 3, [1, 1, 1], 0.0, 1.0, torque_weights=[1.0, 100.0])
    tau = np.array([60.0, 0.0])
    r1, r2 = a1.solve(tau, ARM), a2.solve(tau, ARM)
    assert abs(r2.unallocated[1]) < abs(r1.unallocated[1]) + 1e-12
    assert abs(r2.unallocated[1]) < 1e-3
    cross_check(a2, ARM, tau)


def test_xi_ref_and_xi_prev_vs_reference():
    rng = np.random.default_rng(10)
    al = make(WRIST, [1, 1, 1, 1], rho=0.5, weights=[1, 2, 0.5, 1])
    lo, hi = al.box()
    for tau in random_demands(WRIST, lo, hi, rng, 10):
        cross_check(al, WRIST, tau, xi_prev=rng.uniform(lo, hi), xi_ref=rng.uniform(lo, hi))
    assert np.allclose(al.preload_point(), 0.05)
    np.testing.assert_allclose(al.preload_point(sense=[1, -1, 0, 1]), [0.05, -0.05, 0, 0.05])


# ----------------------------------------------------------- bad input

def test_bad_input_raises_value_error_naming_the_argument():
    al = make(ARM, [1, 1, 1])
    cases = [
        (dict(tau_des=[np.nan, 0.0], A=ARM), "tau_des"),
        (dict(tau_des=[np.inf, 0.0], A=ARM), "tau_des"),
        (dict(tau_des=[1.0, 2.0, 3.0], A=ARM), "tau_des"),
        (dict(tau_des=[1.0, 2.0], A=ARM[:, :2]), "A"),
        (dict(tau_des=[1.0, 2.0], A=np.where(ARM == 0, np.nan, ARM)), "A"),
        (dict(tau_des=[1.0, 2.0], A=ARM, healthy=[True, False]), "healthy"),
        (dict(tau_des=[1.0, 2.0], A=ARM, xi_prev=[0.1, np.nan, 0.1]), "xi_prev"),
        (dict(tau_des=[1.0, 2.0], A=ARM, xi_ref=[0.1, 0.1]), "xi_ref"),
        (dict(tau_des=[1.0, 2.0], A=ARM, sense=[1, 2, 1]), "sense"),
    ]
    for kwargs, name in cases:
        with pytest.raises(ValueError, match=name):
            al.solve(**kwargs)
    with pytest.raises(ValueError, match="method"):
        al.solve([1.0, 2.0], ARM, method="magic")
    ctor = [
        (dict(preload_nm=-0.1), "preload_nm"),
        (dict(max_torque_nm=-1.0), "max_torque_nm"),
        (dict(max_torque_nm=[1.0, np.inf, 1.0]), "max_torque_nm"),
        (dict(preload_nm=2.0), "preload_nm"),
        (dict(rate_nm_per_s=-1.0), "rate_nm_per_s"),
        (dict(period_s=0.0), "period_s"),
        (dict(weights=[1.0, -1.0, 1.0]), "weights"),
        (dict(rho=-1.0), "rho"),
        (dict(torque_weights=[1.0]), "torque_weights"),
        (dict(sense=[1, 1]), "sense"),
        (dict(sense=[1, 0.5, 1]), "sense"),
    ]
    for over, name in ctor:
        kw = dict(n=2, k=3, sense=[1, 1, 1], preload_nm=0.05, max_torque_nm=1.0)
        kw.update(over)
        with pytest.raises(ValueError, match=name):
            TorqueAllocator(**kw)
    with pytest.raises(ValueError, match="weights"):
        TorqueAllocator(2, 3, [1, 1, 1], 0.0, 1.0, weights=[0, 1, 1], rho=0.0)


@pytest.mark.parametrize("name", ["arm", "twin", "wrist"])
def test_huge_demand_saturates_with_right_sign(name):
    A, sense = MECHS[name]
    al = make(A, sense, preload=0.05)
    lo, hi = al.box()
    rng = np.random.default_rng(11)
    for mag in (1e6, 1e12, 1e100, 1e300):
        for _ in range(5):
            tau = rng.normal(size=A.shape[0]) * mag
            for method in ("auto", "active_set"):
                r = al.solve(tau, A, method=method)
                assert r.status == STATUS_SATURATED and not r.feasible
                assert np.all(r.xi >= lo) and np.all(r.xi <= hi)
                assert np.all(np.asarray(sense) * r.xi >= 0.05)
                assert np.isfinite(r.residual_norm) and np.all(np.isfinite(r.unallocated))
    # saturation direction is the same as for a moderately large demand
    tau = np.array([1.0] * A.shape[0])
    r_big = al.solve(tau * 1e12, A)
    r_mid = al.solve(tau * 1e6, A)
    np.testing.assert_allclose(r_big.xi, r_mid.xi, atol=1e-5)


def test_verify_step_raises_on_out_of_box_internal_result(monkeypatch):
    al = make(WRIST, [1, 1, 1, 1], kernel="reference")

    def broken(t, cyc, *args):
        x = list(cyc.lo)
        x[0] = -0.5           # wrong sign: must never be sent
        return x, True, [0] * 4, 1, 1.0

    monkeypatch.setattr(al, "_active_set", broken)
    with pytest.raises(AllocationError):
        al.solve([0.0, 0.0, 0.0], WRIST, method="active_set")


def test_verify_step_raises_on_out_of_box_compiled_result(monkeypatch):
    """The compiled path verifies in a separate step (allocation_kernel.finish):
    run ``solve`` interpreted (``py_func``) around a broken ``allocate``."""
    from redundant_hil.supervisor import allocation_kernel as ak

    al = make(WRIST, [1, 1, 1, 1])
    real = ak.allocate
    x_ok = al.box()[0].copy()

    def wrong_sign(*args):
        out = real(*args)
        args[-2][0] = -0.5    # wrong sign: must never be sent
        return out

    def round_off(*args):
        real(*args)
        args[-2][:] = x_ok - 1e-12
        return ak.ACTIVE_SET, 1.0, 1, True, False

    from redundant_hil.supervisor import allocation

    monkeypatch.setattr(allocation, "_COMPILED", [ak.solve.py_func])
    monkeypatch.setattr(ak, "allocate", wrong_sign)
    for method in ("auto", "active_set"):
        with pytest.raises(AllocationError):
            al.solve([0.0, 0.0, 0.0], WRIST, method=method)
    # a round-off sized excursion is clipped, never sent outside the box
    monkeypatch.setattr(ak, "allocate", round_off)
    r = al.solve([0.0, 0.0, 0.0], WRIST)
    assert np.array_equal(r.xi, x_ok)


def test_result_is_frozen():
    al = make(ARM, [1, 1, 1])
    r = al.solve([1.0, 0.0], ARM)
    with pytest.raises(Exception):
        r.feasible = False
    r2 = dataclasses.replace(r, status="x")
    assert r2.status == "x" and r2.xi is r.xi and r2.binding == r.binding
    assert isinstance(r.xi, np.ndarray) and r.xi.shape == (3,)
    assert isinstance(r.unallocated, np.ndarray) and r.unallocated.shape == (2,)


def test_benchmark_smoke():
    out = benchmark_allocation(ARM, [1, 1, 1], preload_nm=0.05, max_torque_nm=1.0,
                               n_samples=10)
    for key in ("fast_median_us", "fast_p99_us", "cvxpy_median_us", "cvxpy_p99_us",
                "speedup_median", "max_violation", "max_rel_diff"):
        assert key in out
    assert out["max_violation"] == 0.0
    assert out["wrong_sign_count"] == 0
    assert out["max_rel_diff"] <= RTOL


# ------------------------------------------------- warm start and caches

def lissajous(A, lo, hi, steps, amp=0.7, seed=0):
    rng = np.random.default_rng(seed)
    n = A.shape[0]
    t = np.arange(steps) * 1e-3
    phase = rng.uniform(0, 2 * np.pi, n)
    wave = np.sin(2 * np.pi * (0.5 + np.arange(n))[None, :] * t[:, None] + phase)
    return A @ (0.5 * (lo + hi)) + amp * (np.abs(A) @ (0.5 * (hi - lo))) * wave


def test_warm_start_tracks_with_one_subproblem_and_same_result():
    rng = np.random.default_rng(12)
    A = random_3x6(rng)
    warm = make(A, [1] * 6, rate_nm_per_s=100.0)
    cold = make(A, [1] * 6, rate_nm_per_s=100.0, warm_start=False)
    lo, hi = warm.box()
    prev = None
    iters = []
    taus = lissajous(A, lo, hi, 600)
    for step, tau in enumerate(taus):
        rw = warm.solve(tau, A, xi_prev=prev)
        rc = cold.solve(tau, A, xi_prev=prev)
        np.testing.assert_allclose(rw.xi, rc.xi, rtol=0, atol=1e-12)
        assert rw.feasible == rc.feasible and rw.binding == rc.binding
        if step % 100 == 0:
            cross_check(warm, A, tau, xi_prev=prev)
        prev = rw.xi
        iters.append(rw.iterations)
    assert np.mean(iters) < 1.5          # iteration count, not time


def test_changing_A_invalidates_cached_factors():
    rng = np.random.default_rng(13)
    mats = [ARM, ARM * np.array([1.0, 1.1, 0.9]), ARM[:, [1, 0, 2]] * [-1, -1, 1]]
    al = make(ARM, [1, 1, 1])
    lo, hi = al.box()
    for step in range(30):
        A = mats[step % 3]
        tau = A @ rng.uniform(lo, hi)
        fresh = make(ARM, [1, 1, 1])
        for method in ("auto", "active_set"):
            r, rf = al.solve(tau, A, method=method), fresh.solve(tau, A, method=method)
            np.testing.assert_allclose(r.xi, rf.xi, rtol=0, atol=1e-12)
            assert r.sigma_min_ratio == rf.sigma_min_ratio
        # mutating the caller's array in place must not hit a stale cache
        B = A.copy()
        al.solve(tau, B)
        B[0, 0] *= 1.5
        r2 = al.solve(tau, B)
        np.testing.assert_allclose(r2.xi, make(ARM, [1, 1, 1]).solve(tau, B).xi,
                                   rtol=0, atol=1e-12)
        if r2.feasible:
            np.testing.assert_allclose(B @ r2.xi, tau, atol=1e-9)


def test_benchmark_pose_dependent_A_and_trajectory():
    rng = np.random.default_rng(14)
    A0 = random_3x6(rng)
    As = np.array([A0 + 0.2 * np.sin(0.01 * i) for i in range(8)])
    out = benchmark_allocation(As, [1] * 6, preload_nm=0.05, n_samples=8, demands="trajectory")
    assert out["k"] == 6 and out["max_violation"] == 0.0 and out["wrong_sign_count"] == 0
    assert out["max_rel_diff"] <= RTOL
    with pytest.raises(ValueError, match="demands"):
        benchmark_allocation(ARM, [1, 1, 1], n_samples=4, demands="sideways")


@pytest.mark.parametrize("n,k", [(1, 3), (2, 5), (4, 5), (4, 6)])
def test_other_sizes_vs_reference(n, k):
    """The general path is not limited to n <= 3 (no closed form there)."""
    rng = np.random.default_rng(15 + n * 10 + k)
    A = rng.normal(size=(n, k)) * 5
    v = rng.uniform(0.5, 1.5, k)
    A[:, -1] = -(A[:, :-1] @ v[:-1]) / v[-1]      # a positive null direction
    al = make(A, [1] * k, preload=0.05)
    lo, hi = al.box()
    for tau in random_demands(A, lo, hi, rng, 8):
        cross_check(al, A, tau)
