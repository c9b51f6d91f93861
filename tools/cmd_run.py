"""`hil run SCENARIO [--json] [--out DIR] [--log FILE] [--plot FILE] [--channel NAME]`: one scenario
in lockstep on the embedded bus; where its files go: tools/outputs.py, docs/logs.md.

Exit code: 0 passed, 1 criteria failed, 2 usage or file error, 3 boot refused, 4 stopped by a
failure of the system (non-finite numbers, software error), 5 stopped by the operator."""
from __future__ import annotations

import sys
from pathlib import Path

from .outputs import add_output_arguments


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario file (lockstep, embedded virtual bus)")
    p.add_argument("scenario", help="a scenario .toml file, or the name of a shipped scenario")
    p.add_argument("--json", action="store_true", help="print machine-readable results")
    add_output_arguments(p, "write the run's files here (an existing folder): run.json, signals.csv, events.jsonl, "
                            "the CAN log and the plot")
    p.set_defaults(func=run, exit_at_once=True)


def resolve(name: str) -> Path:
    from .scenario import SCENARIO_DIR

    path = Path(name)
    if path.exists() or path.suffix == ".toml":
        return path
    return SCENARIO_DIR / f"{name}.toml"


def run(args) -> int:
    from .outputs import OutputError, resolve_outputs
    from .runner import run_with_logs
    from .summary import print_json, summary_text
    from .scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(resolve(args.scenario))
        out = resolve_outputs(args)
    except (ScenarioError, OutputError) as exc:
        print(f"hil run: error: {exc}", file=sys.stderr)
        return 2
    result = run_with_logs(sc, out.folder, can_log=out.can_log, plot=out.plot, show_progress=not args.json, channel=out.channel)
    if args.json:
        print_json(result)
    else:
        print(summary_text(result, sc))
    return result.exit_code()
