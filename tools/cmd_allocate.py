"""`hil allocate MECH --tau T1,T2,... [--failed LINE ...] [--pose Q] [--preload NM] [--json]`.

One allocation with the supervisor's allocator (supervisor.allocation.TorqueAllocator),
exactly as the supervisor runs it: unidirectional lines keep s_i xi_i >= preload while
more than n lines are healthy; with only n left they are bidirectional.
"""
from __future__ import annotations

import json
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


def register(sub) -> None:
    p = sub.add_parser("allocate", help="allocate a joint-torque demand to the drives of a mechanism")
    p.add_argument("mech", metavar="MECH", help="built-in mechanism name or a mechanism .toml file")
    p.add_argument("--tau", required=True, metavar="T", help="demanded joint torques tau_1,...,tau_n in N m")
    p.add_argument("--failed", action="append", default=[], metavar="LINE", help="a failed line, by name (m2) or 1-based number; repeatable")
    p.add_argument("--pose", metavar="Q", help="joint angles q_1,...,q_n in rad (default 0; matters for pose-dependent A)")
    p.add_argument("--preload", type=float, default=0.02, metavar="NM", help="preload margin of unidirectional lines, N m (default 0.02)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def _numbers(text: str, n: int, what: str) -> np.ndarray:
    import numpy as np

    try:
        values = np.array([float(v) for v in text.split(",")], dtype=float)
    except ValueError:
        raise ValueError(f"{what} = {text!r}: expected {n} comma-separated numbers") from None
    if values.shape != (n,):
        raise ValueError(f"{what} = {text!r}: expected {n} comma-separated numbers, got {values.size}")
    return values


def allocate(mech_name: str, tau_text: str, failed: list[str], pose_text: str | None, preload_nm: float) -> dict:
    import numpy as np

    from redundant_hil import mechanism
    from redundant_hil.supervisor.allocation import TorqueAllocator

    mech = mechanism.load(mech_name)
    n, k = mech.n, mech.k
    tau = _numbers(tau_text, n, "--tau")
    q = _numbers(pose_text, n, "--pose") if pose_text else np.zeros(n)
    names = [line.name for line in mech.lines]
    healthy = np.ones(k, bool)
    for f in failed:
        if f in names:
            healthy[names.index(f)] = False
        elif f.isdigit() and 1 <= int(f) <= k:
            healthy[int(f) - 1] = False
        else:
            raise ValueError(f"--failed {f!r}: expected a line name {names} or a number 1..{k}")
    sense = mech.array("preload_sense").astype(int)
    if healthy.sum() <= n:
        sense = np.zeros(k, int)  # no antagonism left: the remaining drives push both ways
    allocator = TorqueAllocator(n=n, k=k, sense=mech.array("preload_sense").astype(int), preload_nm=preload_nm, max_torque_nm=mech.array("max_torque_nm"))
    a = mech.structure_matrix(q)
    res = allocator.solve(tau, a, healthy=healthy, sense=sense)
    return {
        "mechanism": mech.name,
        "tau_nm": tau.tolist(),
        "healthy": [names[i] for i in np.flatnonzero(healthy)],
        "xi_nm": dict(zip(names, np.asarray(res.xi).tolist())),
        "feasible": bool(res.feasible),
        "status": res.status,
        "allocated_tau_nm": (a @ res.xi).tolist(),
        "unallocated_nm": np.asarray(res.unallocated).tolist(),
        "binding": [{"line": names[i], "side": side, "reason": reason} for i, side, reason in res.binding],
        "sigma_min_ratio": float(res.sigma_min_ratio),
        "method": res.method,
    }


def run(args) -> int:
    import numpy as np

    from redundant_hil import mechanism

    try:
        out = allocate(args.mech, args.tau, args.failed, args.pose, args.preload)
    except (ValueError, mechanism.MechanismError) as exc:
        print(f"hil allocate: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['mechanism']}: tau = {out['tau_nm']} N m, healthy lines {out['healthy']}")
    for name, xi in out["xi_nm"].items():
        print(f"  {name}: xi = {xi:+.6f} N m")
    print(f"feasible: {out['feasible']} ({out['status']}, {out['method']}); sigma_min/sigma_max = {out['sigma_min_ratio']:.3f}")
    if not out["feasible"]:
        print(f"unallocated torque: {np.round(out['unallocated_nm'], 6).tolist()} N m")
    for b in out["binding"]:
        print(f"  binding: {b['line']} at its {b['side']} bound ({b['reason']})")
    return 0
