"""The compiled allocation path (supervisor.allocation_kernel) against the plain-Python
reference of the same algorithm (``TorqueAllocator(..., kernel="reference")``): same
setpoints to 1e-12, same working set, status, binding constraints and (on generic
demands) the same iteration count; warm start gives the cold answer.  No timing."""
import itertools

import numpy as np
import pytest

from redundant_hil.supervisor.allocation import STATUS_NOT_ALLOCATABLE, TorqueAllocator

from test_allocation import ARM, TWIN, WRIST, random_3x6

ATOL = 1e-12


def pair(A, sense, preload=0.05, max_torque=1.0, **kw):
    n, k = A.shape
    return (TorqueAllocator(n, k, sense, preload, max_torque, kernel="numba", **kw),
            TorqueAllocator(n, k, sense, preload, max_torque, kernel="reference", **kw))


def assert_same(rj, rr, *, iterations=True, A=None):
    scale = 1.0 + np.abs(rr.xi).max()
    np.testing.assert_allclose(rj.xi, rr.xi, rtol=0, atol=ATOL * scale)
    # tau - A xi: another summation order than numpy's; round-off of the terms' size
    tscale = 1.0 + np.abs(rr.unallocated).max() + (0.0 if A is None else np.abs(A).max() * scale)
    np.testing.assert_allclose(rj.unallocated, rr.unallocated, rtol=0, atol=1e3 * ATOL * tscale)
    assert rj.feasible == rr.feasible and rj.status == rr.status
    assert rj.binding == rr.binding, (rj.binding, rr.binding)
    assert rj.method == rr.method and rj.rate_relaxed == rr.rate_relaxed
    # closed-form eigenvalues: accurate to ~1e-7 absolute (allocation module docstring)
    assert rj.sigma_min_ratio == pytest.approx(rr.sigma_min_ratio, rel=1e-9, abs=1e-7)
    assert rj.residual_norm == pytest.approx(rr.residual_norm, rel=1e-9, abs=1e3 * ATOL * tscale)
    if iterations:
        assert rj.iterations == rr.iterations


def demands(A, lo, hi, rng, count):
    """Feasible (A xi, xi in the box) and mostly infeasible (pushed 1.5..4x out)."""
    mid = A @ (0.5 * (lo + hi))
    out = []
    for i in range(count):
        tau = A @ rng.uniform(lo, hi)
        if i % 3 == 0:
            tau = mid + rng.uniform(1.5, 4.0) * (tau - mid)
        out.append(tau)
    return out


def vertex_demands(A, lo, hi):
    """Adversarial: the domain's vertices, edge midpoints and slightly beyond."""
    k = A.shape[1]
    out = []
    for corner in itertools.product((0, 1), repeat=k):
        xi = np.where(corner, hi, lo)
        out += [A @ xi, 1.0000001 * (A @ xi), 0.9999999 * (A @ xi)]
    for i in range(k):
        xi = 0.5 * (lo + hi)
        xi[i] = hi[i]
        out.append(A @ xi)
    return out


MECHS = {
    "twin": (TWIN, [1, -1]),
    "arm": (ARM, [1, 1, 1]),
    "wrist": (WRIST, [1, 1, 1, 1]),
    "rrr": (random_3x6(np.random.default_rng(3)), [1] * 6),
}


@pytest.mark.parametrize("name", sorted(MECHS))
@pytest.mark.parametrize("method", ["auto", "active_set"])
def test_random_demands_same_as_reference(name, method):
    A, sense = MECHS[name]
    jit, ref = pair(A, sense)
    lo, hi = jit.box()
    rng = np.random.default_rng(40)
    for tau in demands(A, lo, hi, rng, 60):
        assert_same(jit.solve(tau, A, method=method), ref.solve(tau, A, method=method))


