"""`hil demo`: arm2 on the embedded virtual bus with a mid-run drive failure."""
from __future__ import annotations

import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="arm2 with a mid-run silent torque loss on drive m2: summary, logs and plot")
    p.add_argument("--out", metavar="DIR", help="output folder (default: ./hil-demo-<date>-<time>)")
    p.set_defaults(func=run, exit_at_once=True)


def run(args) -> int:
    from .runner import run_with_logs, summary_text
    from .scenario import SCENARIO_DIR, load_scenario

    sc = load_scenario(SCENARIO_DIR / "demo.toml")
    folder = Path(args.out or f"hil-demo-{time.strftime('%Y%m%d-%H%M%S')}")
    plot = folder / "demo.png"
    result = run_with_logs(sc, folder, can_log="can.log", plot=plot, prog="hil demo")
    print(summary_text(result, sc))
    print(f"\nlogs: {folder}/signals.csv, {folder}/events.jsonl, {folder}/can.log; plot: {plot}")
    return result.exit_code()
