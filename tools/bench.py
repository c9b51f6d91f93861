"""`hil bench` measurements, each comparison side by side in one run (the text
summary: tools/bench_text.py).

Sections:
  1 allocation   fast path vs plain cvxpy (supervisor.allocation.benchmark_allocation)
  -  plant       us per sub-step, numba kernel vs numpy reference (+ their agreement)
  2 lockstep     simulated seconds per wall second of whole scenarios (supervisor + rig),
                 and the floor: the cycle's frames, allocation and plant replayed alone;
                 beside each target's runs, the same with the supervisor's kernels off
  3 realtime     1 kHz across processes: `hil bus` + `hil rig` subprocesses, supervisor here,
                 and how late this host wakes an idle process for a 1 ms deadline
  4 bus_load     frames of a lockstep run on a passive node, bit-accurate worst-case length
  5 campaign     runs per wall second with 1 and 2 local workers, same runs
  6 memory       resident memory of a long run at the short run's length and at its end
  7 failure_reaction  the longest cycle of a failure's reaction against the longest cycle
                 without a failure, same runs (tools/bench_reaction.py)
  8 startup      `hil --help` and a warm `hil demo`, whole processes (tools/bench_startup.py)

Numbers only, no pass/fail on timing (the machine and its load vary): the product's
speed targets are listed beside them as "met" flags. ``checks`` holds the exactness
checks that must hold on any machine (no constraint violation, agreement, ...).
"""
from __future__ import annotations

import copy
import dataclasses
import datetime
import math
import os
import platform
import resource
import time
from contextlib import contextmanager

import numpy as np

from redundant_hil import mechanism
from redundant_hil.protocol import busload

from .bench_reaction import bench_reaction
from .bench_startup import bench_startup
from .scenario import SCENARIO_DIR, build, load_scenario, open_lockstep_bus, run_scenario, shipped_scenarios

DEMO_SCENARIO = "demo"  # what `hil demo` runs (scenarios/demo.toml)
LOCKSTEP_SCENARIOS = ("demo", "arm2_baseline", "rrr3_circle")
ALLOCATION_CASES = ("arm2", "wrist3", "rrr3")
ALLOCATION_PRELOAD_NM = 0.02  # the shipped scenarios' preload margin

REALTIME_SECONDS = {True: 3.0, False: 30.0}  # quick / full
CAMPAIGN_SCENARIOS = ("arm2_baseline", "arm2_power_loss_m1", "arm2_torque_loss_m2", "arm2_internal_m3")


# ---------------------------------------------------------------------------- helpers
def machine_info() -> dict:
    import numba

    info = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "nproc": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
    }
    try:
        import cvxpy

        info["cvxpy"] = cvxpy.__version__
    except ImportError:  # pragma: no cover
        info["cvxpy"] = None
    if hasattr(os, "getloadavg"):
        info["load_average_1min"] = round(os.getloadavg()[0], 2)  # a loaded machine explains slow numbers
    return info


@contextmanager
def _kernel_choice(variable: str, choice: str | None):
    """Set the kernel switch ``variable`` to ``choice`` (None: unset) for the runs inside
    (each part reads its switch when it is built: a Plant, a Supervisor)."""
    old = os.environ.get(variable)
    if choice is None:
        os.environ.pop(variable, None)
    else:
        os.environ[variable] = choice
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(variable, None)
        else:
            os.environ[variable] = old


def _plant_kernel(choice: str | None):
    """Force the plant kernel for the runs inside."""
    from redundant_hil.plant.dynamics import KERNEL_ENV

    return _kernel_choice(KERNEL_ENV, choice)


def _scenario(name: str, duration_s: float | None = None):
    sc = load_scenario(SCENARIO_DIR / f"{name}.toml")
    return sc if duration_s is None else dataclasses.replace(sc, duration_s=min(duration_s, sc.duration_s))


def _r(x, digits=3):
    return None if x is None else round(float(x), digits)


