"""`hil demo`: arm2 on the embedded virtual bus with a mid-run drive failure."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from .outputs import add_output_arguments


def register(sub) -> None:
    p = sub.add_parser("demo", help="arm2 with a mid-run silent torque loss on drive m2: summary, logs and plot")
    add_output_arguments(p, "write the run's files here, an existing folder (default: a new ./hil-demo-<date>-<time>)")
    p.set_defaults(func=run, exit_at_once=True)


def run(args) -> int:
    from .outputs import OutputError, resolve_outputs
    from .runner import run_with_logs
    from .summary import summary_text
    from .scenario import SCENARIO_DIR, load_scenario

    folder = None
    if not args.out:
        folder = Path(f"hil-demo-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        if folder is not None:
            folder.mkdir()  # the demo's own new folder; never an existing one
        out = resolve_outputs(args, folder)
    except (OSError, OutputError) as exc:
        if folder is not None and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()  # made above, for nothing
        print(f"hil demo: error: {exc}", file=sys.stderr)
        return 2
    sc = load_scenario(SCENARIO_DIR / "demo.toml")
    result = run_with_logs(sc, out.folder, can_log=out.can_log, plot=out.plot, prog="hil demo", channel=out.channel)
    print(summary_text(result, sc))
    folder = out.folder
    print(f"\nlogs: {folder}/signals.csv, {folder}/events.jsonl, {out.can_log} (channel {out.channel}); plot: {out.plot}")
    return result.exit_code()
