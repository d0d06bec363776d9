"""The package's import graph has no cycle, counting the imports inside functions (a cycle held
open only by a deferred import is still a cycle: neither module can be understood alone)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "smrlc_jax"


def _modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        parts = f.with_suffix("").relative_to(PKG.parent).parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _target(name: str, mods) -> str | None:
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """Module → the package modules it imports anywhere in its body (``smrlc_jax`` itself, whose
    ``__init__`` imports nothing at module level, counts as a module)."""
    mods = _modules()
    graph = {m: set() for m in mods}
    for name, f in mods.items():
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base
                           for a in node.names]  # fmt: skip
            for t in targets:
                if t.startswith("smrlc_jax"):
                    m = _target(t, mods)
                    if m and m != name:
                        graph[name].add(m)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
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
    return out


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]


def test_the_graph_sees_imports_inside_functions():
    graph = import_graph()
    # backend imports fused only inside its functions
    assert "smrlc_jax.fused" in graph["smrlc_jax.backend"]


def test_no_import_cycle_in_the_package():
    found = cycles(import_graph())
    assert not found, f"import cycles (move the shared piece down a layer): {found}"


ARCHITECTURE = PKG.parent / "docs" / "architecture.md"


def layer_table() -> dict[str, int]:
    """Module → layer, from the table of docs/architecture.md (rows `| k | name | `m` ... |`)."""
    import re

    out = {}
    for line in ARCHITECTURE.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].isdigit():
            for m in re.findall(r"`([^`]+)`", cells[2]):
                full = m if m == "smrlc_jax" else f"smrlc_jax.{m}"
                assert full not in out, f"{m} is in two layers of docs/architecture.md"
                out[full] = int(cells[0])
    return out


def test_every_module_is_in_one_layer_of_the_architecture_page():
    layers, modules = layer_table(), set(import_graph())
    assert modules - set(layers) == set(), "modules missing from docs/architecture.md's table"
    assert set(layers) - modules == set(), "docs/architecture.md names modules that do not exist"


def test_no_module_imports_from_a_layer_above():
    layers = layer_table()
    up = [
        f"{m} (layer {layers[m]}) imports {t} (layer {layers[t]})"
        for m, targets in import_graph().items()
        for t in targets
        if layers.get(t, -1) > layers.get(m, -1)
    ]
    assert not up, "imports from a layer above (docs/architecture.md): " + "; ".join(up)
