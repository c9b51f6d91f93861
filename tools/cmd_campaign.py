"""`hil campaign DIR_OR_SWEEP [--workers N] [--scheduler ADDRESS] [--out DIR] [--json]`.

Runs every scenario of a folder, or the runs of a sweep file, on a local process
pool (or a Dask cluster), resumable from the output folder, and reports detection
quality (false alarms, isolation, latency, confusion; tools/campaign_quality.py). Exit 0 only when every
run finished and passed; 1 when a run failed or some are still pending; 2 for bad
input; 130 when interrupted.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("campaign", help="many scenarios or a parameter sweep, resumable, on a process pool or a Dask cluster")
    p.add_argument("source", metavar="DIR_OR_SWEEP", help="a folder of scenario .toml files, or a sweep .toml file (base + [sweep] axes)")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: the number of CPUs; with --scheduler the cluster decides)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed cluster, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--out", metavar="DIR", help="output folder (default: ./campaign-NAME); a rerun resumes from it")
    p.add_argument("--max-runs", type=int, metavar="N", help="run at most N of the pending runs, then stop (resume later)")
    p.add_argument("--json", action="store_true", help="print the summary and one row per run as JSON")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None, help="force the progress bar on (or off with --no-progress); default: when stderr is a terminal")
    p.set_defaults(func=run)


def run(args) -> int:
    from .campaign import CampaignError, csv_row, expand, run_campaign, summary_rows, summary_text
    from .campaign_quality import QUALITY_MD

    if args.workers is not None and args.workers < 1:
        print(f"hil campaign: error: --workers {args.workers}: expected at least 1", file=sys.stderr)
        return 2
    if args.max_runs is not None and args.max_runs < 0:
        print(f"hil campaign: error: --max-runs {args.max_runs}: expected 0 or more", file=sys.stderr)
        return 2
    source = Path(args.source)
    try:
        variants = expand(source)
        out = Path(args.out) if args.out else Path(f"campaign-{source.stem if source.suffix else source.name}")
        print(f"hil campaign: {len(variants)} run(s) from {source}, results in {out}/", file=sys.stderr)
        result = run_campaign(variants, out, workers=args.workers, scheduler=args.scheduler, max_runs=args.max_runs, progress=args.progress)
    except CampaignError as exc:
        print(f"hil campaign: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        doc = {
            "out": str(result.out_dir), "runs": len(result.variants), "passed": result.passed, "failed": result.failed,
            "pending": result.pending, "ran": result.ran, "skipped": result.skipped, "interrupted": result.interrupted,
            "by_fault_kind_and_drive": summary_rows(result), "detection_quality": result.quality,
            "results": [csv_row(result.entries[v.run_id]) for v in result.variants if v.run_id in result.entries],
        }  # fmt: skip
        print(json.dumps(doc, indent=1, default=str))
    else:
        print(summary_text(result))
        if result.quality is not None and result.quality["runs"]:
            print()
            print((result.out_dir / QUALITY_MD).read_text(), end="")
    if result.interrupted:
        print("hil campaign: interrupted; finished runs are kept, rerun the same command to resume", file=sys.stderr)
        return 130
    return 0 if result.all_passed else 1