# ---------------------------------------------------------------------------- 1 allocation
def bench_allocation(quick: bool) -> dict:
    from redundant_hil.mechanism import parallel_paths
    from redundant_hil.supervisor.allocation import benchmark_allocation

    n_samples = 100 if quick else 1000
    out = {}
    for name in ALLOCATION_CASES:
        mech = mechanism.load(name)
        if isinstance(mech.transmission, mechanism.LinearTransmission):
            a = mech.structure_matrix()
        else:  # pose-dependent A(q): a new A every solve, along the circle (Mao 3.2.2)
            poses = [parallel_paths.at_time("circle", t, 1.0)[0] for t in np.linspace(0.0, 1.0, n_samples)]
            a = np.array([mech.structure_matrix(p) for p in poses])
        kw = dict(preload_nm=ALLOCATION_PRELOAD_NM, max_torque_nm=mech.array("max_torque_nm"),
                  n_samples=n_samples, seed=0)
        # the target's numbers: independent random demands (cold: no useful warm start)
        res = benchmark_allocation(a, mech.array("preload_sense"), **kw)
        # and a smooth 1 kHz sequence as the supervisor sees it (warm start applies)
        traj = benchmark_allocation(a, mech.array("preload_sense"), demands="trajectory", **kw)
        res["trajectory"] = {key: traj[key] for key in (
            "fast_median_us", "fast_p99_us", "active_set_median_us", "active_set_p99_us",
            "python_median_us", "python_p99_us", "cvxpy_median_us", "cvxpy_p99_us", "speedup_median",
            "max_violation", "wrong_sign_count", "max_rel_diff", "n_feasible", "methods", "mean_iterations")}
        res["mechanism"] = name
        res["pose_dependent_A"] = a.ndim == 3
        res["targets"] = {
            "fast_median_le_20us": res["fast_median_us"] <= 20.0,
            "fast_p99_le_100us": res["fast_p99_us"] <= 100.0,
            "speedup_ge_50x": res["speedup_median"] >= 50.0,
        }
        out[name] = res
    return out


# ---------------------------------------------------------------------------- plant
# name: (start pose, torque amplitude as a fraction of rated). The parallel machine
# gets small torques: open loop it must stay inside its workspace for the run.
PLANT_CASES = {"arm2": ((0.3, 1.3), 0.5), "wrist3": ((0.3, 0.3, 0.3), 0.5), "rrr3": ((0.1, 0.1, 0.5235987755982988), 0.005)}


def _plant_run(name: str, kernel: str, periods: int, substeps: int = 10):
    """Open-loop plant run with per-sub-step torques (for arm2 and wrist3 they reverse
    the meshes, so contact is lost and regained)."""
    from redundant_hil.plant import Plant

    mech = mechanism.load(name)
    q0, amplitude = PLANT_CASES[name]
    plant = Plant(mech, kernel=kernel)
    rated = mech.array("rated_torque_nm")
    freq_hz = 150.0 + 60.0 * np.arange(mech.k)  # fast enough to reverse within a few ms
    rows = [rated * amplitude * (0.4 + np.sin(2 * math.pi * np.outer((c * substeps + np.arange(substeps)) * 1e-4, freq_hz)))
            for c in range(periods)]
    state = plant.initial_state(q0, xi_preload_nm=rows[0][0])  # meshes loaded: the reversals lose contact
    t0 = time.perf_counter()
    for r in rows:
        plant.step_period(state, r)
    wall_s = time.perf_counter() - t0
    return state, wall_s / (periods * substeps)


def bench_plant(quick: bool) -> dict:
    out = {}
    for name in PLANT_CASES:
        _plant_run(name, "numba", 2)  # compile or load the cached kernel outside the timing
        ref_periods = 40 if quick else 200
        ref, ref_us = _plant_run(name, "reference", ref_periods)
        fast, _ = _plant_run(name, "numba", ref_periods)  # same inputs as the reference: agreement
        # agreement on the same inputs, relative to each field's scale
        diff = 0.0
        for field in ("q", "qd", "phi", "phid"):
            r, f = getattr(ref, field), getattr(fast, field)
            diff = max(diff, float(np.max(np.abs(f - r)) / max(float(np.max(np.abs(r))), 1e-300)))
        _, fast_us_long = _plant_run(name, "numba", 200 if quick else 1000)  # timing: more periods (it is fast)
        out[name] = {
            "substeps_per_period": 10,
            "reference_us_per_substep": _r(ref_us * 1e6),
            "kernel_us_per_substep": _r(fast_us_long * 1e6),
            "speedup": _r(ref_us / fast_us_long, 1),
            "max_rel_diff_kernel_vs_reference": diff,
            "same_contact_counts": bool(np.array_equal(ref.contact_losses, fast.contact_losses)
                                        and np.array_equal(ref.mesh_reversals, fast.mesh_reversals)),
            "contact_losses": int(ref.contact_losses.sum()),
        }
    return out


