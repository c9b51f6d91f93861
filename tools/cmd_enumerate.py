"""`hil enumerate --dof N --actuators K [--json]`: admissible structure-matrix patterns.

K = N uses Chen's non-redundant rules (R3, non-singular, R4); K = N + 1 Chang &
Tsai's R1-R4 (K > N + 1: the same rules, R2 as "rank N after any single
failure").  See mechanism/enumeration.py and docs/analysis.md.
"""
from __future__ import annotations

import argparse
import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "enumerate",
        help="list admissible structure-matrix patterns for N joints and K actuators",
        description=(
            "Enumerate all admissible structure-matrix patterns up to column permutation "
            "(Chang & Tsai rules R1-R4 for K = N + 1, Chen's non-redundant rules for K = N), "
            "labelled by actuator location family (g, s, e, w = actuator on joint axis 1, 2, 3, 4)."
        ),
    )
    p.add_argument("--dof", "-n", type=int, required=True, metavar="N", help="number of joints (N >= 1)")
    p.add_argument("--actuators", "-k", type=int, required=True, metavar="K", help="number of actuators / transmission lines (K >= N)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def rules_text(n: int, k: int) -> str:
    if k == n:
        return "K = N: R3 (consecutive non-zeros), A non-singular, R4 (column permutations) - Chen"
    if k == n + 1:
        return "K = N + 1: R1 (>= 2 non-zeros per row), R2 (every column-deleted submatrix non-singular), R3, R4 - Chang & Tsai"
    return "K > N + 1: R1, R2 (rank N after deleting any column), R3, R4 - extension of Chang & Tsai"


def run(args: argparse.Namespace) -> int:
    from redundant_hil.mechanism import enumeration

    try:
        patterns = enumeration.enumerate_patterns(args.dof, args.actuators)
    except ValueError as exc:
        print(f"hil enumerate: error: {exc}", file=sys.stderr)
        return 2
    n, k = args.dof, args.actuators
    counts = enumeration.family_counts(patterns)
    if args.json:
        out = {
            "n": n,
            "k": k,
            "rules": rules_text(n, k),
            "r2_test": "structural rank (bipartite matching) of each column-deleted pattern",
            "count": len(patterns),
            "families": counts,
            "patterns": [p.to_dict() for p in patterns],
        }
        print(json.dumps(out, indent=2))
        return 0
    print(f"{n}-DOF, {k} actuators: {len(patterns)} admissible structure-matrix patterns")
    print(f"rules: {rules_text(n, k)}")
    print("families: " + ", ".join(f"{f} {c}" for f, c in counts.items()))
    per_line = max(1, 72 // (2 * k + 6))
    for fam in counts:
        group = [p for p in patterns if p.family == fam]
        print(f"\n{fam} ({len(group)})")
        for start in range(0, len(group), per_line):
            chunk = group[start:start + per_line]
            width = 2 * k + 3
            print("  " + "".join(p.label.ljust(width + 2) for p in chunk).rstrip())
            for r in range(n):
                print("  " + "".join(("[" + p.rows()[r] + "]").ljust(width + 2) for p in chunk).rstrip())
    return 0
