"""`hil design`: from a task to gear ratios, tooth numbers and motor sizes (docs/design.md).

Sub-commands:

* ``task FILE [--out DIR] [--verify]`` -- a task file to a design and a mechanism file;
  ``--verify`` runs the designed machine's baseline and single-failure scenarios.
* ``example`` -- print the example task file.
* ``chen`` -- Chen sec. 6.2 (and 6.3) recomputed from the printed inputs.
* ``chang-tsai`` -- Chang & Tsai sec. 6 sizing of the 2-DOF arm (eq. (17)) from
  end-effector specifications.
* ``mao MECH [--path P] [--plots DIR]`` -- Mao's non-reversing optimisation beside the
  per-cycle QP on circle, spiral and arc, with the torque-curve PNGs.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

EXIT_USAGE = 2


def register(subparsers) -> None:
    p = subparsers.add_parser("design", help="design synthesis: gear ratios, tooth numbers, motor sizes, closed-loop check",
                              description="Design synthesis from a task (Chen sec. 5-6, Chang & Tsai sec. 6, Mao ch. 4-5).")
    sub = p.add_subparsers(dest="design_command", metavar="WHAT")
    sub.required = True
    t = sub.add_parser("task", help="design the machine of a task file")
    t.add_argument("file", help="task TOML (see `hil design example`)")
    t.add_argument("--out", metavar="DIR", help="write the mechanism file (and with --verify the scenarios) here")
    t.add_argument("--verify", action="store_true", help="run the baseline and single-failure scenarios of the design")
    t.add_argument("--json", action="store_true")
    sub.add_parser("example", help="print the example task file")
    c = sub.add_parser("chen", help="Chen sec. 6.2 / 6.3 recomputed from the printed inputs")
    c.add_argument("--json", action="store_true")
    ct = sub.add_parser("chang-tsai", help="Chang & Tsai sec. 6 sizing of the 2-DOF arm from end-effector specifications")
    ct.add_argument("--accel", type=float, default=3.0, help="a_s, end-effector acceleration (m/s^2), default 3")
    ct.add_argument("--speed", type=float, default=0.4, help="v_s, end-effector speed (m/s), default 0.4")
    ct.add_argument("--poses", default="112.885", help="elbow angles in degrees, comma-separated (default 112.885)")
    ct.add_argument("--preload", type=float, default=0.0, help="preload margin per line (N m), default 0")
    ct.add_argument("--json", action="store_true")
    m = sub.add_parser("mao", help="Mao's non-reversing optimisation vs the per-cycle QP, torque-curve plots")
    m.add_argument("mech", choices=("rrr3", "rpr3"))
    m.add_argument("--path", choices=("circle", "spiral", "arc", "all"), default="all")
    m.add_argument("--points", type=int, default=201, help="points along the path (Mao: 201)")
    m.add_argument("--starts", type=int, default=3, help="SLSQP starting points per sign combination")
    m.add_argument("--signs", metavar="S", help="only these sign combinations of the specified joints, e.g. '--+,+++' (default: all 8)")
    m.add_argument("--plots", metavar="DIR", help="write one torque-curve PNG per path here")
    m.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"hil design: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _clean(obj):
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items() if k not in ("mechanism", "statics")}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def run(args) -> int:
    from redundant_hil.mechanism import design

    try:
        return {"task": _task, "example": _example, "chen": _chen, "chang-tsai": _chang_tsai, "mao": _mao}[args.design_command](args)
    except (ValueError, design.TaskError) as exc:
        return _fail(str(exc))


def _example(args) -> int:
    from redundant_hil.mechanism import design

    print(design.example_task_toml(), end="")
    return 0


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.5g}" for x in v) + "]"


def _task(args) -> int:
    from redundant_hil.mechanism import design

    task = design.load_task(args.file)
    d = design.synthesise(task)
    out = {k: v for k, v in d.items() if k != "mechanism_toml"}
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / f"{task['name']}.toml").write_text(d["mechanism_toml"])
    if args.verify:
        from redundant_hil.tools import design_check

        out["verify"] = design_check.verify(task, d, Path(args.out or f"{task['name']}-design"),
                                            progress=None if args.json else lambda c: print(f"running {c} ...", file=sys.stderr))
    if args.json:
        print(json.dumps(_clean(out), indent=1))
    else:
        print(f"design {task['name']}: K_v = {d['kv']['kv']:.6g} m ({d['kv']['method']}), reached {d['kv_reached']:.6g} m, "
              f"isotropy condition number {d['isotropy']['condition_number']:.6f}")
        print("structure matrix (ideal -> tooth numbers):")
        for row_i, row_r in zip(d["ideal_matrix"], d["matrix"]):
            print(f"  {_fmt(row_i)} -> {_fmt(row_r)}")
        print(f"largest ratio error {d['teeth']['max_relative_error']:.2e}; worst single-failure conditioning {d['failure_conditioning']:.3f}")
        for j, ln in enumerate(d["teeth"]["lines"]):
            print(f"  m{j + 1}: joint {ln['first_joint']}, motor axis {ln['motor_axis']:+d}, stages {ln['stages']}")
        s = d["sizing"]
        print("sizing (N m at the motor; Chang & Tsai eq. (38) + (44) + (30) + preload):")
        for j in range(len(d["max_torque_nm"])):
            t = s["terms"][j]
            print(f"  m{j + 1}: redundant {s['redundant'][j]:.4g} (acc {t['eq38_acceleration']:.4g}, vel {t['eq44_velocity']:.4g}, "
                  f"pos {t['eq30_position']:.4g}, preload {t['preload']:.4g}), after a failure "
                  f"{max(f['ranges'][j] for f in s['failures']):.4g}, required x{task['spec']['headroom']:g} "
                  f"{d['required_nm'][j]:.4g} -> {d['motors'][j]} max {d['max_torque_nm'][j]:.4g}")
        print("torque domain (redundant, preload included):")
        for h in d["domain"]["halfspaces"]:
            print(f"  {h['text']}")
        if args.out:
            print(f"mechanism file: {Path(args.out) / (task['name'] + '.toml')}")
        if args.verify:
            for case, c in out["verify"]["cases"].items():
                print(f"  {case}: {'PASS' if c['passed'] else 'FAIL'} modes {c['modes']}, error {c['tracking_error_rad'] * 1e3:.1f} / "
                      f"{c['tracking_error_after_fault_rad'] * 1e3:.1f} mrad, saturated cycles {sum(c['saturated_cycles'].values())}, "
                      f"peak |xi|/max {_fmt(c['peak_torque_fraction'])}" + (f", failed {c['failed_criteria']}" if c["failed_criteria"] else ""))
    return 0 if not args.verify or out["verify"]["passed"] else 1


def _chen(args) -> int:
    import numpy as np

    from redundant_hil.mechanism import synthesis

    r2, r3 = synthesis.chen_6_2(), synthesis.chen_6_3()
    if args.json:
        print(json.dumps(_clean({"section_6_2": r2, "section_6_3": r3}), indent=1))
        return 0
    kv = r2["kv_m"]
    print("Chen sec. 6.2 (2R arm, g2-2, eq. (33)):")
    print(f"  K_v   printed {kv['printed']:.6f} m, recomputed {kv['recomputed']:.6f} m ({100 * kv['relative']:+.2f} %)")
    print(f"  a11   printed +-{r2['a11']['printed']}, recomputed +-{r2['a11']['recomputed']:.5f} m (= {r2['a11']['recomputed_cm']:.2f} cm)")
    print(f"  a12   printed +-{r2['a12']['printed']}, recomputed +-{r2['a12']['recomputed']:.5f} m (= {r2['a12']['recomputed_cm']:.2f} cm)")
    print(f"  b21   printed {r2['b21']['printed']}, recomputed {r2['b21']['recomputed']:.4f}")
    inv = r2["kv_inverse"]
    print(f"  eq. (33) gives the printed K_v only with input inertia {inv['input_inertia_for_printed_kv']:.3e} (printed 8.79e-6), "
          f"or det M_p {inv['det_mp_for_printed_kv']:.4e} (inputs: {np.linalg.det(np.asarray(r2['inputs']['mp_kgm2'])):.4e})")
    print(f"  gear ratios A = E / K_v: {r2['structure_matrix']}")
    print(f"  acceleration capacity at 0.8 / 1 / 1.25 K_v: " + ", ".join(f"{v:.6g}" for v in r2["acceleration_capacity"].values()))
    k3 = r3["kv_m"]
    print("Chen sec. 6.3 (wrist, eq. (44)):")
    print(f"  K_v   printed {k3['printed']:.6f} m, recomputed {k3['recomputed']:.6f} m with M_p(1,3) = 15132.79e-7 "
          f"(printed 1513279e-7: M_p eigenvalues {_fmt(r3['mp_printed_13_eigenvalues'])}, not positive definite)")
    print(f"  with eq. (41a)/(41b) as printed (a and b exchanged): K_v = {r3['kv_with_printed_eq41_labels']:.6f} m")
    return 0


def chang_tsai_example(accel: float, speed: float, elbow_deg, preload: float) -> dict:
    """Chang & Tsai sec. 6 for the 2-DOF arm: A of eq. (17) (tooth numbers, arm2), Chen's 2R geometry."""
    import numpy as np

    from redundant_hil import mechanism
    from redundant_hil.mechanism import synthesis
    arm = mechanism.load("arm2")
    poses = [np.array([0.0, math.radians(float(e))]) for e in elbow_deg]
    specs = [synthesis.dynamics_coefficients(arm, q) for q in poses]
    A = arm.structure_matrix()
    sizing = synthesis.size_from_specs(A, [1, 1, 1], specs, accel, speed, preload=preload)
    return {"matrix": A.tolist(), "poses_rad": [q.tolist() for q in poses], "accel": accel, "speed": speed,
            "G": [s["G"].tolist() for s in specs], "P": [s["P"].tolist() for s in specs], "f": [s["f"].tolist() for s in specs],
            "eq25_rows": synthesis.eq25_rows(A, [1, 1, 1])["c"].tolist(), **sizing}


