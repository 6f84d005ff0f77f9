"""The package's import graph, read from the source: no cycles (function-local imports included), imports run
one way (docs/architecture.md, *Layers*), and a function-local df3 import says why it is local."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Lower layers never import higher ones (docs/architecture.md). A module's layer is its longest listed prefix.
LAYERS = [
    ("df3.utils", "df3.data"),
    ("df3.config",),
    ("df3.attention", "df3.backbone"),
    ("df3.fusion",),
    ("df3.forecaster", "df3.segmenter", "df3.dense_readout", "df3.losses", "df3.baselines"),
    ("df3.actions.forecaster",),
    ("df3.eval", "df3.lit", "df3.bench", "df3.deploy", "df3.actions", "df3.viz"),
    ("df3.cli",),
]


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def read_graph() -> tuple[dict[str, set[str]], list[tuple[str, int, str]]]:
    """{module: the df3 modules it imports}, and the function-local df3 imports (module, line, source line)."""
    paths = sorted(SRC.rglob("*.py"))
    modules = {module_name(p) for p in paths}
    graph: dict[str, set[str]] = {}
    local = []
    for path in paths:
        name, text = module_name(path), path.read_text()
        tree = ast.parse(text)
        top = {id(n) for n in tree.body} | {id(n) for n in ast.walk(tree) if isinstance(n, ast.If)
                                             and any(n is b for b in tree.body)}
        edges = graph.setdefault(name, set())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("df3"):
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("df3")]
            else:
                continue
            edges.update(t for t in targets if t in modules and t != name)
            if targets and id(node) not in top and not _in_type_checking(tree, node):
                local.append((name, node.lineno, text.splitlines()[node.lineno - 1].strip()))
    return graph, local


def _in_type_checking(tree: ast.Module, node: ast.AST) -> bool:
    return any(isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test) and node in ast.walk(n)
               for n in tree.body)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layer(module: str) -> int | None:
    best = None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    return None if best is None else best[0]


def test_no_import_cycles():
    graph, _ = read_graph()
    assert cycles(graph) == []


def test_imports_run_one_way():
    graph, _ = read_graph()
    unplaced = sorted(m for m in graph if m != "df3" and layer(m) is None)
    assert not unplaced, f"modules in no layer of tests/test_imports.py LAYERS: {unplaced}"
    upward = [f"{m} -> {t}" for m, ts in graph.items() for t in ts
              if m != "df3" and layer(t) is not None and layer(t) > layer(m)]
    assert not upward, upward


def test_a_function_local_df3_import_says_why():
    _, local = read_graph()
    silent = [f"{m}:{line}: {src}" for m, line, src in local if "# lazy:" not in src]
    assert not silent, "function-local df3 imports without a "# lazy: <why>" comment:\n" + "\n".join(silent)


def test_the_graph_reader_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
