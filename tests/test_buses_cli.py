"""`hil bus` as a separate process: clients talk through it, it stops cleanly on signals."""
from __future__ import annotations

import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from bus_helpers import recv_all

REPO = Path(__file__).resolve().parents[1]


# How long a `hil bus` process may take to say something or to stop: a process start on a
# loaded machine (imports included) takes seconds, not the tenth of a second it takes idle.
PROCESS_WAIT_S = 60.0


class HubProcess:
    """`python -m redundant_hil bus ...` with its stdout lines readable with a timeout."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "redundant_hil", "bus", *args],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)

    def expect(self, pattern: str, timeout: float = PROCESS_WAIT_S) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            self.seen.append(line)
            match = re.search(pattern, line)
            if match:
                return match
        raise AssertionError(f"no line matching {pattern!r}; got {self.seen!r}; "
                             f"stderr: {self.stderr_if_done()}")

    def stderr_if_done(self) -> str:
        return self.proc.stderr.read() if self.proc.poll() is not None else "(running)"

    def stop(self, sig: int = signal.SIGTERM, timeout: float = PROCESS_WAIT_S) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(PROCESS_WAIT_S)


@pytest.fixture
def hub_process():
    started: list[HubProcess] = []

    def start(*args: str) -> HubProcess:
        p = HubProcess(*args)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()


def join(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0", tcp_tune=True)


def test_hil_bus_process_carries_frames_and_stops_on_sigterm(hub_process):
    hub = hub_process("--port", "0", "-v", "--stats-interval", "0.2")
    port = int(hub.expect(r"listening on 127\.0\.0\.1:(\d+)").group(1))
    assert port > 0
    a, b = join(port), join(port)
    try:
        time.sleep(0.2)  # join settle time of the hub
        sent = [can.Message(arbitration_id=0x080, is_extended_id=False, data=b""),
                can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(range(8))),
                can.Message(arbitration_id=0x18FF0001, is_extended_id=True, data=b"\x11\x22\x33")]
        for msg in sent:
            a.send(msg)
        got = recv_all(b, 3)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
               [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
        b.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02"))
        assert [m.arbitration_id for m in recv_all(a, 1)] == [0x181]
        hub.expect(r"frames received 4, forwarded 4, dropped 0, bad commands 0, clients 2 \(2 connected\)")
    finally:
        a.shutdown()
        b.shutdown()
    assert hub.stop(signal.SIGTERM) == 0
    hub.expect(r"stopped: frames received 4, forwarded 4, dropped 0")


def test_hil_bus_stops_on_ctrl_c_with_clients_connected(hub_process):
    hub = hub_process("--port", "0", "--json-stats")
    port = int(hub.expect(r"listening on 127\.0\.0\.1:(\d+)").group(1))
    a = join(port)  # still connected when the hub stops
    try:
        assert hub.stop(signal.SIGINT) == 0
        hub.expect(r'"clients_total": 1')
    finally:
        a.shutdown()


def test_hil_bus_refuses_a_busy_port(hub_process):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        hub = hub_process("--port", str(port))
        assert hub.proc.wait(PROCESS_WAIT_S) == 2
        assert f"cannot listen on 127.0.0.1:{port}" in hub.proc.stderr.read()


def test_hil_bus_slcan_endpoint_joins_the_hub(hub_process):
    hub = hub_process("--port", "0", "--slcan")
    port = int(hub.expect(r"listening on 127\.0\.0\.1:(\d+)").group(1))
    pty = hub.expect(r"slcan endpoint: (\S+)").group(1)
    serial_client = can.Bus(interface="slcan", channel=pty, sleep_after_open=0, bitrate=1000000)
    tcp_client = join(port)
    try:
        time.sleep(0.2)
        serial_client.send(can.Message(arbitration_id=0x601, is_extended_id=False, data=b"\x40\x41\x60\x00\x00\x00\x00\x00"))
        got = recv_all(tcp_client, 1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x601, b"\x40\x41\x60\x00\x00\x00\x00\x00")]
        tcp_client.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x99"))
        got = recv_all(serial_client, 1)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [(0x1ABCDEF, True, b"\x99")]
    finally:
        serial_client.shutdown()
        tcp_client.shutdown()
    assert hub.stop() == 0
