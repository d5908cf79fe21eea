"""Shared test code lives in helper modules (tests/helpers/) or conftest.py, never in a test
module that another one imports; test files sit in folders that mirror the package."""
import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent
PACKAGE = TESTS.parent / "msm_plugin"


def _imported_modules(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_no_test_module_imports_another():
    test_modules = {p.stem for p in TESTS.rglob("test_*.py")} | {"conftest"}
    offenders = [
        f"{path.relative_to(TESTS)} imports {name}"
        for path in sorted(TESTS.rglob("*.py"))
        for name in _imported_modules(path)
        if not name.startswith("msm_plugin.") and name.split(".")[-1] in test_modules
    ]
    assert not offenders, "move the shared code into a helper module: " + "; ".join(offenders)


def test_test_files_mirror_the_package():
    """Each folder of tests/ (but helpers/ and configs/) names a subpackage of msm_plugin (or
    bench/ and tools/ for the repository's benchmark and tool scripts, msm-segment among the
    command lines), and test file names are unique (pytest imports them by their base name)."""
    folders = {p.parent.relative_to(TESTS) for p in TESTS.rglob("test_*.py")} - {Path(".")}
    strays = [str(f) for f in folders
              if f.parts[0] not in ("bench", "tools") and not (PACKAGE / f).is_dir() and not (PACKAGE / f).with_suffix(".py").is_file()]
    assert not strays, f"test folders that match no part of msm_plugin: {strays}"
    names = [p.name for p in TESTS.rglob("test_*.py")]
    assert len(names) == len(set(names)), "two test files share a name"


def test_bench_scripts_import_no_test_code():
    """bench/ measures the package: what a script needs lives in msm_plugin, not in tests/."""
    bench = TESTS.parent / "bench"
    offenders = [f"{path.name} imports {name}" for path in sorted(bench.glob("*.py"))
                 for name in _imported_modules(path) if name.split(".")[0] in ("tests", "helpers", "conftest")]
    assert not offenders, offenders
