"""The package's layers: no import cycles between modules, and no import from a lower layer to
a higher one. Imports inside functions count (a lazy upward import is still upward).

core → stability → env → agents → search → service, app → cli: a module may import its own
layer and the ones below. The graph is read from the source with ``ast`` (every ``import`` and
``from ... import`` anywhere in a module), not by importing anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "bpp3d"

PACKAGES = {"core": 0, "stability": 1, "env": 2, "agents": 3, "search": 4, "service": 5, "app": 5}

# Top-level modules: the layer of what they import, or of who imports them
MODULES = {
    "bpp3d._version": 0,   # the version string (imports nothing)
    "bpp3d.io": 0,         # atomic file writes: used by core.datasets
    "bpp3d.extras": 0,     # optional-dependency messages: used by agents.registry
    "bpp3d.workers": 0,    # spawned pipe workers: used by agents.vec, search.parallel
    "bpp3d.bench": 3,      # benchmarks: core, stability, env, agents (heuristics, a model)
    "bpp3d.evaluate": 4,   # agents.evaluation with the lookahead search on top
    "bpp3d.audit": 4,      # the stability audit: evaluate, stability.physics
    "bpp3d.demo": 4,       # evaluate, env.viewer
    "bpp3d.packer": 5,     # the planning service as a library
    "bpp3d.cli": 6,        # every command
    "bpp3d": 6,            # the package: registers the envs, imports Packer on first use
}

# Same layer, different packages: service and app import each other only here. The app's
# live viewer reads a pallet from a running planning service through the protocol's client.
CROSS = {("bpp3d.app.server", "bpp3d.service.client")}


def module_files(root: Path = SRC) -> dict[str, Path]:
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def imports_of(name: str, source: str, modules, is_package: bool = False) -> set[str]:
    """The bpp3d modules that module ``name`` imports anywhere in ``source``: ``from A import
    b`` is ``A.b`` where that is a module, else ``A``."""
    def known(mod: str) -> str | None:
        while mod and mod not in modules:
            mod = mod.rpartition(".")[0]
        return mod or None

    out = set()
    for node in ast.walk(ast.parse(source)):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package this module is in
                pkg = name.split(".") if is_package else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names]
        for t in targets:
            m = known(t) if t.split(".")[0] == "bpp3d" else None
            if m and m != name:
                out.add(m)
    return out


def graph(root: Path = SRC) -> dict[str, set[str]]:
    files = module_files(root)
    return {m: imports_of(m, f.read_text(encoding="utf-8"), files, f.name == "__init__.py")
            for m, f in files.items()}


def layer(mod: str) -> int:
    if mod in MODULES:
        return MODULES[mod]
    pkg = mod.split(".")[1]
    if pkg not in PACKAGES:
        raise KeyError(f"{mod}: no layer (add it to MODULES or PACKAGES in tests/test_layers.py)")
    return PACKAGES[pkg]


def package(mod: str) -> str:
    """``bpp3d.app.server`` → ``app``; a top-level module is its own (``bpp3d.cli`` → ``cli``)."""
    return mod.split(".")[1] if "." in mod else ""


def upward(g: dict[str, set[str]]) -> list[str]:
    """Every import of a higher layer, and every service ↔ app import not in CROSS."""
    bad = []
    for a in sorted(g):
        for b in sorted(g[a]):
            la, lb = layer(a), layer(b)
            if lb > la:
                bad.append(f"{a} (layer {la}) imports {b} (layer {lb})")
            elif {package(a), package(b)} == {"service", "app"} and (a, b) not in CROSS:
                bad.append(f"{a} imports {b} (service and app)")
    return bad


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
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


@pytest.fixture(scope="module")
def g():
    return graph()


def test_every_module_has_a_layer(g):
    for m in g:
        layer(m)


def test_no_import_cycles(g):
    found = cycles(g)
    assert not found, "import cycles (move the shared piece down a layer):\n" + "\n".join(
        " <-> ".join(c) for c in found)


def test_no_upward_imports(g):
    found = upward(g)
    assert not found, "imports of a higher layer:\n" + "\n".join(found)


def test_the_graph_sees_imports_inside_functions(g):
    # the registry loads a network only when one is named, and evaluate imports the search
    # only for a search: both inside functions
    assert "bpp3d.agents.policy" in g["bpp3d.agents.registry"]
    assert "bpp3d.search.lookahead" in g["bpp3d.evaluate"]
    assert "bpp3d.service.client" in g["bpp3d.app.server"]


def test_an_upward_import_or_a_cycle_fails():
    files = module_files()
    src = "import numpy\n\ndef f():\n    from bpp3d.search import lookahead\n"
    assert imports_of("bpp3d.core.bin", src, files) == {"bpp3d.search.lookahead"}
    src = "from ..search.lookahead import search\n"  # relative, in a function or not
    assert imports_of("bpp3d.core.bin", src, files) == {"bpp3d.search.lookahead"}
    g = {"bpp3d.core.bin": {"bpp3d.search.lookahead"}, "bpp3d.search.lookahead": set()}
    assert upward(g) == ["bpp3d.core.bin (layer 0) imports bpp3d.search.lookahead (layer 4)"]
    assert upward({"bpp3d.service.cell": {"bpp3d.app.games"}})
    assert not upward({"bpp3d.app.server": {"bpp3d.service.client"}})
    g = {"bpp3d.env.env": {"bpp3d.env.viewer"}, "bpp3d.env.viewer": {"bpp3d.env.env"}}
    assert cycles(g) == [["bpp3d.env.env", "bpp3d.env.viewer"]]
