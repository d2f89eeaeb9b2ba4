"""The project's own source, read with `ast`: which file is which `slopemap.*` module, what each
imports and from where (module level or inside which function), how long each function is.

Import Linter (pyproject.toml) checks the layers from a graph that does not say *where* in a file an
import sits; the rules that depend on that (the simulator imported only inside the sim and demo
commands, no cycle among the imports that run when a module is loaded) are checked from this.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SKIP_DIRS = {".git", ".venv", "venv", "build", "dist", "__pycache__", ".pytest_cache", ".hypothesis",
             "demo-data", "node_modules"}


@dataclass(frozen=True)
class Import:
    """One `import` statement's target, resolved to an absolute module name."""

    path: Path
    line: int
    importer: str       # the importing module ("" for a file outside the slopemap packages)
    imported: str       # the imported module, as precise as the known modules allow
    function: str | None  # qualified name of the enclosing function; None at module level
    type_checking: bool  # under `if TYPE_CHECKING:`: never runs


@dataclass(frozen=True)
class Function:
    path: Path
    line: int
    name: str   # qualified: Class.method, outer.inner
    length: int  # lines from `def` to the last line of the body


def package_dirs(root: Path = ROOT) -> dict[str, Path]:
    """`slopemap.*` package → folder, from setuptools' package-dir mapping in pyproject.toml."""
    conf = tomllib.loads((root / "pyproject.toml").read_text())
    return {pkg: root / d for pkg, d in conf["tool"]["setuptools"]["package-dir"].items()}


def project_files(root: Path = ROOT, suffix: str = ".py") -> list[Path]:
    """Every file of the project with `suffix`, outside virtual environments and build output."""
    out = []
    for p in sorted(root.rglob(f"*{suffix}")):
        rel = p.relative_to(root).parts
        if not any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel[:-1]):
            out.append(p)
    return out


def module_names(root: Path = ROOT) -> dict[Path, str]:
    """Each .py file of the slopemap packages → its module name (`__init__.py` names the package)."""
    dirs = package_dirs(root)
    out: dict[Path, str] = {}
    for pkg, d in dirs.items():
        for p in sorted(d.glob("*.py")):
            out[p.resolve()] = pkg if p.name == "__init__.py" else f"{pkg}.{p.stem}"
    return out


def _absolute(node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _targets(node: ast.Import | ast.ImportFrom, importer: str, is_package: bool, known: set[str]) -> list[str]:
    """The modules an import statement loads: `from a import b` is module `a.b` where that is a module."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = _absolute(node, importer, is_package)
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


class _Walker(ast.NodeVisitor):
    """Collects imports and functions with the function they sit in."""

    def __init__(self, path: Path, importer: str, is_package: bool, known: set[str]):
        self.path, self.importer, self.is_package, self.known = path, importer, is_package, known
        self.scope: list[str] = []
        self.functions_stack: list[bool] = []
        self.type_checking = 0
        self.imports: list[Import] = []
        self.functions: list[Function] = []

    def _in_function(self) -> str | None:
        return ".".join(self.scope) if any(self.functions_stack) else None

    def _add_imports(self, node):
        for target in _targets(node, self.importer, self.is_package, self.known):
            self.imports.append(Import(self.path, node.lineno, self.importer, target, self._in_function(),
                                       self.type_checking > 0))

    visit_Import = visit_ImportFrom = _add_imports

    def _enter(self, node, is_function: bool):
        self.scope.append(node.name)
        self.functions_stack.append(is_function)
        if is_function:
            self.functions.append(Function(self.path, node.lineno, ".".join(self.scope),
                                           node.end_lineno - node.lineno + 1))
        self.generic_visit(node)
        self.scope.pop()
        self.functions_stack.pop()

    def visit_FunctionDef(self, node):
        self._enter(node, True)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_ClassDef(self, node):
        self._enter(node, False)

    def visit_If(self, node):
        if _is_type_checking(node.test):
            self.type_checking += 1
            for child in node.body:
                self.visit(child)
            self.type_checking -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)


def read_source(path: Path, modules: dict[Path, str] | None = None) -> tuple[list[Import], list[Function]]:
    """The imports and functions of one file; `modules` names the files that are slopemap modules."""
    modules = module_names() if modules is None else modules
    path = path.resolve()
    importer = modules.get(path, "")
    walker = _Walker(path, importer, path.name == "__init__.py", set(modules.values()))
    walker.visit(ast.parse(path.read_text(), filename=str(path)))
    return walker.imports, walker.functions


def all_source(root: Path = ROOT) -> tuple[list[Import], list[Function]]:
    """Imports and functions of every .py file of the project."""
    modules = module_names(root)
    imports: list[Import] = []
    functions: list[Function] = []
    for p in project_files(root):
        i, f = read_source(p, modules)
        imports += i
        functions += f
    return imports, functions


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of `graph` (module → modules it imports): every strongly connected component
    with more than one module, or a module importing itself; each sorted, the list sorted.

    Tarjan's algorithm, iterative so a long chain cannot exhaust Python's recursion limit.
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    cycles: list[list[str]] = []
    nodes = sorted(set(graph) | {m for targets in graph.values() for m in targets})
    for start in nodes:
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1 or node in graph.get(node, ()):
                    cycles.append(sorted(component))
    return sorted(cycles)
