"""The layout of docs/architecture.md holds in the code, and every documented import path works."""

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mpcmerge"
ARCHITECTURE = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
MAX_LINES = 600


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(path: Path) -> set[str]:
    """Every mpcmerge module a file imports, at any depth (function-level imports too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mpcmerge"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                out.add(sub if sub in MODULES else node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("mpcmerge"))
    return out


def _documented_order() -> list[tuple[str, list[str]]]:
    block = ARCHITECTURE.split("import order:", 1)[1].split("```", 1)[0]
    order = []
    for line in block.strip().splitlines():
        stage, _, members = line.strip().partition(":")
        order.append((stage, [m.split(" (")[0].strip() for m in members.split(",")]))
    return order


def _rank(module: str, order: list[tuple[str, list[str]]]) -> int:
    """The position of a module's stage: the longest documented prefix it falls under."""
    best, rank = -1, None
    for i, (_, members) in enumerate(order):
        for m in members:
            if (module == m or module.startswith(m + ".")) and len(m) > best:
                best, rank = len(m), i
    assert rank is not None, f"{module} is in no stage of docs/architecture.md"
    return rank


def test_no_module_imports_upward_against_the_documented_order():
    order = _documented_order()
    assert [s for s, _ in order][:3] == ["foundation", "data", "style"]
    upward = []
    for name, path in MODULES.items():
        mine = _rank(name, order)
        for target in _imports(path):
            if _rank(target, order) > mine:
                upward.append(f"{name} -> {target}")
    assert not upward, "imports against docs/architecture.md's order:\n" + "\n".join(sorted(upward))


def test_there_is_no_import_circle():
    graph = {m: {t for t in _imports(p) if t in MODULES and t != m} for m, p in MODULES.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


def test_long_modules_are_explained():
    long = sorted(
        str(p.relative_to(ROOT)) for p in MODULES.values() if len(p.read_text().splitlines()) > MAX_LINES
    )
    unexplained = [p for p in long if f"`{p}`" not in ARCHITECTURE]
    assert not unexplained, (
        f"modules over {MAX_LINES} lines not explained in docs/architecture.md: {unexplained}"
    )


def test_every_stage_package_has_its_folder():
    for stage in ("data", "style", "prediction", "planning", "sim", "sweep"):
        assert (PACKAGE / stage / "__init__.py").is_file()
    for sub in ("models", "training", "evaluation"):
        assert (PACKAGE / "prediction" / sub / "__init__.py").is_file()


# -- every import path of the README and the docs -----------------------------------------------

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
_FROM = re.compile(r"^\s*from (mpcmerge[\w.]*) import \(?([\w, \n]+?)\)?\s*$", re.M)
_DOTTED = re.compile(r"(?<![\w/.])(mpcmerge(?:\.[A-Za-z_]\w*)+)")


def _paths() -> list[tuple[str, str | None]]:
    found: set[tuple[str, str | None]] = set()
    for doc in DOCS:
        text = doc.read_text(encoding="utf-8")
        for module, names in _FROM.findall(text):
            for name in names.replace("\n", " ").split(","):
                if name.strip():
                    found.add((module, name.strip().split(" as ")[0]))
        for dotted in _DOTTED.findall(text):
            if not dotted.endswith("__main__"):  # importing it runs the command
                found.add((dotted.rstrip("."), None))
    return sorted(found, key=lambda x: (x[0], x[1] or ""))


def _resolve(dotted: str) -> object:
    """A module, or an attribute of the longest importable module prefix."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_the_docs_name_import_paths():
    assert len(_paths()) > 50


@pytest.mark.parametrize(("path", "name"), _paths(), ids=str)
def test_documented_import_path_works(path, name):
    obj = _resolve(path)
    if name is not None:
        assert hasattr(obj, name), f"{path} has no {name}"
