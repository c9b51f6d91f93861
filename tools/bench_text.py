"""The text table of `hil bench` (tools/bench.py makes the report)."""
from __future__ import annotations

from .bench import REALTIME_BUDGET_US
from .bench_reaction import reaction_text
from .bench_startup import summary_line as startup_line


def _realtime_verdict(r: dict) -> str:
    """What the real-time run did to the machine: modes with their causes, detections."""
    changes = "; ".join(f"{c['mode']} at {c['t_s']:.3f} s ({c['cause']})" for c in r["mode_changes"]) or "no mode change"
    found = ", ".join(f"{d['kind']} {d['line']}" for d in r["detections"]) or "none"
    return f"{changes}; detections: {found}; tracking error {r['tracking_error_rad'] * 1e3:.1f} mrad"


def summary_text(report: dict) -> str:
    m, s = report["machine"], report["sections"]
    lines = [f"hil bench {'--quick ' if report['quick'] else ''}{m['date_utc']}  nproc {m['nproc']}  python {m['python']}  "
             f"numpy {m['numpy']}  numba {m['numba']}  load avg {m.get('load_average_1min')}"]
    lines.append("1 allocation (median / p99 us)         fast            active set      plain Python    cvxpy          speedup  viol  max rel diff")
    for name, r in s["allocation"].items():
        for label, run in (("random", r), ("trajectory", r.get("trajectory"))):
            if run is None:
                continue
            lines.append(f"  {name:<8} k={r['k']} {label:<10} {run['fast_median_us']:8.1f} / {run['fast_p99_us']:7.1f}  "
                         f"{run['active_set_median_us']:7.1f} / {run['active_set_p99_us']:7.1f}  "
                         f"{run['python_median_us']:7.1f} / {run['python_p99_us']:7.1f}  {run['cvxpy_median_us']:7.0f} / {run['cvxpy_p99_us']:6.0f}  "
                         f"{run['speedup_median']:7.0f}x  {run['max_violation']:.0e}  {run['max_rel_diff']:.1e}")
        if r.get("closed_form_median_us") is not None:
            lines.append(f"  {'':<8}     closed form (random, k = n + 1 solves) {r['closed_form_median_us']:.1f} / {r['closed_form_p99_us']:.1f}")
    lines.append("  plant (us per sub-step)   reference   kernel   speedup   agreement")
    for name, r in s["plant"].items():
        lines.append(f"  {name:<8}                  {r['reference_us_per_substep']:8.2f}  {r['kernel_us_per_substep']:7.3f}  "
                     f"{r['speedup']:7.0f}x   {r['max_rel_diff_kernel_vs_reference']:.1e}")
    lines.append("2 lockstep (simulated s per wall s of the cycles; the boot apart)")
    for name, r in s["lockstep"].items():
        if "not_measured" in r:
            lines.append(f"  {name:<14} {r['not_measured']}")
            continue
        for kernel in ("kernel", "reference"):
            if kernel in r:
                run = r[kernel]
                lines.append(f"  {name:<14} plant={kernel:<9} {run['real_time_factor']:6.2f}x  ({run['simulated_s_per_cpu_s']:.2f}x per CPU s; "
                             f"{run['wall_us_per_cycle']:.0f} us per cycle, "
                             f"supervisor compute p50 {run['supervisor_compute_p50_us']} us)")
        if "breakdown_per_cycle" in r:
            lines.append(f"  {'':<14} per cycle (instrumented run): " + ", ".join(
                f"{k.removesuffix('_us')} {v:.0f}" for k, v in r["breakdown_per_cycle"].items()) + " us")
        if "target_real_time_factor" in r:
            lines.append(f"  {'':<14} target {r['target_real_time_factor']:g}x: {'met' if r['target_met'] else 'NOT met'}")
        if "floor_per_cycle" in r:
            f = r["floor_per_cycle"]
            lines.append(f"  {'':<14} floor per cycle: frames {f['frames_us']} ({f['frames_per_cycle']} per cycle) + allocation "
                         f"{f['allocation_us']} + plant {f['plant_us']} = {f['total_us']} us, ceiling {f['ceiling_real_time_factor']}x; "
                         f"the rest (Python logic) {f['logic_us']} us now ({100 * f['logic_share_of_cycle']:.0f} % of the cycle), "
                         f"{f['logic_budget_at_target_us']} us at the target; achieved {100 * f['achieved_fraction_of_ceiling']:.0f} % of the ceiling")
        if "supervisor_reference" in r:
            ref = r["supervisor_reference"]
            lines.append(f"  {'':<14} supervisor kernels off (HIL_SUPERVISOR_KERNEL=reference), same run: {ref['real_time_factor']:.2f}x, "
                         f"{100 * ref['achieved_fraction_of_ceiling']:.0f} % of the ceiling, logic {100 * ref['logic_share_of_cycle']:.0f} % of the cycle")
    rt = s["realtime_cross_process"]
    lines.append(f"3 real time across processes ({rt['scenario']}, {rt['seconds']:g} s at {1 / rt['period_s']:g} Hz): "
                 f"{rt['achieved_rate_hz']} Hz achieved, cycle p50 / p99 / max {rt['cycle_time_us']['p50_us']} / "
                 f"{rt['cycle_time_us']['p99_us']} / {rt['cycle_time_us']['max_us']} us, compute + I/O p50 / p99 "
                 f"{rt['compute_io_time_us']['p50_us']} / {rt['compute_io_time_us']['p99_us']} us, misses {100 * rt['miss_fraction']:.2f} % "
                 f"(targets p99 <= 300 us: {'met' if rt['target_p99_met'] else 'NOT met'}, < 0.5 %: {'met' if rt['target_misses_met'] else 'NOT met'})")
    lines.append(f"  verdict: {_realtime_verdict(rt)}")
    h = rt["rig_hosted_spinning"]
    lines.append(f"  rig hosting the bus, 2 processes spinning: {h['achieved_rate_hz']} Hz, cycle p50 / p99 {h['cycle_time_us']['p50_us']} / "
                 f"{h['cycle_time_us']['p99_us']} us, compute + I/O p50 / p99 {h['compute_io_time_us']['p50_us']} / {h['compute_io_time_us']['p99_us']} us, "
                 f"misses {100 * h['miss_fraction']:.2f} % (p99 <= 300 us: {'met' if h['target_p99_met'] else 'NOT met'}, "
                 f"< 0.5 %: {'met' if h['target_misses_met'] else 'NOT met'})")
    lines.append(f"  verdict: {_realtime_verdict(h)}")
    for mode, w in rt["host_wake_lateness"].items():
        lines.append(f"  host wake-up lateness, one idle process {mode} to 1 ms deadlines ({w['seconds']:g} s): p50 / p99 / p99.9 / max "
                     f"{w['p50_us']} / {w['p99_us']} / {w['p99_9_us']} / {w['max_us']} us; woken too late for the "
                     f"{REALTIME_BUDGET_US:g} us budget: {100 * w['late_for_budget_fraction']:.2f} %")
    idle = rt["supervisor_step_idle_gap"]
    lines.append(f"  supervisor step in process, p50 / p99: back to back {idle['back_to_back']['p50_us']} / {idle['back_to_back']['p99_us']} us, "
                 f"after {idle['gap_s'] * 1e3:g} ms asleep {idle['after_idle_gap']['p50_us']} / {idle['after_idle_gap']['p99_us']} us ({idle['p50_ratio']}x)")
    lines.append("4 bus load (worst-case stuffing)   mean     peak/10ms  frames/cycle  status")
    for name, r in s["bus_load"].items():
        if "error" in r:
            lines.append(f"  {name:<30} error: {r['error']}")
        else:
            lines.append(f"  {name:<30} {100 * r['mean_load']:5.1f} %  {100 * r['peak_load']:6.1f} %  {r['frames_per_cycle']:8.2f}     "
                         f"{r['status']}{'' if r['peak_status'] == 'ok' else ' (peak: ' + r['peak_status'] + ')'}"
                         f"{'; until ' + r['ended'] if 'ended' in r else ''}")
    c = s["campaign_throughput"]
    lines.append(f"5 campaign ({c['runs']} runs): {c['runs_per_s_1_worker']} runs/s with 1 worker, {c['runs_per_s_2_workers']} with 2: "
                 f"{c['ratio']}x (target 1.7x: {'met' if c['target_met'] else 'NOT met'})")
    mem = s["memory"]
    lines.append(f"6 memory ({mem['scenario']}): RSS {mem['rss_at_short_bytes'] / 1e6:.1f} MB at {mem['short_run_s']:g} s, "
                 f"{mem['rss_at_long_bytes'] / 1e6:.1f} MB at {mem['long_run_s']:g} s: "
                 f"peak {mem['rss_max_first_half_bytes'] / 1e6:.1f} MB in the first half, {mem['rss_max_second_half_bytes'] / 1e6:.1f} MB in the second; "
                 f"second-half slope {mem['growth_bytes_per_simulated_s'] / 1e3:.1f} kB per simulated s")
    if "failure_reaction" in s:
        lines += reaction_text(s["failure_reaction"])
    if "startup" in s:
        lines.append(startup_line(s["startup"]))
    failed = [k for k, ok in report["checks"].items() if not ok]
    lines.append("checks: " + ("all passed" if not failed else "FAILED " + ", ".join(failed)))
    return "\n".join(lines)
