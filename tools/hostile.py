"""Hostile-peer soaks, for users who want to see the bounds hold (docs/failsafe.md, "Soak").

    python -m tools.hostile drive [--frames 1000000] [--seed 1]
        1 M random and aimed frames into one emulated drive (SDO sequences, bad PDO
        lengths, NMT, SYNC, RTR, FD, extended ids), time advancing 1 ms every 100 frames;
        prints the drive's RSS growth after a warm-up, the EMCYs and aborts sent, then
        boots a fresh rig and runs a short scenario.

    python -m tools.hostile hub [--idle 200] [--rate 16000] [--seconds 10] [--good 2]
        a socketcand hub with ``--idle`` clients that never read, one client flooding at
        ``--rate`` frames/s and ``--good`` clients echoing a probe frame: prints the good
        clients' losses and p50/p99 latency and the hub's RSS idle vs. under the flood.

Each prints one JSON document. Not a test: the numbers depend on the host.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import struct
import sys
import time


def rss_mb(pid: int | None = None) -> float:
    with open(f"/proc/{pid or 'self'}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


# --------------------------------------------------------------------- drive
def _hostile_frame(rng: random.Random, node: int):
    import can

    kind = rng.random()
    n = rng.randint(0, 8)
    data = bytes(rng.getrandbits(8) for _ in range(n))
    if kind < 0.03:
        return can.Message(arbitration_id=rng.getrandbits(29), data=data, is_extended_id=True)
    if kind < 0.05:
        return can.Message(arbitration_id=rng.getrandbits(11), is_remote_frame=True, dlc=n, is_extended_id=False)
    if kind < 0.06:
        return can.Message(arbitration_id=0x200 + node, is_fd=True, is_extended_id=False, data=bytes(64))
    if kind < 0.45:  # SDO: commands of every kind at real and missing objects, and raw garbage
        head = rng.choice([0x00, 0x10, 0x20, 0x21, 0x23, 0x2B, 0x40, 0x60, 0x70, 0x80, 0xA0, 0xA3, 0xA2, 0xC0, 0xC2, 0xC1, 0xE0,
                           rng.getrandbits(8)])
        index, sub = rng.choice([(0x1008, 0), (0x6072, 0), (0x7FFF, 0), (0x1018, 1), (0x1015, 0), (0x1A00, 1), (0x6040, 0)])
        body = struct.pack("<BHB", head, index, sub) + bytes(rng.getrandbits(8) for _ in range(4))
        return can.Message(arbitration_id=0x600 + node, data=body if rng.random() < 0.95 else data, is_extended_id=False)
    if kind < 0.75:  # PDOs of a wrong length: each one an EMCY 0x8210 without the inhibit time
        return can.Message(arbitration_id=rng.choice([0x200, 0x300]) + node, data=data[:rng.randint(0, 3)], is_extended_id=False)
    if kind < 0.85:
        return can.Message(arbitration_id=0x000, data=bytes([rng.choice([1, 2, 0x80, 0x81, 0x82, 0x55]), rng.choice([0, node, 99])])[:rng.randint(0, 2)],
                           is_extended_id=False)
    if kind < 0.90:
        return can.Message(arbitration_id=0x080, data=data[:rng.randint(0, 2)], is_extended_id=False)
    return can.Message(arbitration_id=rng.getrandbits(11), data=data, is_extended_id=False)


def soak_drive(frames: int, seed: int) -> dict:
    import gc

    from drive import DriveConfig, EmulatedDrive

    node = 5
    sent = [0]

    def sink(msg) -> None:
        sent[0] += 1

    drive = EmulatedDrive(DriveConfig(node_id=node), sink)
    rng = random.Random(seed)
    pool = [_hostile_frame(rng, node) for _ in range(20_000)]  # frames reused: the drive's memory, not the generator's
    now = 0.0
    warm = min(100_000, frames // 5)
    rss_warm = None
    t0 = time.monotonic()
    for i in range(frames):
        if i == warm:
            gc.collect()
            rss_warm = rss_mb()
        if i % 100 == 0:
            now += 1e-3
            drive.tick(now)
        drive.on_message(pool[rng.randrange(len(pool))] if i % 7 else _hostile_frame(rng, node), now)
    gc.collect()
    rss_end = rss_mb()
    c = drive.counters
    out = {
        "frames": frames, "seconds": round(time.monotonic() - t0, 1), "rss_after_warmup_mb": round(rss_warm or rss_end, 2),
        "rss_end_mb": round(rss_end, 2), "rss_growth_mb": round(rss_end - (rss_warm or rss_end), 2),
        "frames_sent_by_drive": sent[0], "emcy_sent": c.emcy_sent, "emcy_inhibited": c.emcy_inhibited, "sdo_aborts_sent": c.sdo_aborts_sent,
        "emcy_log_length": len(drive.emcy_log), "sdo_buffer_bytes": drive._sdo.buffered_bytes,
    }
    out["scenario_after"] = _short_scenario()
    return out


def _short_scenario() -> dict:
    import dataclasses

    from tools.scenario import SCENARIO_DIR, load_scenario, run_scenario

    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "arm2_baseline.toml"), duration_s=0.8)
    result = run_scenario(sc)
    return {"scenario": sc.name, "duration_s": sc.duration_s, "passed": result.passed}


# --------------------------------------------------------------------- hub
def soak_hub(idle: int, rate: float, seconds: float, good: int, max_clients: int | None) -> dict:
    import socket
    import subprocess
    import threading

    hub_cmd = [sys.executable, "-m", "tools.cli", "bus", "hub", "--port", "0", "--print-port"]
    if max_clients is not None:
        hub_cmd += ["--max-clients", str(max_clients)]
    hub = subprocess.Popen(hub_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = int(hub.stdout.readline().strip())
        time.sleep(0.5)

        def connect() -> socket.socket:
            s = socket.create_connection(("127.0.0.1", port))
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.recv(64)  # < hi >
            s.sendall(b"< open can0 >")
            s.recv(64)  # < ok >
            s.sendall(b"< rawmode >")
            s.recv(64)
            return s

        good_socks = [connect() for _ in range(good)]
        time.sleep(0.2)
        rss_idle = rss_mb(hub.pid)
        idle_socks = []
        for _ in range(idle):
            s = socket.create_connection(("127.0.0.1", port))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.sendall(b"< open can0 >< rawmode >")
            idle_socks.append(s)
        flooder = connect()
        stop = threading.Event()
        flood_sent = [0]

        def flood() -> None:
            period = 1.0 / rate
            frame = b"< send 123 8 11 22 33 44 55 66 77 88 >"
            nxt = time.monotonic()
            while not stop.is_set():
                burst = max(1, int((time.monotonic() - nxt) / period) + 1)
                try:
                    flooder.sendall(frame * burst)
                except OSError:
                    return
                flood_sent[0] += burst
                nxt += burst * period
                delay = nxt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        flood_thread = threading.Thread(target=flood, daemon=True)
        flood_thread.start()
        # probes: the first good client sends a probe id; every good client times its arrival
        latencies: list[float] = []
        lost = 0
        probes = int(seconds * 100)
        sender, receivers = good_socks[0], good_socks[1:] or good_socks[:1]
        bufs = {id(r): b"" for r in receivers}
        for r in receivers:
            r.settimeout(0.2)
        rss_peak = rss_idle
        for k in range(probes):
            tag = f"{k & 0xFFFF:04X}"
            t_send = time.monotonic()
            sender.sendall(f"< send 7F0 2 {tag[:2]} {tag[2:]} >".encode())
            want = f"7F0 {t_send:.0f}"[:0]  # arrival is matched by data bytes
            for r in receivers:
                got = False
                deadline = t_send + 0.5
                while time.monotonic() < deadline and not got:
                    try:
                        chunk = r.recv(65536)
                    except socket.timeout:
                        continue
                    bufs[id(r)] += chunk
                    data = bufs[id(r)]
                    marker = f"< frame 7F0 ".encode()
                    while marker in data:
                        i = data.index(marker)
                        j = data.find(b">", i)
                        if j < 0:
                            break
                        line = data[i:j].decode()
                        data = data[j + 1:]
                        if line.split()[-2:] == [tag[:2], tag[2:]]:
                            got = True
                            latencies.append(time.monotonic() - t_send)
                    # keep only the tail that may hold a partial frame
                    bufs[id(r)] = data[-200:] if not got else data[-200:]
                if not got:
                    lost += 1
            if k % 50 == 0:
                rss_peak = max(rss_peak, rss_mb(hub.pid))
            time.sleep(max(0.0, 0.01 - (time.monotonic() - t_send)))
        stop.set()
        rss_flood = rss_mb(hub.pid)
        latencies.sort()
        pct = lambda p: round(latencies[min(len(latencies) - 1, int(p * len(latencies)))] * 1e3, 2) if latencies else None  # noqa: E731
        for s in idle_socks + good_socks + [flooder]:
            s.close()
        return {
            "idle_clients": idle, "flood_rate_per_s": rate, "flood_frames_sent": flood_sent[0], "seconds": seconds,
            "probes": probes * len(receivers), "probes_lost": lost, "latency_p50_ms": pct(0.5), "latency_p99_ms": pct(0.99),
            "hub_rss_idle_mb": round(rss_idle, 1), "hub_rss_peak_mb": round(max(rss_peak, rss_flood), 1),
            "rss_ratio": round(max(rss_peak, rss_flood) / rss_idle, 2),
        }
    finally:
        hub.terminate()
        try:
            hub.wait(5)
        except subprocess.TimeoutExpired:
            hub.kill()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.hostile", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    d = sub.add_parser("drive", help="hostile frames into one emulated drive")
    d.add_argument("--frames", type=int, default=1_000_000)
    d.add_argument("--seed", type=int, default=1)
    h = sub.add_parser("hub", help="idle non-readers and a flood against the socketcand hub")
    h.add_argument("--idle", type=int, default=200)
    h.add_argument("--rate", type=float, default=16_000.0)
    h.add_argument("--seconds", type=float, default=10.0)
    h.add_argument("--good", type=int, default=2)
    h.add_argument("--max-clients", type=int, default=None)
    args = parser.parse_args(argv)
    if args.what == "drive":
        out = soak_drive(args.frames, args.seed)
    else:
        out = soak_hub(args.idle, args.rate, args.seconds, args.good, args.max_clients)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
