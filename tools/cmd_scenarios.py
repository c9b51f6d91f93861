"""`hil scenarios`: the shipped scenarios, one line each: name (what `hil run NAME` takes),
mechanism and the first sentence of the description (with the next ones while it is very short)."""
from __future__ import annotations

import re
import shutil
import sys


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="list the shipped scenarios (name, mechanism, description)")
    p.add_argument("--width", type=int, default=None, metavar="N", help="line width (default: the terminal's, at least 60)")
    p.set_defaults(func=run)


MIN_SENTENCE = 24  # characters: a lead like "500 Hz." says too little alone


def first_sentence(text: str) -> str:
    """Up to the first '.' or ';' that ends a clause (not a decimal point: '1.5 s'), taking in
    the next ones while it is shorter than MIN_SENTENCE characters."""
    out = ""
    for m in re.finditer(r".*?(?:[.;](?=\s|$)|$)", " ".join(text.split())):
        out += m.group(0)
        if len(out.strip().rstrip(".;")) >= MIN_SENTENCE or m.end() >= len(m.string):
            break
    return out.strip().rstrip(".;")


def _shorten(text: str, width: int) -> str:
    return text if len(text) <= width else text[: max(0, width - 3)].rstrip() + "..."


def run(args) -> int:
    from pathlib import Path

    from redundant_hil.mechanism.schema import read_toml  # TOML only: no scenario is built

    import redundant_hil.scenarios

    width = args.width or max(60, shutil.get_terminal_size((100, 24)).columns)
    rows = []
    for path in sorted(Path(redundant_hil.scenarios.__file__).parent.glob("*.toml")):
        try:
            data = read_toml(path, "scenario file", ValueError)
        except ValueError as exc:
            print(f"hil scenarios: warning: {exc}", file=sys.stderr)
            continue
        mech = data.get("mechanism", "?")
        mech = mech if isinstance(mech, str) else str(mech.get("name", "inline")) if isinstance(mech, dict) else "?"
        rows.append((path.stem, mech, first_sentence(str(data.get("description", "")))))
    name_w = max((len(r[0]) for r in rows), default=4)
    mech_w = max((len(r[1]) for r in rows), default=9)
    for name, mech, text in rows:
        head = f"{name:<{name_w}}  {mech:<{mech_w}}  "
        print(head + _shorten(text, width - len(head)))
    return 0
