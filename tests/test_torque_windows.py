"""Torque windows written in the cycle (CanopenMaster.queue_torque_window): no wait for the
SDO answers inside a cycle, the opening limit first, errors raised by the next SYNC."""
from __future__ import annotations

import dataclasses
import time

import can
import pytest

from redundant_hil.protocol import cia301, units
from redundant_hil.supervisor.master import CanopenMaster, MasterConfig, SdoAbortError, WaitBounds
from redundant_hil.supervisor.stops import LinkLost
from redundant_hil.tools.scenario import build, load_scenario

ARM2 = "scenarios/arm2_baseline.toml"


@pytest.fixture
def booted():
    rig, master, sv, buses = build(load_scenario(ARM2))
    try:
        sv.boot()
        yield rig, master, sv
    finally:
        for b in buses:
            b.shutdown()


def window_permille(rig, i):
    d = rig.drives[i]
    return d.read_object(0x60E1), d.read_object(0x60E0)  # (negative, positive)


def cycle(master):
    master.send_sync()
    master.collect()


def test_a_flipped_window_opens_its_new_side_first_and_holds_two_cycles_later(booted):
    rig, master, sv = booted
    i = next(j for j, s in enumerate(sv.sense) if s > 0)  # a line pushing +: window (0, max)
    nid, m = sv.nodes[i], sv.model.lines[i].max_torque_nm
    full = units.torque_limit_nm_to_permille(m, master.links[nid].rated_torque_nm)
    assert window_permille(rig, i) == (0, full)
    master.queue_torque_window(nid, m, 0.0)  # flipped: pushes - from now on
    assert master.torque_windows_pending()
    cycle(master)
    assert window_permille(rig, i) == (full, full)  # both ways for one cycle, never neither
    cycle(master)
    assert window_permille(rig, i) == (full, 0)
    assert not master.torque_windows_pending()


def test_a_blocking_sdo_to_the_same_node_waits_for_its_queued_window(booted):
    rig, master, sv = booted
    nid, m = sv.nodes[0], sv.model.lines[0].max_torque_nm
    master.queue_torque_window(nid, m, m)
    rated = master.links[nid].rated_torque_nm
    assert master.sdo_read(nid, 0x60E0, 0, "<H") == master.sdo_read(nid, 0x60E1, 0, "<H") == units.torque_limit_nm_to_permille(m, rated)
    assert not master.torque_windows_pending()


def test_an_abort_of_a_queued_window_is_raised_by_the_next_sync(booted):
    rig, master, sv = booted
    nid, m = sv.nodes[0], sv.model.lines[0].max_torque_nm
    master.queue_torque_window(nid, m, m)
    index = master._window_pending[nid][0]
    master._dispatch(cia301.sdo_abort_frame(cia301.cob_sdo_tx(nid), index, 0, 0x06090030))  # value range exceeded
    with pytest.raises(SdoAbortError, match=f"node {nid}: SDO 0x{index:04X}:0 aborted"):
        master.send_sync()


def test_no_answer_to_a_queued_window_is_raised_once_its_bound_has_passed():
    bus = can.Bus(interface="virtual", channel=f"windows-{time.monotonic_ns()}")
    try:
        config = MasterConfig(node_ids=(1,), period_s=0.001, waits=dataclasses.replace(WaitBounds(), sdo_s=0.02))
        master = CanopenMaster(bus, config)
        master.queue_torque_window(1, 0.3, 0.0)
        master.send_sync()  # within the bound: nothing to say yet
        time.sleep(0.05)
        with pytest.raises(LinkLost, match="no SDO answer for 0x60E1:0 within 0.02 s"):
            master.send_sync()
    finally:
        bus.shutdown()


def test_a_window_opened_both_ways_writes_only_its_closed_limit_and_holds_the_stuck_check(booted):
    """A reaction opens a line both ways: only the limit that was closed is written (ahead of
    the cycle's RPDO, so the drive accepts either sign from that cycle on), and the line's
    reported torque is not judged until the drive has confirmed it and WINDOW_HOLD_CYCLES more
    (a drive slower with the SDO than with its RPDO clamps the setpoint meanwhile)."""
    from redundant_hil.supervisor.supervisor import WINDOW_HOLD_CYCLES

    rig, master, sv = booted
    i = next(j for j, s in enumerate(sv.sense) if s > 0)  # pushes +: window (0, max)
    nid, m = sv.nodes[i], sv.model.lines[i].max_torque_nm
    full = units.torque_limit_nm_to_permille(m, master.links[nid].rated_torque_nm)
    sent = []
    send = master.send
    master.send = lambda msg: (sent.append(msg), send(msg))[1]
    sv.bidirectional[i] = True
    sv._send_window(i)
    assert [bytes(msg.data[1:3]) for msg in sent] == [(0x60E1).to_bytes(2, "little")]  # one write: the negative limit
    assert sv.allocation_sense()[i] == 0 and i in sv._window_changing
    cycle(master)
    assert window_permille(rig, i) == (full, full) and master.window_confirmed(nid)
    for _ in range(WINDOW_HOLD_CYCLES - 1):
        sv._follow_windows()
        assert i in sv._window_changing
    sv._follow_windows()
    assert i not in sv._window_changing
