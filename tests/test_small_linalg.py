"""The compiled small algebra (supervisor.small_linalg, mechanism.small_dense) agrees with numpy."""
import math

import numpy as np
import pytest

from redundant_hil.mechanism import small_dense
from redundant_hil.supervisor import line_kernels, small_linalg


@pytest.mark.parametrize("n,k", [(2, 3), (3, 4), (3, 6)])
def test_compiled_equals_numpy(n, k):
    # numba compiles the very functions numpy runs (supervisor.jit): same results
    rng = np.random.default_rng(n * 10 + k)
    for _ in range(20):
        a = rng.normal(size=(n, k))
        j = np.ascontiguousarray(a.T)
        every, ones = np.ones(k, bool), np.ones(n)
        sv = np.linalg.svd(a, compute_uv=False)
        for f in (small_linalg.gram_eigenvalue_range, small_linalg.gram_eigenvalue_range.py_func):
            lo, hi = f(a, every, ones, False)  # sigma_min^2, sigma_max^2 of A
            assert hi == pytest.approx(sv[0] ** 2, rel=1e-12) and lo == pytest.approx(sv[-1] ** 2, rel=1e-9, abs=1e-12)
        y = rng.normal(size=k)
        every = np.ones(k, bool)
        press = small_linalg.press_residuals(a, y, every)
        np.testing.assert_allclose(press, small_linalg.press_residuals.py_func(a, y, every), rtol=1e-9, atol=1e-12)
        use = every.copy()
        use[rng.integers(k)] = False  # a line left out: NaN there, the others fitted without it
        if np.count_nonzero(use) > n:
            masked = small_linalg.press_residuals(a, y, use)
            assert np.isnan(masked[~use]).all()
            np.testing.assert_allclose(masked[use], small_linalg.press_residuals(a[:, use], y[use], np.ones(k - 1, bool)), rtol=1e-12)
        if k > n + 1:  # every row predictable from the others: the identity equals refitting without it
            for i in range(k):
                others = np.arange(k) != i
                fit = np.linalg.lstsq(j[others], y[others], rcond=None)[0]
                assert press[i] == pytest.approx(y[i] - j[i] @ fit, rel=1e-8, abs=1e-10)


def test_singular_systems_raise_like_numpy():
    a = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])  # rank 1
    with pytest.raises(np.linalg.LinAlgError):
        small_linalg.press_residuals(a, np.ones(3), np.ones(3, bool))


def test_gram_eigenvalue_range_of_the_scaled_normalised_used_columns():
    """The supervisor's conditioning: sigma_min / sigma_max of the used columns, rows
    scaled, columns then normalised."""
    rng = np.random.default_rng(3)
    row_scale = np.array([1.0, 1.0, 1 / 0.07])
    for k in (3, 4, 6):
        a = rng.normal(size=(3, k))
        use = np.ones(k, bool)
        if k > 3:
            use[rng.integers(k)] = False  # a failed line's column left out
        b = a[:, use] * row_scale[:, None]
        sv = np.linalg.svd(b / np.linalg.norm(b, axis=0), compute_uv=False)
        for f in (small_linalg.gram_eigenvalue_range, small_linalg.gram_eigenvalue_range.py_func):
            lo, hi = f(a, use, row_scale, True)
            assert np.sqrt(lo / hi) == pytest.approx(sv[-1] / sv[0], rel=1e-9)
            assert hi == pytest.approx(sv[0] ** 2, rel=1e-12)
    rank_one = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])
    lo, hi = small_linalg.gram_eigenvalue_range(rank_one, np.ones(3, bool), np.ones(2), True)
    assert hi > 0 and lo == pytest.approx(0.0, abs=1e-12 * hi)
    lo, hi = small_linalg.gram_eigenvalue_range(np.zeros((2, 3)), np.ones(3, bool), np.ones(2), True)
    assert lo == hi == 0.0  # zero columns stay zero


