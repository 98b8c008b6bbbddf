"""The package's import graph: no cycles, and no module imports another module's underscore names."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchgc"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> list[tuple[str, list[str]]]:
    """(imported module, names) of every torchgc import in the file, relative imports resolved; imports
    inside functions count (a lazy import still forms a cycle)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")
            target = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            target = target if node.level else node.module
            if target.startswith("torchgc"):
                out.append((target, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names if a.name.startswith("torchgc")]
    return out


def graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for m, path in modules.items():
        for target, names in imports(path):
            # "from .pkg import mod" imports the submodule pkg.mod
            targets = [f"{target}.{n}" if f"{target}.{n}" in modules else target for n in names] or [target]
            edges[m].update(t for t in targets if t in modules and t != m)
    return edges


def test_no_module_imports_another_modules_private_names():
    offenders = [
        f"{module_name(p)} imports {n} from {target}"
        for p in PACKAGE.rglob("*.py")
        for target, names in imports(p)
        for n in names
        if n.startswith("_") and n != "__version__"
    ]
    assert offenders == []


def test_import_graph_has_no_cycle():
    """Package __init__ modules re-export their children, so the edge parent -> child is ignored."""
    edges = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph().items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_graph_sees_the_solver_imports():
    """The check is not vacuous: the solver's known edges are found."""
    edges = graph()
    assert {"torchgc.fit", "torchgc.gradient_collocation", "torchgc.policy"} <= edges["torchgc.solver"]
