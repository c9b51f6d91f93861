"""A rig behind an slcan device: `python tests/vcan_slcan_rig.py SCENARIO REPORT`.

The emulated hardware of SCENARIO (lockstep) on an in-process python-can bus that the
project's slcan endpoint (protocol.slcan_endpoint) exposes on a pseudo-terminal: the
rig is reachable only as a USB-serial slcan adapter would be (slcand attaches it to the
kernel as an slcan interface). Prints ``ready DEVICE`` once the pty is there, serves
until NMT stop (all nodes) or no SYNC for 3 s after the first, writes the rig report
(JSON) to REPORT and prints the endpoint's counters. Run with the repository on
PYTHONPATH.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import uuid

import can

from redundant_hil.protocol.slcan_endpoint import SlcanEndpoint
from redundant_hil.tools.crossprocess import serve_rig, write_json
from redundant_hil.tools.scenario import load_scenario


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: vcan_slcan_rig.py SCENARIO REPORT", file=sys.stderr)
        return 2
    scenario, report = argv
    sc = load_scenario(scenario)
    channel = f"slcan-rig-{uuid.uuid4().hex[:8]}"
    rig_bus = can.Bus(interface="virtual", channel=channel)
    endpoint = SlcanEndpoint(can.Bus(interface="virtual", channel=channel), own_bus=True).start()
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.set())
    try:
        out = serve_rig(sc, rig_bus, "lockstep", stop=stop, idle_timeout_s=3.0,
                        on_ready=lambda: print(f"ready {endpoint.device_path}", flush=True))
    finally:
        rig_bus.shutdown()
        counters = {"frames_to_bus": endpoint.frames_to_bus, "frames_from_bus": endpoint.frames_from_bus,
                    "frames_dropped": endpoint.frames_dropped, "bad_commands": endpoint.bad_commands}
        endpoint.stop()
    write_json(report, out)
    print(f"stopped ({out['stop_reason']}) after {out['cycles']} cycles; endpoint {json.dumps(counters)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
