"""A scenario split over processes: the rig (`hil rig`) and the supervisor (`hil supervisor`)
on any python-can bus -- the `hil bus` hub (socketcand), socketcan/vcan0, a real adapter.

How the two sides keep time:

- **lockstep**: the supervisor sends SYNC and waits until every drive it still considers
  healthy has sent its TPDO of that SYNC, then steps and sends RPDOs. The rig integrates
  one period per SYNC and sends that SYNC's frames together once integrated, TPDOs last
  (``Rig.defer_sync_output``): when the TPDOs are in, so are the EMCYs and heartbeats of
  the cycle, and once the first TPDO of a cycle is in, the others that exist follow in the
  same burst. So the wait has two stages: up to ``WaitBounds.first_tpdo_s`` for the first
  TPDO (the rig's period on a loaded machine), then up to ``WaitBounds.other_tpdos_s`` for
  the rest (what a silent drive costs). Frames of one sender keep their order on every tier, so the RPDOs of cycle
  c reach the rig before SYNC c+1, as in process. Same scenario, same seed: the same
  cycles as the in-process run.
- **realtime**: the supervisor sends SYNC at the wall-clock period (absolute
  ``perf_counter`` schedule, no drift), collects TPDOs until ``collect_fraction`` of the
  period (the synchronous window: later TPDOs are not taken for the next cycle), steps,
  sends RPDOs. A cycle whose work ends after the next SYNC time is an
  overrun; when the loop falls a whole period behind, the schedule restarts from now
  (the slots skipped are counted) instead of sending a burst of SYNCs. The rig sends its
  TPDOs at once on SYNC, as a drive does.

The rig has the plant truth, the supervisor the modes and detections; each writes its
part (``serve_rig`` -> rig report, ``run_supervisor`` -> supervisor report, both JSON) and
``combine`` replays them, cycle by cycle, through the one evaluation of tools/scenario.py.
This module imports drive/ and plant/ only inside ``serve_rig`` (through ``build_rig``).
"""
from __future__ import annotations

import array
import collections
import contextlib
import dataclasses
import gc
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import can
import numpy as np

from redundant_hil.protocol import cia301
from redundant_hil.protocol.socketcand_hub import quiet_python_can_socketcand_logging
from redundant_hil.supervisor.master import WaitBounds
from redundant_hil.supervisor.operation import Operation
from redundant_hil.supervisor.stops import RunEnd, one_line

from .busargs import TIMINGS
from .compile_notice import compile_notice
from .evaluation import Evaluation, RunResult, evaluate, plant_summary, supervisor_summary
from .scenario import Scenario, ScenarioError, build_rig, build_supervisor, load_scenario

REALTIME_COLLECT_FRACTION = 0.6  # realtime: TPDOs are collected until 60 % of the period
JOIN_SETTLE_S = 0.1  # the hub forwards to a new client 50 ms after its handshake


# ---------------------------------------------------------------------------- helpers
def write_json(path: str | Path, data: dict) -> None:
    """Write atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, default=str))
    os.replace(tmp, path)


def _percentiles_us(values) -> dict:
    if len(values) == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None}
    a = np.asarray(values) * 1e6
    return {"p50_us": round(float(np.percentile(a, 50)), 1), "p99_us": round(float(np.percentile(a, 99)), 1), "max_us": round(float(a.max()), 1)}


def set_rt_priority(priority: int, pid: int = 0) -> str | None:
    """SCHED_FIFO at ``priority`` (1..99) for ``pid`` (0: this process): the real-time loop then
    waits for the CPU far less on a busy machine. Linux, needs CAP_SYS_NICE; returns None or
    why it could not be set (the run goes on at normal priority)."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return f"SCHED_FIFO {priority} not set: {exc}"
    return None


def tune_for_realtime() -> None:
    """Two things a real-time loop in CPython needs, done once the process is set up:
    ``gc.freeze()`` moves every object alive now (modules, model, boot state) out of the
    cyclic collector's sight, so its full collections stop scanning them (a multi-ms
    pause inside some cycle otherwise); and on Linux a 1 us timer slack, so ``sleep()``
    until the next SYNC wakes on time instead of up to 50 us late (the default slack of
    a SCHED_OTHER thread). The caller unfreezes at the end of its loop."""
    gc.collect()
    gc.freeze()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, ns
        except (OSError, AttributeError):  # pragma: no cover - not a glibc/musl Linux
            pass


