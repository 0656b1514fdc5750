"""The numba cache folder follows the kernel modules (``pcaflow._jit``): numba checks only the
file of the function it compiled, so a kernel that inlines a function of another module would
keep its old machine code after that module changes."""

from __future__ import annotations

import os

import numba

from pcaflow import _jit


def _write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)


def test_the_kernel_modules_are_those_that_import_the_jit_settings():
    found = {os.path.relpath(p, _jit.ROOT) for p in _jit.kernel_modules()}
    assert {"_jit.py", os.path.join("flow", "filters.py"), os.path.join("flow", "pca.py")} <= found
    assert not any(p.startswith("tests") for p in found)
    assert os.path.join("flow", "options.py") not in found       # no kernel there


def test_the_stamp_changes_with_any_kernel_module_and_only_then(tmp_path):
    root = str(tmp_path)
    _write(os.path.join(root, "_jit.py"), "import numba\n")
    _write(os.path.join(root, "flow", "__init__.py"), "")
    _write(os.path.join(root, "flow", "a.py"), "from pcaflow._jit import njit\n")
    _write(os.path.join(root, "flow", "b.py"), "import math\n")
    _write(os.path.join(root, "tests", "c.py"), "from pcaflow._jit import njit\n")  # not a package
    first = _jit.kernel_stamp(root)
    assert first == _jit.kernel_stamp(root) and len(first) == 16
    for name, changes in (("flow/b.py", False), ("tests/c.py", False), ("flow/a.py", True),
                          ("_jit.py", True)):
        before = _jit.kernel_stamp(root)
        path = os.path.join(root, name)
        st = os.stat(path)
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        assert (_jit.kernel_stamp(root) != before) == changes, name


def test_numba_caches_in_the_stamped_folder():
    assert numba.config.CACHE_DIR == _jit.CACHE_DIR
    assert os.path.basename(_jit.CACHE_DIR) == f"numba-{_jit.kernel_stamp()}"
