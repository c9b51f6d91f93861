"""`hil bench`, the failure reaction's cycle: is the cycle that isolates a failure, or any of
those after it, longer than the longest cycle without a failure in the same run?

Each scenario runs in lockstep several times, round robin with the others, with the
supervisor warmed up first (its compiled kernels loaded, as a real-time run does); every
``Supervisor.step`` is timed (``compute_times``). A lockstep run repeats the same work
cycle for cycle, so each cycle's time is the minimum over the repeats: what the cycle
costs, without the machine's own interruptions (timeit's rule). Fault-free part: the
cycles before the fault's onset (after the first); reaction: the isolation cycle and the
``WINDOW_CYCLES`` after it. ``reaction_times`` measures one scenario alone.
"""
from __future__ import annotations

import numpy as np

from .scenario import SCENARIO_DIR, build, load_scenario

# A still-redundant reaction with a flip (b3: s2's window over SDO), one with no plan
# (b2: SAFE_STOP, five windows opened), one that leaves no spare line (arm2: two
# windows opened, non-redundant tracking); and arm2's other detectors' isolations (the
# residual's column fit and parity check, the stuck and frozen detectors' alarms).
SCENARIOS = ("rrr3_power_loss_b3", "rrr3_power_loss_b2", "arm2_power_loss_m1",
             "arm2_torque_loss_m1", "arm2_torque_stuck_m1", "arm2_encoder_frozen_m1")
REPEATS = {True: 1, False: 5}  # quick (structure only: one run keeps its noise) / full
WINDOW_CYCLES = 25  # the isolation cycle and the 24 after it (50 ms at 500 Hz)


def step_times(sc) -> tuple[dict[int, float], int]:
    """One lockstep run of ``sc``: {master cycle: Supervisor.step seconds} and the cycle that
    isolated the first failure (-1: none)."""
    from redundant_hil.supervisor.operation import Operation

    rig, master, sv, buses = build(sc)
    times: dict[int, float] = {}

    def cycle() -> None:
        master.send_sync()
        master.collect()
        sv.step()
        times[master.cycle] = sv.compute_times.last_s

    try:
        Operation(sv, cycle, warm_up=True).run(int(round(sc.duration_s / sc.period_s)))
    finally:
        for b in buses:
            b.shutdown()
    return times, (sv.detections[0].cycle if sv.detections else -1)


def reaction_times(sc, repeats: int) -> dict:
    """The reaction's longest cycle against the fault-free part's (module doc), in us."""
    return reaction_figures(sc, [step_times(sc) for _ in range(repeats)])


def reaction_figures(sc, runs: list[tuple[dict[int, float], int]]) -> dict:
    """``reaction_times`` from runs of ``sc`` already made (``step_times``)."""
    repeats = len(runs)
    isolation = runs[0][1]
    if isolation < 0 or any(r[1] != isolation for r in runs):
        return {"error": f"isolation cycles {[r[1] for r in runs]}: expected the same failure isolated in every run"}
    cycles = sorted(set.intersection(*(set(t) for t, _ in runs)))
    cyc = np.array(cycles)
    t = np.array([min(times[c] for times, _ in runs) for c in cycles])
    onset_s = min(f.at_s for f in sc.faults)
    free = (cyc > 1) & (cyc * sc.period_s < onset_s)
    window = (cyc >= isolation) & (cyc < isolation + WINDOW_CYCLES)
    free_max, react_max = float(t[free].max()), float(t[window].max())
    us = lambda x: round(x * 1e6, 1)  # noqa: E731
    return {
        "repeats": repeats,
        "isolation_cycle": int(isolation),
        "fault_free_cycles": int(np.count_nonzero(free)),
        "fault_free_p50_us": us(np.median(t[free])),
        "fault_free_max_us": us(free_max),
        "fault_free_max_cycle": int(cyc[free][np.argmax(t[free])]),
        "isolation_cycle_us": us(float(t[cyc == isolation][0])),
        "reaction_max_us": us(react_max),
        "reaction_max_cycle": int(cyc[window][np.argmax(t[window])]),
        "ratio": round(react_max / free_max, 3),
        "target_met": bool(react_max <= free_max),
        "per_run_max_us": [{"fault_free": us(max(v for c, v in times.items() if 1 < c and c * sc.period_s < onset_s)),
                            "reaction": us(max(v for c, v in times.items() if isolation <= c < isolation + WINDOW_CYCLES))}
                           for times, _ in runs],
    }


def bench_reaction(quick: bool) -> dict:
    """Section 7. The repeats go round robin over the scenarios (as the lockstep section's do):
    the host's slow phases last seconds, and one that covered a scenario's repeats in a row
    would raise its every cycle's minimum (one run's fault-free median at 278 us against
    171-186 otherwise)."""
    scenarios = {name: load_scenario(SCENARIO_DIR / f"{name}.toml") for name in SCENARIOS}
    runs: dict[str, list] = {name: [] for name in SCENARIOS}
    for _ in range(REPEATS[quick]):
        for name, sc in scenarios.items():
            runs[name].append(step_times(sc))
    return {name: reaction_figures(scenarios[name], runs[name]) for name in SCENARIOS}


def reaction_text(section: dict) -> list[str]:
    lines = [f"7 failure reaction (Supervisor.step, per cycle the minimum over the repeats; reaction = isolation cycle "
             f"+ {WINDOW_CYCLES - 1} after)   fault-free p50 / max     reaction max (isolation)   ratio"]
    for name, r in section.items():
        if "error" in r:
            lines.append(f"  {name:<22} error: {r['error']}")
            continue
        lines.append(f"  {name:<22} {r['fault_free_p50_us']:7.0f} / {r['fault_free_max_us']:6.0f} us   "
                     f"{r['reaction_max_us']:6.0f} us ({r['isolation_cycle_us']:.0f})   {r['ratio']:5.2f}  "
                     f"(target <= 1: {'met' if r['target_met'] else 'NOT met'})")
    return lines