# ---------------------------------------------------------------------------- 2 lockstep
LOCKSTEP_REPEATS = 5  # runs per scenario; the table takes the fastest (the least disturbed)


def _lockstep(sc, repeats: int = LOCKSTEP_REPEATS) -> dict:
    """The scenario ``repeats`` times: the fastest run's numbers (as timeit reports the
    minimum: on this shared VM one run can be 2x slower than the next for no reason of
    its own) and every run's real-time factor."""
    return _fastest([_lockstep_once(sc) for _ in range(repeats)])


def _fastest(runs: list[dict]) -> dict:
    best = max(runs, key=lambda r: r["real_time_factor"] or 0.0)
    return {**best, "real_time_factor_all_runs": [r["real_time_factor"] for r in runs]}


def _lockstep_once(sc) -> dict:
    """One lockstep run of ``sc``. Its speed is that of the cycles, timed between the first
    and the last progress call (cycle 0, after the build and the boot, and the last
    hundredth cycle): the boot's planning (2-3 s on the 3-RRR, failure plans and rehearsals)
    is a cost once per run, not a rate; the whole run's wall time is reported beside it."""
    marks: list[tuple[float, float, float]] = []  # (wall s, CPU s, fraction of the run) per progress call
    res = run_scenario(sc, progress=lambda fraction: marks.append((time.perf_counter(), time.process_time(), fraction)))
    m, c = res.metrics, res.criteria
    cycles = int(round(sc.duration_s / sc.period_s))
    (wall0, cpu0, _), (wall1, cpu1, last) = marks[0], marks[-1]
    timed = int(round(last * cycles))  # cycles between the two calls
    simulated_s = timed * sc.period_s
    return {
        "duration_s": sc.duration_s,
        "timed_cycles": timed,
        "real_time_factor": _r(simulated_s / (wall1 - wall0), 3) if timed else None,
        "simulated_s_per_cpu_s": _r(simulated_s / (cpu1 - cpu0), 3) if timed and cpu1 > cpu0 else None,
        "wall_us_per_cycle": _r((wall1 - wall0) / timed * 1e6, 1) if timed else None,
        "whole_run_wall_s": m["wall_s"],  # boot and cycles
        "supervisor_compute_p50_us": m.get("compute_p50_us"),
        "passed": res.passed,
        "wrong_sign_setpoints": c["wrong_sign_setpoints"]["value"],
        "contact_losses_redundant": c["contact_losses_redundant"]["value"],
    }


@contextmanager
def _timed_methods(targets: dict[str, tuple[type, str]], totals_s: dict[str, float]):
    """Accumulate the wall time of class methods (name -> (class, method)) into totals_s
    while inside; the originals are restored on exit. Nested calls count in both."""
    saved = []
    for label, (cls, name) in targets.items():
        own = cls.__dict__.get(name)  # None when inherited (e.g. VirtualBus.recv from BusABC)
        original = getattr(cls, name)
        totals_s[label] = 0.0

        def timed(*args, _f=original, _label=label, **kwargs):
            t0 = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                totals_s[_label] += time.perf_counter() - t0

        saved.append((cls, name, own))
        setattr(cls, name, timed)
    try:
        yield totals_s
    finally:
        for cls, name, own in saved:
            if own is None:
                delattr(cls, name)
            else:
                setattr(cls, name, own)


def lockstep_breakdown(sc) -> dict:
    """Where a lockstep cycle goes (us per cycle), from a separate, instrumented run."""
    from redundant_hil.protocol.lockstep_bus import LockstepBus
    from redundant_hil.supervisor.allocation import TorqueAllocator
    from redundant_hil.supervisor.supervisor import Supervisor

    from .rig import Rig

    targets = {
        "supervisor_step": (Supervisor, "step"),  # includes the allocation below
        "supervisor_allocation": (TorqueAllocator, "solve"),
        "rig_handle_all_frames": (Rig, "handle"),  # drives' on_message, the SYNC period, TPDO sends
        "rig_integrate_period": (Rig, "_integrate_period"),  # drives' torque loops + plant
        "bus_send": (LockstepBus, "send"),  # both ends (python-can plugin, zero-copy)
        "bus_recv": (LockstepBus, "recv"),
    }
    with _timed_methods(targets, {}) as totals_s:
        res = run_scenario(sc)
    cycles = int(round(sc.duration_s / sc.period_s))
    out = {f"{label}_us": _r(t / cycles * 1e6, 1) for label, t in totals_s.items()}
    out["wall_us_per_cycle_instrumented"] = _r(res.metrics["wall_s"] / cycles * 1e6, 1)
    return out


