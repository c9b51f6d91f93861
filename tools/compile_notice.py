"""What a command says while numba compiles its kernels (the first run after an install or
an edit of a kernel's source; later runs load them from numba's on-disk cache).

``compile_notice(prog)`` listens to numba's compile events: the first kernel numba
compiles (not one it loads from the cache) of each group below prints one line on the
stream, e.g. ``hil demo: compiling kernels (first run only) 2/3: torque allocation ...``,
and the end one line with the time they took. A run whose kernels are all cached prints
nothing. Without numba it does nothing (the kernels run as plain Python).
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import TextIO

# (what the user is told, module prefixes of the kernels): in the order a run compiles them.
GROUPS = (
    ("plant dynamics", ("redundant_hil.plant.", "redundant_hil.mechanism.")),
    ("torque allocation, the longest", ("redundant_hil.supervisor.allocation_kernel",)),
    ("supervisor cycle: control law, fault detection", ("redundant_hil.supervisor.",)),
)


def group_of(module: str) -> int | None:
    """Index in GROUPS of the kernel defined in ``module`` (None: not one of the project's)."""
    for i, (_, prefixes) in enumerate(GROUPS):
        if module.startswith(prefixes):
            return i
    return None


class _Notice:
    """numba event listener: one line per group at its first compile, depth-aware (a kernel
    compiles the kernels it calls inside its own compile event)."""

    def __init__(self, prog: str, stream: TextIO):
        self.prog, self.stream = prog, stream
        self.depth = 0
        self.announced: set[int | None] = set()
        self.compile_s = 0.0
        self._t0 = 0.0

    def _say(self, text: str) -> None:
        print(f"{self.prog}: {text}", file=self.stream, flush=True)

    # numba.core.event.Listener's interface
    def notify(self, event) -> None:
        if event.is_start:
            self.depth += 1
            if self.depth == 1:
                self._t0 = time.perf_counter()
                self._announce(event.data.get("dispatcher"))
        elif event.is_end:
            self.depth -= 1
            if self.depth == 0:
                self.compile_s += time.perf_counter() - self._t0

    def _announce(self, dispatcher) -> None:
        func = getattr(dispatcher, "py_func", None)
        module = getattr(func, "__module__", "") or ""
        group = group_of(module)
        if group in self.announced:
            return
        self.announced.add(group)
        if group is None:
            self._say(f"compiling kernel {module}.{getattr(func, '__qualname__', '?')} (first run only) ...")
        else:
            self._say(f"compiling kernels (first run only) {group + 1}/{len(GROUPS)}: {GROUPS[group][0]} ...")

    def close(self) -> None:
        if self.announced:
            self._say(f"kernels compiled in {self.compile_s:.1f} s; later runs load them from the cache")


@contextlib.contextmanager
def compile_notice(prog: str, stream: TextIO | None = None):
    """Within the block, say what numba compiles (see the module docstring)."""
    try:
        from numba.core import event
    except ImportError:  # numba missing: nothing is compiled
        yield None
        return
    if not issubclass(_Notice, event.Listener):
        event.Listener.register(_Notice)  # numba's own ABC: notify() is all it calls
    notice = _Notice(prog, sys.stderr if stream is None else stream)
    event.register("numba:compile", notice)
    try:
        yield notice
    finally:
        event.unregister("numba:compile", notice)
        notice.close()
