"""The vcan tier's gate: tests marked ``vcan`` need Linux SocketCAN with ``vcan0`` up.

- Where SocketCAN and ``vcan0`` are there, they run.
- Where not (a kernel without SocketCAN), they are skipped with the reason and a banner
  at the end of the run naming ``bash .ci/vcan``, which runs them: natively where the
  kernel has the vcan module, else in a user-mode Linux guest (``.ci/run`` does both).
- With ``HIL_VCAN_REQUIRED=1`` (set by ``.ci/vcan``), a vcan test that cannot run or
  skips itself is a failure: the tier never passes by skipping.
"""
from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

REQUIRED = os.environ.get("HIL_VCAN_REQUIRED") == "1"
_skipped: list[str] = []


def socketcan_unavailable(channel: str = "vcan0") -> str | None:
    """None when python-can's socketcan interface can use ``channel``, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"the kernel has no SocketCAN (socket(AF_CAN) failed: {exc.strerror or exc})"
    if not Path(f"/sys/class/net/{channel}").exists():
        return f"no {channel} interface (ip link add dev {channel} type vcan)"
    return None


def pytest_collection_modifyitems(config, items):
    vcan_items = [item for item in items if item.get_closest_marker("vcan") is not None]
    if not vcan_items:
        return
    reason = socketcan_unavailable()
    if reason is None:
        return
    if REQUIRED:
        return  # pytest_runtest_setup fails them, one line each
    mark = pytest.mark.skip(reason=f"vcan tier not run in this process: {reason}; `bash .ci/vcan` runs it")
    for item in vcan_items:
        item.add_marker(mark)


def pytest_runtest_setup(item):
    if REQUIRED and item.get_closest_marker("vcan") is not None:
        reason = socketcan_unavailable()
        if reason is not None:
            pytest.fail(f"vcan tier required (HIL_VCAN_REQUIRED=1) but {reason}", pytrace=False)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if item.get_closest_marker("vcan") is None or not report.skipped:
        return
    if REQUIRED:  # the tier must not pass by skipping
        why = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"vcan tier required (HIL_VCAN_REQUIRED=1), but the test skipped: {why}"
    elif report.when in ("setup", "call"):
        _skipped.append(item.nodeid)


def pytest_terminal_summary(terminalreporter):
    if _skipped:
        terminalreporter.write_sep("!", f"VCAN TIER NOT RUN here: {len(_skipped)} SocketCAN tests skipped", red=True, bold=True)
        terminalreporter.write_line(f"  {socketcan_unavailable() or 'they skipped themselves'}; "
                                    "`bash .ci/vcan` runs them (natively, or in a user-mode Linux guest); `bash .ci/run` does both.")