def lockstep_floor(sc, repeats: int = 3) -> dict:
    """What a lockstep cycle of ``sc`` costs at the least, however the Python around it is
    written (us per cycle): its CAN frames as python-can messages through the lockstep bus
    (built, sent, received), the allocation of its torque demand (TorqueAllocator.solve)
    and one period of the plant (Plant.step_period at its sub-steps). The cycles of one
    run are recorded, then replayed piece by piece without the supervisor's estimation,
    FDIR and control law, or the drives' CiA 402 / PDO logic and torque loops. The
    real-time factor that this cost allows is the ceiling of any rewrite of that logic;
    each piece is its fastest of ``repeats`` replays."""
    import can

    cycles = int(round(sc.duration_s / sc.period_s))
    frames, demands, states = [], [], []
    with _sniffed_lockstep(sc) as (rig, master, sv, sniffer, _):
        for _ in range(cycles):
            master.send_sync()
            master.collect()
            sv.step()
            frames.append([(m.arbitration_id, bytes(m.data)) for m in _drain(sniffer)])
            # the cycle's demand, as the supervisor allocated it (preload sides, failed lines)
            demands.append((sv.tau.copy(), sv.model.structure_matrix(sv.q).copy(), sv.healthy.copy(), sv.allocation_sense()))
            states.append(copy.deepcopy(rig.state))
        xi_nm, plant, allocator = rig.xi_applied.copy(), rig.plant, sv.allocator
    channel = f"floor-{os.getpid()}-{time.perf_counter_ns()}"
    sender, receiver = open_lockstep_bus(channel), open_lockstep_bus(channel)
    best = {"frames_us": math.inf, "allocation_us": math.inf, "plant_us": math.inf}
    try:
        for _ in range(repeats):
            scratch = copy.deepcopy(states)  # each replay integrates from the recorded states
            t0 = time.perf_counter()
            for cycle in frames:
                for cob, data in cycle:
                    sender.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
                    receiver.recv(0.0)
            t1 = time.perf_counter()
            for tau, a, healthy, sense in demands:
                allocator.solve(tau, a, healthy=healthy, sense=sense)
            t2 = time.perf_counter()
            for state in scratch:
                substeps = plant.substeps_for(state.q, sc.period_s)
                plant.step_period(state, np.tile(xi_nm, (substeps, 1)), None, sc.period_s / substeps)
            t3 = time.perf_counter()
            for key, dt in (("frames_us", t1 - t0), ("allocation_us", t2 - t1), ("plant_us", t3 - t2)):
                best[key] = min(best[key], dt / cycles * 1e6)
    finally:
        sender.shutdown()
        receiver.shutdown()
    total = sum(best.values())
    return {**{k: _r(v, 1) for k, v in best.items()}, "frames_per_cycle": _r(sum(map(len, frames)) / cycles, 2),
            "total_us": _r(total, 1), "ceiling_real_time_factor": _r(sc.period_s * 1e6 / total, 1)}