def _chang_tsai(args) -> int:
    import numpy as np

    try:
        elbows = [float(x) for x in args.poses.split(",")]
    except ValueError:
        return _fail(f"--poses: expected elbow angles in degrees separated by commas, got {args.poses!r}")
    r = chang_tsai_example(args.accel, args.speed, elbows, args.preload)
    if args.json:
        print(json.dumps(_clean(r), indent=1))
        return 0
    print(f"Chang & Tsai sec. 6, A = {r['matrix']} (eq. (17)), a_s = {args.accel} m/s^2, v_s = {args.speed} m/s, W = I")
    for t, (G, f) in enumerate(zip(r["G"], r["f"])):
        print(f"  pose {t + 1} q = {_fmt(r['poses_rad'][t])} rad: G = {np.round(G, 5).tolist()}, f = {_fmt(f)}")
    for j, term in enumerate(r["terms"]):
        print(f"  xi_hat_{j + 1} = {r['redundant'][j]:.5g} N m (line {term['held_low'] + 1} held low: eq. (38) {term['eq38_acceleration']:.5g} "
              f"+ eq. (44) {term['eq44_velocity']:.5g} + eq. (30) {term['eq30_position']:.5g} + preload {term['preload']:.5g})")
    print(f"  after a single failure (bidirectional): envelope {_fmt(r['envelope'])}")
    return 0


