"""`hil analyze MECH`: design analysis of a mechanism's structure matrix at a pose.

Rank, null space, rules R1-R3, preload feasibility, available joint-torque
domain (redundant and every single failure), optional actuator sizing and
kinematic isotropy.  MECH is a built-in name (see `mechanism.builtins.names()`)
or a TOML file; `--matrix '[[..],[..]]'` analyses a bare matrix instead.
Output format: docs/analysis.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "analyze",
        help="structure-matrix analysis: rules R1-R3, torque domains, failures, sizing, isotropy",
        description=(
            "Analyse a mechanism's structure matrix at a pose: rank, null space, rules R1-R3 "
            "(Chang & Tsai), available joint-torque domain with and without each actuator, "
            "actuator sizing for required joint torques (eq. (25)) and kinematic isotropy (Chen eq. (11)-(13))."
        ),
    )
    p.add_argument("mech", nargs="?", metavar="MECH", help="built-in mechanism name or path to a TOML description")
    p.add_argument("--matrix", metavar="JSON", help="analyse this n x k structure matrix instead of MECH, e.g. '[[40.96,-40.96,0],[5.12,0,-24]]'")
    p.add_argument("--pose", metavar="Q", help="joint angles q1,q2,... in rad (suffix 'deg' for degrees, e.g. 0,112.885deg); default 0")
    p.add_argument("--range", dest="range_", metavar="T", help="actuator torque limit T (one value or one per actuator, Nm); default: the lines' max_torque_nm, 1 for --matrix")
    p.add_argument("--preload", metavar="M", help="preload margin m >= 0 (one value or one per actuator): a unidirectional line keeps s*xi in [m, T]; default 0")
    p.add_argument("--sense", metavar="S", help="preload senses, one of +1/-1/0 per actuator (e.g. +,+,-); default: the lines' preload_sense, or the null vector's signs for --matrix")
    p.add_argument("--failure-bounds", choices=("bidirectional", "same"), default="bidirectional",
                   help="bounds of the remaining actuators after a failure: [-T, T] (default; backlash control is lost anyway) or the redundant mode's sense-constrained bounds")
    p.add_argument("--require-box", metavar="B", help="size actuators for the joint-torque box: t1,t2,... (symmetric +-t) or lo1:hi1,lo2:hi2,...")
    p.add_argument("--require-points", metavar="JSON", help="size actuators for these joint-torque points, e.g. '[[1,0],[0,-2]]'")
    p.add_argument("--jtj", metavar="JSON", help="J^T J at the pose for the isotropy analysis (default: from the mechanism's Jacobian if it has one)")
    p.add_argument("--json", action="store_true", help="machine-readable output (docs/analysis.md)")
    p.set_defaults(func=run)


class UsageError(ValueError):
    pass


def _json_arg(text: str, what: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{what}: not valid JSON ({exc.msg} at position {exc.pos}): {text!r}") from None


def _floats(text: str, what: str) -> list[float]:
    out = []
    for part in text.replace(" ", "").split(","):
        if not part:
            raise UsageError(f"{what}: empty value in {text!r}")
        scale = 1.0
        if part.endswith("deg"):
            part, scale = part[:-3], math.pi / 180.0
        try:
            v = float(part) * scale
        except ValueError:
            raise UsageError(f"{what}: {part!r} is not a number") from None
        if not math.isfinite(v):
            raise UsageError(f"{what}: {part!r} is not finite")
        out.append(v)
    return out


def _per_actuator(values: list[float], k: int, what: str) -> list[float]:
    if len(values) == 1:
        return values * k
    if len(values) != k:
        raise UsageError(f"{what}: expected 1 or {k} values (one per actuator), got {len(values)}")
    return values


def _senses(text: str, k: int) -> list[int]:
    out = []
    for part in text.replace(" ", "").split(","):
        if part in ("+", "+1", "1"):
            out.append(1)
        elif part in ("-", "-1"):
            out.append(-1)
        elif part in ("0",):
            out.append(0)
        else:
            raise UsageError(f"--sense: {part!r} is not one of +1, -1, 0")
    if len(out) != k:
        raise UsageError(f"--sense: expected {k} values (one per actuator), got {len(out)}")
    return out


def _box(text: str, n: int) -> np.ndarray:
    from redundant_hil.mechanism import analysis

    parts = text.replace(" ", "").split(",")
    if len(parts) != n:
        raise UsageError(f"--require-box: expected {n} entries (one per joint), got {len(parts)}")
    lo, hi = [], []
    for part in parts:
        if ":" in part:
            a, b = part.split(":", 1)
            (x,), (y,) = _floats(a, "--require-box"), _floats(b, "--require-box")
        else:
            (t,) = _floats(part, "--require-box")
            x, y = -abs(t), abs(t)
        if x > y:
            raise UsageError(f"--require-box: lower bound {x} > upper bound {y}")
        lo.append(x)
        hi.append(y)
    return analysis.box_vertices(lo, hi)


def _load_mechanism(name: str):
    try:
        from redundant_hil import mechanism
    except ImportError as exc:  # the mechanism package is being written by others
        raise UsageError(f"cannot load mechanisms ({exc}); use --matrix") from None
    if name.endswith(".toml") or os.path.sep in name:
        if not os.path.exists(name):
            raise UsageError(f"mechanism file {name!r} not found")
        loader = getattr(mechanism, "load_file", None)
        if loader is None:
            raise UsageError("this build cannot read mechanism files; use --matrix")
        return loader(name)
    loader = getattr(mechanism, "load", None)
    if loader is None:
        raise UsageError("this build has no built-in mechanisms; use --matrix")
    return loader(name)


def build_request(args: argparse.Namespace) -> dict:
    """Resolve MECH / --matrix and the options into keyword arguments of analysis.analyze."""
    import numpy as np

    from redundant_hil.mechanism import analysis

    if args.matrix is not None and args.mech is not None:
        raise UsageError("give either MECH or --matrix, not both")
    if args.matrix is None and args.mech is None:
        raise UsageError("give a mechanism name / TOML file, or --matrix '[[..],[..]]'")
    req: dict[str, Any] = {}
    title: str
    mech = None
    if args.matrix is not None:
        A = analysis.as_matrix(_json_arg(args.matrix, "--matrix"), "--matrix")
        n, k = A.shape
        if k < n:
            raise UsageError(f"--matrix is {n}x{k}: K = {k} actuators cannot drive N = {n} joints (need K >= N)")
        q = None
        if args.pose is not None:
            q = _floats(args.pose, "--pose")
            if len(q) != n:
                raise UsageError(f"--pose: expected {n} joint angles, got {len(q)}")
        title = f"matrix ({n} x {k})"
        T = [1.0] * k
        senses = None
    else:
        mech = _load_mechanism(args.mech)
        n, k = int(mech.n), int(mech.k)
        q = [0.0] * n
        if args.pose is not None:
            q = _floats(args.pose, "--pose")
            if len(q) != n:
                raise UsageError(f"--pose: expected {n} joint angles for {args.mech}, got {len(q)}")
        A = analysis.as_matrix(np.asarray(mech.structure_matrix(np.asarray(q)), dtype=float), "structure matrix", n, k)
        title = f"mechanism {getattr(mech, 'name', args.mech)}"
        T = [float(getattr(line, "max_torque_nm", 1.0)) for line in mech.lines]
        senses = [int(getattr(line, "preload_sense", 0)) for line in mech.lines]
        req["line_names"] = [str(getattr(line, "name", f"xi{j + 1}")) for j, line in enumerate(mech.lines)]
        jn = tuple(getattr(mech, "joint_names", ()) or ())
        if len(jn) == n:
            req["joint_names"] = list(jn)
    if args.range_ is not None:
        T = _per_actuator(_floats(args.range_, "--range"), k, "--range")
    if any(t <= 0 for t in T):
        raise UsageError(f"--range: torque limits must be > 0, got {T}")
    preload = [0.0] * k
    if args.preload is not None:
        preload = _per_actuator(_floats(args.preload, "--preload"), k, "--preload")
    if args.sense is not None:
        senses = _senses(args.sense, k)
    if args.require_box is not None and args.require_points is not None:
        raise UsageError("give either --require-box or --require-points, not both")
    if args.require_box is not None:
        req["required"] = _box(args.require_box, n)
    elif args.require_points is not None:
        pts = _json_arg(args.require_points, "--require-points")
        arr = analysis.as_matrix(pts if (isinstance(pts, list) and pts and isinstance(pts[0], list)) else [pts],
                                 "--require-points")
        if arr.shape[1] != n:
            raise UsageError(f"--require-points: each point needs {n} joint torques, got {arr.shape[1]}")
        req["required"] = arr
    jtj_source = None
    if args.jtj is not None:
        req["jtj"] = analysis.as_matrix(_json_arg(args.jtj, "--jtj"), "--jtj", n, n)
        jtj_source = "--jtj"
    elif mech is not None:
        jac = getattr(getattr(mech, "body", None), "jacobian", None) or getattr(mech, "jacobian", None)
        if callable(jac):
            J = np.asarray(jac(np.asarray(q, dtype=float)), dtype=float)
            if J.ndim == 2 and J.shape[1] == n:
                req["jtj"] = J.T @ J
                jtj_source = "mechanism Jacobian"
    req.update(a=A, senses=senses, max_torque=T, preload=preload, failure_bounds=args.failure_bounds)
    return {"kwargs": req, "title": title, "pose": q, "jtj_source": jtj_source,
            "sense_source": "mechanism lines" if (mech is not None and args.sense is None) else None}


def _clean(x: Any) -> Any:
    """Replace non-finite floats by None so the JSON is strict."""
    import numpy as np

    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        return _clean(x.item())
    return x


def run(args: argparse.Namespace) -> int:
    from redundant_hil.mechanism import analysis

    try:
        req = build_request(args)
        report = analysis.analyze(**req["kwargs"])
    except ValueError as exc:  # includes MechanismError and UsageError
        print(f"hil analyze: error: {exc}", file=sys.stderr)
        return 2
    report["title"] = req["title"]
    report["pose"] = req["pose"]
    if req["sense_source"]:
        report["preload"]["source"] = req["sense_source"]
    if "isotropy" in report:
        report["isotropy"]["source"] = req["jtj_source"]
    report = _clean(report)
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(format_report(report))
    return 0


def _fmt(x: float | None) -> str:
    if x is None:
        return "inf"
    if abs(x) < 5e-13:
        x = 0.0
    return f"{x:.6g}"


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def format_report(r: dict) -> str:
    L: list[str] = []
    pose = "" if r.get("pose") is None else " at q = " + _vec(r["pose"]) + " rad"
    L.append(f"{r['title']}: n = {r['n']} joints, k = {r['k']} actuators (redundancy {r['redundancy']}){pose}")
    L.append("")
    L.append("structure matrix A (tau = A xi):")
    cells = [[_fmt(x) for x in row] for row in r["matrix"]]
    w = max(len(c) for row in cells for c in row + r["lines"])
    wj = max(len(j) for j in r["joints"])
    L.append("  " + " " * wj + "  " + " ".join(s.rjust(w) for s in r["lines"]))
    for j, row in zip(r["joints"], cells):
        L.append("  " + j.ljust(wj) + "  " + " ".join(c.rjust(w) for c in row))
    ns = r["null_space"]
    L.append(f"rank {r['rank']}, null space dimension {ns['dimension']} ({ns['convention']})")
    if "null_vector" in ns:
        extra = f"  ~ {ns['null_vector_integer']}" if ns.get("null_vector_integer") else ""
        L.append(f"  null vector mu = {_vec(ns['null_vector'])}{extra}")
        if not ns.get("all_nonzero", True):
            zero = [r["lines"][j] for j, x in enumerate(ns["null_vector"]) if abs(x) <= 1e-9]
            L.append(f"  mu has zero element(s) at {', '.join(zero)}: those lines cannot be kept preloaded")
    else:
        for b in ns["basis"]:
            L.append(f"  basis vector {_vec(b)}")
    pat = r["pattern"]
    L.append(f"pattern: {pat['label'] + ' (family ' + pat['family'] + ')' if pat['label'] else 'not an admissible pattern'}")
    for row in pat["rows"]:
        L.append(f"  [{row}]")
    L.append("")
    L.append("rules:")
    for rule in r["rules"]:
        status = {True: "PASS", False: "FAIL", None: "n/a "}[rule["passed"]]
        L.append(f"  {rule['rule']:<3} {status}  {rule['title']}")
        L.append(f"               {rule['reason']}")
    L.append(f"  admissible: {'yes' if r['admissible'] else 'NO'}")
    pre = r["preload"]
    L.append("")
    L.append(f"preload senses {_signs(pre['senses'])} ({pre['source']}): {'OK' if pre['feasible'] else 'NOT FEASIBLE'}")
    L.append(f"  {pre['note']}")
    if pre["preload_null_vector"] is not None and any(pre["senses"]):
        L.append(f"  preload direction mu = {_vec(pre['preload_null_vector'])}")
    dom = r["domain"]
    L.append("")
    red = dom["redundant"]
    mode = "redundant mode" if r["k"] > r["n"] else "non-redundant"
    L.append(f"available joint-torque domain, all actuators working ({mode}; xi in [lo, hi]):")
    L.append(f"  lo = {_vec(red['lo'])}, hi = {_vec(red['hi'])}  (T = {_vec(dom['max_torque'])}, preload margin {_vec(dom['preload_margin'])})")
    L.extend(_domain_lines(red))
    L.append("")
    L.append(f"single failures (failed xi_j = 0, others {'in [-T, T]' if dom['failure_bounds'] == 'bidirectional' else 'with the redundant bounds'}):")
    for f in dom["failures"]:
        L.append(f"  actuator {f['failed']} ({f['line']}) failed:")
        L.extend("  " + s for s in _domain_lines(f))
    if "sizing" in r:
        s = r["sizing"]
        L.append("")
        L.append(f"actuator sizing for {len(s['required_points'])} required joint-torque point(s):")
        L.append(f"  all working (senses {_signs(r['preload']['senses'])}): {_size(s['redundant'], r['lines'])}")
        for f in s["failures"]:
            L.append(f"  actuator {f['failed']} ({f['line']}) failed: {_size(f, r['lines'])}")
        if s.get("envelope") is not None:
            L.append(f"  fail-operational envelope (max over all cases): {_vec(s['envelope'])}")
        if s.get("eq25") is not None:
            L.append(f"  Chang & Tsai eq. (25) cross-check (all working): {_vec(s['eq25'])}")
    if "isotropy" in r:
        iso = r["isotropy"]
        L.append("")
        L.append(f"kinematic isotropy (Chen eq. (11)-(13), J^T J from {iso.get('source')}):")
        L.append(f"  generalised eigenvalues of (J^T J, A A^T): {_vec(iso['eigenvalues'])}")
        L.append(f"  velocity ratio K_v in [{_fmt(iso['kv_min'])}, {_fmt(iso['kv_max'])}], "
                 f"condition number {_fmt(iso['condition_number'])} -> {'isotropic' if iso['isotropic'] else 'not isotropic'}")
    return "\n".join(L)


def _signs(s) -> str:
    return "[" + ", ".join({1: "+1", -1: "-1", 0: "0"}[x] for x in s) + "]"


def _size(res: dict, lines) -> str:
    if not res["feasible"]:
        return "infeasible - " + res["message"]
    return ", ".join(f"{nm} {_fmt(x)}" for nm, x in zip(lines, res["ranges"])) + f" ({res['message']})"


def _domain_lines(d: dict) -> list[str]:
    out = []
    if not d["full_dimensional"]:
        out.append(f"  FLAT domain: dimension {d['dimension']} < n; these joint-torque combinations are fixed:")
        for e in d["equalities"]:
            out.append(f"    {_vec(e['normal'])} . tau = {_fmt(e['value'])}")
    for h in d["halfspaces"]:
        out.append(f"    {h['text']}")
    m = d["origin_margin"]
    out.append(f"    margin about tau = 0: {_fmt(m) if m is not None else '-inf (origin outside)'}"
               + ("" if m is None or m >= 0 else " (origin outside)"))
    return out