def _nmt_stopped_nodes(msg: can.Message, node_ids: tuple[int, ...]) -> tuple[int, ...]:
    """The rig's nodes an NMT stop frame addresses (node 0: all), else ()."""
    if msg.arbitration_id != cia301.COB_NMT or len(msg.data) != 2 or msg.data[0] != cia301.NmtCommand.STOP:
        return ()
    return node_ids if msg.data[1] == 0 else tuple(n for n in node_ids if n == msg.data[1])


# Lockstep: the drives' time stands still between SYNCs, so their heartbeat consumers cannot
# see a master that died; the rig watches for master silence (no SYNC, no master heartbeat) on
# the wall clock instead, for the drives' consumer time but at least this long (a supervisor's
# own pauses -- a sign-pattern search at a failure -- stay well below it).
LOCKSTEP_MASTER_SILENCE_S = 0.5
REALTIME_POLL_S = 0.002  # real time: longest block on the bus, so consumers are checked this often


# ---------------------------------------------------------------------------- rig side
def serve_rig(sc: Scenario, bus: can.BusABC, timing: str = "lockstep", stop: threading.Event | None = None,
              idle_timeout_s: float = 2.0, on_ready: Callable[[], None] | None = None, spin: bool = False,
              master_node_id: int = 0x7F) -> dict:
    """Run the emulated hardware of ``sc`` on ``bus`` until NMT stop of all its nodes, ``stop``,
    a bus that fails, or no SYNC for ``idle_timeout_s`` after the first (the supervisor is gone).

    The drives protect themselves from a lost master: in real time their heartbeat consumers
    run on the wall clock; in lockstep the rig watches for master silence on the wall clock
    (``LOCKSTEP_MASTER_SILENCE_S``). Either way the drives react per 0x6007 with EMCY 0x8130,
    and physical time then goes on without SYNC (``Rig.free_period``) so their quick stops
    complete. ``spin``: poll the bus without blocking (see ``busargs.add_common_arguments``).
    Returns the rig report: the plant truth per cycle (true q, contact losses), totals, the
    drives' final states and EMCYs, and how the master's loss was handled."""
    if timing not in TIMINGS:
        raise ValueError(f"timing {timing!r}: expected one of {TIMINGS}")
    realtime = timing == "realtime"
    with compile_notice("hil rig"):
        rig = build_rig(sc, bus, consumer_clock=time.perf_counter if realtime else None)
    rig.defer_sync_output = not realtime
    q_true = array.array("d")
    loss_changes: list[list] = []  # [cycle index, cumulative contact losses per line] when they change
    last_losses = rig.state.contact_losses.copy()
    initial_losses = last_losses.tolist()
    sync_cycles = 0

    # The totals of the last cycles: the supervisor's last recorded cycle is not the rig's (its
    # brake, quick stop and NMT stop come after), and the evaluation takes the totals there.
    recent_totals: collections.deque = collections.deque(maxlen=int(round(2.0 / sc.period_s)) + 16)

    def on_cycle() -> None:
        nonlocal last_losses, sync_cycles
        sync_cycles += 1
        st = rig.state
        q_true.extend(st.q.tolist())
        recent_totals.append([sync_cycles, plant_summary(rig)])
        if not np.array_equal(st.contact_losses, last_losses):
            last_losses = st.contact_losses.copy()
            loss_changes.append([sync_cycles - 1, last_losses.tolist()])

    rig.on_cycle = on_cycle
    rig.warm_up()
    if realtime:
        tune_for_realtime()
    period_work = array.array("d")  # wall time the rig spends on each SYNC
    reason = None
    last_sync = last_master = None  # wall clock of the last SYNC, and of the last SYNC or master heartbeat
    master_hb_cob = cia301.cob_heartbeat(master_node_id)
    stopped_nodes: set[int] = set()
    master_loss: dict | None = None  # when and how the drives reacted to a lost master
    free_next = None  # wall clock of the next free-running period (master gone)
    tx_errors = 0
    if on_ready is not None:
        on_ready()

    def lose_master(why: str, now: float) -> None:
        """The drives react to the master's loss (those whose consumer has not fired already),
        and physical time goes on from ``now``."""
        nonlocal master_loss, free_next
        if master_loss is not None:
            return
        before = rig.powered_drives
        rig.master_lost()
        master_loss = {"why": why, "after_silence_s": None if last_master is None else round(now - last_master, 4),
                       "drives_reacted": sum(1 for d in rig.drives if d.counters.heartbeat_timeouts),
                       "powered_before": before}
        free_next = now

    while reason is None:
        if stop is not None and stop.is_set():
            reason = "signal"
            break
        try:
            msg = bus.recv(0.0 if spin else (REALTIME_POLL_S if realtime or master_loss else 0.05))
        except (can.CanError, OSError, ValueError) as exc:
            reason = f"bus lost ({one_line(exc)})"
            lose_master("bus lost", time.perf_counter())
            break
        now = time.perf_counter()
        rig.poll_drives()
        if msg is not None:
            if msg.arbitration_id == cia301.COB_SYNC:
                rig.handle(msg)
                last_sync = last_master = time.perf_counter()
                period_work.append(last_sync - now)
            else:
                rig.handle(msg)
                if msg.arbitration_id == master_hb_cob:
                    last_master = now
                stopped_nodes.update(_nmt_stopped_nodes(msg, sc.node_ids))
                if len(stopped_nodes) == len(sc.node_ids):
                    reason = "NMT stop"
        if master_loss is None and last_master is not None:
            if realtime:
                rig.check_heartbeats()
                if any(d.counters.heartbeat_timeouts for d in rig.drives):
                    lose_master("heartbeat consumer", now)
            elif now - last_master > rig.master_silence_limit_s(LOCKSTEP_MASTER_SILENCE_S):
                lose_master("master silent (wall-clock watchdog)", now)
        if master_loss is not None and rig.powered_drives and now >= free_next:
            rig.free_period()  # physical time goes on: the drives' quick stops complete
            free_next += sc.period_s
            if not rig.powered_drives:
                master_loss["drives_off_after_s"] = round(now - last_master, 4) if last_master else None
        errors = sum(d.counters.tx_errors for d in rig.drives)
        if errors > tx_errors and reason is None and last_sync is not None:
            reason = f"bus lost ({errors - tx_errors} frames could not be sent)"
            lose_master("bus lost", now)
        tx_errors = errors
        # Checked on every frame: other traffic (a flood on an ID no drive uses) must not keep it alive.
        if reason is None and last_sync is not None and now - last_sync > idle_timeout_s:
            reason = f"supervisor gone (no SYNC for {idle_timeout_s:g} s)"
    if master_loss is not None:  # finish the drives' reactions before reporting (bounded)
        for _ in range(int(round(1.0 / sc.period_s))):
            if not rig.powered_drives:
                break
            rig.free_period()
    if realtime:
        gc.unfreeze()
    work = _percentiles_us(period_work)
    return {
        "scenario": sc.name,
        "timing": timing,
        "period_s": sc.period_s,
        "n": sc.mechanism.n,
        "cycles": sync_cycles,
        "stop_reason": reason,
        "master_loss": master_loss,
        "drives": [{"node_id": d.node_id, "state": d.state.value, "torque_nm": round(d.torque_nm, 6),
                    "emcy": [f"0x{code:04X}" for _, code in d.emcy_log], "heartbeat_timeouts": d.counters.heartbeat_timeouts}
                   for d in rig.drives],
        "q_true": list(q_true),
        "initial_contact_losses": initial_losses,
        "contact_loss_changes": loss_changes,
        **plant_summary(rig),
        "totals_after_cycle": dict(recent_totals),
        "rig_work_per_sync": {**work, "late": int(sum(1 for w in period_work if w > sc.period_s))},
    }