@pytest.mark.parametrize("name", sorted(MECHS))
def test_adversarial_demands_same_as_reference(name):
    A, sense = MECHS[name]
    jit, ref = pair(A, sense)
    lo, hi = jit.box()
    taus = vertex_demands(A, lo, hi) + [np.zeros(A.shape[0]), np.full(A.shape[0], 1e300),
                                        np.full(A.shape[0], -1e-300), A @ (lo + 1e-15)]
    for tau in taus:
        for method in ("auto", "active_set"):
            # degenerate demands may take another (equally optimal) path: answer only
            assert_same(jit.solve(tau, A, method=method), ref.solve(tau, A, method=method),
                        iterations=False)


@pytest.mark.parametrize("name", ["arm", "wrist", "rrr"])
def test_failures_senses_weights_and_rates_same_as_reference(name):
    A, sense = MECHS[name]
    n, k = A.shape
    rng = np.random.default_rng(41)
    kw = dict(weights=rng.uniform(0.5, 2.0, k), rho=0.3, torque_weights=rng.uniform(0.5, 2.0, n),
              rate_nm_per_s=200.0)
    jit, ref = pair(A, sense, **kw)
    lo, hi = jit.box()
    prev = None
    for step, tau in enumerate(demands(A, lo, hi, rng, 60)):
        healthy = np.ones(k, bool)
        if step % 4 == 1:
            healthy[step % k] = False
        sns = np.zeros(k, int) if step % 5 == 2 else None
        args = dict(healthy=healthy, sense=sns)
        if step % 2:
            args["xi_prev"] = prev if prev is not None else jit.preload_point()
        if step % 7 == 3:
            args["xi_ref"] = rng.uniform(lo, hi)
        rj, rr = jit.solve(tau, A, **args), ref.solve(tau, A, **args)
        assert_same(rj, rr)
        np.testing.assert_array_equal(jit.box(**{key: args.get(key) for key in ("xi_prev", "healthy", "sense")})[0],
                                      ref.box(**{key: args.get(key) for key in ("xi_prev", "healthy", "sense")})[0])
        prev = rj.xi


def test_rate_window_missing_the_box_pins_like_the_reference():
    jit, ref = pair(ARM, [1, 1, 1], rate_nm_per_s=10.0)
    prev = np.array([-0.2, 0.5, 0.5])          # drive 0 on the wrong side: its rate window misses
    for tau in ([1.0, 0.1], [30.0, -5.0], [0.0, 0.0]):
        rj, rr = jit.solve(tau, ARM, xi_prev=prev), ref.solve(tau, ARM, xi_prev=prev)
        assert_same(rj, rr)
        assert rj.rate_relaxed == (0,) and (0, "lower", "sign") in rj.binding


@pytest.mark.parametrize("case", ["repeated_column", "zero_column", "rank_deficient", "tiny", "huge"])
def test_degenerate_structure_matrices_same_as_reference(case):
    rng = np.random.default_rng(42)
    A = random_3x6(rng)
    if case == "repeated_column":
        A[:, 1] = A[:, 0]
    elif case == "zero_column":
        A[:, 2] = 0.0
    elif case == "rank_deficient":
        A[2] = A[0] + A[1]
    elif case == "tiny":
        A = A * 1e-150
    else:
        A = A * 1e120
    jit, ref = pair(A, [1] * 6)
    lo, hi = jit.box()
    for tau in demands(A, lo, hi, rng, 30) + [A @ hi, A @ lo]:
        for method in ("auto", "active_set"):
            rj, rr = jit.solve(tau, A, method=method), ref.solve(tau, A, method=method)
            assert_same(rj, rr, iterations=False, A=A)
            if case == "rank_deficient":
                assert rj.status == STATUS_NOT_ALLOCATABLE


@pytest.mark.parametrize("n,k", [(1, 3), (2, 5), (4, 5), (4, 6), (5, 7)])
def test_other_sizes_same_as_reference(n, k):
    rng = np.random.default_rng(43 + n * 10 + k)
    A = rng.normal(size=(n, k)) * 5
    v = rng.uniform(0.5, 1.5, k)
    A[:, -1] = -(A[:, :-1] @ v[:-1]) / v[-1]
    jit, ref = pair(A, [1] * k)
    lo, hi = jit.box()
    for tau in demands(A, lo, hi, rng, 30):
        for method in ("auto", "active_set"):
            assert_same(jit.solve(tau, A, method=method), ref.solve(tau, A, method=method))


