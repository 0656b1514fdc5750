"""numba settings, set in one place for every kernel of the project."""

from __future__ import annotations

import numba

#: Options for every ``@numba.njit`` kernel. ``cache`` keeps compiled kernels between runs;
#: ``fastmath`` stays off so that kernels and their pure-Python references agree to rounding.
JIT_OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


#: ``fastmath`` flags of :func:`njit_sum`: reassociation (and fused multiply-add), which lets
#: LLVM vectorize a floating-point sum; the result then differs from a fixed-order sum by
#: rounding only, so such kernels' tests compare with their references to a tolerance.
SUM_FASTMATH = {"reassoc", "contract"}


#: Device functions that a kernel calls once or more per event are compiled with
#: ``njit(inline="always")``: numba calls a separately compiled function through a pointer,
#: with every array argument passed as its fields (data pointer, shape, strides, ...) and the
#: tuple results through memory, which on the PCA kernel cost 11-13 % of its time (0.131-0.137
#: -> 0.117-0.119 us/event inlined, same results). The price is compile time on a first run
#: (numba copies the callee's IR into each call site), so functions whose own work dwarfs a
#: call (the 49-cell consensus pass, the eigen-solve) stay separate.


def njit(*args, **kwargs):
    """``numba.njit`` with the project's settings (keyword arguments override them)."""
    options = {**JIT_OPTIONS, **kwargs}
    if args and callable(args[0]) and len(args) == 1:
        return numba.njit(**options)(args[0])
    return numba.njit(*args, **options)


def njit_sum(func):
    """:func:`njit` for a reduction whose summation order may change (:data:`SUM_FASTMATH`)."""
    return njit(fastmath=SUM_FASTMATH)(func)
