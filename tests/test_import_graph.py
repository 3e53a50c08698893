"""The package's import graph: every ``mtgrasp_jax`` module's imports of other package modules
(at module level and inside functions alike) form a DAG, and so do the top-level packages
(``mtgrasp_jax.<name>``, a folder or a module), which keep the layering of
``docs/architecture.md`` ("Package layering"): each imports only packages of the layers below
its own."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mtgrasp_jax"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# What the layering must keep forbidden, whatever order the list in docs/architecture.md gives
# (importer, imported): the building blocks import no stage, the stages nothing that composes
# or runs them, the workdir reader and inference no trainer, the NumPy runtime no network code.
PROMISES = (
    [(low, high) for low in ("geometry", "ops", "layers")
     for high in ("perception", "reasoning", "model", "train_state", "training", "inference")]
    + [(stage, user) for stage in ("perception", "reasoning")
       for user in ("model", "train_state", "training", "weights", "workdir", "inference")]
    + [("inference", "training"), ("workdir", "training"), ("train_state", "training"),
       ("train_state", "weights"), ("weights", "training")]
    + [("runtime", jax_side) for jax_side in ("ops", "layers", "perception", "reasoning",
                                              "model", "train_state", "training", "weights",
                                              "workdir", "inference", "export", "onnx")]
)


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (``from pkg import name`` counts as pkg.name
    where that is a module, else pkg)."""
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        deps = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("mtgrasp_jax"))
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    pkg = pkg[:len(pkg) - node.level + 1]
                    base = ".".join(pkg + ([base] if base else []))
                if not base.startswith("mtgrasp_jax"):
                    continue
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    deps.add(sub if sub in files else base)
        graph[mod] = {d for d in deps if d in files and d != mod}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_find_cycle_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_package_import_graph_is_acyclic():
    graph = import_graph()
    assert "mtgrasp_jax.model.network" in graph and graph["mtgrasp_jax.model.network"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def package_of(module: str) -> str:
    """``mtgrasp_jax.a.b`` -> ``a``; the package root itself -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def package_graph(graph: dict[str, set[str]]) -> dict[str, dict[str, list[str]]]:
    """top-level package -> {package it imports: the module imports ("a.x -> b.y") that make
    the edge}; the package root (``mtgrasp_jax/__init__.py``) is left out."""
    out: dict[str, dict[str, list[str]]] = {}
    for mod, deps in graph.items():
        src = package_of(mod)
        if not src:
            continue
        edges = out.setdefault(src, {})
        for dep in sorted(deps):
            dst = package_of(dep)
            if dst and dst != src:
                edges.setdefault(dst, []).append(f"{mod} -> {dep}")
    return out


def documented_layers(text: str) -> dict[str, int]:
    """package -> layer number of the "Package layering" list of docs/architecture.md (the
    first fenced block after that heading: lines ``<number>  <package> <package> ...``)."""
    section = text.split("## Package layering", 1)[1]
    block = section.split("```", 2)[1]
    layers = {}
    for line in block.splitlines():
        if m := re.fullmatch(r"\s*(\d+)\s+(.+?)\s*", line):
            for name in m.group(2).split():
                assert name not in layers, f"{name} is on two layers of docs/architecture.md"
                layers[name] = int(m.group(1))
    return layers


def upward_imports(edges: dict[str, dict[str, list[str]]], layers: dict[str, int]) -> list[str]:
    """Each import of a package on its own layer or above (one line with the module imports
    that make it)."""
    return [f"{src} (layer {layers[src]}) imports {dst} (layer {layers[dst]}): "
            + ", ".join(why[:3]) + (" ..." if len(why) > 3 else "")
            for src, deps in sorted(edges.items()) for dst, why in sorted(deps.items())
            if layers[dst] >= layers[src]]


def test_layer_rule_sees_an_upward_import():
    edges = {"low": {"high": ["mtgrasp_jax.low.a -> mtgrasp_jax.high.b"]}, "high": {}}
    assert upward_imports(edges, {"low": 0, "high": 1}) == [
        "low (layer 0) imports high (layer 1): mtgrasp_jax.low.a -> mtgrasp_jax.high.b"]
    assert upward_imports(edges, {"low": 1, "high": 1})          # one layer: no imports
    assert upward_imports(edges, {"low": 2, "high": 1}) == []
    assert documented_layers("## Package layering\n\n```text\n 1  a  b\n 0  c\n```\n") == {
        "a": 1, "b": 1, "c": 0}


def test_top_level_packages_have_no_cycle():
    edges = package_graph(import_graph())
    assert {"model", "perception", "training", "inference"} <= set(edges)
    cycle = find_cycle({src: set(deps) for src, deps in edges.items()})
    assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)


def test_every_package_is_on_one_documented_layer():
    layers = documented_layers(ARCHITECTURE.read_text())
    packages = {package_of(m) for m in import_graph()} - {""}
    assert packages - set(layers) == set(), "packages missing from docs/architecture.md's layers"
    assert set(layers) - packages == set(), "docs/architecture.md lists packages that do not exist"


def test_packages_import_only_the_layers_below():
    layers = documented_layers(ARCHITECTURE.read_text())
    edges = package_graph(import_graph())
    assert not (bad := upward_imports(edges, layers)), "\n".join(bad)


def test_the_documented_layering_keeps_the_promises():
    layers = documented_layers(ARCHITECTURE.read_text())
    allowed = [(a, b) for a, b in PROMISES if layers[b] < layers[a]]
    assert allowed == [], "docs/architecture.md's layers let these imports happen"
