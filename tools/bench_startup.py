"""`hil bench` section ``startup``: what a user waits for before anything is computed.

Whole processes, as a shell starts them: ``hil --help`` (interpreter start, the command
line, no numeric stack) and a warm ``hil demo`` (numba kernels loaded from the on-disk
cache: imports, boot, the 3 s run, logs and plot). Each is run a few times and the fastest
is reported (the least disturbed by other jobs; all runs are in the JSON). A first run
after an install, which compiles the kernels, is not measured here: it would need the
caches deleted (docs/performance.md, "Start-up and first run", has the figures).
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import time

HELP_TARGET_S = 0.3
WARM_DEMO_TARGET_S = 4.0
RUN_TIMEOUT_S = 600  # a loaded machine; a cold cache compiles for tens of seconds


def _hil(*args: str) -> list[str]:
    return [sys.executable, "-m", "redundant_hil", *args]


def _wall_s(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):  # hil demo: 1 = a criterion failed, still a whole run
        raise RuntimeError(f"{' '.join(cmd[2:])} exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return wall


def bench_startup(quick: bool) -> dict:
    """Wall seconds of ``hil --help`` and of a warm ``hil demo``, subprocesses, fastest of a few.
    Run after the sections that load the kernels, so the demo finds them cached."""
    help_runs = [_wall_s(_hil("--help")) for _ in range(3 if quick else 5)]
    demo_runs = []
    for _ in range(1 if quick else 3):
        with tempfile.TemporaryDirectory(prefix="hil-bench-demo-") as out:  # --out: an existing folder
            demo_runs.append(_wall_s(_hil("demo", "--out", out)))
    return {
        "help_s": round(min(help_runs), 3), "help_all_runs_s": [round(x, 3) for x in help_runs],
        "help_target_s": HELP_TARGET_S, "help_target_met": min(help_runs) <= HELP_TARGET_S,
        "warm_demo_s": round(min(demo_runs), 2), "warm_demo_all_runs_s": [round(x, 2) for x in demo_runs],
        "warm_demo_target_s": WARM_DEMO_TARGET_S, "warm_demo_target_met": min(demo_runs) <= WARM_DEMO_TARGET_S,
    }  # fmt: skip


def summary_line(r: dict) -> str:
    return (f"7 start-up (whole processes, fastest run): hil --help {r['help_s']:.2f} s (target {r['help_target_s']:g} s: "
            f"{'met' if r['help_target_met'] else 'NOT met'}), warm hil demo {r['warm_demo_s']:.2f} s "
            f"(target {r['warm_demo_target_s']:g} s: {'met' if r['warm_demo_target_met'] else 'NOT met'})")