@pytest.mark.parametrize("n", [2, 3])
def test_cycle_kernels_written_as_loops_equal_their_formulas(n):
    """computed_torque and momentum_observer_step spell M x as loops (numba's @ calls
    BLAS): compiled and plain, they equal the matrix formulas of their docstrings."""
    from redundant_hil.supervisor.control import computed_torque
    from redundant_hil.supervisor.fdir import momentum_observer_step

    rng = np.random.default_rng(n)
    for _ in range(20):
        m, m_prev = rng.normal(size=(2, n, n))  # not symmetric: a transposed loop shows
        bias, kp, kd, q, qd, q_ref, qd_ref, qdd_ref = rng.normal(size=(8, n))
        accel = qdd_ref + kp * (q_ref - q) + kd * (qd_ref - qd)
        for f in (computed_torque, computed_torque.py_func):
            tau, acc = f(m, bias, kp, kd, q, qd, q_ref, qd_ref, qdd_ref)
            np.testing.assert_allclose(acc, accel, rtol=1e-15)
            np.testing.assert_allclose(tau, m @ accel + bias, rtol=1e-12, atol=1e-12)
        tau_in, r, p0 = rng.normal(size=(3, n))
        period, gain = 1e-3, 50.0
        integral0 = rng.normal(size=n)
        want_integral = integral0 + (tau_in - bias + (m - m_prev) @ qd / period + r) * period
        want_r = gain * (m @ qd - p0 - want_integral)
        for f in (momentum_observer_step, momentum_observer_step.py_func):
            integral = integral0.copy()
            got = f(m, m_prev, qd, tau_in, bias, r, integral, p0, gain, period)
            np.testing.assert_allclose(integral, want_integral, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(got, want_r, rtol=1e-9, atol=1e-9)


def _cholesky_solve(m, b):
    """m x = b by mechanism.small_dense (x into b); False when m is singular."""
    ok = small_dense.cholesky_in_place(m, 1e-12)
    if ok:
        small_dense.forward_solve_in_place(m, b)
        small_dense.back_solve_in_place(m, b)
    return ok


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_small_dense_loops_agree_with_lapack(n):
    """mechanism.small_dense as plain Python and compiled into a jitted caller, as the
    kernels use it, against numpy's LAPACK."""
    from numba import njit

    small_dense.register_with_numba()
    solve = njit(_cholesky_solve)
    eig_range = njit(lambda g: small_dense.symmetric_eigenvalue_range(g))
    gram = njit(lambda b, w, out: small_dense.weighted_gram(b, w, out))
    plain_solve = _cholesky_solve
    rng = np.random.default_rng(40 + n)
    for _ in range(20):
        b = rng.normal(size=(n, n + 2))
        spd, rhs = b @ b.T, rng.normal(size=n)
        sym = rng.normal(size=(n, n))
        sym = sym + sym.T  # indefinite too
        for f_solve, f_eig in ((plain_solve, small_dense.symmetric_eigenvalue_range), (solve, eig_range)):
            m, x = spd.copy(), rhs.copy()
            assert f_solve(m, x)
            np.testing.assert_allclose(np.tril(m), np.linalg.cholesky(spd), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(x, np.linalg.solve(spd, rhs), rtol=1e-8, atol=1e-10)
            ev = np.linalg.eigvalsh(sym)
            lo, hi = f_eig(sym.copy())
            scale = np.abs(ev).max()
            assert lo == pytest.approx(ev[0], abs=1e-13 * scale) and hi == pytest.approx(ev[-1], abs=1e-13 * scale)
    # singular to the tolerance: refused, not a silently wrong solve
    v = rng.normal(size=(n, 1))
    m = v @ v.T
    assert solve(m.copy(), np.ones(n)) is (n == 1) and plain_solve(m.copy(), np.ones(n)) is (n == 1)
    b, w = rng.normal(size=(n, n + 2)), rng.uniform(0.5, 2.0, size=n + 2)
    for f in (small_dense.weighted_gram, gram):
        out = np.empty((n, n))
        f(b, w, out)
        np.testing.assert_allclose(out, (b * w) @ b.T, rtol=1e-12, atol=1e-12)
        out_t = np.empty((n + 2, n + 2))
        f(b.T, w[:n], out_t)  # a transposed view, as plant.kernel passes A^T
        np.testing.assert_allclose(out_t, (b.T * w[:n]) @ b, rtol=1e-12, atol=1e-12)
    # repeated eigenvalues (the rotors' J^-1 block of the plant's mode matrix): still exact
    lo, hi = eig_range(np.diag(np.full(n, 2.5)) + 0.0)
    assert lo == hi == 2.5


def test_degraded_line_kernels_match_their_numpy_formulas():
    rng = np.random.default_rng(7)
    for k, n in ((3, 2), (4, 3), (6, 3)):
        xi = rng.normal(0, 0.05, k)
        sense = rng.choice([-1, 1], k)
        both = rng.random(k) < 0.5
        half_gap, stiffness = rng.uniform(1e-4, 1e-2, k), rng.uniform(50, 500, k)
        push = np.where(both, np.tanh(xi / 0.01), sense)
        expected = push * half_gap + np.where(both, xi, np.abs(xi) * sense) / stiffness
        a, qd = rng.normal(0, 5, (n, k)), rng.normal(0, 1, n)
        viscous, coulomb = rng.uniform(0, 1e-3, k), rng.uniform(0, 1e-2, k)
        phid = a.T @ qd
        friction = a @ (viscous * phid + coulomb * np.tanh(phid / 0.05))
        for f, g in ((line_kernels.blended_deflection, line_kernels.friction_feedforward),
                     (line_kernels.blended_deflection.py_func, line_kernels.friction_feedforward.py_func)):
            np.testing.assert_allclose(f(xi, sense, both, half_gap, stiffness, 0.01), expected, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(g(a, qd, viscous, coulomb, 0.05), friction, rtol=1e-12, atol=1e-15)


def test_failed_lines_wrench_kernel_equals_numpy():
    """The wrench failed drives still apply (a stuck drive's reported torque, until it has
    stopped) against numpy's A @ where(trusted, torque, 0): bit for bit with none or one such
    line (a single failure), to rounding with more; strided A as a pose-dependent A(q) is."""
    rng = np.random.default_rng(8)
    for trial in range(600):
        n, k = ((2, 3), (3, 4), (3, 6))[trial % 3]
        a = rng.normal(0, 5, (k, n)).T  # a transposed (strided) view
        torque = rng.normal(0, 1, k)
        failed = np.zeros(k, bool)
        failed[rng.choice(k, trial % 3, replace=False)] = True
        fresh = rng.random(k) > 0.2
        expected = a @ np.where(failed & fresh, torque, 0.0)
        for f in (line_kernels.failed_lines_wrench, line_kernels.failed_lines_wrench.py_func):
            got = f(a, failed, fresh, torque)
            if np.count_nonzero(failed & fresh) <= 1:
                assert np.array_equal(got, expected), (trial, got, expected)
            else:
                np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["arm2_power_loss_m1", "wrist3_baseline"])
def test_tracking_law_kernel_equals_the_tracker_and_feed_forward_it_replaces(name, monkeypatch):
    """Both tracking laws in one call (line_kernels.tracking_torque) against the numpy path
    ($HIL_SUPERVISOR_KERNEL=reference), bit for bit, torque and commanded acceleration: the
    non-redundant law (JointTracker.torque on the low-passed state + the friction
    feed-forward) and the redundant one (JointTracker.torque with the model at the estimate,
    as the cycle evaluates it), at full and degraded gains; and the model at the estimate
    (line_kernels.reflected_inertia_bias against Mechanism.reflected_model)."""
    from redundant_hil.tools.scenario import SCENARIO_DIR, build, load_scenario

    def supervisor(sc):
        rig, master, sv, buses = build(sc)
        for b in buses:
            b.shutdown()
        return sv

    sc = load_scenario(SCENARIO_DIR / f"{name}.toml")
    kernel = supervisor(sc)
    monkeypatch.setenv("HIL_SUPERVISOR_KERNEL", "reference")
    reference = supervisor(sc)
    monkeypatch.delenv("HIL_SUPERVISOR_KERNEL")
    assert kernel._law_body is not None and reference._law_body is None
    rng = np.random.default_rng(3)
    a = kernel.model.structure_matrix(kernel.q)
    for trial in range(500):
        n = kernel.n
        q_f, qd_f = rng.normal(0, 1.5, n), rng.normal(0, 3, n)
        q_ref, qd_ref, qdd_ref = rng.normal(0, 1.5, n), rng.normal(0, 2, n), rng.normal(0, 20, n)
        out = []
        for sv in (kernel, reference):
            sv.q_filtered, sv.qd_filtered = q_f, qd_f
            out.append((sv._non_redundant_torque(a, q_ref, qd_ref, qdd_ref), sv.tracker.accel.copy()))
        (tau_k, acc_k), (tau_r, acc_r) = out
        assert np.array_equal(tau_k, tau_r) and np.array_equal(acc_k, acc_r), (tau_k - tau_r, acc_k - acc_r)
        scale = 1.0 if trial % 2 else kernel.config.degraded_gain_scale
        _, m, bias = reference.model.reflected_model(q_f, qd_f)
        tau_r = reference.tracker.torque(q_f, qd_f, q_ref, qd_ref, qdd_ref, gain_scale=scale, m=m, bias=bias)
        tau_k = kernel._compiled_law(q_f, qd_f, q_ref, qd_ref, qdd_ref, scale, a, kernel._no_friction, kernel._no_friction)
        assert np.array_equal(tau_k, tau_r) and np.array_equal(kernel.tracker.accel, reference.tracker.accel), tau_k - tau_r
        m_k, bias_k = line_kernels.reflected_inertia_bias(*kernel._law_body, q_f, qd_f)
        assert np.array_equal(m_k, m) and np.array_equal(bias_k, bias), (m_k - m, bias_k - bias)


def _column_fit_numpy(r, a, candidates, xi, sense, tol):
    """The column fit written with numpy operations (the torque-loss isolation's formula)."""
    best = None
    rn = float(np.linalg.norm(r))
    if rn == 0.0:
        return None
    for j in candidates:
        col = a[:, j]
        alpha = float(col @ r) / float(col @ col)
        misfit = float(np.linalg.norm(r - alpha * col)) / rn
        push = sense[j] if sense[j] != 0 else math.copysign(1.0, xi[j]) if xi[j] != 0 else 0.0
        if push * alpha >= 0:
            misfit += 1.0
        if best is None or misfit < best[2]:
            best = (j, alpha, misfit)
    return None if best is None or best[2] > tol else best


def test_torque_loss_column_fit_equals_its_numpy_formula():
    """fdir.fit_column (the column fit as loops, which loss_candidate compiles) against the
    numpy formula, bit for bit: random residuals on arm2-, wrist3- and rrr3-sized A (columns
    strided views), senses with bidirectional lines, commands of either sign or zero, failed
    lines, r = 0. (Compiled, inside loss_candidate, in the test below.)"""
    from redundant_hil.supervisor.fdir import fit_column

    rng = np.random.default_rng(11)
    found = 0
    for trial in range(3000):
        n, k = ((2, 3), (3, 4), (3, 6))[trial % 3]
        a = rng.normal(0, 1, (n, k))
        r = np.zeros(n) if trial % 97 == 0 else rng.normal(0, 1, n)
        if trial % 5 == 0:  # a residual along one column, as a loss makes it
            r = rng.normal(0, 1) * a[:, trial % k] + rng.normal(0, 1e-3, n)
        healthy = rng.random(k) > 0.15
        sense = rng.choice([-1, 0, 1], k)
        xi = rng.choice([-1.0, 0.0, 1.0], k) * rng.random(k)
        tol = 0.2
        expected = _column_fit_numpy(r, a, np.flatnonzero(healthy).tolist(), xi, sense, tol)
        j, alpha, misfit = fit_column(r, a, healthy, xi, sense, tol)
        assert (None if j < 0 else (j, alpha, misfit)) == expected, (trial, j, alpha, misfit, expected)
        found += expected is not None
    assert found > 300  # the comparison covers fits found, not only "none"


def _loss_candidate_numpy(r, a, healthy, xi, sense_kept, tol, frozen, frozen_over, xi_seen, loss_fraction,
                          bidirectional, stiffness, counts_per_rad, from_others, phi, delta, sense, half_gap):
    """The torque-loss candidate written with numpy operations: the frozen-encoder veto, the
    column fit, the partial-loss refusal, then the parity check of the line found."""
    from redundant_hil.supervisor.fdir import MESH_LOADED, MESH_UNKNOWN, MESH_UNLOADED

    if np.any((frozen >= 2) & (frozen_over >= 1)):
        return None
    best = _column_fit_numpy(r, a, np.flatnonzero(healthy).tolist(), xi, sense_kept, tol)
    if best is None or abs(best[1]) < loss_fraction * abs(xi_seen[best[0]]):
        return None
    j = best[0]
    load = abs(xi[j]) / stiffness[j]
    if bidirectional[j] or load * counts_per_rad[j] < 8.0 or np.isnan(from_others[j]):
        return best + (MESH_UNKNOWN,)
    deflection = sense[j] * (phi[j] - (from_others[j] - delta[j]))  # phi_j - h_j(q) of the other lines' fit
    return best + (MESH_UNLOADED if deflection < half_gap[j] + 0.5 * load else MESH_LOADED,)


def test_torque_loss_candidate_compiled_equals_its_numpy_formula():
    """fdir.loss_candidate, the isolation cycle's one call (veto, fit, refusal, parity), against
    the same steps written with numpy: random residuals and states on arm2-, wrist3- and
    rrr3-sized machines, frozen encoders, partial losses, bidirectional lines, stiff meshes at
    small torques, lines the others cannot predict, meshes loaded and unloaded."""
    from redundant_hil.supervisor.fdir import MESH_LOADED, MESH_UNLOADED, loss_candidate

    rng = np.random.default_rng(12)
    verdicts = {MESH_LOADED: 0, MESH_UNLOADED: 0}
    for trial in range(3000):
        n, k = ((2, 3), (3, 4), (3, 6))[trial % 3]
        a = rng.normal(0, 1, (n, k))
        j_lost = trial % k
        xi = rng.choice([-1.0, 1.0], k) * rng.uniform(0.05, 2.0, k)
        r = -xi[j_lost] * a[:, j_lost] * rng.uniform(0.3, 1.2) + rng.normal(0, 1e-3, n)
        healthy = rng.random(k) > 0.1
        sense = np.sign(xi).astype(int)
        bidirectional = rng.random(k) < 0.15
        sense_kept = np.where(bidirectional, 0, sense)
        frozen = rng.choice([0.0, 1.0, 2.0, 3.0], k, p=[0.85, 0.05, 0.05, 0.05])
        frozen_over = rng.choice([0.0, 1.0], k, p=[0.7, 0.3])
        xi_seen = xi * rng.uniform(0.5, 1.5, k)
        stiffness = rng.uniform(50.0, 5000.0, k)
        counts_per_rad = np.full(k, 4096 / (2 * math.pi)) * rng.choice([1.0, 100.0], k)
        half_gap = np.full(k, 1e-3)
        phi = rng.normal(0, 1, k)
        delta = sense * (half_gap + np.abs(xi) / stiffness)
        # The other lines' prediction: the mesh deflected by its load, by nothing, or unknown.
        unloaded = rng.random(k) < 0.5
        from_others = phi + delta - sense * np.where(unloaded, 0.0, half_gap + np.abs(xi) / stiffness)
        from_others[rng.random(k) < 0.05] = np.nan
        args = (r, a, healthy, xi, sense_kept, 0.2, frozen, frozen_over, xi_seen, 0.5,
                bidirectional, stiffness, counts_per_rad, from_others, phi, delta, sense, half_gap)
        expected = _loss_candidate_numpy(*args)
        for fit in (loss_candidate(*args), loss_candidate.py_func(*args)):
            got = None if fit[0] < 0 else tuple(fit)
            assert got == expected, (trial, got, expected)
        if expected is not None and expected[3] in verdicts:
            verdicts[expected[3]] += 1
    assert min(verdicts.values()) > 100  # both verdicts compared, not only "cannot tell"


def test_torque_loss_step_equals_the_detectors_steps_one_by_one():
    """fdir.torque_loss_step, a REDUNDANT cycle's torque-loss numbers in one call, against the
    reference's steps (LineDetection._torque_loss_numbers without the kernel): the mesh torque
    estimate, MomentumObserver.update, TorqueLossBounds.update, the threshold, loss_candidate.
    Random machines and states; residuals over and under the threshold, judged or not."""
    from redundant_hil.supervisor.fdir import (FRICTION_SMOOTHING_RAD_S, FdirConfig, MomentumObserver, TorqueLossBounds,
                                               loss_candidate, torque_loss_step)

    rng = np.random.default_rng(13)
    fd = FdirConfig()
    candidates = under = 0
    for trial in range(1500):
        n, k = ((2, 3), (3, 4), (3, 6))[trial % 3]
        a = rng.normal(0, 1, (n, k))
        m = rng.normal(0, 1, (n, n)) + 3 * np.eye(n)
        m_prev = m + rng.normal(0, 1e-3, (n, n))
        qd, bias, accel, planned = rng.normal(0, 1, (4, n))
        healthy = rng.random(k) > 0.1
        torque = rng.normal(0, 1, k)
        xi_cmd = rng.normal(0, 1, k)
        viscous, coulomb = rng.uniform(0, 0.01, (2, k))
        sense = rng.choice([-1, 1], k)
        bidirectional = rng.random(k) < 0.15
        frozen = rng.choice([0.0, 2.0], k, p=[0.95, 0.05])
        frozen_over = rng.choice([0.0, 1.0], k, p=[0.7, 0.3])
        stiffness = rng.uniform(50.0, 5000.0, k)
        counts_per_rad = np.full(k, 4096 / (2 * math.pi)) * 100
        half_gap = np.full(k, 1e-3)
        phi, from_others = rng.normal(0, 1, (2, k))
        delta = sense * (half_gap + np.abs(torque) / stiffness)
        floor_nm = rng.choice([0.0, 0.5, 1.0, 1e3])
        judge = bool(trial % 4)

        phid = a.T @ qd
        mesh = np.where(healthy, torque - (viscous * phid + coulomb * np.tanh(phid / FRICTION_SMOOTHING_RAD_S)), 0.0)
        obs = MomentumObserver(n, fd.observer_gain_per_s, 1e-3)
        obs.r, obs.integral, obs.m_prev = rng.normal(0, 1, n), rng.normal(0, 1, n), m_prev
        # p0 such that |r| is of the order of the threshold (0.25 |A xi_cmd|, or the floor)
        integral_next = obs.integral + (a @ mesh - planned - bias + (m - m_prev) @ qd / 1e-3 + obs.r) * 1e-3
        obs.p0 = m @ qd - integral_next - rng.normal(0, 0.01, n)
        bounds = TorqueLossBounds(k, fd, 1e-3)
        bounds.dynamic_peak_nm = float(rng.uniform(0, 5))
        bounds.xi_seen = rng.normal(0, 1, k)
        r0, integral0, xi_seen0, peak0 = obs.r.copy(), obs.integral.copy(), bounds.xi_seen.copy(), bounds.dynamic_peak_nm

        r = obs.update(m, qd, a @ mesh - planned, bias)
        bounds.update(m, accel, bias, xi_cmd)
        r_norm = math.sqrt(r @ r)
        commanded = a @ xi_cmd
        expected = (-1, 0.0, 0.0, -1)
        if judge and r_norm >= max(floor_nm, fd.torque_residual_threshold * math.sqrt(commanded @ commanded)):
            expected = tuple(loss_candidate.py_func(r, a, healthy, xi_cmd, np.where(bidirectional, 0, sense), fd.fit_tolerance, frozen,
                                                    frozen_over, bounds.xi_seen, fd.loss_fraction, bidirectional, stiffness,
                                                    counts_per_rad, from_others, phi, delta, sense, half_gap))
        for f in (torque_loss_step, torque_loss_step.py_func):
            integral, xi_seen = integral0.copy(), xi_seen0.copy()
            got = f(a, m, m_prev, qd, bias, accel, planned, healthy, torque, xi_cmd, viscous, coulomb, FRICTION_SMOOTHING_RAD_S,
                    r0, integral, obs.p0, obs.gain, obs.period, xi_seen, peak0, bounds.decay, floor_nm, fd.torque_residual_threshold,
                    judge, np.where(bidirectional, 0, sense), fd.fit_tolerance, frozen, frozen_over, fd.loss_fraction, bidirectional,
                    stiffness, counts_per_rad, from_others, phi, delta, sense, half_gap)
            r_got, peak, norm, j, alpha, misfit, parity = got
            np.testing.assert_allclose(r_got, r, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(integral, obs.integral, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(xi_seen, bounds.xi_seen, rtol=1e-15)
            assert peak == pytest.approx(bounds.dynamic_peak_nm, rel=1e-12) and norm == pytest.approx(r_norm, rel=1e-12)
            assert (j, parity) == (expected[0], expected[3]), trial
            assert (alpha, misfit) == pytest.approx(expected[1:3], rel=1e-9, abs=1e-12)
        candidates += expected[0] >= 0
        under += judge and r_norm < max(floor_nm, fd.torque_residual_threshold * math.sqrt(commanded @ commanded)) and r_norm >= floor_nm
    assert candidates > 100  # candidates compared, not only "under the threshold"
    assert under > 50  # ... and residuals over the floor but under the commanded share
