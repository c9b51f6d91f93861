"""The hub's resource policy (protocol/hub_limits.py): clients, queues with replies, total
bytes, input rate, non-readers, accept failures, standard ids. Counts, not timings."""
from __future__ import annotations

import errno
import logging
import socket
import time

import pytest

from redundant_hil.protocol.hub_limits import RateLimitedLog, TokenBucket
from redundant_hil.protocol.socketcand_hub import SocketcandHub


def _raw(port: int, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.settimeout(5)
    return s


def _read_until(s: socket.socket, token: bytes) -> bytes:
    got = b""
    while token not in got:
        chunk = s.recv(4096)
        if not chunk:
            break
        got += chunk
    return got


def _joined(port: int) -> socket.socket:
    s = _raw(port)
    _read_until(s, b"< hi >")
    s.sendall(b"< open vcan0 >")
    _read_until(s, b"< ok >")
    s.sendall(b"< rawmode >")
    _read_until(s, b"< ok >")
    return s


def _wait(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_clients_beyond_max_clients_are_refused_with_a_line():
    with SocketcandHub(port=0, max_clients=2) as hub:
        a, b = _raw(hub.port), _raw(hub.port)
        assert _wait(lambda: hub.stats()["clients_total"] == 2)
        c = _raw(hub.port)
        assert _read_until(c, b">").endswith(b"< error too many clients >")
        assert c.recv(100) == b""  # closed by the hub
        assert hub.stats()["clients_refused"] == 1
        for s in (a, b, c):
            s.close()


def test_replies_to_a_client_that_never_reads_are_bounded():
    with SocketcandHub(port=0, max_queue_bytes=8 * 1024, client_sndbuf=8 * 1024) as hub:
        s = _raw(hub.port, rcvbuf=4096)
        try:
            for _ in range(400):
                s.sendall(b"< echo >" * 100)
        except OSError:
            pass  # the hub has closed it
        assert _wait(lambda: hub.stats()["clients_dropped"] == 1)
        assert hub.stats()["buffered_bytes"] == 0
        s.close()


def test_a_standard_id_above_0x7ff_is_refused_not_widened():
    with SocketcandHub(port=0, join_settle=0.0) as hub:
        a, b = _joined(hub.port), _joined(hub.port)
        a.sendall(b"< send 800 1 aa >< send 7ff 1 bb >")
        got = _read_until(b, b"< frame 7FF ")
        assert b"00000800" not in got and b"< frame 800" not in got
        assert _wait(lambda: hub.stats()["bad_commands"] == 1)
        a.close()
        b.close()


def test_a_flooding_client_is_throttled_and_loses_nothing():
    n = 3000
    with SocketcandHub(port=0, join_settle=0.0, max_rate=5000.0) as hub:
        flood, reader = _joined(hub.port), _joined(hub.port)
        flood.sendall(b"".join(f"< send 123 2 {i >> 8:x} {i & 0xFF:x} >".encode() for i in range(n)))
        got = b""
        deadline = time.monotonic() + 30
        while got.count(b"< frame ") < n and time.monotonic() < deadline:
            got += reader.recv(1 << 16)
        assert got.count(b"< frame 123 ") == n
        stats = hub.stats()
        assert stats["clients_throttled"] > 0 and stats["frames_dropped"] == 0
        flood.close()
        reader.close()


def test_a_client_that_stops_reading_is_dropped_after_the_stall_timeout():
    with SocketcandHub(port=0, join_settle=0.0, max_queue_bytes=4096, client_sndbuf=4096, stall_timeout_s=0.3) as hub:
        sender, reader = _joined(hub.port), _joined(hub.port)
        silent = _joined(hub.port)
        silent.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        frame = b"< send 123 8 1 2 3 4 5 6 7 8 >"
        for _ in range(40):
            sender.sendall(frame * 100)
            reader.recv(1 << 20)
            time.sleep(0.02)
        assert _wait(lambda: hub.stats()["clients_dropped"] >= 1)
        stats = hub.stats()
        assert len(stats["clients"]) == 2
        dropped = [c for c in stats["past_clients"]]
        assert dropped and dropped[-1]["drops"] > 0
        for s in (sender, reader, silent):
            s.close()


class _FailingListener:
    def __init__(self, real: socket.socket):
        self.real = real

    def accept(self):
        raise OSError(errno.EMFILE, "Too many open files")

    def fileno(self) -> int:
        return self.real.fileno()


def test_accept_failures_pause_the_listener_and_log_once_per_interval(caplog):
    hub = SocketcandHub(port=0, accept_backoff_s=0.2).bind()
    real = hub._listener
    hub._listener = _FailingListener(real)
    with caplog.at_level(logging.WARNING, logger="redundant_hil.protocol.socketcand_hub"):
        for _ in range(500):
            hub._accept()
    assert hub.accept_failures == 500
    assert sum("accept failed" in r.getMessage() for r in caplog.records) == 1
    assert hub._listener_paused_until > 0
    time.sleep(0.25)
    hub._listener = real
    hub.poll(0.0)
    hub.poll(0.0)
    assert hub._listener_paused_until == 0.0  # listening again
    c = _raw(hub.port)
    hub.poll(0.5)
    assert hub.stats()["clients_total"] == 1
    c.close()
    hub._shutdown()


def test_token_bucket_and_rate_limited_log(caplog):
    bucket = TokenBucket(rate=100.0, burst=10)
    now = bucket.stamp
    assert sum(bucket.take(now) for _ in range(50)) == 10
    assert bucket.ready_at() == pytest.approx(now + 0.01, abs=1e-6)
    assert bucket.take(now + 0.05)
    log = logging.getLogger("test-rlog")
    rl = RateLimitedLog(log, 60.0)
    with caplog.at_level(logging.WARNING, logger="test-rlog"):
        for _ in range(100):
            rl.warning("k", "same thing")
    assert len(caplog.records) == 1
