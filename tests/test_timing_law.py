"""Time-optimal timing of a platform path under the sign constraints (supervisor.timing_law)."""
from __future__ import annotations

import numpy as np
import pytest

from redundant_hil import mechanism
from redundant_hil.supervisor.timing_law import (SlowedDown, TimingLimits, check_path_timing, path_coefficients, quintic_unit_speeds,
                                   time_optimal, uniform_scaling_duration)


@pytest.fixture(scope="module")
def rrr3_arc():
    model = mechanism.load("rrr3")
    limits = TimingLimits(preload_margin_nm=0.05)
    return model, limits, time_optimal(model, "arc", limits, senses=(-1,) * 6)


def test_time_optimal_arc_is_admissible_and_no_uniform_scaling_beats_it(rrr3_arc):
    """Cross-check by brute force over uniform time scalings: of the time-optimal timing
    itself, the fastest admissible scale is 1 (no faster one exists), and of the quintic
    timing, no admissible pass is shorter than the time-optimal one."""
    model, limits, res = rrr3_arc
    tp = res.trajectory
    assert res.margin_nm > -1e-6  # admissible on the exact constraints (tight: it is time-optimal)
    unit = np.asarray(tp.sd) * tp.duration_s  # the same timing stretched to 1 s
    scales = np.linspace(0.9, 1.1, 11)
    fastest = uniform_scaling_duration(model, "arc", limits, res.senses, unit, list(tp.duration_s * scales))
    assert fastest is not None and fastest >= tp.duration_s * (1 - 1e-9)
    quintic = uniform_scaling_duration(model, "arc", limits, res.senses, quintic_unit_speeds(path_coefficients(model, "arc", limits).s),
                                       list(np.arange(0.5, 8.01, 0.25)))
    # No quintic pass up to 8 s is admissible on all 151 points with this pattern, or the
    # shortest that is takes longer: either way none beats the time-optimal one.
    assert quintic is None or quintic > tp.duration_s


def test_smoothed_and_slowed_timing_stays_admissible_between_grid_points(rrr3_arc):
    model, limits, res = rrr3_arc
    fine = path_coefficients(model, "arc", limits, 401)
    smooth = res.trajectory.smoothed(0.05).scaled(0.35)
    lines = np.arange(model.k)
    assert check_path_timing(fine, smooth, lines, limits, model.array("max_torque_nm")) > 0.01
    assert check_path_timing(fine, res.trajectory, lines, limits, model.array("max_torque_nm")) == -np.inf  # over the speed bound in between


def test_slowed_down_clock_is_smooth_and_consistent():
    class Line:
        def sample(self, t):
            return np.array([t * t]), np.array([2 * t]), np.array([2.0])

    sl = SlowedDown(Line(), 0.5, 0.4, 0.2)
    for t in (0.3, 0.55, 0.65, 0.9):
        h = 1e-5
        q = [sl.sample(t + d)[0][0] for d in (-h, 0.0, h)]
        assert abs((q[2] - q[0]) / (2 * h) - sl.sample(t)[1][0]) < 1e-6
        assert abs((q[2] - 2 * q[1] + q[0]) / h**2 - sl.sample(t)[2][0]) < 1e-3
    assert abs(sl.clock(sl.time_at(1.3))[0] - 1.3) < 1e-9
    assert sl.clock(2.0)[1] == pytest.approx(0.4)


def test_the_planner_adds_no_log_handler_and_keeps_toppras_retry_notes_off_the_console(rrr3_arc):
    """Boot plans call toppra dozens of times: no call adds a console handler (each would
    print every later note once more), and toppra's notes of the retries it makes on a
    grid point just infeasible do not reach the user's console (errors still would)."""
    import logging

    model, limits, _ = rrr3_arc
    logger = logging.getLogger("toppra")
    before = list(logger.handlers)
    for _ in range(2):
        time_optimal(model, "arc", limits, senses=(-1,) * 6)
    assert logger.handlers == before
    assert logger.getEffectiveLevel() == logging.ERROR
