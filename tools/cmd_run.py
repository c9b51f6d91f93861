"""`hil run SCENARIO [--json] [--log FILE] [--plot FILE]`: one scenario in lockstep on the embedded bus.

Exit code: 0 passed, 1 criteria failed, 2 usage or file error, 3 boot refused, 4 stopped by a
failure of the system (non-finite numbers, software error), 5 stopped by the operator."""
from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario file (lockstep, embedded virtual bus)")
    p.add_argument("scenario", help="a scenario .toml file, or the name of a shipped scenario")
    p.add_argument("--json", action="store_true", help="print machine-readable results")
    p.add_argument("--log", metavar="FILE", help="CAN log file (.log, .asc, .blf); signals.csv and events.jsonl go beside it")
    p.add_argument("--plot", metavar="FILE", help="write a PNG of the run")
    p.set_defaults(func=run, exit_at_once=True)


def resolve(name: str) -> Path:
    from .scenario import SCENARIO_DIR

    path = Path(name)
    if path.exists() or path.suffix == ".toml":
        return path
    return SCENARIO_DIR / f"{name}.toml"


def run(args) -> int:
    from .runner import print_json, run_with_logs, summary_text
    from .scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(resolve(args.scenario))
    except ScenarioError as exc:
        print(f"hil run: error: {exc}", file=sys.stderr)
        return 2
    folder = can_log = None
    if args.log or args.plot:
        log = Path(args.log) if args.log else Path(args.plot).with_suffix(".can.log")
        folder, can_log = log.parent, log.name
    result = run_with_logs(sc, folder, can_log=can_log or "can.log", plot=Path(args.plot) if args.plot else None, show_progress=not args.json)
    if args.json:
        print_json(result)
    else:
        print(summary_text(result, sc))
    return result.exit_code()
