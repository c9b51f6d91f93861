"""Run a scenario with its logs and plot: the shared path of `hil run` and `hil demo`."""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import can

from redundant_hil.supervisor.stops import RunEnd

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
    through its way out; a run ended by the system or the operator prints one line."""
    rig, master, sv, buses = build(sc)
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
            recorder.event("result", result.end["t_s"], passed=result.passed, criteria=result.criteria,
                           contact_losses=result.metrics["contact_losses_by_phase"])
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
