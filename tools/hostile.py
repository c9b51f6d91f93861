"""Hostile-peer soaks, for users who want to see the bounds hold (docs/robustness.md, "Soak").

    python -m redundant_hil.tools.hostile drive [--frames 1000000] [--seed 1]
        1 M random and aimed frames into one emulated drive (SDO sequences, bad PDO
        lengths, NMT, SYNC, RTR, FD, extended ids), time advancing 1 ms every 100 frames;
        prints the drive's RSS growth after a warm-up, the EMCYs and aborts sent, then
        boots a fresh rig and runs a short scenario.

    python -m redundant_hil.tools.hostile hub [--idle 200] [--rate 16000] [--seconds 10] [--good 2]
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

    from redundant_hil.drive import DriveConfig, EmulatedDrive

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

    from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario, run_scenario

    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "arm2_baseline.toml"), duration_s=0.8)
    result = run_scenario(sc)
    return {"scenario": sc.name, "duration_s": sc.duration_s, "passed": result.passed}


# --------------------------------------------------------------------- hub
def _flood(port: int, rate: float, seconds: float, sent) -> None:
    """A client sending 8-byte frames at ``rate`` frames/s (its own process)."""

    s = _join(port)
    frame = b"< send 123 8 11 22 33 44 55 66 77 88 >"
    t0 = nxt = time.monotonic()
    n = 0
    while time.monotonic() - t0 < seconds:
        burst = max(1, int((time.monotonic() - nxt) * rate) + 1)
        try:
            s.sendall(frame * burst)
        except OSError:
            break
        n += burst
        nxt += burst / rate
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    sent.value = n
    time.sleep(5.0)  # the hub may still be serving what it throttled: closing now would reset it
    s.close()


def _join(port: int, rcvbuf: int | None = None, read_handshake: bool = True):
    import socket

    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    if read_handshake:
        for command in (b"", b"< open vcan0 >", b"< rawmode >"):
            if command:
                s.sendall(command)
            got = b""
            while not got.endswith(b">"):
                got += s.recv(1)
    else:
        s.sendall(b"< open vcan0 >< rawmode >")
    return s


def _p99(values: list[float]) -> float | None:
    values = sorted(values)
    return round(values[min(len(values) - 1, int(0.99 * len(values)))] * 1e3, 2) if values else None


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def soak_hub(idle: int, rate: float, seconds: float, good: int, max_clients: int | None) -> dict:
    import multiprocessing
    import subprocess
    import threading

    cmd = [sys.executable, "-m", "redundant_hil", "bus", "--port", "0", "--json-stats"]
    if max_clients is not None:
        cmd += ["--max-clients", str(max_clients)]
    hub = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        port = int(hub.stdout.readline().split()[-3].rsplit(":", 1)[1])
        receivers = [_join(port) for _ in range(good)]
        prober = _join(port)
        time.sleep(0.3)
        rss_idle = rss_mb(hub.pid)
        sent_at: dict[int, float] = {}
        latencies: list[float] = []
        timeline: list[tuple[float, float]] = []  # (probe sent, s after the flood began; its latency)
        t_flood = [time.monotonic()]
        frames_got = [0] * good
        probes_got = [0] * good
        stop = threading.Event()
        lock = threading.Lock()

        def receive(i: int, sock) -> None:
            sock.settimeout(0.2)
            tail = b""
            while not stop.is_set():
                try:
                    chunk = sock.recv(1 << 16)
                except OSError:
                    continue
                if not chunk:
                    return
                now = time.monotonic()
                data = tail + chunk
                cut = data.rfind(b">") + 1
                tail, data = data[cut:], data[:cut]
                frames_got[i] += data.count(b"< frame ")
                k = data.find(b"< frame 7F0 ")
                while k >= 0:
                    end = data.index(b">", k)
                    seq = int(data[k:end].split()[-1], 16)
                    with lock:
                        t = sent_at.get(seq)
                    if t is not None:
                        latencies.append(now - t)
                        timeline.append((t - t_flood[0], now - t))
                        probes_got[i] += 1
                    k = data.find(b"< frame 7F0 ", end)

        threads = [threading.Thread(target=receive, args=(i, s), daemon=True) for i, s in enumerate(receivers)]
        for t in threads:
            t.start()
        idle_socks = [_join(port, rcvbuf=4096, read_handshake=False) for _ in range(idle)]
        time.sleep(0.5)
        sent = multiprocessing.Value("q", 0)
        flooder = multiprocessing.Process(target=_flood, args=(port, rate, seconds, sent), daemon=True)
        cpu0 = _cpu_s(hub.pid)
        flooder.start()
        rss_peak = rss_mb(hub.pid)
        probes = 0
        t0 = t_flood[0] = time.monotonic()
        while time.monotonic() - t0 < seconds:
            with lock:
                sent_at[probes] = time.monotonic()
            prober.sendall(f"< send 7F0 4 {' '.join(f'{b:x}' for b in probes.to_bytes(4, 'big'))} >".encode())
            probes += 1
            if probes % 20 == 0:
                rss_peak = max(rss_peak, rss_mb(hub.pid))
            time.sleep(0.01)
        while sent.value == 0 and flooder.is_alive():
            time.sleep(0.05)
        drain_until = time.monotonic() + 4.0
        expected = sent.value + probes
        while time.monotonic() < drain_until and min(frames_got) < expected:
            time.sleep(0.05)
        cpu_s = _cpu_s(hub.pid) - cpu0
        stop.set()
        for t in threads:
            t.join(2)
        latencies.sort()
        pct = lambda p: round(latencies[min(len(latencies) - 1, int(p * len(latencies)))] * 1e3, 2) if latencies else None  # noqa: E731
        expected = sent.value + probes
        for sock in idle_socks + receivers + [prober]:
            sock.close()
        flooder.join(10)
        hub.terminate()
        text = hub.communicate(timeout=10)[0]
        stats = json.loads(text[text.index("{"):]) if "{" in text else {}
        hub_stats = {k: v for k, v in stats.items() if not isinstance(v, list)}
        return {
            "hub": hub_stats,
            "idle_clients": idle, "flood_rate_per_s": rate, "seconds": seconds, "flood_frames_sent": sent.value, "probes_sent": probes,
            "good_clients": good, "frames_expected_per_good_client": expected, "frames_received_per_good_client": frames_got,
            "frames_lost_per_good_client": [expected - n for n in frames_got], "probes_received": probes_got,
            "probe_latency_p50_ms": pct(0.5), "probe_latency_p99_ms": pct(0.99), "probe_latency_max_ms": pct(1.0),
            "probe_latency_p99_after_2s_ms": _p99([lat for at, lat in timeline if at >= 2.0]),
            "slowest_probes": [{"at_s": round(at, 2), "ms": round(lat * 1e3, 1)} for at, lat in sorted(timeline, key=lambda x: -x[1])[:8]],
            "hub_cpu_s": round(cpu_s, 2), "hub_rss_idle_mb": round(rss_idle, 1), "hub_rss_peak_mb": round(rss_peak, 1), "rss_ratio": round(rss_peak / rss_idle, 2),
        }
    finally:
        hub.terminate()
        try:
            out, _ = hub.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            hub.kill()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m redundant_hil.tools.hostile", description=__doc__.split("\n\n")[0])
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
