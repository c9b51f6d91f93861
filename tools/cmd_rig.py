"""`hil rig SCENARIO -i IFACE -c CHANNEL [--bus-kwargs ...] [--timing lockstep|realtime] [--report FILE]`

The emulated hardware of a scenario (drives + plant + its injected faults) on any
python-can bus, for a supervisor in another process (`hil supervisor`) or on another
machine. Time advances one period per SYNC received. Prints ``hil rig: ready`` once it
listens; ends on NMT stop (all nodes), SIGINT/SIGTERM, or when no SYNC came for
``--idle-timeout`` seconds after the first (the supervisor is gone), and then writes the
plant truth (true q per cycle, contact losses, mesh reversals), the drives' final states
and EMCYs to ``--report`` as JSON -- also when the bus failed under it.

The drives protect themselves from a lost master: in real time their heartbeat consumers
(0x1016, set by the supervisor) run on the wall clock; in lockstep the rig watches for
master silence on the wall clock (the consumer time, at least 0.5 s). Either way every
drive sends EMCY 0x8130 and reacts per 0x6007 (the supervisor sets quick stop).
See tools/crossprocess.py for how the two sides keep time.
"""
from __future__ import annotations

import argparse
import sys
import time

from . import busargs
from .busargs import TIMINGS, add_common_arguments


def register(sub) -> None:
    p = sub.add_parser("rig", help="the emulated drives + plant of a scenario on a python-can bus (cross-process)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p)
    p.add_argument("--timing", choices=TIMINGS, default=None,
                   help="lockstep: the SYNC's frames leave together once the period is integrated (TPDOs last); "
                        "realtime: TPDOs leave at once on SYNC, as a drive sends them. Use the supervisor's "
                        "(default: the scenario's timing.mode)")
    p.add_argument("--report", metavar="FILE", help="write the plant-truth report (JSON) here at exit")
    p.add_argument("--idle-timeout", type=float, default=3.0, metavar="S",
                   help="end when no SYNC came for S seconds after the first (default 3)")
    p.set_defaults(func=run, exit_at_once=True)


def run(args) -> int:
    from .crossprocess import JOIN_SETTLE_S, serve_rig, start_command, write_json

    started = start_command(args, "hil rig")
    if isinstance(started, int):
        return started
    sc, bus, operator = started
    stop = operator.event
    timing = args.timing or sc.timing_mode

    def ready() -> None:
        time.sleep(JOIN_SETTLE_S)
        print(f"hil rig: ready, {sc.name} ({sc.mechanism.name}, nodes {list(sc.node_ids)}) on {busargs.describe(args)}, {timing}", flush=True)

    try:
        report = serve_rig(sc, bus, timing, stop=stop, idle_timeout_s=args.idle_timeout, on_ready=ready, spin=args.spin)
    finally:
        try:
            bus.shutdown()
        except Exception:  # a bus already gone: serve_rig has said so in its report
            pass
        operator.restore()
    if args.report:
        write_json(args.report, report)
    loss = report["master_loss"]
    if loss is not None:
        states = ", ".join(f"node {d['node_id']} {d['state']}" for d in report["drives"])
        print(f"hil rig: master lost ({loss['why']}, {loss['after_silence_s']} s after its last SYNC or heartbeat): "
              f"{loss['drives_reacted']} drive(s) reacted per 0x6007 with EMCY 0x8130; now {states}", file=sys.stderr, flush=True)
    print(f"hil rig: stopped ({report['stop_reason']}) after {report['cycles']} cycles; "
          f"contact losses {report['contact_loss_changes'][-1][1] if report['contact_loss_changes'] else report['initial_contact_losses']}", flush=True)
    return 0
