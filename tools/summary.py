"""What a run prints: the human summary (3 significant digits, units) and the JSON document.

The JSON of ``hil run --json`` and ``hil supervisor --json`` is ``RunResult.as_dict()`` with
``schema`` and ``schema_version`` first (docs/json.md); a change that renames or removes a
key raises the version.
"""
from __future__ import annotations

import json
import math

RUN_SCHEMA = "redundant-hil/run"
RUN_SCHEMA_VERSION = 1


def sig3(x: float) -> str:
    """``x`` with 3 significant digits, no exponent for everyday magnitudes."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    digits = max(0, 2 - int(math.floor(math.log10(abs(x)))))
    return f"{x:.{digits}f}" if abs(x) < 1e6 else f"{x:.3g}"


def quantity(name: str, value) -> str:
    """A criterion's value or limit in its unit, read from the name's suffix: ``_rad`` in
    mrad, ``_s`` in ms below 1 s; counts and lists as they are."""
    if value is None:
        return "none"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, int) and not name.endswith(("_rad", "_s")):
        return str(value)
    if name.endswith("_rad"):
        return f"{sig3(value * 1e3)} mrad"
    if name.endswith("_s"):
        return f"{sig3(value * 1e3)} ms" if abs(value) < 1 else f"{sig3(value)} s"
    return sig3(value)


def summary_text(result, sc) -> str:
    """The summary ``hil run`` and ``hil demo`` print for ``result`` (a RunResult) of ``sc``."""
    m = result.metrics
    lines = [f"scenario {sc.name} ({sc.mechanism.name}, {sc.duration_s:g} s simulated in {sig3(m['wall_s'])} s wall, "
             f"{sig3(m['real_time_factor'])}x real time)"]
    lines += [f"warning: {w}" for w in sc.warnings]
    lines.append("modes: " + " -> ".join(m["modes"]))
    for ev in result.events[1:]:
        who = "" if ev["actuator"] is None else f" drive {sc.mechanism.lines[ev['actuator']].name} (node {ev['node_id']})"
        lines.append(f"  t = {ev['t_s']:.3f} s  {ev['mode']}: {ev['cause']}{who}  {ev['detail']}")
    for key, lat in m["detection_latency_s"].items():
        lines.append(f"detection latency {key.removeprefix('detection_')}: {quantity('_s', lat)}")
    of = f" of the {m['tracking_error_of']}" if "tracking_error_of" in m else ""
    after = f", after {quantity('_rad', m['tracking_error_after_fault_rad'])}" if "tracking_error_after_fault_rad" in result.criteria else ""
    lines.append(f"tracking error{of} (max |q_ref - q|): before fault {quantity('_rad', m['tracking_error_before_fault_rad'])}{after}")
    phases = m.get("contact_losses_by_phase")
    if phases is None:
        lines.append("contact losses per line: unknown (no plant truth)")
    else:
        lines.append("contact losses per line (after the start-up):")
        width = max(len(p) for p in phases)
        for phase, per_line in phases.items():
            lines.append(f"  {phase:<{width}}  " + "  ".join(f"{name}={v}" for name, v in per_line.items()))
    ages = {age: n for age, n in m["tpdo_age_cycles"].items() if age != "0"}
    if ages or m["bus_suspect_cycles"]:
        shown = ", ".join(f"{n} cycles {'being acquired' if age == '-1' else f'{age} SYNCs old'}" for age, n in ages.items())
        lines.append(f"TPDO timing: {m['bus_suspect_cycles']} cycles with several drives silent" + (f"; TPDOs {shown}" if shown else ""))
    t = m.get("timing")
    if t is not None:
        ct = t["cycle_time"]
        lines.append(f"timing ({t['mode']}): {t['cycles']} cycles at {sig3(t['achieved_rate_hz'])} Hz; cycle time p50/p99/max "
                     f"{sig3(ct['p50_us'])}/{sig3(ct['p99_us'])}/{sig3(ct['max_us'])} us; overruns {t['overruns']}, "
                     f"skipped slots {t['skipped_slots']}, cycles with TPDOs missing at the deadline {t['late_tpdo_cycles']}")
    lines.append("criteria:")
    for name, c in result.criteria.items():
        lines.append(f"  [{'PASS' if c['passed'] else 'FAIL'}] {name}: {quantity(name, c['value'])} (limit {quantity(name, c['limit'])})")
    end = result.end or {}
    if end and end["cause"] not in ("end", "safe_stop"):
        lines.append(f"ended: {end['cause']}: {end['detail']}; controlled stop: {'; '.join(end['stop_frames']) or 'nothing sent'}")
    lines.append("RESULT: " + ("PASS" if result.passed else "FAIL"))
    return "\n".join(lines)


def run_document(result) -> dict:
    """The JSON document of a run (docs/json.md)."""
    return {"schema": RUN_SCHEMA, "schema_version": RUN_SCHEMA_VERSION, **result.as_dict()}


def print_json(result) -> None:
    print(json.dumps(run_document(result), indent=2, default=str))
