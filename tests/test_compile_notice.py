"""What a first run says while numba compiles (tools/compile_notice.py)."""
from __future__ import annotations

import io
import re
from pathlib import Path

import numba
import numpy as np

from redundant_hil.tools.compile_notice import GROUPS, compile_notice, group_of

ROOT = Path(__file__).resolve().parent.parent


def test_a_compile_is_announced_and_a_compiled_kernel_is_not():
    @numba.njit  # defined here: not in any cache
    def twice(x):
        return 2.0 * x

    out = io.StringIO()
    with compile_notice("hil demo", out):
        assert twice(np.ones(2)).tolist() == [2.0, 2.0]
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("hil demo: compiling kernel ") and "twice (first run only)" in lines[0]
    assert re.fullmatch(r"hil demo: kernels compiled in \d+\.\d s; later runs load them from the cache", lines[-1])

    again = io.StringIO()
    with compile_notice("hil demo", again):
        twice(np.ones(2))
    assert again.getvalue() == ""


PACKAGES = ("drive", "mechanism", "plant", "protocol", "scenarios", "supervisor", "tools")


def test_every_kernel_module_of_the_project_belongs_to_a_group():
    # a module with compiled kernels that no group names would print its own line with
    # no "i/N" progress: each belongs to one of the groups a run goes through
    kernel_modules = []
    # the project's packages only (not a build/ tree that `pip install .` leaves behind)
    for path in (p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")):
        if path.name.startswith("."):
            continue
        text = path.read_text()
        if "@njit" in text or "@compiled_lazily" in text:
            kernel_modules.append("redundant_hil." + ".".join(path.relative_to(ROOT).with_suffix("").parts))
    assert "redundant_hil.supervisor.allocation_kernel" in kernel_modules and "redundant_hil.plant.kernel" in kernel_modules
    assert {m: group_of(m) for m in kernel_modules if group_of(m) is None} == {}
    assert group_of("redundant_hil.supervisor.allocation_kernel") == 1 and len(GROUPS) == 3
