"""numba settings, set in one place for every kernel of the project."""

from __future__ import annotations

import hashlib
import os

import numba

#: Options for every ``@numba.njit`` kernel. ``cache`` keeps compiled kernels between runs;
#: ``fastmath`` stays off so that kernels and their pure-Python references agree to rounding.
JIT_OPTIONS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")

#: The package's root folder (the repository in an editable install).
ROOT = os.path.dirname(os.path.abspath(__file__))

def kernel_modules(root: str = ROOT) -> list[str]:
    """The Python files of the package at ``root`` and its subpackages (folders with an
    ``__init__.py``: not the tests, the docs, a virtual environment or data kept beside the
    code) that compile kernels (they import ``pcaflow._jit``), and this one, sorted."""
    found = [os.path.join(root, "_jit.py")]
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if os.path.isfile(os.path.join(folder, d, "__init__.py")))
        for name in files:
            path = os.path.join(folder, name)
            if name.endswith(".py") and path != found[0]:
                with open(path, "rb") as f:
                    if b"pcaflow._jit" in f.read(8192):
                        found.append(path)
    return sorted(found)


def kernel_stamp(root: str = ROOT) -> str:
    """Digest of the kernel modules' names, modification times and sizes (16 hex digits).

    numba's cache checks only the file of the function it compiled, but a kernel's machine code
    also holds the functions it inlines or calls from other modules (``filter_event`` of
    flow/filters.py in every PCA kernel, for one): after a change there (a ``git pull``, a
    branch switch, an edit) the cache would go on loading the old code. So the cache lives in
    a folder named by this stamp (:data:`CACHE_DIR`): any change to a kernel module starts a
    fresh one, and every kernel compiles again once (measured: 2-3 ms to compute)."""
    h = hashlib.sha256()
    for path in kernel_modules(root):
        st = os.stat(path)
        h.update(f"{os.path.relpath(path, root)}\0{st.st_mtime_ns}\0{st.st_size}\0".encode())
    return h.hexdigest()[:16]


def _cache_dir(stamp: str) -> str:
    """``numba-<stamp>`` in ``NUMBA_CACHE_DIR`` where the user set it, else in the package's
    ``__pycache__`` where it is writable, else in ``~/.cache/pcaflow``."""
    base = os.environ.get("NUMBA_CACHE_DIR", "")
    if not base:
        base = os.path.join(ROOT, "__pycache__")
        if not os.access(ROOT, os.W_OK) or (os.path.isdir(base) and not os.access(base, os.W_OK)):
            base = os.path.join(os.path.expanduser("~"), ".cache", "pcaflow")
    return os.path.join(base, f"numba-{stamp}")


#: Where the compiled kernels are cached (set before any kernel is decorated, which is when
#: numba chooses a kernel's cache folder).
CACHE_DIR = _cache_dir(kernel_stamp())
numba.config.CACHE_DIR = CACHE_DIR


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
