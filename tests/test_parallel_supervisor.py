"""Closed-loop pieces for the 3-RRR / 3-RPR (Mao 2012) that the shipped scenarios rely on:
the "path" trajectory kind and its cutting force, the planned-load feedforward, the
per-cycle preload of the allocator, and the sign-pattern choice after a drive failure.

Measured here: sign patterns feasible on the planned closed-loop motion (see the last
test): 3-RRR circle 18, spiral 18, circle + 100 N 9, arc (6 s pass) 1 of 64 (------; none
in 1.2 s or below 5 s); 3-RPR circle 10, spiral 9, arc (6 s) 1 (+-+-++; none below 5 s). After a failure (rrr3 on the 1 Hz circle of scenarios/rrr3_circle.toml, failure at 0.9 s,
sign patterns over the next 1 s of the plan with mesh and drive torque on the preload
side, within 70 % of max torque):
  b1 lost: kept (-+-++), b2 lost: none feasible -> SAFE_STOP, b3 lost: ----+ (s2 flipped),
  s1 lost: none feasible -> SAFE_STOP, s2 / s3 lost: kept (--+-+).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from redundant_hil.mechanism import parallel_paths as pp
from redundant_hil.mechanism.files import read_toml
from redundant_hil.mechanism.parallel import pattern_margin
from redundant_hil.supervisor.allocation import TorqueAllocator
from redundant_hil.supervisor.control import CuttingPath
from redundant_hil.tools.scenario import SCENARIO_DIR, ScenarioError, build, load_scenario, parse_scenario
from redundant_hil.tools.scenario import _load_fn, _planned_load_fn


def test_cutting_path_starts_and_stops_at_rest_on_the_printed_path():
    for name in pp.PATHS:
        traj = CuttingPath(name, duration_s=1.2)
        for t, s in ((0.0, 0.0), (1.2, 1.0), (-0.3, 0.0), (2.0, 1.0)):
            q, qd, qdd = traj.sample(t)
            assert np.allclose(q, pp.point(name, s).pose) and np.allclose(qd, 0.0) and np.allclose(qdd, 0.0)
        q, qd, _ = traj.sample(0.6)  # mid-way: on the path, moving along it
        assert np.allclose(q, pp.point(name, 0.5).pose)
        assert np.allclose(qd, pp.point(name, 0.5).dpose_ds * 1.875 / 1.2)  # quintic peak rate 15/8
        w = traj.process_wrench(0.6, 100.0)
        assert np.isclose(np.linalg.norm(w[:2]), 100.0) and abs(w[2]) < 1e-12
        assert np.isclose(w[:2] @ qd[:2], 100.0 * np.linalg.norm(qd[:2]))  # tangent, along the motion
    with pytest.raises(ValueError, match="path = 'ellipse'"):
        CuttingPath("ellipse", 1.0)


def _scenario(name: str) -> dict:
    return read_toml(SCENARIO_DIR / name, "scenario file")


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda d: d["trajectory"].update(path="ellipse"), "trajectory.path = 'ellipse': expected one of"),
        (lambda d: d["trajectory"].pop("path"), "trajectory.path = None"),
        (lambda d: d["load"].update(path_force_n=-5.0), "load.path_force_n = -5.0: expected a force in N >= 0"),
        (lambda d: d["control"].update(feedforward_load="yes"), "control.feedforward_load = 'yes': expected true or false"),
        (lambda d: d.pop("load"), "control.feedforward_load = True: expected false, or a [load]"),
        (lambda d: d["trajectory"].update(speed=2.0), "unknown key(s) ['speed']"),
    ],
)
def test_bad_path_and_load_keys_are_named(edit, expected):
    data = _scenario("rrr3_circle_cutting.toml")
    edit(data)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert expected in str(err.value)


def test_path_kinds_only_where_they_mean_something():
    data = _scenario("arm2_baseline.toml")
    data["trajectory"] = {"kind": "path", "path": "circle"}
    with pytest.raises(ScenarioError, match='trajectory.kind = .path.: expected a joint-space kind'):
        parse_scenario(data)
    data = _scenario("rrr3_circle.toml")
    data["load"] = {"path_force_n": 100.0}
    with pytest.raises(ScenarioError, match='load.path_force_n = 100.0: expected a force along a .trajectory. of kind "path"'):
        parse_scenario(data)


def test_planned_load_is_the_rigs_load_reversed_and_off_by_default():
    sc = load_scenario(SCENARIO_DIR / "rrr3_circle_cutting.toml")
    assert sc.feedforward_load and sc.q0_rad == tuple(pp.point("circle", 0.0).pose)  # homed at the path start
    load, planned = _load_fn(sc), _planned_load_fn(sc)
    for t in (0.0, 0.25, 0.7, 1.3):
        assert np.array_equal(planned(t), -load(t))
    assert np.allclose(load(0.1), 0.0)  # faded in after the start-up
    t = 0.2 + 0.6  # trajectory half way (supervisor start-up 0.2 s)
    assert np.allclose(-load(t), sc.trajectory.process_wrench(0.6, 100.0))
    unknown = dataclasses.replace(sc, feedforward_load=False)
    assert _planned_load_fn(unknown) is None and _load_fn(unknown) is not None


def test_per_cycle_preload_raises_the_sign_bounds_and_matches_cvxpy():
    sc = load_scenario(SCENARIO_DIR / "rrr3_circle.toml")
    a = sc.model.structure_matrix(np.array(sc.q0_rad))
    sense = sc.model.array("preload_sense")
    alloc = TorqueAllocator(3, 6, sense, 0.05, 3.0)
    tau = np.array([20.0, -5.0, 0.3])
    extra = np.array([0.05, 0.3, 0.05, 0.05, 0.2, 0.05])
    fast = alloc.solve(tau, a, preload_nm=extra)
    ref = alloc.solve_reference(tau, a, preload_nm=extra)
    assert fast.feasible and np.all(sense * fast.xi >= extra - 1e-12)
    assert np.allclose(fast.xi, ref.xi, atol=1e-6)
    lo, hi = alloc.box(preload_nm=extra)
    assert np.allclose(np.where(sense > 0, lo, -hi), extra)
    base = alloc.solve(tau, a)  # without it: the constructor's margin, as before
    assert np.all(sense * base.xi >= 0.05 - 1e-12) and np.any(sense * base.xi < extra - 1e-6)


def test_pattern_margin_with_per_point_bounds_equals_the_scalar_form():
    sc = load_scenario(SCENARIO_DIR / "rrr3_circle.toml")
    path = pp.sample("circle", 21)
    a = [sc.model.structure_matrix(q) for q in path.poses]
    s = sc.model.array("preload_sense")
    scalar = pattern_margin(a, path.tau, s, 3.0)
    assert math.isclose(pattern_margin(a, path.tau, s, np.full((21, 6), 3.0)), scalar, rel_tol=1e-9)
    assert pattern_margin(a, path.tau, s, np.full((21, 6), 0.01)) == -math.inf  # 100 N needs more than 10 mN m


@pytest.fixture(scope="module")
def choices_after_failure():
    """What the supervisor decides when each drive of rrr3 fails at 0.9 s on the circle."""
    sc = load_scenario(SCENARIO_DIR / "rrr3_circle.toml")
    rig, master, sv, buses = build(sc)
    out = {}
    try:
        sv.t_s, sv._booted = 0.9, True
        windows = []
        sv.master.queue_torque_window = lambda node, neg, pos: windows.append(node)
        for j, line in enumerate(sv.model.lines):
            sense0 = sv.sense.copy()
            sv.healthy[:] = True
            sv.healthy[j] = False
            sv.mode, n_events, windows[:] = "DEGRADED", len(sv.events), []
            sv._choose_sign_pattern(f"{line.name} lost")
            ev = sv.events[-1] if len(sv.events) > n_events else None
            flipped = [sv.model.lines[i].name for i in np.flatnonzero(sv.sense != sense0)]
            out[line.name] = (sv.mode, ev.cause if ev else None, flipped, [sv.nodes.index(n) for n in windows])
            sv.sense[:] = sense0
    finally:
        for b in buses:
            b.shutdown()
    return out


def test_sign_pattern_after_a_failure_fewest_flips_or_a_controlled_stop(choices_after_failure):
    c = choices_after_failure
    for kept in ("b1", "s2", "s3"):
        assert c[kept] == ("DEGRADED", "sign pattern kept", [], [])
    assert c["b3"] == ("DEGRADED", "sign pattern re-chosen", ["s2"], [4])  # new torque window on s2 only
    for stop in ("b2", "s1"):
        assert c[stop][:3] == ("SAFE_STOP", "no feasible sign pattern", [])


def test_sign_patterns_feasible_on_the_planned_closed_loop_motion():
    """Which of the 64 patterns hold the preload margin on drive *and* mesh torque (rotor
    shares included) within 70 % of max torque, over each shipped trajectory as planned
    (dynamics, not the static cutting-force table of test_parallel.py). The arcs, in 6 s,
    have one each (in 1.2 s none: the rotors of leg 2, whose wrist passes within 14.7 mm
    of its base joint)."""
    import itertools

    counts, chosen = {}, {}
    for name in ("rrr3_circle", "rrr3_spiral", "rrr3_arc", "rrr3_circle_cutting", "rpr3_circle", "rpr3_spiral", "rpr3_arc"):
        sc = load_scenario(SCENARIO_DIR / f"{name}.toml")
        rig, master, sv, buses = build(sc)
        try:
            plan = sv.planned_motion(getattr(sc.trajectory, "end_s", None))
            ok = {s for s in itertools.product((1, -1), repeat=6) if sv.pattern_margin(plan, s) >= sc.preload_margin_nm}
            counts[name] = len(ok)
            sv.boot()  # plans the pattern on the trajectory: kept, re-chosen or refused
            chosen[name] = None if sv.mode == "SAFE_STOP" else "".join("+" if v > 0 else "-" for v in sv.sense)
            assert chosen[name] is None or tuple(sv.sense) in ok
        finally:
            for b in buses:
                b.shutdown()
    assert counts == {"rrr3_circle": 18, "rrr3_spiral": 18, "rrr3_arc": 1, "rrr3_circle_cutting": 9,
                      "rpr3_circle": 10, "rpr3_spiral": 9, "rpr3_arc": 1}  # fmt: skip
    assert chosen == {"rrr3_circle": "--+-++", "rrr3_spiral": "--+-++", "rrr3_arc": "------", "rrr3_circle_cutting": "--+-++",
                      "rpr3_circle": "-+-++-", "rpr3_spiral": "-+-+--", "rpr3_arc": "+-+-++"}  # fmt: skip


def test_allocation_is_made_for_the_pose_where_the_torque_acts():
    """A torque computed from the TPDOs of SYNC k acts from SYNC k + 1 to k + 2; with a
    pose-dependent A(q) the supervisor allocates for q + 1.5 T qd_ref. Allocated at the
    measured pose, the internal preload leaks a wrench d(A xi)/dq (q_act - q) (near the
    folded leg of the 3-RRR on Mao's arc ~950 /s^2 per unit inertia, over kp) and the
    arc diverged in closed loop (scenarios/rrr3_arc.toml)."""
    from redundant_hil.supervisor.supervisor import COMMAND_DELAY_PERIODS

    sc = load_scenario(SCENARIO_DIR / "rrr3_arc.toml")
    rig, master, sv, buses = build(sc)
    try:
        sv.boot()
        for _ in range(int(round(0.9 / sc.period_s))):  # 0.2 s start-up + 0.7 s of motion
            master.send_sync()
            master.collect()
            sv.step()
        assert sv.mode == "REDUNDANT"
        qd_ref = sc.trajectory.sample(sv.t_s - sv.config.startup_s)[1]
        q_act = sv.q + COMMAND_DELAY_PERIODS * sc.period_s * qd_ref
        assert np.allclose(sv.model.structure_matrix(q_act) @ sv.xi_cmd, sv.tau, atol=1e-8)
        assert not np.allclose(sv.model.structure_matrix(sv.q) @ sv.xi_cmd, sv.tau, atol=1e-4)
        assert np.all(sv.sense * sv.xi_cmd >= sc.preload_margin_nm - 1e-12)
    finally:
        for b in buses:
            b.shutdown()


def test_failure_plans_made_at_boot_on_the_circle():
    """Every single failure's reaction is decided at boot (patterns.failure_plans): where a
    pattern within one flip holds it holds at the planned speed; where none does (b2, s1),
    the plan is a controlled stop whose cause says how much preload is left even at rest."""
    import re

    from redundant_hil.supervisor import patterns

    rig, master, sv, buses = build(load_scenario(SCENARIO_DIR / "rrr3_power_loss_b2.toml"))
    try:
        boot_senses = sv.model.array("preload_sense").astype(int)
        sv.boot()
        plans = {sv.model.lines[j].name: p for j, p in sv.failure_plans.items()}
        assert set(plans) == {"b1", "b2", "b3", "s1", "s2", "s3"}
        for kept in ("b1", "s2", "s3"):
            p = plans[kept]
            assert p.rate == 1.0 and p.flipped == () and p.cause == "sign pattern kept" and np.array_equal(p.senses, boot_senses)
        s2 = [l.name for l in sv.model.lines].index("s2")
        assert plans["b3"].flipped == (s2,) and plans["b3"].rate == 1.0 and plans["b3"].cause == "sign pattern re-chosen"
        for stop in ("b2", "s1"):
            p = plans[stop]
            assert p.senses is None and p.cause == "no feasible sign pattern" and p.event.startswith(f"{stop} lost (plan made at boot): ")
            left = float(re.search(r"at rest on the path the best of them keeps ([0-9.]+) N m of the 0.05 N m needed", p.detail).group(1))
            assert left < sv.config.preload_margin_nm
            healthy = np.ones(sv.k, bool)
            healthy[[l.name for l in sv.model.lines].index(stop)] = False
            assert patterns.at_rest_margin(sv, healthy, patterns.plan_span_s(sv), 1) == pytest.approx(left, abs=5e-4)
        healthy = np.ones(sv.k, bool)
        healthy[0] = False  # b1 lost: its kept pattern holds at rest as well
        assert patterns.at_rest_margin(sv, healthy, patterns.plan_span_s(sv), 0) >= sv.config.preload_margin_nm
    finally:
        for b in buses:
            b.shutdown()
