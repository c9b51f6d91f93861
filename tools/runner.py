"""Run a scenario with its logs and plot: the shared path of `hil run` and `hil demo`."""
from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path

import can

from redundant_hil.supervisor.stops import RunEnd

from .compile_notice import compile_notice
from .scenario import RunResult, Scenario, _run, build, open_lockstep_bus


class OperatorStop:
    """SIGINT and SIGTERM set ``event`` (the run then takes its way out: brake, quick stop,
    NMT stop) instead of raising wherever the process happens to be; ``restore()`` (or the
    end of a ``with`` block) puts the handlers before back."""

    def __init__(self):
        self.event = threading.Event()
        self._old = {s: signal.signal(s, lambda signum, frame: self.event.set()) for s in (signal.SIGINT, signal.SIGTERM)}

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __enter__(self) -> threading.Event:
        return self.event

    def __exit__(self, *exc) -> None:
        self.restore()


def print_end(prog: str, end: RunEnd) -> None:
    """The one line on stderr naming how the run ended and what its controlled stop sent."""
    print(f"{prog}: {end.line()}", file=sys.stderr, flush=True)


def run_with_logs(sc: Scenario, folder: Path | None, can_log: str = "can.log", plot: Path | None = None, show_progress: bool = True,
                  prog: str = "hil run") -> RunResult:
    """Run ``sc`` in lockstep; with ``folder``, write signals.csv, events.jsonl and the CAN log
    there (kept up to a failure), and a PNG when ``plot`` is given. SIGINT/SIGTERM end the run
    through its way out; a run ended by the system or the operator prints one line.
    Every compiled kernel of the run is compiled (said on stderr) or loaded before its
    first cycle, so the progress bar starts when the run does."""
    with compile_notice(prog):
        rig, master, sv, buses = build(sc)
        try:
            sv.warm_up()
        except BaseException:
            for b in buses:
                b.shutdown()
            raise
    recorder = None
    try:
        if folder is not None:
            from .recording import RunRecorder

            recorder = RunRecorder(folder, sc.mechanism.joint_names, [l.name for l in sc.mechanism.lines], can_log=can_log)
            # A passive node on the same virtual channel sees every frame, both directions.
            sniffer = open_lockstep_bus(buses[0].channel_id)
            buses = (*buses, sniffer)
            rig.on_cycle = lambda: _drain_into(sniffer, recorder, rig.t_s)
        progress = _progress_bar(sc) if show_progress else None
        with OperatorStop() as stop:
            result = _run(sc, rig, master, sv, recorder, progress, stop, on_end=lambda end: print_end(prog, end))
        if progress is not None:
            progress(1.0)
        if recorder is not None:
            _drain_into(sniffer, recorder, rig.t_s)  # the way out's frames, after the last SYNC
            recorder.event("result", result.end["t_s"], passed=result.passed, criteria=result.criteria)
        return result
    finally:
        if recorder is not None:
            recorder.close()
            if plot is not None:
                from .plotting import plot_run

                plot_run(folder, plot, title=f"{sc.name}: {sc.description}")
        for b in buses:
            b.shutdown()


def _drain_into(bus: can.BusABC, recorder, t_s: float) -> None:
    msg = bus.recv(0.0)
    while msg is not None:
        recorder.on_frame(msg, t_s)
        msg = bus.recv(0.0)


def _progress_bar(sc: Scenario):
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=100, desc=sc.name, unit="%", leave=False)

    def update(fraction: float) -> None:
        bar.n = int(fraction * 100)
        bar.refresh()
        if fraction >= 1.0:
            bar.close()

    return update


def summary_text(result: RunResult, sc: Scenario) -> str:
    m = result.metrics
    lines = [f"scenario {sc.name} ({sc.mechanism.name}, {sc.duration_s:g} s simulated in {m['wall_s']:.2f} s wall, {m['real_time_factor']}x real time)"]
    lines += [f"warning: {w}" for w in sc.warnings]
    lines.append("modes: " + " -> ".join(m["modes"]))
    for ev in result.events[1:]:
        who = "" if ev["actuator"] is None else f" drive {sc.mechanism.lines[ev['actuator']].name} (node {ev['node_id']})"
        lines.append(f"  t = {ev['t_s']:.3f} s  {ev['mode']}: {ev['cause']}{who}  {ev['detail']}")
    for key, lat in m["detection_latency_s"].items():
        lines.append(f"detection latency {key.removeprefix('detection_')}: {lat * 1e3:.1f} ms")
    of = f" of the {m['tracking_error_of']}" if "tracking_error_of" in m else ""
    lines.append(f"tracking error{of} (max |q_ref - q|): before fault {m['tracking_error_before_fault_rad'] * 1e3:.2f} mrad, after {m['tracking_error_after_fault_rad'] * 1e3:.2f} mrad")
    if m["contact_losses"] is None:
        lines.append("contact losses per line: unknown (no plant truth)")
    else:
        lines.append("contact losses per line:")
        for mode, per_line in m["contact_losses"].items():
            lines.append(f"  {mode:<10} " + "  ".join(f"{name}={v}" for name, v in per_line.items()))
    ages = {age: n for age, n in m["tpdo_age_cycles"].items() if age != "0"}
    if ages or m["bus_suspect_cycles"]:
        shown = ", ".join(f"{n} cycles {'being acquired' if age == '-1' else f'{age} SYNCs old'}" for age, n in ages.items())
        lines.append(f"TPDO timing: {m['bus_suspect_cycles']} cycles with several drives silent" + (f"; TPDOs {shown}" if shown else ""))
    t = m.get("timing")
    if t is not None:
        ct = t["cycle_time"]
        lines.append(f"timing ({t['mode']}): {t['cycles']} cycles at {t['achieved_rate_hz']} Hz; cycle time p50/p99/max "
                     f"{ct['p50_us']}/{ct['p99_us']}/{ct['max_us']} us; overruns {t['overruns']}, skipped slots {t['skipped_slots']}, "
                     f"cycles with TPDOs missing at the deadline {t['late_tpdo_cycles']}")
    lines.append("criteria:")
    for name, c in result.criteria.items():
        lines.append(f"  [{'PASS' if c['passed'] else 'FAIL'}] {name}: {c['value']} (limit {c['limit']})")
    end = result.end or {}
    if end and end["cause"] not in ("end", "safe_stop"):
        lines.append(f"ended: {end['cause']}: {end['detail']}; controlled stop: {'; '.join(end['stop_frames']) or 'nothing sent'}")
    lines.append("RESULT: " + ("PASS" if result.passed else "FAIL"))
    return "\n".join(lines)


def print_json(result: RunResult) -> None:
    print(json.dumps(result.as_dict(), indent=2, default=str))
