"""Latency of the cross-process tier: a 1 kHz CANopen-like load through the hub.

Two python-can socketcand clients in two processes (master: SYNC + 3 RPDO per
ms, drives: 3 TPDO per ms).  The numbers are printed (pytest -s) and checked
against loose bounds only: this machine is shared and loaded, the point of
the assertions is "no frame lost, no batching or timeout-driven delays".
"""
from __future__ import annotations

from redundant_hil.protocol.socketcand_hub import SocketcandHub, measure_latency


def test_one_way_latency_at_1khz_control_load():
    hub = SocketcandHub(port=0).start()
    try:
        result = measure_latency("127.0.0.1", hub.port, cycles=500, period=0.001)
    finally:
        hub.stop()
    print(
        f"\nsocketcand hub, 1 kHz (7 frames/ms, {result['cycles']} cycles): "
        f"p50 {result['p50_us']:.0f} us, p90 {result['p90_us']:.0f} us, p99 {result['p99_us']:.0f} us, "
        f"max {result['max_us']:.0f} us, lost {result['frames_lost']}, sender overruns {result['overruns']}"
    )
    assert result["frames_lost"] == 0
    assert hub.stats()["frames_forwarded"] == result["frames_sent"]
    # Loose on purpose (shared 2-core machine; 0.2-0.5 ms p50 when quiet, ~5 ms
    # with three suites running at once): catches a hub that batches or waits
    # for timeouts (1 s select timeout, 40 ms Nagle/delayed-ACK stalls).
    assert result["p50_us"] < 20_000
    assert result["p99_us"] < 500_000
