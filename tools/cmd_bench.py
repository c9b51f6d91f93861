"""`hil bench [--json] [--quick]`: the speed, memory and timing measurements, side by side in one run (tools/bench.py).

The JSON document has ``schema`` and ``schema_version`` first (docs/json.md)."""
from __future__ import annotations

import json
import sys

BENCH_SCHEMA = "redundant-hil/bench"
BENCH_SCHEMA_VERSION = 1


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: allocation, plant, lockstep speed, bus load, memory, start-up")
    p.add_argument("--json", action="store_true", help="print every number as JSON (with date and machine)")
    p.add_argument("--quick", action="store_true", help="short runs (about a minute): for CI, not for the README table")
    p.add_argument("--memory-long-s", type=float, metavar="S", default=None,
                   help="simulated length of the long memory run (default 600 s, --quick 3 s)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .bench import run_bench
    from .bench_text import summary_text

    report = run_bench(quick=args.quick, memory_long_s=args.memory_long_s, log=lambda text: print(text, file=sys.stderr))
    if args.json:
        print(json.dumps({"schema": BENCH_SCHEMA, "schema_version": BENCH_SCHEMA_VERSION, **report}, indent=2, default=str))
    else:
        print(summary_text(report))
    return 0 if all(report["checks"].values()) else 1