def bench_lockstep(quick: bool) -> dict:
    shipped = {p.stem for p in shipped_scenarios()}
    out = {}
    scenarios = {name: _scenario(name, 0.5 if quick else None) for name in LOCKSTEP_SCENARIOS if name in shipped}
    # Round robin (demo, arm2, rrr3, demo, ...): the machine's slow phases last seconds,
    # so the repetitions of one scenario should not all fall into the same one.
    from redundant_hil.supervisor.line_kernels import KERNEL_ENV as SUPERVISOR_KERNEL_ENV

    runs = {name: [] for name in scenarios}
    reference_runs = {name: [] for name in scenarios if _lockstep_target(name) is not None}
    for _ in range(LOCKSTEP_REPEATS):
        for name, sc in scenarios.items():
            runs[name].append(_lockstep_once(sc))
            if name in reference_runs:  # side by side: the supervisor's numpy path (its kernels' reference)
                with _kernel_choice(SUPERVISOR_KERNEL_ENV, "reference"):
                    reference_runs[name].append(_lockstep_once(sc))
    for name in LOCKSTEP_SCENARIOS:
        if name not in shipped:
            out[name] = {"not_measured": f"scenario {name!r} is not shipped yet"}
            continue
        sc = scenarios[name]
        out[name] = {"kernel": _fastest(runs[name])}
        if name == DEMO_SCENARIO:
            out[name]["breakdown_per_cycle"] = lockstep_breakdown(sc)
            if not quick:
                with _plant_kernel("reference"):  # the same run on the numpy plant: before / after
                    out[name]["reference"] = _lockstep(sc)
        rtf = out[name]["kernel"]["real_time_factor"]
        target = _lockstep_target(name)
        if target is not None:
            out[name]["target_real_time_factor"] = target
            out[name]["target_met"] = rtf is not None and rtf >= target
            floor = out[name]["floor_per_cycle"] = lockstep_floor(sc)
            # what the rest of the cycle (the Python logic) costs now, and may cost at the target
            wall_us = out[name]["kernel"]["wall_us_per_cycle"]
            floor["logic_us"] = _r(wall_us - floor["total_us"], 1)
            floor["logic_share_of_cycle"] = _r((wall_us - floor["total_us"]) / wall_us, 3)
            floor["achieved_fraction_of_ceiling"] = _r(rtf / floor["ceiling_real_time_factor"], 3)
            floor["logic_budget_at_target_us"] = _r(sc.period_s * 1e6 / target - floor["total_us"], 1)
            ref = out[name]["supervisor_reference"] = _fastest(reference_runs[name])
            ref["logic_share_of_cycle"] = _r((ref["wall_us_per_cycle"] - floor["total_us"]) / ref["wall_us_per_cycle"], 3)
            ref["achieved_fraction_of_ceiling"] = _r(ref["real_time_factor"] / floor["ceiling_real_time_factor"], 3)
    return out


def _lockstep_target(name: str) -> float | None:
    """The lockstep real-time target of a scenario (the demo 20x, the 3-RRR 5x), if any."""
    return 20.0 if name == DEMO_SCENARIO else 5.0 if name.startswith("rrr3") else None


# ---------------------------------------------------------------------------- 4 bus load
@contextmanager
def _sniffed_lockstep(sc):
    """``sc`` built for lockstep and booted, with a passive node on its virtual bus:
    yields (rig, master, supervisor, sniffer, frames of the boot); closes every bus."""
    rig, master, sv, buses = build(sc)
    sniffer = open_lockstep_bus(buses[0].channel_id)
    try:
        sv.boot()
        yield rig, master, sv, sniffer, len(_drain(sniffer))
    finally:
        for b in (*buses, sniffer):
            b.shutdown()


def _drain(bus) -> list:
    """Every frame waiting on ``bus``."""
    frames = []
    msg = bus.recv(0.0)
    while msg is not None:
        frames.append(msg)
        msg = bus.recv(0.0)
    return frames


def measure_bus_load(sc, window_s: float = 0.01) -> dict:
    """Run ``sc`` in lockstep with a passive node on its virtual bus and measure the load.

    Frames of the boot (NMT, SDO configuration) happen before simulated time starts
    and are counted apart; every other frame is stamped with the rig's time. A scenario
    that loses its bus by design (the supervisor's ``LinkLost``) is measured up to then."""
    from redundant_hil.supervisor.stops import LinkLost

    meter = busload.BusLoadMeter(bitrate_bps=int(sc.bus["bitrate"]), window_s=window_s)
    cycles = int(round(sc.duration_s / sc.period_s))
    ended, ran = None, 0
    with _sniffed_lockstep(sc) as (rig, master, sv, sniffer, boot_frames):
        def meter_frames() -> None:
            for msg in _drain(sniffer):
                meter.add(msg, rig.t_s)

        rig.on_cycle = meter_frames
        try:
            for _ in range(cycles):
                ran += 1
                master.send_sync()
                master.collect()
                sv.step()
        except LinkLost as exc:
            ended = f"link lost in cycle {ran} ({ran * sc.period_s:.3f} s): {exc}"
        meter_frames()
    out = meter.summary(sc.duration_s if ended is None else ran * sc.period_s)
    out["boot_frames"] = boot_frames
    out["frames_per_cycle"] = _r(meter.frames / ran, 2)
    if ended is not None:
        out["ended"] = ended
    return out


