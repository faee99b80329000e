"""The import graph, read from the source: the layers of docs/architecture.md, and the
solvers' modules acyclic and free of the front ends.

Every import counts, at module level or inside a function, so a cycle cannot hide behind a
deferred import.
"""

from __future__ import annotations

import ast
from importlib import resources

import pytest

PACKAGE = "flexinv.solvers"
FORBIDDEN = ("flexinv.service", "flexinv.client", "flexinv.plant_sim")


def _modules(package: str = PACKAGE) -> dict[str, str]:
    """Module name -> source of every module of ``package``, subpackages included."""
    out: dict[str, str] = {}

    def walk(node, prefix: str) -> None:
        for entry in node.iterdir():
            if entry.is_dir() and entry.joinpath("__init__.py").is_file():
                walk(entry, f"{prefix}.{entry.name}")
            elif entry.name.endswith(".py"):
                stem = entry.name[:-3]
                name = prefix if stem == "__init__" else f"{prefix}.{stem}"
                out[name] = entry.read_text()

    walk(resources.files(package), package)
    return out


def _imports(name: str, source: str, modules: set[str]) -> set[str]:
    """Every module ``name`` imports (absolute or relative, at any depth of the code)."""
    is_pkg = name in modules and any(m.startswith(name + ".") for m in modules)
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[:len(base) - node.level + 1] + ([node.module]
                                                                   if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            # ``from flexinv.solvers import codegen`` imports the submodule codegen
            found.update(f"{mod}.{a.name}" for a in node.names
                         if f"{mod}.{a.name}" in modules)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = _modules()
    names = set(mods)
    return {m: _imports(m, src, names) for m, src in mods.items()}


def test_the_graph_is_read(graph):
    # a few edges known from the layout, so an empty or wrong graph cannot pass
    assert "flexinv.solvers.inverse_model" in graph["flexinv.solvers.rigid_inversion"]
    assert "flexinv.solvers.rigid_inversion" in graph["flexinv.solvers.inversion"]
    assert "flexinv.solvers.integrators" in graph["flexinv.solvers.ukf"]
    assert len(graph) > 20


def test_solvers_import_no_front_end(graph):
    bad = {m: sorted(i for i in imps if i.startswith(FORBIDDEN)) for m, imps in graph.items()}
    assert {m: i for m, i in bad.items() if i} == {}


def test_the_import_graph_of_the_solvers_is_acyclic(graph):
    inner = {m: {i for i in imps if i in graph and i != m}
             for m, imps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(inner[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(inner):
        if m not in state:
            visit(m)


#: layer -> the layers it may import (docs/architecture.md, "Layers"); ``flexinv`` itself,
#: the public API, may import every layer.
LAYERS: dict[str, set[str]] = {
    "flexinv._version": set(),
    "flexinv.schemas": set(),
    "flexinv.zenoh_config": {"flexinv.schemas"},
    "flexinv.solvers": {"flexinv.schemas", "flexinv._version"},
    "flexinv.plant_sim": {"flexinv.solvers", "flexinv.schemas", "flexinv.zenoh_config"},
    "flexinv.service": {"flexinv.solvers", "flexinv.schemas", "flexinv.zenoh_config"},
    "flexinv.client": {"flexinv.solvers", "flexinv.schemas", "flexinv.zenoh_config",
                       "flexinv.plant_sim", "flexinv.service", "flexinv._version"},
}


def _layer(module: str) -> str | None:
    return next((layer for layer in LAYERS
                 if module == layer or module.startswith(layer + ".")), None)


def test_layers_import_only_the_layers_below():
    mods: dict[str, str] = {}
    for package in ("flexinv", "flexinv.schemas", "flexinv.solvers", "flexinv.plant_sim",
                    "flexinv.service", "flexinv.client"):
        mods.update(_modules(package))
    names = set(mods)
    assert {"flexinv._version", "flexinv.zenoh_config", "flexinv.schemas.samples",
            "flexinv.plant_sim.node", "flexinv.service.app", "flexinv.client.rig_loop"} <= names
    wrong = {}
    for module, source in mods.items():
        layer = _layer(module)
        if layer is None:  # the public API
            continue
        for target in _imports(module, source, names):
            if target != "flexinv" and not target.startswith("flexinv."):
                continue
            to = _layer(target) or "flexinv"  # the public API is no layer's to import
            if to != layer and to not in LAYERS[layer]:
                wrong.setdefault(module, []).append(target)
    assert wrong == {}
