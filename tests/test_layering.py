"""The import graph of src/d2c: no circles, and no module imports one of a higher layer.

Read from the source with ``ast``: imports at module level (also inside
``if TYPE_CHECKING:``, which tools follow as if they ran) and inside functions
(which run later but are an arrow all the same). ``from d2c import fileio``
is an import of d2c.fileio. Importing a module's own package (``d2c``,
``d2c.tasks`` from d2c.tasks.pendulum) is not counted: Python imports a
module's packages before the module anyway, so that arrow is always there.
"""

from __future__ import annotations

import ast
from pathlib import Path


PKG = Path(__file__).resolve().parents[1] / "src" / "d2c"

# Lowest first; a module may import its own layer and the ones below. A name
# stands for a module or a whole package (d2c.tasks: tasks/*). "d2c" is
# d2c/__init__.py, which re-exports from everywhere.
LAYERS = [
    ["d2c.fileio", "d2c._mjguard", "d2c._mjcapi", "d2c._jit", "d2c._lqr_kernels", "d2c.runlock",
     "d2c.rollout_threads", "d2c._numba_threads"],
    ["d2c.system", "d2c.feedback_rollout", "d2c.tangent", "d2c._tangent_kernels", "d2c.mjwarnings"],
    ["d2c.cost", "d2c.identify", "d2c.lqr", "d2c.model_derivatives"],
    ["d2c.taskspec", "d2c.task", "d2c.tasks", "d2c.taskfile"],
    ["d2c.optimize"],
    ["d2c.policy"],
    ["d2c.rundir"],
    ["d2c.checkpoint"],
    ["d2c.train", "d2c.starts", "d2c.resources"],
    ["d2c.evaluate", "d2c.envs", "d2c.baselines", "d2c.compare", "d2c.compare_rl", "d2c.compare_report", "d2c.plots",
     "d2c.render", "d2c.sweep"],
    ["d2c", "d2c.cli"],
]
UNLISTED_LAYER = 9  # a module not named above sits with evaluate, envs, ...

# (importer, imported) -> why an arrow may point up. Function level only, so it
# cannot take part in an import-time circle (checked below).
ALLOWED_UPWARD = {
    ("d2c.policy", "d2c.rundir"): "Policy.load(dir), the README's one-liner, delegates to rundir.load_policy",
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(source: str, module: str, is_package: bool, known: set[str]) -> list[tuple[str, str]]:
    """(imported d2c module, kind) for every import in ``source``; kind is module, type-checking or function."""
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[str, str]] = []

    def target(base: str, name: str | None) -> str:
        return f"{base}.{name}" if name and f"{base}.{name}" in known else base

    def visit(node: ast.AST, kind: str) -> None:
        if isinstance(node, ast.Import):
            found.extend((a.name, kind) for a in node.names if a.name.split(".")[0] == "d2c")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            if base.split(".")[0] == "d2c":
                found.extend((target(base, a.name), kind) for a in node.names)
        for field, value in ast.iter_fields(node):
            children = value if isinstance(value, list) else [value]
            for child in children:
                if not isinstance(child, ast.AST):
                    continue
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                    visit(child, "function")
                elif isinstance(node, ast.If) and field == "body" and _is_type_checking(node.test) and kind == "module":
                    visit(child, "type-checking")
                else:
                    visit(child, kind)

    visit(ast.parse(source), "module")
    return found


def import_graph() -> dict[tuple[str, str], set[str]]:
    """(importer, imported) -> the kinds of import that make the arrow."""
    modules = all_modules()
    edges: dict[tuple[str, str], set[str]] = {}
    for name, path in modules.items():
        ancestors = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        for dst, kind in imports_of(path.read_text(), name, path.name == "__init__.py", set(modules)):
            if dst != name and dst not in ancestors:
                edges.setdefault((name, dst), set()).add(kind)
    return edges


def layer_of(module: str) -> int:
    best, level = -1, UNLISTED_LAYER
    for i, names in enumerate(LAYERS):
        for n in names:
            covers = module == n or (n != "d2c" and module.startswith(n + "."))
            if covers and len(n) > best:
                best, level = len(n), i
    return level


def test_the_parser_sees_every_kind_of_import() -> None:
    src = (
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "import numpy\n"
        "from d2c import fileio, Policy\n"
        "import d2c.system as s\n"
        "from .cost import Cost\n"
        "if TYPE_CHECKING:\n"
        "    from d2c.task import Task\n"
        "else:\n"
        "    from d2c import lqr\n"
        "class C:\n"
        "    from d2c.identify import identify_ltv\n"
        "    def m(self):\n"
        "        from d2c.rundir import load\n"
        "def f():\n"
        "    import d2c.train\n"
    )
    known = {"d2c", "d2c.fileio", "d2c.system", "d2c.cost", "d2c.task", "d2c.lqr", "d2c.identify", "d2c.rundir",
             "d2c.train", "d2c.policy"}
    assert sorted(imports_of(src, "d2c.policy", False, known)) == sorted([
        ("d2c.fileio", "module"), ("d2c", "module"), ("d2c.system", "module"), ("d2c.cost", "module"),
        ("d2c.task", "type-checking"), ("d2c.lqr", "module"), ("d2c.identify", "module"),
        ("d2c.rundir", "function"), ("d2c.train", "function"),
    ])
    assert imports_of("from . import pendulum\n", "d2c.tasks", True, {"d2c.tasks.pendulum"}) == [
        ("d2c.tasks.pendulum", "module")]


def test_the_graph_is_read_from_the_real_source() -> None:
    edges = import_graph()
    assert "module" in edges[("d2c.train", "d2c.rundir")]
    assert "function" in edges[("d2c.cli", "d2c.train")]
    assert "module" in edges[("d2c.rundir", "d2c.policy")]
    assert len(all_modules()) >= 25


def test_no_module_imports_a_higher_layer() -> None:
    wrong = []
    for (src, dst), kinds in sorted(import_graph().items()):
        if layer_of(src) >= layer_of(dst):
            continue
        if (src, dst) in ALLOWED_UPWARD and kinds == {"function"}:
            continue
        how = ", ".join(sorted(kinds))
        wrong.append(f"{src} (layer {layer_of(src)}) imports {dst} (layer {layer_of(dst)}) [{how}]")
    assert not wrong, "\n".join(wrong)


def test_the_allowed_upward_imports_are_still_needed() -> None:
    edges = import_graph()
    assert all(pair in edges for pair in ALLOWED_UPWARD), "drop the entries of ALLOWED_UPWARD that no longer occur"


def _circles(edges: set[tuple[str, str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    graph: dict[str, list[str]] = {}
    for a, b in sorted(edges):
        graph.setdefault(a, []).append(b)
        graph.setdefault(b, [])
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def _module_level_edges() -> set[tuple[str, str]]:
    return {pair for pair, kinds in import_graph().items() if kinds - {"function"}}


def test_the_circle_finder_finds_circles() -> None:
    assert _circles({("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")}) == [["a", "b", "c"]]
    assert _circles({("a", "b"), ("b", "c")}) == []


def test_no_import_circles_at_module_level() -> None:
    circles = _circles(_module_level_edges())
    assert not circles, circles