def trajectory(A, lo, hi, steps, seed):
    """Smooth 1 kHz demands, partly saturated (as benchmark_allocation's 'trajectory')."""
    rng = np.random.default_rng(seed)
    k = A.shape[1]
    t = np.arange(steps)[:, None] * 1e-3
    mid = 0.5 * (lo + hi)
    xi = mid + 0.5 * (hi - lo) * np.sin(2 * np.pi * (0.3 + 0.4 * np.arange(k)) * t + rng.uniform(0, 6, k))
    return (A @ mid) + 1.15 * (xi - mid) @ A.T


@pytest.mark.parametrize("name", ["arm", "wrist", "rrr"])
def test_warm_start_gives_the_cold_answer(name):
    A, sense = MECHS[name]
    n, k = A.shape
    warm = TorqueAllocator(n, k, sense, 0.05, 1.0, rate_nm_per_s=300.0)
    cold = TorqueAllocator(n, k, sense, 0.05, 1.0, rate_nm_per_s=300.0, warm_start=False)
    ref = TorqueAllocator(n, k, sense, 0.05, 1.0, rate_nm_per_s=300.0, kernel="reference")
    lo, hi = warm.box()
    prev = None
    it_warm, it_cold = [], []
    for tau in trajectory(A, lo, hi, 800, seed=44):
        rw, rc, rr = (al.solve(tau, A, xi_prev=prev, method="active_set") for al in (warm, cold, ref))
        np.testing.assert_allclose(rw.xi, rc.xi, rtol=0, atol=ATOL)
        assert rw.binding == rc.binding and rw.feasible == rc.feasible
        assert_same(rw, rr)                # the reference warm-starts the same way
        it_warm.append(rw.iterations)
        it_cold.append(rc.iterations)
        prev = rw.xi
    assert np.mean(it_warm) <= np.mean(it_cold)
    assert np.mean(it_warm) < 1.5


def test_cached_bounds_follow_the_arguments():
    """Bounds are cached per (sense, healthy) value: changing either takes effect."""
    jit, ref = pair(WRIST, [1, 1, 1, 1])
    tau = np.array([0.5, -0.2, 0.1])
    h = np.ones(4, bool)
    for _ in range(2):
        for failed in range(4):
            h[:] = True
            h[failed] = False                 # same array object, new value
            rj, rr = jit.solve(tau, WRIST, healthy=h), ref.solve(tau, WRIST, healthy=h)
            assert_same(rj, rr)
            assert rj.xi[failed] == 0.0
        for sense in ([1, 1, 1, 1], [0, 0, 0, 0], np.array([1.0, 0.0, 1.0, 0.0]), (1, 1, 0, 1)):
            assert_same(jit.solve(tau, WRIST, sense=sense), ref.solve(tau, WRIST, sense=sense))
    with pytest.raises(ValueError, match="sense"):
        jit.solve(tau, WRIST, sense=[1, 2, 1, 1])
    with pytest.raises(ValueError, match="sense"):
        jit.solve(tau, WRIST, sense=np.array([[1, 1, 1, 1]]))
    with pytest.raises(ValueError, match="healthy"):
        jit.solve(tau, WRIST, healthy=[1, 1, 1])


def test_bad_numbers_name_the_argument():
    jit, _ = pair(ARM, [1, 1, 1])
    with pytest.raises(ValueError, match="tau_des"):
        jit.solve([np.nan, 0.0], ARM)
    with pytest.raises(ValueError, match="A"):
        bad = ARM.copy()
        bad[0, 1] = np.inf
        jit.solve([1.0, 0.0], bad)
    # non-contiguous inputs are accepted (copied)
    big = np.zeros((2, 6))
    big[:, ::2] = ARM
    r = jit.solve(np.array([[1.0, 5.0], [0.1, 5.0]])[:, 0], big[:, ::2])
    assert_same(r, TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0, kernel="reference").solve([1.0, 0.1], ARM))


