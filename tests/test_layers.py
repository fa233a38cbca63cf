"""The package's layering, read from its source (ast): no import circle between modules of
``console/``, every import goes to the same layer or one below (``docs/architecture.md``,
"Layers"), and the outside libraries that need a place of their own stay in it (viser in
``console/ui``, FastAPI/uvicorn in ``console/api`` and the app, ROS behind
``console/robots/ros1.py``; the pure math imports no thread, server or backend).

Every import counts: at module level, inside functions (lazy imports) and under
``TYPE_CHECKING``. ``from pkg import sub`` of a submodule is an import of ``pkg.sub`` only (a
package's ``__init__`` runs first for every import of its submodules; that is not a
dependency on it).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "console"

#: The layers, lowest first. A module belongs to the first entry whose name is its name or a
#: package above it; it may import its own layer and those below, never one above.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("conventions", ("console", "console.frames")),
    ("anatomy", ("console.anatomy",)),
    ("control", ("console.control",)),
    ("robots", ("console.robots",)),
    ("drilling", ("console.drilling",)),
    ("calibration", ("console.calibration",)),
    ("tracking", ("console.tracking",)),
    ("loop", ("console.loop",)),
    ("session", ("console.session",)),
    ("rigs", ("console.rigs",)),
    ("surface", ("console.surface",)),
    ("faces", ("console.ui", "console.api")),
    ("app", ("console.app", "console.warmup", "console.cli")),
]

#: Sibling packages of one layer that must not import each other.
SIBLINGS = [("console.ui", "console.api")]

#: Outside modules (top-level names) and the only packages of ours that may import them.
CONFINED = {
    "viser": ("console.ui",),
    "fastapi": ("console.api",),
    "starlette": ("console.api",),
    "uvicorn": ("console.app.server",),
    "rospy": ("console.robots.ros1",),
    "rosgraph": ("console.robots.ros1",),
    "roslib": ("console.robots.ros1",),
    "genpy": ("console.robots.ros1",),
    "ray": ("console.app",),
}

#: The pure math: no thread, process pool, server, UI or backend.
PURE = ("console.control.virtual_fixture", "console.control.admittance",
        "console.control.safety", "console.calibration.pivot", "console.calibration.handeye",
        "console.calibration.registration", "console.calibration.gravity",
        "console.anatomy.edt", "console.anatomy.sparse_edt", "console.frames")
IMPURE = ("threading", "multiprocessing", "concurrent", "queue", "asyncio", "viser",
          "fastapi", "uvicorn", "rospy", "console.robots", "console.loop", "console.rigs",
          "console.surface", "console.ui", "console.api", "console.app", "console.session",
          "console.tracking")


def _modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (path, is_pkg)
    return mods


MODULES = _modules()


def _imports(name: str) -> list[tuple[str, int]]:
    """``(imported module, line)`` for every import in module ``name``: absolute names; for
    ``from X import a``, ``X.a`` when that is a module, else ``X``."""
    path, is_pkg = MODULES[name]
    package = name if is_pkg else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            subs = [f"{base_name}.{a.name}" for a in node.names]
            if subs and all(s in MODULES for s in subs):
                out += [(s, node.lineno) for s in subs]
            else:
                out += [(base_name, node.lineno)]
                out += [(s, node.lineno) for s in subs if s in MODULES]
    return out


def _ours(target: str) -> str | None:
    """The module of ours that importing ``target`` loads (its longest known prefix)."""
    while target:
        if target in MODULES:
            return target
        target = target.rpartition(".")[0]
    return None


def _graph() -> dict[str, set[str]]:
    g = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _ in _imports(m):
            t = _ours(target)
            if t is not None and t != m:
                g[m].add(t)
    return g


def _layer(module: str) -> int:
    best, rank = -1, None
    for k, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), k
    assert rank is not None, f"{module} is in no layer: add it to LAYERS (and the docs)"
    return rank


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(root):
        work = [(root, iter(sorted(g[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(g[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_the_reader_sees_the_known_imports():
    # The reader itself: a lazy import, a relative submodule import and a package import.
    g = _graph()
    assert "console.surface.console" in g["console.app.server"]
    assert "console.robots.rems" in g["console.rigs.rems"]  # inside a function
    assert "console.ui.scene" in g["console.ui.panels"]  # from . import scene
    assert "console.ui" not in g["console.ui.panels"]


def test_no_import_circle_between_modules():
    cycles = _cycles(_graph())
    assert not cycles, "import circles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_every_import_goes_down_or_sideways():
    bad = []
    for m in sorted(MODULES):
        for target, line in _imports(m):
            t = _ours(target)
            if t is not None and t != m and _layer(t) > _layer(m):
                bad.append(f"{MODULES[m][0].relative_to(ROOT.parent)}:{line}: {m} "
                           f"({LAYERS[_layer(m)][0]}) imports {t} ({LAYERS[_layer(t)][0]})")
    assert not bad, "imports that go up a layer:\n" + "\n".join(bad)


@pytest.mark.parametrize("a, b", SIBLINGS)
def test_siblings_stay_apart(a, b):
    g = _graph()
    crossing = [(m, t) for m in g for t in g[m]
                for x, y in ((a, b), (b, a))
                if (m == x or m.startswith(x + ".")) and (t == y or t.startswith(y + "."))]
    assert not crossing, crossing


def test_outside_libraries_stay_where_they_belong():
    bad = []
    for m in sorted(MODULES):
        for target, line in _imports(m):
            top = target.split(".")[0]
            allowed = CONFINED.get(top)
            if allowed and not any(m == a or m.startswith(a + ".") for a in allowed):
                bad.append(f"{m}:{line} imports {target} (only {', '.join(allowed)})")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("module", PURE)
def test_pure_math_imports_no_thread_server_or_backend(module):
    bad = [(t, line) for t, line in _imports(module)
           if any(t == x or t.startswith(x + ".") for x in IMPURE)]
    assert not bad, f"{module} imports {bad}"
