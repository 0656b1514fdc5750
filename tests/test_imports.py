"""The shape of the house, checked on the source: no import circles, no borrowed private
names, and imports that follow the folders' direction.

Every module of the project (not the tests) is parsed with ``ast``; every ``import`` and
``from ... import`` counts, at module level or inside a function (a lazy import is still a
dependency, and a circle through one is still a circle). The rules:

1. **No circles**: the graph of module -> imported project module has no cycle. An import
   names the module it reads from (``from pcaflow.datasets import open_sequence`` depends on
   ``pcaflow/datasets/__init__.py``; ``from pcaflow.datasets.formats import ecd`` on ``ecd``);
   the parent packages Python initialises on the way are not counted. Known circles still
   to be opened are listed in :data:`KNOWN_CIRCLES`, a list that may only shrink.
2. **No borrowed private names**: no module imports a ``_name`` from another module, or reads
   ``alias._name`` from a project module it imported. A module whose own name starts with
   ``_`` (``calib/_yaml.py``) is private to its package. Allowed, as the style's kernels rule
   has it (a private numba kernel behind the public wrapper that validates and allocates): a
   ``<stem>_kernels`` module's private kernels used by the wrapper modules of its own folder
   whose names start with ``<stem>`` (``prophesee_kernels`` -> ``prophesee``,
   ``aedat_kernels`` -> ``aedat2``, ``aedat3``); and ``pcaflow._jit`` (the project's numba
   settings), usable by all. Tests are not checked: they test private kernels on purpose.
3. **Direction**: ``datasets -> flow -> vo -> apps``: a module imports from its own folder or
   from folders to its left. ``calib`` may be used by all and itself uses only the base
   modules; the base modules at the root (``errors``, ``config``, ``atomic``, ``geometry``,
   ``_jit``, the package ``__init__``) are usable by all and import only each other. Any other
   module at the root (an orchestrator such as the batch runner) sits with ``apps``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "pcaflow"
#: Folders in the direction data flows; each may import those to its left.
LAYERS = ("datasets", "flow", "vo", "apps")
#: Root modules usable by everything; they import only each other.
BASE = {"pcaflow", "pcaflow.errors", "pcaflow.config", "pcaflow.atomic", "pcaflow.geometry",
        "pcaflow._jit"}
#: Private modules usable outside their package.
SHARED_PRIVATE_MODULES = {"pcaflow._jit"}
#: Known circles, to be removed, never added to (the test fails when one is gone).
KNOWN_CIRCLES: list[list[str]] = []
SKIP_DIRS = {"tests", "docs", ".venv", "build", "dist", "__pycache__"}


def project_modules() -> dict[str, Path]:
    mods = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in SKIP_DIRS or rel.parts[0].startswith(".") or \
                any(p.endswith(".egg-info") for p in rel.parts):
            continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join([PACKAGE, *parts])] = path
    return mods


MODULES = project_modules()
PACKAGES = {m for m, p in MODULES.items() if p.name == "__init__.py"}


def _resolve_relative(module: str, level: int, name: str | None) -> str:
    base = module.split(".") if module in PACKAGES else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(module: str) -> list[tuple[str, str | None, int]]:
    """``(imported module, imported name or None, line)`` of every import in ``module``."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"), str(MODULES[module]))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == PACKAGE or a.name.startswith(PACKAGE + "."):
                    out.append((a.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            src = _resolve_relative(module, node.level, node.module) if node.level else node.module
            if src != PACKAGE and not (src or "").startswith(PACKAGE + "."):
                continue
            for a in node.names:
                sub = f"{src}.{a.name}"
                if sub in MODULES:
                    out.append((sub, None, node.lineno))       # a submodule
                else:
                    out.append((src, a.name, node.lineno))     # a name from a module
    return out


def private_attribute_reads(module: str) -> list[tuple[str, str, int]]:
    """``(imported module, _name, line)`` for every ``alias._name`` read on an imported project
    module (``from pcaflow.datasets.formats import prophesee_kernels as K`` ... ``K._decode``)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"), str(MODULES[module]))
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            src = _resolve_relative(module, node.level, node.module) if node.level else node.module
            for a in node.names:
                if f"{src}.{a.name}" in MODULES:
                    aliases[a.asname or a.name] = f"{src}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in MODULES and a.asname:
                    aliases[a.asname] = a.name
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in aliases and _is_private(node.attr):
            out.append((aliases[node.value.id], node.attr, node.lineno))
    return out


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _package_of(module: str) -> str:
    return module if module in PACKAGES else module.rsplit(".", 1)[0]


def kernel_use_allowed(user: str, source: str) -> bool:
    """A ``<stem>_kernels`` module's private kernels, used by a wrapper beside it."""
    src_pkg, src_name = source.rsplit(".", 1)
    user_pkg, user_name = user.rsplit(".", 1)
    return (src_name.endswith("_kernels") and src_pkg == user_pkg
            and user_name.startswith(src_name[: -len("_kernels")]))


def private_module_allowed(user: str, source: str) -> bool:
    name = source.rsplit(".", 1)[-1]
    if not _is_private(name) or source in SHARED_PRIVATE_MODULES:
        return True
    return _package_of(user) == _package_of(source) or user.startswith(_package_of(source) + ".")


def folder(module: str) -> str:
    """``datasets``, ``flow``, ``vo``, ``apps``, ``calib``, ``base`` or ``root``."""
    if module in BASE:
        return "base"
    parts = module.split(".")
    if len(parts) > 2 or module in PACKAGES:
        return parts[1]
    return "root"


def allowed_direction(user: str, source: str) -> bool:
    fu, fs = folder(user), folder(source)
    if fs == "base" or fu == fs:
        return True
    if fu == "base":
        return False
    if fs == "calib":
        return True
    if fu == "calib":
        return False
    rank = {name: i for i, name in enumerate(LAYERS)}
    rank["root"] = rank["apps"]
    if fs == "root":
        return rank[fu] >= rank["apps"]
    return rank[fs] <= rank[fu]


# -- the tests ----------------------------------------------------------------------------------
def test_the_walk_sees_the_project():
    assert {"pcaflow.geometry", "pcaflow.datasets.registry", "pcaflow.datasets.formats.ecd",
            "pcaflow.datasets.sim.simulator", "pcaflow.flow.estimator", "pcaflow.vo.pipeline",
            "pcaflow.apps.cli"} <= set(MODULES)
    # a lazy import inside a function counts
    assert any(src == "pcaflow.datasets.formats.ecd" for src, _, _ in
               imports_of("pcaflow.datasets.convert"))


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module, or a module importing itself
    (Tarjan, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        comp.append(m)
                        if m == node:
                            break
                    if len(comp) > 1 or node in graph.get(node, ()):
                        out.append(sorted(comp))
    return out


def test_find_cycles_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"a"}}) == [["a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    graph = {m: {src for src, _, _ in imports_of(m) if src in MODULES and src != m}
             for m in MODULES}
    cycles = find_cycles(graph)
    new = [c for c in cycles if c not in KNOWN_CIRCLES]
    assert not new, "import circles: " + "; ".join(" <-> ".join(c) for c in new)
    stale = [c for c in KNOWN_CIRCLES if c not in cycles]
    assert not stale, f"no longer a circle, remove from KNOWN_CIRCLES: {stale}"


def private_uses() -> list[tuple[str, str, str, str]]:
    """``(user, source, name, where)`` of every private name used across modules (rule 2)."""
    out = []
    for m in MODULES:
        rel = MODULES[m].relative_to(ROOT)
        for src, name, line in imports_of(m):
            if src not in MODULES:
                continue
            if not private_module_allowed(m, src):
                out.append((m, src, "", f"{rel}:{line} imports private module {src}"))
            if name is not None and _is_private(name) and src != m \
                    and not kernel_use_allowed(m, src):
                out.append((m, src, name, f"{rel}:{line} imports {src}.{name}"))
        for src, name, line in private_attribute_reads(m):
            if src != m and not kernel_use_allowed(m, src):
                out.append((m, src, name, f"{rel}:{line} reads {src}.{name}"))
    return out


def test_no_module_imports_another_modules_private_names():
    bad = [text for _, _, _, text in private_uses()]
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_imports_follow_the_folders_direction():
    bad = [f"{MODULES[m].relative_to(ROOT)}:{line} ({folder(m)}) imports {src} ({folder(src)})"
           for m in MODULES for src, _, line in imports_of(m)
           if src in MODULES and not allowed_direction(m, src)]
    assert not bad, "imports against datasets -> flow -> vo -> apps:\n" + "\n".join(bad)


@pytest.mark.parametrize("user, source, ok", [
    ("pcaflow.flow.pca", "pcaflow.datasets.events", True),
    ("pcaflow.datasets.events", "pcaflow.flow.pca", False),
    ("pcaflow.vo.pipeline", "pcaflow.apps.cli", False),
    ("pcaflow.datasets.sim.simulator", "pcaflow.calib.camera", True),
    ("pcaflow.calib.camera", "pcaflow.datasets.events", False),
    ("pcaflow.geometry", "pcaflow.vo.fusion", False),
    ("pcaflow.datasets.trajectory", "pcaflow.geometry", True),
])
def test_direction_rule(user, source, ok):
    assert allowed_direction(user, source) is ok


def test_kernel_exception_is_narrow():
    assert kernel_use_allowed("pcaflow.datasets.formats.prophesee",
                              "pcaflow.datasets.formats.prophesee_kernels")
    assert kernel_use_allowed("pcaflow.datasets.formats.aedat3",
                              "pcaflow.datasets.formats.aedat_kernels")
    assert not kernel_use_allowed("pcaflow.datasets.formats.hdf5",
                                  "pcaflow.datasets.formats.prophesee_kernels")
    assert not kernel_use_allowed("pcaflow.flow.prophesee",
                                  "pcaflow.datasets.formats.prophesee_kernels")