def test_kernel_constants_and_layouts_agree_with_the_reference():
    from redundant_hil.supervisor import allocation, allocation_kernel as ak

    for name in ("FEAS_RTOL", "VIOLATION_RTOL", "SINGULAR_RTOL", "RANK_CUT", "TAU_CLAMP"):
        assert getattr(ak, name) == getattr(allocation, "_" + name), name
    al = TorqueAllocator(3, 6, [1] * 6, 0.05, 1.0)
    assert al._params.shape == (ak.params_size(3, 6),) and al._iw.shape == (ak.iw_size(6),)
    assert (ak.BOX_LO, ak.BOX_HI, ak.BOX_C, ak.BOX_HEALTHY) == (0, 1, 2, 3)


def test_kernel_choice(monkeypatch):
    assert TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0).kernel == "numba"
    monkeypatch.setenv("HIL_ALLOC_KERNEL", "reference")
    assert TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0).kernel == "reference"
    with pytest.raises(ValueError, match="kernel"):
        TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0, kernel="fast")


def test_falls_back_to_the_reference_without_numba(monkeypatch):
    """The supervisor side must run without numba (real drives): kernel=None
    then takes the plain-Python path; kernel="numba" insists."""
    import sys

    from redundant_hil import supervisor
    from redundant_hil.supervisor import allocation

    monkeypatch.setattr(allocation, "_ak", None)
    monkeypatch.delattr(supervisor, "allocation_kernel", raising=False)
    monkeypatch.setitem(sys.modules, "redundant_hil.supervisor.allocation_kernel", None)
    al = TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0)
    assert al.kernel == "reference"
    assert al.solve([1.0, 0.1], ARM).feasible
    with pytest.raises(ImportError):
        TorqueAllocator(2, 3, [1, 1, 1], 0.05, 1.0, kernel="numba")


def test_per_cycle_preload_same_on_both_paths():
    # The parallel machines raise each line's preload margin per cycle (mesh-sign rule):
    # the compiled path must honour it exactly as the reference, and never cache it.
    rng = np.random.default_rng(11)
    A = random_3x6(rng)
    sense = np.array([1, -1, 1, -1, 1, -1])
    fast, ref = pair(A, sense, preload=0.02, max_torque=3.0)
    for _ in range(30):
        extra = rng.uniform(0.0, 0.8, 6)
        lo, hi = ref.box(preload_nm=extra)
        assert np.all(np.where(sense > 0, lo, -hi) >= np.maximum(extra, 0.02) - 1e-15)
        np.testing.assert_array_equal(fast.box(preload_nm=extra)[0], lo)
        for tau in demands(A, lo, hi, rng, 4):
            rj, rr = fast.solve(tau, A, preload_nm=extra), ref.solve(tau, A, preload_nm=extra)
            assert_same(rj, rr, A=A)
            assert np.all(sense * rj.xi >= np.maximum(extra, 0.02) - 1e-12)
    # and without it the constructor's margin comes back (nothing was cached)
    lo0, _ = fast.box()
    assert np.all(np.where(sense > 0, lo0, 0.0) <= 0.02 + 1e-15)
    # with a failed line and a bidirectional one (the supervisor after a failure), and
    # margins up to the torque limit (the box of a line closes: lo == hi)
    healthy = np.array([True, True, False, True, True, True])
    cycle_sense = np.array([1, -1, 1, 0, 1, -1])
    for _ in range(30):
        extra = rng.uniform(0.0, 4.0, 6)
        lo, hi = ref.box(healthy=healthy, sense=cycle_sense, preload_nm=extra)
        for tau in demands(A, lo, hi, rng, 3):
            rj = fast.solve(tau, A, healthy=healthy, sense=cycle_sense, preload_nm=extra)
            rr = ref.solve(tau, A, healthy=healthy, sense=cycle_sense, preload_nm=extra)
            assert_same(rj, rr, A=A)
            for got, want in zip(rj.box_nm, (lo, hi)):
                np.testing.assert_array_equal(got, want)
            for got, want in zip(rr.box_nm, (lo, hi)):
                np.testing.assert_array_equal(got, want)

