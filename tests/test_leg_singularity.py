"""Type-I (leg) singularities of the parallel machines: the index
(ParallelTransmission.leg_singularity), its report on the plan, the plan refused at boot
and the machine stopped in the cycle when a leg comes closer than min_leg_index."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from redundant_hil.mechanism.parallel import LINK_M, rpr3, rrr3
from redundant_hil.supervisor.supervisor import SAFE_STOP
from redundant_hil.tools.scenario import SCENARIO_DIR, build, load_scenario

CIRCLE = SCENARIO_DIR / "rrr3_circle.toml"


def stretched_leg_pose(tr, leg: int, fraction: float) -> np.ndarray:
    """A pose whose wrist of ``leg`` lies ``fraction`` of the way to the fully stretched
    2 LINK_M from its base joint, the platform angle and the other legs as at the start."""
    q = np.array([0.1, 0.1, math.pi / 6])
    base = tr.base_points_m[leg]
    offset = tr.wrist_offsets_m(q)[leg]
    direction = (q[:2] + offset - base) / np.linalg.norm(q[:2] + offset - base)
    q[:2] = base + direction * 2 * LINK_M * fraction - offset
    return q


def test_the_rrr_index_is_the_elbow_sine_and_vanishes_with_a_stretched_leg():
    tr = rrr3().transmission
    q = np.array([0.1, 0.1, math.pi / 6])
    assert np.allclose(tr.leg_singularity(q), np.abs(np.sin(tr.joint_coordinates(q)[3:])))
    near = tr.leg_singularity(stretched_leg_pose(tr, 1, 1 - 1e-6))
    assert near[1] < 0.01 and min(near[0], near[2]) > 0.1  # only that leg is near its singularity


def test_the_rpr_index_is_the_leg_length_over_the_link():
    tr = rpr3().transmission
    q = np.array([0.0, 0.1, math.pi / 6])
    d = q[:2] + tr.wrist_offsets_m(q) - tr.base_points_m
    assert np.allclose(tr.leg_singularity(q), np.linalg.norm(d, axis=1) / LINK_M)


def booted_circle(min_leg_index: float | None = None):
    rig, master, sv, buses = build(load_scenario(CIRCLE))
    if min_leg_index is not None:
        sv.config = dataclasses.replace(sv.config, min_leg_index=min_leg_index)
    sv.boot()
    return rig, master, sv, buses


def close(buses):
    for b in buses:
        b.shutdown()


def test_the_plan_reports_the_leg_closest_to_its_singularity():
    rig, master, sv, buses = booted_circle()
    try:
        plan = sv.planned_motion(1.0)
        smallest = float(np.min(plan.leg_index))
        assert 0.05 < smallest < 0.5  # the circle stays clear of the 0.02 limit
        assert f"smallest leg singularity index ahead {smallest:.3f}" in sv.events[-1].detail
        assert sv.mode != SAFE_STOP
    finally:
        close(buses)


def test_a_plan_that_brings_a_leg_below_min_leg_index_is_refused_at_boot():
    rig, master, sv, buses = booted_circle(min_leg_index=0.5)
    try:
        assert sv.mode == SAFE_STOP
        ev = sv.events[-1]
        assert ev.cause == "leg singularity ahead" and "below min_leg_index = 0.5" in ev.detail
    finally:
        close(buses)


def test_a_leg_below_min_leg_index_in_the_cycle_stops_the_machine():
    rig, master, sv, buses = booted_circle()
    try:
        now = float(np.min(sv._legs(sv.q)))
        sv.config = dataclasses.replace(sv.config, min_leg_index=now + 0.05)  # as if the machine had drifted there
        for _ in range(int(round(sv.config.startup_s / sv.config.period_s)) + 3):
            master.send_sync()
            master.collect()
            sv.step()
            if sv.mode == SAFE_STOP:
                break
        assert sv.mode == SAFE_STOP
        ev = next(e for e in sv.events if e.mode == SAFE_STOP)
        assert ev.cause == "leg singularity" and "(type-I singularity at 0)" in ev.detail
        assert sv._started  # not before tracking begins: the start-up only ramps the preload
    finally:
        close(buses)


@pytest.mark.parametrize("fraction", [0.9, 0.99])
def test_the_index_falls_as_a_leg_stretches(fraction):
    tr = rrr3().transmission
    far = tr.leg_singularity(stretched_leg_pose(tr, 0, 0.8))[0]
    assert tr.leg_singularity(stretched_leg_pose(tr, 0, fraction))[0] < far
