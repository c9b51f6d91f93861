"""Run a scenario with its logs and plot: the shared path of `hil run` and `hil demo`."""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path


from redundant_hil.supervisor.stops import RunEnd

from .compile_notice import compile_notice
from .scenario import RunResult, Scenario, _run, build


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


def run_with_logs(sc: Scenario, folder: Path | None, can_log: Path | str | None = "can.log", plot: Path | None = None,
                  show_progress: bool = True, prog: str = "hil run", channel: str = "can0") -> RunResult:
    """Run ``sc`` in lockstep and write what is asked, nothing else:

    - ``folder``: signals.csv, events.jsonl and run.json there (kept up to a failure), and the
      CAN log ``can_log`` (a name inside ``folder`` or a path);
    - no ``folder``: the CAN log ``can_log`` alone (None: none), and the PNG ``plot`` drawn from
      a recording in a temporary folder that is removed afterwards.

    The CAN log is the traffic seen by the supervisor (its frames Tx, the drives' Rx) on
    ``channel``, stamped on the wall clock: the run's start time plus the run time (see
    tools/canlog.py). SIGINT/SIGTERM end the run through its way out; a run ended by the system
    or the operator prints one line. Every compiled kernel of the run is compiled (said on
    stderr) or loaded before its first cycle, so the progress bar starts when the run does."""
    import tempfile

    from redundant_hil.protocol import lockstep_bus

    from .canlog import CanLog, epoch_now_s
    from .recording import RunRecorder

    start_epoch_s = epoch_now_s()
    scratch = tempfile.TemporaryDirectory(prefix="hil-plot-") if folder is None and plot is not None else None
    with compile_notice(prog):
        rig, master, sv, buses = build(sc)
        try:
            sv.warm_up()
        except BaseException:
            for b in buses:
                b.shutdown()
            raise
    sv_bus = buses[1]
    recorder = can_file = tap = None
    try:
        names = (sc.mechanism.joint_names, [l.name for l in sc.mechanism.lines])
        if folder is not None:
            recorder = RunRecorder(folder, *names, can_log=can_log, channel=channel, start_epoch_s=start_epoch_s)
            log_frame = recorder.on_frame if can_log is not None else None
        else:
            if scratch is not None:
                recorder = RunRecorder(scratch.name, *names, can_log=None)
            can_file = None if can_log is None else CanLog(can_log, channel, start_epoch_s)
            log_frame = None if can_file is None else can_file.write
        if log_frame is not None:
            def tap(msg, sender) -> None:  # every frame on the bus, in send order, with its sender
                log_frame(msg, rig.t_s, sender is not sv_bus)

            lockstep_bus.add_tap(sv_bus.channel_id, tap)
        progress = _progress_bar(sc) if show_progress else None
        with OperatorStop() as stop:
            result = _run(sc, rig, master, sv, recorder, progress, stop, on_end=lambda end: print_end(prog, end))
        if progress is not None:
            progress(1.0)
        if recorder is not None:
            recorder.event("result", result.end["t_s"], passed=result.passed, criteria=result.criteria,
                           contact_losses=result.metrics["contact_losses_by_phase"])
        return result
    finally:
        if tap is not None:
            lockstep_bus.remove_tap(sv_bus.channel_id, tap)
        if can_file is not None:
            can_file.close()
        if recorder is not None:
            recorder.close()
            if plot is not None:
                from .plotting import plot_run

                plot_run(recorder.folder, plot, title=f"{sc.name}: {sc.description}")
        if scratch is not None:
            scratch.cleanup()
        for b in buses:
            b.shutdown()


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