# ---------------------------------------------------------------------------- supervisor side
def run_supervisor(sc: Scenario, bus: can.BusABC, timing: str = "lockstep", stop: threading.Event | None = None,
                   waits: WaitBounds = WaitBounds(), collect_fraction: float = REALTIME_COLLECT_FRACTION,
                   progress: Callable[[float], None] | None = None, on_event: Callable | None = None,
                   time_scale: float = 1.0, spin: bool = False, on_end: Callable[[RunEnd], None] | None = None) -> dict:
    """The supervisor side of ``sc`` on ``bus`` (no rig in this process), through the one way out
    of ``supervisor.operation``: boot the drives, run ``sc.duration_s`` of cycles, then brake,
    quick-stop and NMT-stop each node, whatever ended the run (``stop`` set by a signal, a lost
    rig or bus, an exception). ``waits``: the lockstep waits for a cycle's TPDOs.
    ``time_scale`` < 1 runs the real-time loop on a slowed wall clock (SYNC every period /
    time_scale), e.g. to try it on a loaded machine. ``spin``: wait for the TPDOs (and in real
    time for the next SYNC time) by polling, never sleeping (see ``busargs.add_common_arguments``).
    Returns the supervisor report (``end``: why it ended, ``RunEnd.as_dict``)."""
    if timing not in TIMINGS:
        raise ValueError(f"timing {timing!r}: expected one of {TIMINGS}")
    realtime = timing == "realtime"
    # a first run compiles the allocation here and the cycle's kernels in the warm-up of
    # op.run (before the boot): said on stderr, the total once the run is over
    compiling = contextlib.ExitStack()
    compiling.enter_context(compile_notice("hil supervisor"))
    try:
        master, sv = build_supervisor(sc, bus, waits=waits, realtime=realtime)
    except BaseException:
        compiling.close()
        raise
    master.on_boot_note = lambda line: print(f"hil supervisor: boot: {line}", file=sys.stderr, flush=True)
    if on_event is not None:
        sv.on_event = on_event
    period = sc.period_s / time_scale  # wall-clock period of the real-time loop
    q_ref, q_est = array.array("d"), array.array("d")
    mode_changes: list[list] = []
    cycle_time, tpdo_wait, late_tpdos = array.array("d"), array.array("d"), 0
    busy_time = array.array("d")  # this side's compute + bus I/O of a cycle, without the waits
    overruns = skipped = 0
    wall0 = t_sync = None
    time.sleep(JOIN_SETTLE_S)

    heard_last_cycle = True  # lockstep: some TPDO came in the last cycle

    def one_cycle() -> None:
        nonlocal t_sync, wall0, late_tpdos, overruns, skipped, heard_last_cycle
        if wall0 is None:  # the first cycle, right after boot
            if realtime:
                tune_for_realtime()
            wall0 = t_sync = time.perf_counter()
        if realtime:
            now = time.perf_counter()
            if now < t_sync:
                if spin:
                    while time.perf_counter() < t_sync:
                        pass
                else:
                    time.sleep(t_sync - now)
            elif now > t_sync + period:  # a whole period behind: restart the schedule from now
                skipped += int((now - t_sync) / period)
                t_sync = now
        start = t_sync if realtime else time.perf_counter()
        woke = time.perf_counter()
        if realtime:
            # Synchronous window (CiA 301 0x1007): a TPDO that came after its cycle's collect
            # deadline is dispatched now, under its own (old) cycle, so that it is not taken
            # for the coming cycle's.
            master.drain()
        sent = time.perf_counter()
        master.send_sync()
        synced = time.perf_counter()
        healthy = [nid for nid, ok in zip(sv.nodes, sv.healthy) if ok]
        if realtime:
            all_in = master.wait_for_tpdos(healthy, t_sync + collect_fraction * period - time.perf_counter(), spin=spin)
        else:
            # Nothing at all from the rig within the first wait: no second wait; after a cycle
            # with nothing, the first wait is the short one (a stall was given its time once;
            # a lost rig is found within link_lost_syncs cycles, well inside 1 s).
            first_s = waits.first_tpdo_s if heard_last_cycle else waits.silent_tpdo_s
            heard_last_cycle = master.wait_for_tpdos(sv.nodes, first_s, at_least=1, spin=spin)
            all_in = heard_last_cycle and master.wait_for_tpdos(healthy, waits.other_tpdos_s, spin=spin)
        if not all_in:
            late_tpdos += 1
        collected = time.perf_counter()
        tpdo_wait.append(collected - sent)
        sv.step()
        end = time.perf_counter()
        cycle_time.append(end - start)
        busy_time.append((synced - woke) + (end - collected))
        if realtime:
            t_sync += period
            if end > t_sync:
                overruns += 1

    def after_cycle(c: int) -> None:
        q_ref.extend(np.asarray(sv.q_ref, float).tolist())
        q_est.extend(np.asarray(sv.q, float).tolist())
        if not mode_changes or mode_changes[-1][1] != sv.mode:
            mode_changes.append([master.cycle - 1, sv.mode])
        if progress is not None and c % 100 == 0:
            progress(c / cycles)

    cycles = int(round(sc.duration_s / sc.period_s))
    op = Operation(sv, one_cycle, stop, on_end=on_end)
    try:
        end = op.run(cycles, after_cycle)
    finally:
        compiling.close()
        if realtime and wall0 is not None:
            gc.unfreeze()
    recorded = len(q_ref) // sc.mechanism.n
    wall = 0.0 if wall0 is None else time.perf_counter() - wall0
    first = cycle_time[:10]
    stats = {
        "mode": timing,
        "period_s": sc.period_s,
        "wall_period_s": period,
        "cycles": recorded,
        "wall_s": round(wall, 3),
        "achieved_rate_hz": round(recorded / wall, 1) if wall > 0 else None,
        "cycle_time": _percentiles_us(cycle_time[:recorded]),
        # the longest of the first cycles, against the drives' heartbeat consumer time
        "first_cycles_max_us": round(max(first) * 1e6, 1) if first else None,
        "heartbeat_consumer_ms": master.config.heartbeat_consumer_ms,
        "compute_time": _percentiles_us(sv.compute_times.samples()[:recorded]),
        # drain + SYNC out, then step + RPDOs out: what this side spends, not the drives' answer
        "compute_io_time": _percentiles_us(busy_time[:recorded]),
        "tpdo_wait": _percentiles_us(tpdo_wait[:recorded]),  # SYNC sent -> the cycle's TPDOs in (or the deadline)
        "late_tpdo_cycles": late_tpdos,
        "overruns": overruns if realtime else 0,
        "skipped_slots": skipped,
        "deadline_misses": overruns + skipped if realtime else 0,
    }
    return {
        "scenario": sc.name,
        "n": sc.mechanism.n,
        "cycles": recorded,
        "end": end.as_dict(),
        "timing": stats,
        "q_ref": list(q_ref),
        "q_est": list(q_est),
        "mode_changes": mode_changes,
        **supervisor_summary(sv, op.events_in_run),
    }


