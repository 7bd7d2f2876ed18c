"""The package's import graph, imports inside functions counted, has no cycle."""
import ast

from _support import ROOT
PACKAGE = "pipeline"


def module_names():
    """{module name: path} of every module of the package (a package by its __init__.py)."""
    out = {}
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name, modules):
    """The package module ``name`` names (itself, or the nearest enclosing module), or None."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph():
    """{module: set of package modules it imports anywhere (top level or inside a function)}.

    ``from a.b import c`` counts as an import of ``a.b.c`` when that is a module, else of ``a.b``; a package's
    import runs its __init__, so a module importing ``a.b.c`` imports ``a.b`` (and ``a``) too, which is why
    the enclosing packages are edges as well.
    """
    modules = module_names()
    graph = {}
    for name, path in modules.items():
        edges = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name if is_pkg else name.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        base = base.rpartition(".")[0]
                    mod = f"{base}.{node.module}" if node.module else base
                else:
                    mod = node.module or ""
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
            for t in targets:
                if not (t == PACKAGE or t.startswith(PACKAGE + ".")):
                    continue
                target = _resolve(t, modules)
                # the packages the target lies in are imported first
                while target:
                    if target != name and not name.startswith(target + "."):
                        edges.add(target)
                    target = target.rpartition(".")[0] if "." in target else None
        graph[name] = edges - {PACKAGE}  # pipeline/__init__ (thread settings) imports nothing of the package
    return graph


def cycles(graph):
    """The strongly connected components of more than one module (Tarjan), each sorted."""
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

    import sys
    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_is_read_as_the_modules_import():
    g = import_graph()
    # a top-level import, an import inside a function, a package's re-export
    assert "pipeline.errors" in g["pipeline.paths"]
    assert "pipeline.plate_names" in g["pipeline.paths"]        # inside ReductionDir.of_plate
    assert "pipeline.series.command" in g["pipeline.series"]


def test_a_cycle_is_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)
