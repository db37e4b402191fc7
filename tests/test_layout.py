"""The house: imports between the package's modules run one way (no circle, not even one that
only type checking follows), so each module can be read knowing only what it imports."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "cmsnet_export"


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(unresolved: list[str] | None = None) -> dict[str, set[str]]:
    """Module → the package's modules it imports (``from x import y`` counts ``x.y`` where that
    is a module, else ``x``), every import statement, under ``TYPE_CHECKING`` or in a function.
    A relative import naming no module of the package is appended to ``unresolved``."""
    paths = {_module(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in paths}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                graph[name] |= {a.name for a in node.names if a.name in paths}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")
                    base = parts[: len(parts) - (node.level - 1)]
                    target = ".".join([*base, node.module] if node.module else base)
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    hit = sub if sub in paths else target
                    if hit in paths and hit != name:
                        graph[name].add(hit)
                    elif node.level and hit not in paths and unresolved is not None:
                        unresolved.append(f"{name}: from {'.' * node.level}{node.module} import")
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_circle() -> None:
    assert cycles(import_graph()) == []


def test_every_relative_import_names_a_module_of_the_package() -> None:
    """A moved module leaves its function-level imports behind (``pipeline/build.py`` once
    imported ``.keras_import``, found by one Keras test only): every one must resolve."""
    unresolved: list[str] = []
    import_graph(unresolved)
    assert unresolved == []


def test_the_check_finds_a_circle_and_reads_every_kind_of_import() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = import_graph()
    assert "cmsnet_export.quantization.config" in graph["cmsnet_export.steps.quantize"]
    # an import only type checking follows counts (presets imports config under TYPE_CHECKING)
    assert "cmsnet_export.quantization.config" in graph["cmsnet_export.quantization.presets"]


def test_the_pipeline_runs_one_way() -> None:
    """build → facts, accuracy; publish → build, facts; timing → accuracy, build, publish."""
    graph = import_graph()
    inside = {
        m.rsplit(".", 1)[-1]: {
            t.rsplit(".", 1)[-1] for t in ts if t.startswith(m.rsplit(".", 1)[0])
        }
        for m, ts in graph.items()
        if m.startswith("cmsnet_export.pipeline.")
    }
    assert inside == {
        "facts": set(),
        "accuracy": set(),
        "build": {"facts", "accuracy"},
        "publish": {"build", "facts"},
        "timing": {"accuracy", "build", "publish"},
    }
