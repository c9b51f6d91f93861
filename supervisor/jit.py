"""numba for the supervisor's per-cycle numerics, where it is installed.

The supervisor works on arrays of 2..6 elements, where numpy spends ~0.5-1 µs of call
overhead per operation and a cycle makes a hundred of them; a compiled function doing
the same arithmetic costs one call. The functions stay plain Python / numpy, readable
and runnable as they are: ``compiled_lazily`` compiles one with numba on its first call
(``cache=True``: later processes load it), or runs it as written where numba is missing --
the supervisor side must import, and work, on a bench without it (it imports nothing of
numba until a cycle needs it). ``f.py_func`` is the plain function (the tests compare).
"""
from __future__ import annotations

import functools

_KERNEL_HELPERS: list = []  # plain functions the compiled ones call (``kernel_helper``)


def kernel_helper(func):
    """A plain function that functions compiled by ``compiled_lazily`` may call (numba
    compiles it into them); from Python it runs as written. Registered with numba when the
    first kernel compiles."""
    _KERNEL_HELPERS.append(func)
    return func


def compiled_lazily(func):
    impl = None

    @functools.wraps(func)
    def call(*args):
        nonlocal impl
        if impl is None:
            impl = _compile(func)
        return impl(*args)

    call.py_func = func
    return call


def _compile(func):
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency; a bare bench may lack it
        return func
    from numba.extending import register_jitable

    from redundant_hil.mechanism import small_dense

    small_dense.register_with_numba()  # the loops these functions may call (mechanism.small_dense)
    while _KERNEL_HELPERS:
        register_jitable(_KERNEL_HELPERS.pop())
    return njit(cache=True)(func)
