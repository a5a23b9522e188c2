"""The package's import graph runs one way (core <- problems <- solver <- simulation <- target_search <- io
<- apps), no module imports another module's private names, and the package holds no developer tools."""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "ergodic_sddp"
FLOORS = ["core", "problems", "solver", "simulation", "target_search", "io", "apps"]


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if len(parts) > 1:  # the top-level __init__ is the public API: it may import every floor
            yield path, parts


def _imports(path, parts):
    """(target subpackage, imported names) of every relative import in the module, lazy ones included."""
    package = list(parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)]
            target = base + (node.module.split(".") if node.module else [])
            yield target, [a.name for a in node.names]


@pytest.mark.parametrize("path,parts", list(_modules()), ids=lambda v: "/".join(v) if isinstance(v, tuple) else "")
def test_imports_run_one_way_and_skip_private_names(path, parts):
    floor = FLOORS.index(parts[0])
    for target, names in _imports(path, parts):
        if not target:  # `from .. import __version__`: the package's metadata
            assert names == ["__version__"], (path, names)
            continue
        assert target[0] in FLOORS, (path, target)
        assert FLOORS.index(target[0]) <= floor, f"{'/'.join(parts)} imports the higher floor {'.'.join(target)}"
        private = [n for n in names if n.startswith("_")]
        assert not private, f"{'/'.join(parts)} imports the private names {private} of {'.'.join(target)}"


def test_no_module_pair_imports_each_other():
    edges = set()
    for path, parts in _modules():
        me = ".".join(parts)
        for target, names in _imports(path, parts):
            for name in names:
                full = ".".join(target + [name])
                module = full if (PACKAGE / Path(*target, name)).with_suffix(".py").exists() else ".".join(target)
                edges.add((me, module))
    circles = sorted((a, b) for a, b in edges if (b, a) in edges and a < b)
    assert not circles, circles


DEVELOPER_TOOLS = {"bench", "bench_limits", "peers", "sweep_bench", "docs_tables"}


def test_the_package_holds_no_developer_tools():
    """The benchmarks and the documentation tools live in benchmarks/ and tools/ at the repository's
    top, outside what `pip install` ships; nothing in the package imports them."""
    shipped = {path.stem for path in PACKAGE.rglob("*.py")}
    assert not shipped & DEVELOPER_TOOLS, sorted(shipped & DEVELOPER_TOOLS)
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            assert not any(n.split(".")[0] in ("benchmarks", "tools") for n in names), (path, names)
