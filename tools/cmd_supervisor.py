"""`hil supervisor SCENARIO -i IFACE -c CHANNEL [--bus-kwargs ...] [--timing lockstep|realtime] [--json]`

The supervisor side of a scenario only (CANopen master, control, allocation, FDIR, modes)
on any python-can bus: against `hil rig` in another process, or against real drives. It
boots the drives, runs the scenario's cycles and applies its reactions. Every end --
the last cycle, SAFE_STOP, Ctrl-C / SIGTERM, a lost rig or bus, an error in a cycle --
takes the one way out: the brake where it can be trusted, quick stop and NMT stop to
each node, one line naming the cause on stderr (and in --events), then the exit code:
0 passed, 1 criteria failed, 2 usage or file error, 3 boot refused, 4 stopped by a
failure of the system (bus, rig, numbers, software), 5 stopped by the operator.

It evaluates the scenario's criteria from what it knows (modes, detections, latencies,
tracking error of its own estimate); with ``--rig-report FILE`` (the rig's ``--report``)
it waits for that file and evaluates with the plant truth, exactly as in-process.
See tools/crossprocess.py.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from redundant_hil.supervisor.waits import WaitBounds

from .busargs import TIMINGS, add_common_arguments

_WAITS = WaitBounds()


def register(sub) -> None:
    p = sub.add_parser("supervisor", help="the supervisor side of a scenario on a python-can bus (cross-process, real drives)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p)
    p.add_argument("--timing", choices=TIMINGS, default=None,
                   help="lockstep: step when every healthy drive's TPDO is in (or after --tpdo-timeout); "
                        "realtime: SYNC at the wall-clock period (default: the scenario's timing.mode)")
    p.add_argument("--tpdo-timeout", type=float, default=_WAITS.other_tpdos_s, metavar="S",
                   help=f"lockstep: once a cycle's first TPDO is in, longest wait for the others (default {_WAITS.other_tpdos_s:g} s)")
    p.add_argument("--rig-timeout", type=float, default=_WAITS.first_tpdo_s, metavar="S",
                   help=f"lockstep: longest wait for a cycle's first TPDO (default {_WAITS.first_tpdo_s:g} s; "
                        "three of these with nothing from any drive end the run as a lost link)")
    p.add_argument("--json", action="store_true", help="print machine-readable results")
    p.add_argument("--out", metavar="FILE", help="write the supervisor report (JSON: events, detections, per-cycle record, timing)")
    p.add_argument("--rig-report", metavar="FILE", help="the rig's --report: wait for it at the end and evaluate with the plant truth")
    p.add_argument("--rig-report-timeout", type=float, default=10.0, metavar="S", help="how long to wait for --rig-report (default 10 s)")
    p.add_argument("--events", metavar="FILE", help="write events.jsonl here: mode changes and the end, one JSON object per line, flushed as they come")
    p.set_defaults(func=run, exit_at_once=True)


def run(args) -> int:
    import dataclasses

    from redundant_hil.supervisor.stops import RunEnd

    from .crossprocess import combine, run_supervisor, start_command, write_json
    from .recording import EventLog
    from .runner import _progress_bar, print_end
    from .summary import print_json, summary_text

    rig_report = Path(args.rig_report) if args.rig_report else None
    if rig_report is not None and rig_report.exists():
        rig_report.unlink()  # a report from an earlier run must not be taken for this one's
    try:
        events = EventLog(args.events) if args.events else None
    except OSError as exc:
        print(f"hil supervisor: error: cannot write --events {args.events}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    started = start_command(args, "hil supervisor")
    if isinstance(started, int):
        return started
    sc, bus, operator = started
    stop = operator.event
    timing = args.timing or sc.timing_mode
    waits = dataclasses.replace(_WAITS, first_tpdo_s=args.rig_timeout, other_tpdos_s=args.tpdo_timeout)

    def on_event(ev) -> None:
        if events is not None:
            events.write("mode", ev.t_s, mode=ev.mode, cause=ev.cause, actuator=ev.actuator, node_id=ev.node_id, detail=ev.detail)

    def on_end(end: RunEnd) -> None:
        print_end("hil supervisor", end)
        if events is not None:
            events.write("stop", end.t_s, **end.event_fields())

    try:
        progress = None if args.json else _progress_bar(sc)  # a bar on a terminal only
        sup = run_supervisor(sc, bus, timing, stop=stop, waits=waits, progress=progress, spin=args.spin, on_event=on_event, on_end=on_end)
        if progress is not None:
            progress(1.0)
    finally:
        try:
            bus.shutdown()
        except Exception:  # a bus that is already gone: its end was reported above
            pass
        if events is not None:
            events.close()
        operator.restore()
    if args.out:
        write_json(args.out, sup)
    rig = None
    if rig_report is not None:
        deadline = time.monotonic() + args.rig_report_timeout
        while not rig_report.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if rig_report.exists():
            rig = json.loads(rig_report.read_text())
        else:
            print(f"hil supervisor: warning: no rig report at {rig_report} after {args.rig_report_timeout:g} s; "
                  "evaluating without the plant truth", file=sys.stderr)
    result = combine(sc, sup, rig)
    if args.json:
        print_json(result)
    else:
        print(summary_text(result, sc))
    return result.exit_code()
