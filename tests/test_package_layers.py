"""The package's layering, read from the source: subpackages import each other without a
cycle, geometry/ and structures/ are the ground floor, no private name crosses a subpackage,
and no command-line tool imports another."""
import ast
from collections import defaultdict
from pathlib import Path
from typing import Dict, Iterator, Set, Tuple

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "msm_plugin"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> Iterator[Tuple[str, Tuple[str, ...]]]:
    """(absolute module, imported names) for every import in ``path``, lazy ones included."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, tuple(alias.name for alias in node.names)


def _subpackage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "msm_plugin" else ""


def _graph() -> Dict[str, Set[str]]:
    edges: Dict[str, Set[str]] = defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        src = _subpackage(_module_name(path))
        for target, _ in _imports(path):
            dst = _subpackage(target)
            if src and dst and dst != src:
                edges[src].add(dst)
    return edges


def test_subpackages_import_each_other_without_a_cycle():
    edges = _graph()
    state: Dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]) if nxt in stack else f"{node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, f"import cycles between subpackages: {cycles}"


def test_geometry_and_structures_are_the_ground_floor():
    edges = _graph()
    assert edges.get("geometry", set()) <= {"utils"}, edges.get("geometry")
    assert edges.get("structures", set()) <= {"utils"}, edges.get("structures")
    assert edges.get("utils", set()) == set(), edges.get("utils")
    assert "scenegen" not in edges.get("data", set()), "data imports scenegen (scenegen imports data)"


def test_no_private_name_crosses_a_subpackage():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        src = _subpackage(_module_name(path))
        for target, names in _imports(path):
            dst = _subpackage(target)
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            private += [p for p in target.split(".") if p.startswith("_") and not p.startswith("__")]
            if dst and dst != src and private:
                offenders.append(f"{path.relative_to(ROOT)} imports {private} from {target}")
    assert not offenders, offenders


def test_no_tool_imports_another():
    tools = {p.stem for p in (ROOT / "tools").glob("*.py")}
    offenders = []
    for path in list((ROOT / "tools").glob("*.py")) + list((PACKAGE / "cli").glob("*.py")):
        for target, names in _imports(path):
            last = target.split(".")[-1]
            if (target.startswith("tools") or last in tools) and last != path.stem:
                offenders.append(f"{path.relative_to(ROOT)} imports {target}")
            if path.parent.name == "tools" and target.startswith("msm_plugin.cli"):
                offenders.append(f"{path.relative_to(ROOT)} imports a console script ({target})")
    assert not offenders, offenders