def plot_torque_curves(result: dict, path: Path) -> None:
    """One PNG: each actuator's joint torque (or force) along the path for every solution, zero
    crossings marked."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = result["statics"]
    styles = {"base_only": ("non-redundant (base)", "0.55", ":"), "second_only": ("non-redundant (second)", "0.55", "--"),
              "pseudo_inverse": ("pseudo-inverse", "tab:blue", "-"), "mao_optimised": ("Mao optimised", "tab:red", "-"),
              "per_cycle_qp": ("per-cycle QP", "tab:green", "-")}
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    for j, ax in enumerate(axes.ravel()):
        for key, (label, color, ls) in styles.items():
            sol = result["solutions"].get(key)
            if sol is None or not np.any(sol["t"][:, j]):
                continue
            y = sol["t"][:, j]
            ax.plot(st.theta, y, color=color, ls=ls, lw=1.4, label=label)
            cross = np.flatnonzero(np.sign(y[1:]) * np.sign(y[:-1]) < 0)
            xs = st.theta[cross] - y[cross] * (st.theta[cross + 1] - st.theta[cross]) / (y[cross + 1] - y[cross])
            ax.plot(xs, np.zeros_like(xs), "x", color=color, ms=8, mew=2)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(f"{st.line_names[j]} ({st.joint_units[j]})")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("path angle (rad)")
    fig.suptitle(f"{st.machine} on the {st.path}: joint torques / forces, x = sign change")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _mao(args) -> int:
    from redundant_hil import mechanism
    from redundant_hil.mechanism import nonreversing
    mech = mechanism.load(args.mech)
    paths = ("circle", "spiral", "arc") if args.path == "all" else (args.path,)
    combos = None
    if args.signs:
        combos = [[1 if ch == "+" else -1 for ch in c] for c in args.signs.split(",")]
        if any(len(c) != 3 or set(c_text) - {"+", "-"} for c, c_text in zip(combos, args.signs.split(","))):
            return _fail(f"--signs: expected combinations of three '+'/'-' separated by commas, got {args.signs!r}")
    report = {}
    for name in paths:
        r = nonreversing.compare(mech, name, n_points=args.points, starts=args.starts, combinations=combos)
        if args.plots:
            Path(args.plots).mkdir(parents=True, exist_ok=True)
            png = Path(args.plots) / f"{args.mech}_{name}.png"
            plot_torque_curves(r, png)
            r["plot"] = str(png)
        report[name] = r
        if not args.json:
            tab = r["mao_table"]
            print(f"{args.mech} {name}: Mao's combinations (specified joints {[mech.lines[j].name for j in r['specified']]}), OF/n_pts:")
            print("  " + "  ".join(f"{c} {'DNC' if o is None else f'{o:.0f}'}" for c, o in zip(tab["combination"], tab["of_per_point"])))
            print(f"  printed 'ARS1 * Force' leaves {r['printed_code']['printed_product']:.1f} unbalanced (the solve {r['printed_code']['solve']:.1e})")
            for key, s in r["summaries"].items():
                print(f"  {key:15s} sign changes {s['sign_changes']}, peak motor {_fmt(s['peak_motor_nm'])} N m, "
                      f"least preload {_fmt(s['least_preload_nm'])} N m, residual {s['residual_model']:.1e}")
            if args.plots:
                print(f"  plot: {r['plot']}")
    if args.json:
        print(json.dumps(_clean({k: {kk: vv for kk, vv in v.items() if kk != "solutions"} for k, v in report.items()}), indent=1))
    return 0