# ---------------------------------------------------------------------------- combined evaluation
def combine(sc: Scenario, sup: dict, rig: dict | None) -> RunResult:
    """The scenario's criteria from the supervisor report and the rig report (None: from the
    supervisor alone, tracking error of its own estimate, no contact-loss criteria)."""
    n = sc.mechanism.n
    ev = Evaluation(sc, sup["startup_s"])
    cycles = sup["cycles"]
    if rig is not None:
        cycles = min(cycles, rig["cycles"])
        q_true = np.asarray(rig["q_true"], float).reshape(-1, n)
        changes = rig["contact_loss_changes"]
        losses = np.asarray(rig["initial_contact_losses"], int)
    q_ref = np.asarray(sup["q_ref"], float).reshape(-1, n)
    q_est = np.asarray(sup["q_est"], float).reshape(-1, n)
    modes = sup["mode_changes"]
    mode, mi, li = None, 0, 0
    for c in range(cycles):
        while mi < len(modes) and modes[mi][0] <= c:
            mode = modes[mi][1]
            mi += 1
        if rig is None:
            ev.cycle(c, (c + 1) * sc.period_s, mode, q_ref[c], q_est[c], None)
            continue
        while li < len(changes) and changes[li][0] <= c:
            losses = np.asarray(changes[li][1], int)
            li += 1
        ev.cycle(c, (c + 1) * sc.period_s, mode, q_ref[c], q_true[c], losses)
    plant = None
    if rig is not None:
        # Totals after the supervisor's last cycle (JSON object keys are strings).
        plant = rig["totals_after_cycle"].get(str(cycles)) or {k: rig[k] for k in ("mesh_reversals", "time_out_of_contact_s", "dropped_frames")}
    result = evaluate(sc, ev, sup, plant, sup["timing"]["wall_s"], sup["end"], timing=sup["timing"])
    if rig is not None:
        result.metrics["rig"] = {"cycles": rig["cycles"], "stop_reason": rig["stop_reason"], "work_per_sync": rig["rig_work_per_sync"]}
        if rig["cycles"] < sup["cycles"]:  # the rig stopped early: part of the run has no truth
            result.criteria["rig_cycles"] = {"value": rig["cycles"], "limit": sup["cycles"], "passed": False}
            result.passed = False
    return result