def bench_bus_load(quick: bool) -> dict:
    out = {}
    for path in shipped_scenarios():
        try:
            sc = _scenario(path.stem, 0.1 if quick else None)
            out[path.stem] = measure_bus_load(sc)
        except Exception as exc:  # one broken scenario must not hide the others' numbers
            out[path.stem] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


# ---------------------------------------------------------------------------- 6 memory
def _rss_bytes() -> int:
    """Current resident set size (Linux /proc; elsewhere the peak, which only grows)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # pragma: no cover
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def bench_memory(quick: bool, long_s: float | None = None) -> dict:
    """Resident memory during one long run (10 simulated minutes by default),
    sampled as it goes. A run that does not grow with its length has a flat second half:
    ``growth_bytes_per_simulated_s`` is measured from the half-way point to the end, so
    the warm-up does not count as growth: about 1.5 MB over the first ~65 simulated s,
    mostly the supervisor's fixed ring of 65536 cycle times (512 kB allocated zeroed,
    resident page by page as it fills) and the allocator's arenas.

    Why RSS and not tracemalloc: tracemalloc reports ~200 B per plant-kernel call as
    growth that RSS does not show (flat over 3e5 calls; numba's runtime allocations
    are not traced consistently), and RSS also counts C allocations. No tracing
    also means no slowdown, so the long run can be long."""
    long_s = long_s or (3.0 if quick else 600.0)
    half_s = 0.5 * long_s
    sc = dataclasses.replace(_scenario("arm2_baseline"), duration_s=long_s)  # periodic sine: runs as long as asked
    # Samples go into arrays allocated up front: a list growing by one tuple per
    # progress call (every 100 cycles) would itself be ~0.3 MB of "growth" here.
    cycles = int(round(long_s / sc.period_s))
    t_s, rss = np.full(cycles // 100 + 2, np.inf), np.zeros(cycles // 100 + 2, np.int64)
    count = [0]

    def sample(fraction: float) -> None:
        i = min(count[0], len(rss) - 2)
        t_s[i], rss[i] = fraction * long_s, _rss_bytes()
        count[0] = i + 1

    run_scenario(sc, progress=sample)
    last = count[0]
    t_s[last], rss[last] = long_s, _rss_bytes()
    t_s, rss = t_s[:last + 1], rss[:last + 1]
    second = t_s >= half_s
    at_half = int(rss[int(np.argmax(second))])
    at_end = int(rss[last])
    # The least-squares slope over the second half: RSS moves by +-1 MB as the
    # allocator takes and returns arenas, so two end points alone are noise.
    per_s = float(np.polyfit(t_s[second], rss[second].astype(float), 1)[0]) if second.sum() > 2 else (at_end - at_half) / (long_s - half_s)
    return {
        "scenario": sc.name,
        "short_run_s": half_s,
        "long_run_s": long_s,
        "rss_at_start_bytes": int(rss[0]),
        "rss_at_short_bytes": at_half,
        "rss_at_long_bytes": at_end,
        "rss_max_during_run_bytes": int(rss.max()),
        "rss_max_first_half_bytes": int(rss[~second].max()),
        "rss_max_second_half_bytes": int(rss[second].max()),
        "growth_bytes_per_simulated_s": round(per_s, 1),
        "extrapolated_10_min_growth_bytes": round(per_s * 600.0),
        "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }


def step_time_with_idle_gap(cycles: int, gap_s: float = 0.0005) -> dict:
    """The supervisor's step, in process (lockstep, arm2_baseline), back to back and with
    the process asleep ``gap_s`` before each step, as a real-time loop sleeps until its
    SYNC: the same work, timed side by side. The ratio is what sleeping costs the next
    cycle on this machine (caches and a descheduled vCPU are cold again)."""
    sc = _scenario("arm2_baseline")
    out = {}
    for label, gap in (("back_to_back", 0.0), ("after_idle_gap", gap_s)):
        rig, master, sv, buses = build(sc)
        try:
            sv.boot()
            times = []
            for _ in range(cycles):
                master.send_sync()
                master.collect()
                if gap:
                    time.sleep(gap)
                t0 = time.perf_counter()
                sv.step()
                times.append(time.perf_counter() - t0)
        finally:
            for b in buses:
                b.shutdown()
        a = np.asarray(times[cycles // 10:]) * 1e6  # after the start-up ramp
        out[label] = {"p50_us": _r(float(np.median(a)), 1), "p99_us": _r(float(np.percentile(a, 99)), 1)}
    out["gap_s"] = gap_s
    out["p50_ratio"] = _r(out["after_idle_gap"]["p50_us"] / out["back_to_back"]["p50_us"], 2)
    return out


REALTIME_BUDGET_US = 300.0  # the target: p99 compute + I/O per 1 ms cycle


def wake_lateness(seconds: float, period_s: float = 1e-3, spin: bool = False) -> dict:
    """How late this host wakes a process for a periodic deadline, with no work to do
    (what cyclictest measures, in Python, as the supervisor's loop waits): sleeping to
    each deadline or, with ``spin``, polling the clock. ``late_for_budget_fraction``: the
    periods woken so late that the target's compute + I/O budget no longer fits -- the
    miss rate this host imposes on a 1 kHz loop before it does any work."""
    n = int(round(seconds / period_s))
    late = np.empty(n)
    deadline = time.perf_counter() + period_s
    for i in range(n):
        if spin:
            while time.perf_counter() < deadline:
                pass
        else:
            left = deadline - time.perf_counter()
            if left > 0.0:
                time.sleep(left)
        now = time.perf_counter()
        late[i] = now - deadline
        deadline = max(deadline + period_s, now)  # behind: the next deadline is now, as the loop restarts
    us = late * 1e6
    return {"seconds": seconds, "spin": spin, "p50_us": _r(np.median(us), 1), "p99_us": _r(np.percentile(us, 99), 1),
            "p99_9_us": _r(np.percentile(us, 99.9), 1), "max_us": _r(us.max(), 1),
            "late_for_budget_fraction": _r(float(np.mean(us > period_s * 1e6 - REALTIME_BUDGET_US)), 5)}


def _realtime_targets(r: dict) -> dict:
    """The real-time targets on one run. "p99 cycle time <= 300 us of compute + I/O":
    the supervisor's own work in a cycle (SYNC out, step, RPDOs out), not the drives' answer
    time it waits through; the full SYNC -> RPDO cycle is reported beside it (cycle_time_us)
    and bounded by the deadline-miss count."""
    busy = r["compute_io_time_us"]
    miss_fraction = r["deadline_miss_fraction"]
    return {
        "target_p99_cycle_us": REALTIME_BUDGET_US,
        "target_p99_met": busy["p99_us"] is not None and busy["p99_us"] <= REALTIME_BUDGET_US,
        "target_miss_fraction": 0.005,
        "miss_fraction": round(miss_fraction, 5),
        "target_misses_met": miss_fraction < 0.005,
    }


def bench_realtime(quick: bool) -> dict:
    """Section 3: the real-time closed loop across processes (tools.crossprocess) in its
    reference topology -- hub, rig and supervisor, three processes that sleep between cycles -- and as
    a bench without SocketCAN runs it best: the rig hosting the bus (two processes, one hop
    fewer each way), both busy-polling (``--spin``; each takes a core). Plus the supervisor
    step with and without an idle gap before it (in process)."""
    from .crossprocess import realtime_crossprocess

    idle = step_time_with_idle_gap(300 if quick else 3000)
    host = {mode: wake_lateness(REALTIME_SECONDS[quick] / 3, spin=mode == "spinning") for mode in ("sleeping", "spinning")}
    r = realtime_crossprocess(REALTIME_SECONDS[quick])
    hosted = realtime_crossprocess(REALTIME_SECONDS[quick], topology="rig-hosted", spin=True)
    keys = ("topology", "processes", "spin", "achieved_rate_hz", "cycle_time_us", "compute_time_us", "compute_io_time_us",
            "tpdo_wait_us", "overruns", "skipped_slots", "deadline_misses", "late_tpdo_cycles", "rig_work_per_sync_us", "modes",
            "mode_changes", "detections", "tpdo_age_cycles", "tracking_error_rad", "contact_losses", "criteria", "passed")
    return {
        **r,
        **_realtime_targets(r),
        "supervisor_step_idle_gap": idle,
        "host_wake_lateness": host,
        "rig_hosted_spinning": {**{k: hosted[k] for k in keys}, **_realtime_targets(hosted)},
    }


def bench_campaign(quick: bool) -> dict:
    """Section 5: campaign throughput, 1 vs 2 workers on the same runs (tools.campaign)."""
    from .campaign import campaign_throughput

    duration = 0.8 if quick else None
    variants = []
    for name in CAMPAIGN_SCENARIOS:
        path = SCENARIO_DIR / f"{name}.toml"
        variants.append(path if duration is None else _short_variant(path, duration))
    # Full: each run twice; with 8 runs on 2 workers the last run's tail (one worker
    # idle) weighs half what it does with 4.
    variants = variants * (1 if quick else 2)
    # 1 and 2 workers alternately, three times; each at its best (the least disturbed pass:
    # this VM has slow phases of several seconds, about one pass long).
    passes = {1: [], 2: []}
    for _ in range(1 if quick else 3):
        for workers in (1, 2):
            passes[workers].append(campaign_throughput(variants, workers))
    one, two = max(passes[1]), max(passes[2])
    return {"runs": len(variants), "runs_per_s_1_worker": round(one, 3), "runs_per_s_2_workers": round(two, 3),
            "passes_runs_per_s": {str(w): [round(x, 3) for x in v] for w, v in passes.items()},
            "ratio": round(two / one, 2) if one else None, "target_ratio": 1.7, "target_met": bool(one and two / one >= 1.7)}


def _short_variant(path, duration_s: float):
    """A shipped scenario cut to ``duration_s`` (faults moved inside it), as a campaign Variant."""
    from redundant_hil.mechanism.files import read_toml

    from .campaign import Variant, run_id_of

    data = read_toml(path, "scenario file")
    data["timing"]["duration_s"] = duration_s
    for fault in data.get("faults", []):
        fault["at_s"] = min(fault["at_s"], 0.5 * duration_s)
    return Variant(run_id=run_id_of(path.stem, data), name=path.stem, data=data, path=str(path), source=str(path))


# ---------------------------------------------------------------------------- all
def run_bench(quick: bool = False, memory_long_s: float | None = None, log=None) -> dict:
    """Every section; ``log(text)`` gets progress lines (stderr for the CLI)."""
    log = log or (lambda text: None)
    report = {"bench": "hil bench", "quick": quick, "machine": machine_info(), "sections": {}}
    sections = report["sections"]
    steps = [
        ("allocation", lambda: bench_allocation(quick)),
        ("plant", lambda: bench_plant(quick)),
        ("lockstep", lambda: bench_lockstep(quick)),
        ("bus_load", lambda: bench_bus_load(quick)),
        ("memory", lambda: bench_memory(quick, memory_long_s)),
        ("campaign_throughput", lambda: bench_campaign(quick)),
        ("realtime_cross_process", lambda: bench_realtime(quick)),
        ("failure_reaction", lambda: bench_reaction(quick)),
        ("startup", lambda: bench_startup(quick)),  # last: the kernels are cached by then
    ]
    for name, fn in steps:
        t0 = time.perf_counter()
        log(f"hil bench: {name} ...")
        sections[name] = fn()
        log(f"hil bench: {name} done in {time.perf_counter() - t0:.1f} s")
    report["checks"] = checks(report)
    return report


def checks(report: dict) -> dict:
    """Exactness checks that hold on any machine (never timing)."""
    s = report["sections"]
    out = {}
    for name, r in s["allocation"].items():
        for label, run in ((name, r), (f"{name}_trajectory", r.get("trajectory", r))):
            out[f"allocation_{label}_no_violation"] = run["max_violation"] == 0.0 and run["wrong_sign_count"] == 0
            out[f"allocation_{label}_agrees_1e-6"] = run["max_rel_diff"] <= 1e-6
    for name, r in s["plant"].items():
        out[f"plant_{name}_kernel_agrees_1e-9"] = r["max_rel_diff_kernel_vs_reference"] <= 1e-9 and r["same_contact_counts"]
    for name, r in s["lockstep"].items():
        for kernel, run in r.items():
            if isinstance(run, dict) and "wrong_sign_setpoints" in run:
                out[f"lockstep_{name}_{kernel}_no_wrong_sign"] = run["wrong_sign_setpoints"] == 0
    for name, r in s["bus_load"].items():
        out[f"bus_load_{name}_measured"] = "error" not in r  # the load itself is a finding (status), not a check
    return out
