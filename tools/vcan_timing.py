"""Cycle-time distribution of the real-time loop over Linux SocketCAN (``vcan0``).

    python -m redundant_hil.tools.vcan_timing [--seconds 10] [--rates 1000,250] [--spin] [--json]

For each rate: `hil rig` (a subprocess) and the supervisor (this process) on ``vcan0`` in
real time, ``arm2_baseline`` with its period set to 1/rate, for ``--seconds`` (see
``tools.crossprocess.realtime_crossprocess``, topology "socketcan"). Prints one row per
rate: achieved rate, cycle time (SYNC time to RPDOs sent) p50/p99/max, the SYNC -> TPDO
wait, the supervisor's compute + bus I/O, overruns and skipped slots, and how the run
ended (the supervisor stops itself in SAFE_STOP when the TPDO timing cannot be trusted),
and first the floor: a python-can send -> recv round trip between two sockets on vcan0. Needs ``vcan0`` (on a host without SocketCAN:
``bash .ci/vcan python -m redundant_hil.tools.vcan_timing``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from .crossprocess import realtime_crossprocess
from .scenario import SCENARIO_DIR


def measure(rate_hz: float, seconds: float, spin: bool = False) -> dict:
    text = (SCENARIO_DIR / "arm2_baseline.toml").read_text()
    text = re.sub(r"^period_s = .*$", f"period_s = {1.0 / rate_hz!r}", text, count=1, flags=re.M)
    text = re.sub(r'^name = ".*"$', f'name = "arm2_baseline_{rate_hz:g}hz"', text, count=1, flags=re.M)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        out = realtime_crossprocess(seconds, path, topology="socketcan", spin=spin)
    out["rate_hz"] = rate_hz
    return out


def round_trip(samples: int = 2000, channel: str = "vcan0") -> dict:
    """send() on one socketcan socket to recv() return on another, in microseconds."""
    times = []
    with can.Bus(interface="socketcan", channel=channel) as a, can.Bus(interface="socketcan", channel=channel) as b:
        msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
        for _ in range(samples):
            t0 = time.perf_counter()
            a.send(msg)
            if b.recv(1.0) is None:
                raise RuntimeError(f"round trip on {channel}: a frame did not come back within 1 s")
            times.append(time.perf_counter() - t0)
    us = np.asarray(times) * 1e6
    return {"samples": samples, **{f"p{q}_us": round(float(np.percentile(us, q)), 1) for q in (50, 90, 99)},
            "max_us": round(float(us.max()), 1)}


def _ended(out: dict) -> str:
    stops = [e for e in out["mode_changes"] if e["mode"] == "SAFE_STOP"]
    return f"SAFE_STOP at {stops[0]['t_s']:g} s ({stops[0]['cause']})" if stops else "ran to the end"


def _ms(us) -> str:
    return "-" if us is None else f"{us / 1000:.2f}"


def row(out: dict) -> str:
    c, w, b = out["cycle_time_us"], out["tpdo_wait_us"], out["compute_io_time_us"]
    slots = out["cycles"] + out["skipped_slots"]
    return (f"| {out['rate_hz']:g} Hz | {out['achieved_rate_hz']} | {_ms(c['p50_us'])} / {_ms(c['p99_us'])} / {_ms(c['max_us'])} "
            f"| {_ms(w['p50_us'])} / {_ms(w['p99_us'])} | {_ms(b['p50_us'])} / {_ms(b['p99_us'])} "
            f"| {out['overruns']} + {out['skipped_slots']} of {slots} | {_ended(out)} |")


HEADER = ("| rate | achieved cycles/s | cycle time p50 / p99 / max (ms) | SYNC -> TPDOs p50 / p99 (ms) "
          "| compute + I/O p50 / p99 (ms) | overruns + skipped | run |\n"
          "|------|------|------|------|------|------|------|")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m redundant_hil.tools.vcan_timing", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="run length per rate (default 10)")
    p.add_argument("--rates", default="1000,250", help="comma list of loop rates in Hz (default 1000,250)")
    p.add_argument("--spin", action="store_true", help="rig and supervisor busy-poll (needs a core each)")
    p.add_argument("--json", action="store_true", help="print the full results as JSON")
    args = p.parse_args(argv)
    try:
        rates = [float(r) for r in args.rates.split(",") if r.strip()]
    except ValueError:
        p.error(f"--rates wants a comma list of numbers, got {args.rates!r}")
    if not rates or any(r <= 0 for r in rates):
        p.error(f"--rates must be positive, got {args.rates!r}")
    try:
        rtt = round_trip()
        results = [measure(r, args.seconds, args.spin) for r in rates]
    except (OSError, RuntimeError, can.CanError) as exc:
        print(f"vcan_timing: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"round_trip": rtt, "runs": results}, indent=1, default=str))
        return 0
    print(f"{platform.system()} {platform.release()}, {os.cpu_count()} CPU, load {os.getloadavg()[0]:.2f}; "
          f"{args.seconds:g} s per rate, socketcan on vcan0, spin={args.spin}")
    print(f"round trip send -> recv, two sockets on vcan0 ({rtt['samples']}): p50 {rtt['p50_us']} us, "
          f"p90 {rtt['p90_us']} us, p99 {rtt['p99_us']} us, max {rtt['max_us']} us")
    print(HEADER)
    for out in results:
        print(row(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