# ---------------------------------------------------------------------------- processes (tests, bench)
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "redundant_hil", *args]


def start_hub_process(channel: str = "vcan0") -> tuple[subprocess.Popen, int]:
    """`hil bus --port 0` as a subprocess; returns it and the port it listens on."""
    proc = subprocess.Popen(_cli("bus", "--port", "0", "-c", channel), stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if "listening on" not in line:
        proc.kill()
        raise RuntimeError(f"hil bus did not start: {line!r}")
    return proc, int(line.split("listening on ")[1].split()[0].rsplit(":", 1)[1])


def start_rig_process(scenario: str | Path, bus_args: list[str], timing: str, report: str | Path,
                      ready_timeout_s: float = 120.0, extra_args: tuple[str, ...] = ()) -> subprocess.Popen:
    """`hil rig` as a subprocess, returned once it says it is ready."""
    proc = subprocess.Popen(_cli("rig", str(scenario), *bus_args, "--timing", timing, "--report", str(report), *extra_args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + ready_timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("hil rig: ready"):
            return proc
    proc.kill()
    raise RuntimeError(f"hil rig did not become ready (exit code {proc.poll()})")


def socketcand_args(port: int, channel: str = "vcan0") -> list[str]:
    return ["-i", "socketcand", "-c", channel, "--bus-kwargs", "host=127.0.0.1", f"port={port}", "tcp_tune=True"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on now (for a server started right after)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def hosted_bus_args(port: int, channel: str = "vcan0") -> list[str]:
    """`hil rig` options to host the bus itself (python-can interface ``hil-host``)."""
    return ["-i", "hil-host", "-c", channel, "--bus-kwargs", "host=127.0.0.1", f"port={port}"]


TOPOLOGIES = ("hub", "rig-hosted", "socketcan")


def realtime_crossprocess(seconds: float = 30.0, scenario: str | Path | None = None, time_scale: float = 1.0,
                          rt_priority: int | None = None, topology: str = "hub", spin: bool = False) -> dict:
    """The real-time closed loop across processes for ``seconds``, the supervisor in this
    process at the scenario's period (1 kHz for the shipped ones). ``topology`` "hub": `hil bus`
    and `hil rig` as subprocesses (three processes); "rig-hosted": `hil rig` hosting the bus
    itself (``hil-host``, two processes and one hop fewer each way, as a drive on a real bus);
    "socketcan": `hil rig` and this process on the kernel's ``vcan0`` (Linux SocketCAN).
    Returns achieved rate, cycle-time p50/p99/max (SYNC time -> RPDOs sent, i.e. compute +
    bus I/O including the drives' answer), compute time, overruns, deadline misses, and
    whether the scenario's plant criteria held. ``rt_priority``: SCHED_FIFO for the
    processes (see ``set_rt_priority``). ``spin``: rig and supervisor busy-poll (``--spin``).
    For `hil bench`."""
    from .scenario import SCENARIO_DIR

    if topology not in TOPOLOGIES:
        raise ValueError(f"topology {topology!r}: expected one of {TOPOLOGIES}")
    path = Path(scenario) if scenario else SCENARIO_DIR / "arm2_baseline.toml"
    sc = dataclasses.replace(load_scenario(path), duration_s=seconds)
    if topology == "hub":
        hub, port = start_hub_process()
        rig_bus = socketcand_args(port)
    elif topology == "socketcan":
        hub, port = None, None
        rig_bus = ["-i", "socketcan", "-c", "vcan0"]
    else:
        hub, port = None, free_tcp_port()
        rig_bus = hosted_bus_args(port)
    priority_notes = []
    own_policy = (os.sched_getscheduler(0), os.sched_getparam(0)) if hasattr(os, "sched_getscheduler") else None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            report = Path(tmp) / "rig.json"
            extra = (() if rt_priority is None else ("--rt-priority", str(rt_priority))) + (("--spin",) if spin else ())
            rig = start_rig_process(path, rig_bus, "realtime", report, extra_args=extra)
            if rt_priority is not None:
                pids = ([hub.pid] if hub is not None else []) + [0]  # 0: this process
                priority_notes = [n for n in (set_rt_priority(rt_priority, pid) for pid in pids) if n]
            try:
                if port is None:
                    bus = can.Bus(interface="socketcan", channel="vcan0")
                else:
                    quiet_python_can_socketcand_logging()
                    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0", tcp_tune=True)
                try:
                    sup = run_supervisor(sc, bus, "realtime", time_scale=time_scale, spin=spin)
                finally:
                    bus.shutdown()
                rig.wait(timeout=30)
            finally:
                if rig.poll() is None:
                    rig.kill()
            rig_report = json.loads(report.read_text())
    finally:
        if rt_priority is not None and own_policy is not None:
            try:
                os.sched_setscheduler(0, *own_policy)
            except OSError:
                pass
        if hub is not None:
            hub.terminate()
            hub.wait(timeout=10)
    result = combine(sc, sup, rig_report)
    t = sup["timing"]
    return {
        "scenario": sc.name,
        "topology": topology,
        "processes": 3 if hub is not None else 2,
        "spin": spin,
        "seconds": seconds,
        "rt_priority": rt_priority,
        "rt_priority_notes": priority_notes,
        "period_s": sc.period_s,
        "cycles": t["cycles"],
        "achieved_rate_hz": t["achieved_rate_hz"],
        "cycle_time_us": t["cycle_time"],
        "compute_time_us": t["compute_time"],
        "compute_io_time_us": t["compute_io_time"],
        "tpdo_wait_us": t["tpdo_wait"],
        "overruns": t["overruns"],
        "skipped_slots": t["skipped_slots"],
        "deadline_misses": t["deadline_misses"],
        "deadline_miss_fraction": round(t["deadline_misses"] / max(1, t["cycles"] + t["skipped_slots"]), 5),
        "late_tpdo_cycles": t["late_tpdo_cycles"],
        "rig_work_per_sync_us": rig_report["rig_work_per_sync"],
        "modes": result.metrics["modes"],
        "detections": result.metrics["detections"],
        "mode_changes": [{"t_s": e["t_s"], "mode": e["mode"], "cause": e["cause"]} for e in result.events[1:]],
        "tpdo_age_cycles": result.metrics["tpdo_age_cycles"],
        "tracking_error_rad": result.metrics["tracking_error_before_fault_rad"],
        "contact_losses": result.metrics["contact_losses"],
        "criteria": result.criteria,
        "passed": result.passed,
        "end": sup["end"],
        "rig_stop_reason": rig_report["stop_reason"],
    }


def _bus_of_machine(args, bus: dict) -> None:
    """A machine file's [bus] where the command line names no bus."""
    if any(k in args for k in ("interface", "channel", "bus_kwargs")) or bus["interface"] is None:
        return
    args.interface, args.bitrate = bus["interface"], bus["bitrate"]
    if bus["channel"] is not None:
        args.channel = bus["channel"]
    if bus["kwargs"]:
        args.bus_kwargs = dict(bus["kwargs"])


def start_command(args, prog: str):
    """The shared start of `hil rig` and `hil supervisor`: the scenario, the bus (python-can
    options), SCHED_FIFO when asked, and SIGINT/SIGTERM setting a stop event from here on.
    Returns (scenario, bus, ``runner.OperatorStop``), or the exit code 2 after printing what
    is wrong."""
    import sys

    from . import busargs
    from .cmd_run import resolve
    from .runner import OperatorStop

    if (args.scenario is None) == (getattr(args, "machine", None) is None):
        print(f"{prog}: error: give a scenario or --machine M.toml (one of them)", file=sys.stderr)
        return 2
    try:
        if args.scenario is not None:
            sc = load_scenario(resolve(args.scenario))
        else:
            from .machine import load_machine

            machine = load_machine(args.machine)
            sc = machine.scenario()
            _bus_of_machine(args, machine.bus)
    except ScenarioError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        busargs.check_log(args)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        bus = busargs.open_logged_bus(args)
    except Exception as exc:  # python-can raises many kinds; name the bus and the cause
        print(f"{prog}: error: cannot open the bus ({busargs.describe(args)}): {one_line(exc.__cause__ or exc)}", file=sys.stderr)
        return 2
    if args.rt_priority is not None:
        note = set_rt_priority(args.rt_priority)
        if note:
            print(f"{prog}: warning: {note}", file=sys.stderr)
    return sc, bus, OperatorStop()
