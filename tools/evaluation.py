"""Scenario criteria: the per-cycle evaluation of a run, the supervisor's and the plant's
summaries, and the pass/fail of every criterion (``evaluate``) into a ``RunResult``."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from redundant_hil.supervisor.stops import EXIT_OF_CAUSE, RunEnd
from redundant_hil.supervisor.supervisor import DEGRADED, REDUNDANT, SAFE_STOP, Supervisor

if TYPE_CHECKING:
    from .scenario import Scenario

ACTUATOR_FAULTS = {"power_loss", "internal", "torque_loss", "torque_stuck", "encoder_frozen"}
# Detection budgets (fault onset -> decision) at the 1 kHz default, in cycles.
LATENCY_BUDGET_CYCLES = {"power_loss": 3, "internal": 1, "torque_loss": 20, "torque_stuck": 20, "encoder_frozen": 20}


@dataclass
class RunResult:
    scenario: str
    passed: bool
    criteria: dict[str, dict]
    metrics: dict[str, Any]
    events: list[dict]

    end: dict | None = None  # RunEnd.as_dict(): why the run ended and what the controlled stop sent

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "passed": self.passed, "criteria": self.criteria, "metrics": self.metrics, "events": self.events,
                "end": self.end}

    def exit_code(self) -> int:
        """0 passed; else the class of a system end (3 boot, 4 system, 5 operator), else 1."""
        if self.passed:
            return 0
        code = EXIT_OF_CAUSE.get((self.end or {}).get("cause"))
        return 1 if code is None else code


# ---------------------------------------------------------------------------- evaluation
def first_actuator_fault_s(sc: Scenario) -> float:
    return min((f.at_s for f in sc.faults if f.kind in ACTUATOR_FAULTS), default=math.inf)


class Evaluation:
    """The per-cycle part of the criteria: tracking error before/after the first actuator
    fault and contact losses per mode. Fed once per control cycle ``c`` (0-based; the
    supervisor's time ``t_s`` and ``mode`` after its step, its reference ``q_ref``, the
    joint angles ``q`` -- the plant's truth, or the supervisor's estimate when the truth
    is not available -- and the plant's cumulative ``contact_losses`` per line, or None)."""

    def __init__(self, sc: Scenario, startup_s: float):
        k = sc.mechanism.k
        self.startup_cycles = int(round(startup_s / sc.period_s))
        self.first_fault_s = first_actuator_fault_s(sc)
        self.losses_by_mode = {REDUNDANT: np.zeros(k, int), DEGRADED: np.zeros(k, int), SAFE_STOP: np.zeros(k, int)}
        self.losses_before_fault = np.zeros(k, int)  # the backlash-free claim: none while every drive is healthy
        self.err_before = 0.0
        self.err_after = 0.0
        self.has_truth = True  # False once fed without contact losses (supervisor-only evaluation)
        self.non_finite_cycles = 0  # cycles whose q_ref or q had a NaN or an infinity
        self._prev_losses = None
        self._started = False

    def cycle(self, c: int, t_s: float, mode: str, q_ref, q, contact_losses) -> None:
        if c == self.startup_cycles:
            self._started = True  # engagement at start-up is not a loss in operation
            if contact_losses is not None:
                self._prev_losses = np.array(contact_losses, int)
        if not self._started:
            return
        if contact_losses is None:
            self.has_truth = False
        else:
            losses = np.asarray(contact_losses, int)
            new = losses - self._prev_losses
            if np.count_nonzero(new):
                self.losses_by_mode[mode] += new
                if t_s < self.first_fault_s:
                    self.losses_before_fault += new
                self._prev_losses = losses.copy()
        d = np.subtract(q_ref, q).tolist()  # n <= 3: plain floats are cheaper
        if not math.isfinite(sum(d)):  # max() would let a NaN vanish
            self.non_finite_cycles += 1
        elif mode != SAFE_STOP:
            e = max(map(abs, d))
            if t_s < self.first_fault_s:
                self.err_before = max(self.err_before, e)
            else:
                self.err_after = max(self.err_after, e)


def supervisor_summary(sv: Supervisor, events: int | None = None) -> dict:
    """What the evaluation needs from the supervisor, as plain (JSON) data; ``events``: how
    many of its mode events belong to the run (the way out's brake comes after)."""
    return {
        "startup_s": sv.config.startup_s,
        "events": [e.as_dict() for e in sv.events[:events]],
        "detections": [{"line": int(d.line), "kind": d.kind, "cycle": int(d.cycle), "detail": d.detail} for d in sv.detections],
        "wrong_sign_setpoints": int(sv.wrong_sign_setpoints),
        "bus_suspect_cycles": int(sv.silence.bus_suspect_cycles),
        # cycles per TPDO age in SYNCs (a latency all drives share; "-1": being acquired after a gap)
        "tpdo_age_cycles": {str(age): n for age, n in sorted(sv.timing.cycles_by_age.items())},
        "compute_p50_us": round(float(np.median(sv.compute_times.samples())) * 1e6, 1) if sv.compute_times.count else None,
        "overruns": int(sv.overruns),
    }


def plant_summary(rig) -> dict:
    """What the evaluation needs from the rig at the end of a run, as plain (JSON) data."""
    st = rig.state
    return {
        "mesh_reversals": st.mesh_reversals.tolist(),
        "time_out_of_contact_s": np.round(st.time_out_of_contact_s, 6).tolist(),
        "dropped_frames": int(rig.dropped_frames),
        "non_finite_plant": rig.plant_failure,
    }


def contact_loss_phases(ev: Evaluation, modes: list[str], faulted: bool) -> dict[str, np.ndarray]:
    """Contact losses per line after the start-up, split into the phases of the run: REDUNDANT
    before the first actuator fault (what ``contact_losses_redundant`` counts), REDUNDANT after
    it (the failed line's mesh opening before it is isolated), then each later mode entered."""
    redundant = ev.losses_by_mode[REDUNDANT]
    phases = {"REDUNDANT before the fault" if faulted else REDUNDANT: ev.losses_before_fault}
    if faulted:
        phases["REDUNDANT after the fault"] = redundant - ev.losses_before_fault
    for mode in (DEGRADED, SAFE_STOP):
        if mode in modes or ev.losses_by_mode[mode].any():
            phases[mode] = ev.losses_by_mode[mode]
    return phases


def evaluate(sc: Scenario, ev: Evaluation, sup: dict, plant: dict | None, wall_s: float, end: RunEnd | dict,
             timing: dict | None = None) -> RunResult:
    """The pass criteria of ``sc`` from the per-cycle ``ev``, the ``supervisor_summary``, the
    ``plant_summary`` (None: no plant truth, contact-loss criteria are not evaluated) and how
    the run ended (``end``: a run cut short by the system or the operator has not completed,
    unless the scenario expects that stop). ``timing`` (cross-process runs): in real time, its
    ``overruns`` are checked against ``max_overruns``."""
    end = end.as_dict() if isinstance(end, RunEnd) else end
    cr = sc.criteria
    line_names = [l.name for l in sc.mechanism.lines]
    truth = plant is not None and ev.has_truth
    results: dict[str, dict] = {}

    def check(name, value, limit, ok):
        results[name] = {"value": value, "limit": limit, "passed": bool(ok)}

    err_before, err_after = ev.err_before, ev.err_after
    check("tracking_error_before_fault_rad", err_before, cr.max_tracking_error_rad, err_before <= cr.max_tracking_error_rad)
    actuator_faults = [f for f in sc.faults if f.kind in ACTUATOR_FAULTS]
    if actuator_faults:
        check("tracking_error_after_fault_rad", err_after, cr.max_tracking_error_after_fault_rad, err_after <= cr.max_tracking_error_after_fault_rad)
    if truth:
        # Losses counted while REDUNDANT and before the first actuator fault: after the onset,
        # the failed line's own mesh opens before the supervisor can know (and that is the fault).
        red = int(ev.losses_before_fault.sum()) if sc.mechanism.k > sc.mechanism.n else 0
        check("contact_losses_redundant", red, cr.max_contact_losses_redundant, red <= cr.max_contact_losses_redundant)
        if cr.min_contact_losses:
            total = int(sum(v.sum() for v in ev.losses_by_mode.values()))
            check("contact_losses_min", total, cr.min_contact_losses, total >= cr.min_contact_losses)
    check("wrong_sign_setpoints", sup["wrong_sign_setpoints"], 0, sup["wrong_sign_setpoints"] == 0)
    events = sup["events"]
    modes = [events[0]["mode"]] + [e["mode"] for e in events[1:] if e["mode"] != events[0]["mode"]]
    modes = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    expected = list(cr.expected_modes) if cr.expected_modes else ([events[0]["mode"]] if not actuator_faults else None)
    if expected is not None:
        check("mode_sequence", modes, expected, modes == expected)
    if cr.expected_safe_stop_cause is not None:
        cause = next((e["cause"] for e in events if e["mode"] == SAFE_STOP), None)
        check("safe_stop_cause", cause, cr.expected_safe_stop_cause, cause == cr.expected_safe_stop_cause)
    detections = sup["detections"]
    latencies = {}
    for f in actuator_faults:
        line = line_names.index(f.target)
        det = next((d for d in detections if d["line"] == line), None)
        budget = cr.max_detection_latency_s or LATENCY_BUDGET_CYCLES[f.kind] * sc.period_s
        key = f"detection_{f.target}_{f.kind}"
        if det is None:
            check(key, None, budget, False)
            continue
        latency = det["cycle"] * sc.period_s - f.at_s
        latencies[key] = latency
        check(key + "_latency_s", round(latency, 9), budget, -1e-9 <= latency <= budget + 1e-9)
    isolated = sorted(line_names[d["line"]] for d in detections)
    wanted = sorted({f.target for f in actuator_faults})
    check("isolated_actuators", isolated, wanted, isolated == wanted)
    if truth and cr.max_contact_losses_degraded_healthy is not None:
        # Backlash-free with a spare line left: no healthy line's mesh may open in DEGRADED
        # (the failed line's own mesh rattles; that is not the claim).
        failed = {d["line"] for d in detections}
        losses = int(sum(v for i, v in enumerate(ev.losses_by_mode[DEGRADED]) if i not in failed))
        check("contact_losses_degraded_healthy_lines", losses, cr.max_contact_losses_degraded_healthy, losses <= cr.max_contact_losses_degraded_healthy)
    if timing is not None and timing.get("mode") == "realtime":
        check("overruns", timing["overruns"], cr.max_overruns, timing["overruns"] <= cr.max_overruns)
    ended_by_system = EXIT_OF_CAUSE[end["cause"]] is not None
    if ended_by_system or cr.expected_stop is not None:
        check("completed", f"{end['cause']}: {end['detail']}", cr.expected_stop or "end",
              end["cause"] == cr.expected_stop if cr.expected_stop else not ended_by_system)
    if ev.non_finite_cycles or (plant is not None and plant.get("non_finite_plant")):
        # NaN vanishes inside max(): a run with a non-finite sample never passes.
        check("finite_samples", {"non_finite_cycles": ev.non_finite_cycles, "plant": plant.get("non_finite_plant") if plant else None}, 0, False)
    per_line = lambda values: None if values is None else dict(zip(line_names, values))  # noqa: E731
    phases = contact_loss_phases(ev, modes, bool(actuator_faults)) if truth else None
    metrics = {
        "mechanism": sc.mechanism.name,
        "bus_load_worst_case": round(sc.bus_load, 4),
        "warnings": list(sc.warnings),
        "duration_s": sc.duration_s,
        "wall_s": round(wall_s, 3),
        "real_time_factor": round(sc.duration_s / wall_s, 2) if wall_s > 0 else None,
        "tracking_error_before_fault_rad": err_before,
        "tracking_error_after_fault_rad": err_after,
        "contact_losses": {mode: dict(zip(line_names, v.tolist())) for mode, v in ev.losses_by_mode.items()} if truth else None,
        "contact_losses_before_fault": dict(zip(line_names, ev.losses_before_fault.tolist())) if truth else None,
        # the same counts split by phase (they add up to the total; the first is the criterion's)
        "contact_losses_by_phase": {name: dict(zip(line_names, v.tolist())) for name, v in phases.items()} if truth else None,
        "mesh_reversals": per_line(plant["mesh_reversals"]) if plant else None,
        "time_out_of_contact_s": per_line(plant["time_out_of_contact_s"]) if plant else None,
        "modes": modes,
        "detection_latency_s": latencies,
        "detections": [{"line": line_names[d["line"]], "kind": d["kind"], "t_s": d["cycle"] * sc.period_s, "detail": d["detail"]} for d in detections],
        "bus_suspect_cycles": sup["bus_suspect_cycles"],
        "tpdo_age_cycles": sup["tpdo_age_cycles"],
        "rig_dropped_frames": plant["dropped_frames"] if plant else None,
        "compute_p50_us": sup["compute_p50_us"],
        "overruns": sup["overruns"],
        "end": end,
    }
    if not truth:
        metrics["tracking_error_of"] = "supervisor estimate (no plant truth)"
    if timing is not None:
        metrics["timing"] = timing
    return RunResult(sc.name, all(r["passed"] for r in results.values()), results, metrics, events, end)
