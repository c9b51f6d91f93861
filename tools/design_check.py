"""The closed-loop check of a designed machine (`hil design task ... --verify`).

Writes a scenario per case for the designed mechanism file: the baseline (a sine
about the design pose, timed so that the end effector stays inside the task's
velocity and acceleration specification) and a power loss of each drive in turn.
Each runs in lockstep through ``tools.scenario.run_scenario``; a duck-typed
recorder watches the setpoints for saturation. A case holds when its scenario
criteria pass (tracking, no contact loss while REDUNDANT, the degraded bound,
the modes, detection) and no setpoint reached its drive's maximum torque.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from redundant_hil.supervisor.control import Sine
from redundant_hil.tools import scenario as scen

FREQUENCY_RATIO = (0.7, 1.0)  # shoulder and elbow sine frequencies relative to the elbow's
SATURATION_FRACTION = 0.999


class SaturationWatch:
    """Records, per line, the largest |xi| / max torque and the cycles at the limit, per mode
    (the recorder interface of ``tools.scenario._run``: ``event`` and ``record_cycle``)."""

    def __init__(self, max_torque_nm, startup_s: float):
        self.max = np.asarray(max_torque_nm, dtype=float)
        self.startup_s = startup_s
        self.peak_fraction = np.zeros(self.max.size)
        self.saturated_cycles: dict[str, int] = {}

    def event(self, kind, t_s, **fields) -> None:
        pass

    def record_cycle(self, t_s, mode, q_ref, q, tau, xi_cmd, lo, hi, contact_side, mesh_torque) -> None:
        if t_s < self.startup_s:
            return
        frac = np.abs(np.asarray(xi_cmd, dtype=float)) / self.max
        self.peak_fraction = np.maximum(self.peak_fraction, frac)
        if np.any(frac >= SATURATION_FRACTION):
            self.saturated_cycles[str(mode)] = self.saturated_cycles.get(str(mode), 0) + 1


def end_effector_peaks(body, sine: Sine, duration_s: float, dt: float = 1e-3) -> tuple[float, float]:
    """Largest end-effector speed and acceleration (2-norm) along the sine over the run."""
    v_max = a_max = 0.0
    for t in np.arange(0.0, duration_s, dt):
        q, qd, qdd = sine.sample(t)
        J = body.jacobian(q)
        h = 1e-6
        jdot = (body.jacobian(q + h * qd) - body.jacobian(q - h * qd)) / (2 * h)
        v_max = max(v_max, float(np.linalg.norm(J @ qd)))
        a_max = max(a_max, float(np.linalg.norm(J @ qdd + jdot @ qd)))
    return v_max, a_max


def verification_sine(task: dict) -> tuple[Sine, dict]:
    """The baseline trajectory: amplitude_deg about the design pose, the elbow's frequency the
    largest (<= 1 Hz) that keeps speed and acceleration within the specification."""
    v = task["verify"]
    spec = task["spec"]
    amp = tuple(float(x) for x in np.radians(v["amplitude_deg"]))
    off = tuple(float(x) for x in task["pose_rad"])
    f = 1.0
    for _ in range(40):
        sine = Sine(off, amp, tuple(f * r for r in FREQUENCY_RATIO))
        speed, accel = end_effector_peaks(task["body"], sine, v["duration_s"])
        if speed <= spec["speed"] and accel <= spec["accel"]:
            break
        f *= 0.95 * min(1.0, spec["speed"] / speed if speed else 1.0, math.sqrt(spec["accel"] / accel) if accel else 1.0)
    return sine, {"elbow_frequency_hz": f, "peak_speed_mps": speed, "peak_acceleration_mps2": accel}


def scenario_tables(task: dict, design: dict, mech_file: Path, sine: Sine) -> dict[str, dict]:
    """The scenario tables (as ``tools.scenario.parse_scenario`` reads them), by case name."""
    v = task["verify"]
    base = {
        "mechanism": str(mech_file.resolve()),
        "timing": {"period_s": 0.001, "duration_s": v["duration_s"]},
        "trajectory": {"kind": "sine", "offset_rad": list(sine.offset_rad), "amplitude_rad": list(sine.amplitude_rad),
                       "frequency_hz": list(sine.frequency_hz)},
        "control": {"q0_rad": list(sine.offset_rad), "preload_margin_nm": task["spec"]["preload"]},
    }
    out = {"baseline": {**base, "name": f"{task['name']}_baseline",
                        "description": "designed machine, sine within the specification, fault-free",
                        "criteria": {"max_tracking_error_rad": v["max_tracking_error_rad"], "max_contact_losses_redundant": 0,
                                     "expected_modes": ["REDUNDANT"]}}}
    for j in range(len(design["max_torque_nm"])):
        line = f"m{j + 1}"
        out[f"power_loss_{line}"] = {
            **base, "name": f"{task['name']}_power_loss_{line}",
            "description": f"designed machine, drive {line} loses power at {v['fault_at_s']} s",
            "faults": [{"at_s": v["fault_at_s"], "target": line, "kind": "power_loss"}],
            "criteria": {"max_tracking_error_rad": v["max_tracking_error_rad"],
                         "max_tracking_error_after_fault_rad": v["max_tracking_error_after_fault_rad"],
                         "max_contact_losses_redundant": 0, "expected_modes": ["REDUNDANT", "DEGRADED"]},
        }
    return out


def toml_text(table: dict) -> str:
    """A scenario table as TOML (the keys used here only)."""
    from redundant_hil.mechanism.design import _toml_value

    lines = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, (dict, list))]
    for key, sub in table.items():
        if isinstance(sub, dict):
            lines += ["", f"[{key}]"] + [f"{k} = {_toml_value(v)}" for k, v in sub.items()]
    for fault in table.get("faults", []):
        lines += ["", "[[faults]]"] + [f"{k} = {_toml_value(v)}" for k, v in fault.items()]
    return "\n".join(lines) + "\n"


def verify(task: dict, design: dict, out_dir: Path, progress=None, cases_to_run=None) -> dict:
    """Write the mechanism and scenario files into ``out_dir`` and run every case (or only the
    names in ``cases_to_run``: "baseline", "power_loss_m1", ...)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    mech_file = out_dir / f"{task['name']}.toml"
    mech_file.write_text(design["mechanism_toml"])
    sine, timing = verification_sine(task)
    cases = {}
    for case, table in scenario_tables(task, design, mech_file, sine).items():
        if cases_to_run is not None and case not in cases_to_run:
            continue
        path = out_dir / f"{table['name']}.toml"
        path.write_text(toml_text(table))
        sc = scen.load_scenario(path)
        watch = SaturationWatch(design["max_torque_nm"], scen.STARTUP_S)
        if progress is not None:
            progress(case)
        res = scen.run_scenario(sc, recorder=watch)
        saturated = sum(watch.saturated_cycles.values())
        cases[case] = {
            "scenario": str(path), "passed": bool(res.passed and saturated == 0), "criteria_passed": res.passed,
            "failed_criteria": [k for k, c in res.criteria.items() if not c["passed"]],
            "saturated_cycles": watch.saturated_cycles, "peak_torque_fraction": watch.peak_fraction.round(4).tolist(),
            "tracking_error_rad": res.metrics["tracking_error_before_fault_rad"],
            "tracking_error_after_fault_rad": res.metrics["tracking_error_after_fault_rad"],
            "contact_losses_before_fault": res.metrics["contact_losses_before_fault"], "modes": res.metrics["modes"],
            "detection_latency_s": res.metrics["detection_latency_s"],
        }
    return {"mechanism_file": str(mech_file), "trajectory": timing, "cases": cases,
            "passed": all(c["passed"] for c in cases.values())}
