"""The project's shape, checked on every run: the layers (docs/architecture.md, "Layers"), where the
simulator may be imported, no import cycle, short functions, and comments that point inside the project.

core < drivers < (drivers.sim | pipeline) < daemon. Import Linter holds the layer contracts
(`[tool.importlinter]` in pyproject.toml) and counts every import wherever it sits. It builds its graph
with grimp, which finds the `slopemap.*` packages through the editable install's package-dir mapping
when each is named as a root package (`slopemap` itself has no `__init__.py`). Its graph does not say
whether an import runs at module level or inside a function, so the two rules that depend on that are
checked here from the source with `ast` (tests/harness/source.py):

- the simulator (`slopemap.drivers.sim`) is imported at module level only by the simulator itself and
  by tests; in the daemon only inside the functions of the sim and demo commands;
- no cycle among the imports that run when a module is loaded (module-level, outside TYPE_CHECKING).

Each check's failure lists every offender as `file:line name ...`, and each has a self-test on a
small synthetic case, so a check that passes is known to be able to fail.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from harness.source import ROOT, Function, Import, all_source, find_cycles, project_files, read_source

SIM = "slopemap.drivers.sim"
MAX_FUNCTION_LINES = 60
LENGTH_CHECKED_DIRS = ("daemon", "drivers", "pipeline", "core", "bench", "tests")
# Built from pieces so that this file does not match itself.
CITATION = re.compile("|".join([r"\bDESIGN" + r"\.md\b", r"\bSTYLE" + r"\.md\b", r"\bissues?\s+#?\d+"]),
                      re.IGNORECASE)


def _rel(path: Path, root: Path = ROOT) -> str:
    return str(path.relative_to(root))


def _listing(title: str, lines: list[str]) -> str:
    return f"{title} ({len(lines)}):\n" + "\n".join(f"  {line}" for line in lines)


# -- the rules, as pure functions over what harness.source read ---------------------------------------


def run_import_linter(config: Path, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    """`lint-imports` on `config`, uncached, in its own process (it puts its cwd on sys.path)."""
    code = ("from importlinter.cli import lint_imports; "
            f"raise SystemExit(lint_imports(config_filename={str(config)!r}, no_cache=True, no_logo=True))")
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "COLUMNS": "200", **(env or {})})


def is_sim_code(path: Path, root: Path = ROOT) -> bool:
    """The simulator itself, and the tests and benchmarks, which drive simulated devices by design."""
    rel = path.relative_to(root).parts
    return rel[:2] == ("drivers", "sim") or rel[:1] in (("tests",), ("bench",))


def is_sim_or_demo_command(imp: Import) -> bool:
    """A daemon function that runs the simulator for the sim or demo commands says so in its name
    (`_cmd_sim_imu`, `_cmd_demo`, `_start_sim_imu`), or lives in the demo command's module."""
    words = re.split(r"[._]", imp.function or "")
    return imp.importer == "slopemap.daemon.demo" or "sim" in words or "demo" in words


def sim_import_problems(imports: list[Import], root: Path = ROOT) -> list[str]:
    """Imports of the simulator outside the places allowed to make them."""
    out = []
    for imp in imports:
        if not (imp.imported == SIM or imp.imported.startswith(SIM + ".")) or is_sim_code(imp.path, root):
            continue
        where = f"{_rel(imp.path, root)}:{imp.line} {imp.function or '<module>'} imports {imp.imported}"
        if imp.function is None:
            out.append(f"{where} at module level")
        elif imp.importer.startswith("slopemap.daemon") and not is_sim_or_demo_command(imp):
            out.append(f"{where} outside the sim and demo commands")
    return out


def load_time_graph(imports: list[Import]) -> dict[str, set[str]]:
    """Module → project modules it imports when it is loaded (module level, not under TYPE_CHECKING)."""
    known = {i.importer for i in imports if i.importer}
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if imp.importer and imp.function is None and not imp.type_checking and imp.imported in known:
            if imp.imported != imp.importer:
                graph.setdefault(imp.importer, set()).add(imp.imported)
    return graph


def cycle_report(imports: list[Import], root: Path = ROOT) -> list[str]:
    """Each cycle with the import lines that make it."""
    graph = load_time_graph(imports)
    out = []
    for cycle in find_cycles(graph):
        members = set(cycle)
        edges = sorted({f"{_rel(i.path, root)}:{i.line} {i.importer} -> {i.imported}" for i in imports
                        if i.importer in members and i.imported in members and i.importer != i.imported
                        and i.function is None and not i.type_checking})
        out.append(" <-> ".join(cycle) + "\n    " + "\n    ".join(edges))
    return out


def long_functions(functions: list[Function], root: Path = ROOT, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """Functions over `limit` lines in the length-checked folders (the simulator is exempt)."""
    out = []
    for f in functions:
        rel = f.path.relative_to(root).parts
        if rel[0] in LENGTH_CHECKED_DIRS and rel[:2] != ("drivers", "sim") and f.length > limit:
            out.append(f"{_rel(f.path, root)}:{f.line} {f.name} {f.length} lines")
    return out


def citations(path: Path, root: Path = ROOT) -> list[str]:
    out = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        for m in CITATION.finditer(line):
            out.append(f"{_rel(path, root)}:{n} {m.group(0)!r}")
    return out


# -- the checks on the project -----------------------------------------------------------------------


@functools.cache
def project_source() -> tuple[list[Import], list[Function]]:
    return all_source()


def test_import_linter_contracts_hold():
    r = run_import_linter(ROOT / "pyproject.toml", ROOT)
    report = r.stdout[r.stdout.find("Broken contracts"):] if "Broken contracts" in r.stdout else r.stdout
    assert r.returncode == 0, f"import-linter contracts broken:\n{report}{r.stderr}"


def test_the_simulator_is_imported_only_by_sim_code_and_inside_the_sim_and_demo_commands():
    imports, _ = project_source()
    problems = sim_import_problems(imports)
    assert not problems, _listing("simulator imported where it must not be", problems)


def test_no_import_cycle_among_the_imports_that_run_at_load_time():
    imports, _ = project_source()
    cycles = cycle_report(imports)
    assert not cycles, _listing("import cycles (module-level imports)", cycles)


def test_no_function_outside_the_simulator_is_longer_than_60_lines():
    _, functions = project_source()
    long = long_functions(functions)
    assert not long, _listing(f"functions longer than {MAX_FUNCTION_LINES} lines", long)


def test_no_file_cites_design_notes_outside_the_project_or_issue_numbers():
    found = [c for suffix in (".py", ".md") for p in project_files(ROOT, suffix) for c in citations(p)]
    assert not found, _listing("citations of documents outside the project or of issue numbers", found)


# -- self-tests: each check fails where it should ------------------------------------------------------


def test_cycle_finder_on_a_small_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}, "f": {"g"}, "g": {"d"}}
    assert find_cycles(graph) == [["a", "b", "c"], ["e"]]
    assert find_cycles({"x": {"y"}, "y": set()}) == []
    chain = {f"m{i}": {f"m{i + 1}"} for i in range(5000)} | {"m5000": {"m0"}}
    assert len(find_cycles(chain)[0]) == 5001


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


@pytest.fixture()
def toy(tmp_path) -> Path:
    """A project laid out like this one, with one offender of every kind."""
    body = "\n".join(f"    x{i} = {i}" for i in range(60))
    _write(tmp_path, {
        "pyproject.toml": """
            [tool.setuptools.package-dir]
            "slopemap.daemon" = "daemon"
            "slopemap.drivers" = "drivers"
            "slopemap.drivers.sim" = "drivers/sim"
            "slopemap.pipeline" = "pipeline"
            """,
        "daemon/__init__.py": "",
        "daemon/cli.py": """
            from typing import TYPE_CHECKING
            from . import service
            from slopemap.drivers.sim import uav
            if TYPE_CHECKING:
                from slopemap.pipeline import report
            def _cmd_sim_uav():
                from slopemap.drivers.sim.uav import fly
            def _cmd_run():
                from ..drivers.sim import uav
            def simplify():
                import slopemap.drivers.sim
            """,
        "daemon/service.py": "from .cli import main\n",
        "drivers/__init__.py": "",
        "drivers/sim/__init__.py": "",
        "drivers/sim/uav.py": "from slopemap.drivers.sim import faults\n",
        "pipeline/__init__.py": "",
        "pipeline/report.py": "import slopemap.daemon.cli\n",
        "pipeline/long.py": f"class Stage:\n  def run(self):\n{body}\n",
        "bench/notes.md": "As DESIGN" ".md says, see issue " "12.\n",
    })
    return tmp_path


def test_source_reader_resolves_relative_imports_and_knows_where_each_import_sits(toy):
    from harness.source import module_names

    modules = module_names(toy)
    imports, functions = read_source(toy / "daemon" / "cli.py", modules)
    seen = {(i.imported, i.function, i.type_checking) for i in imports}
    assert ("slopemap.daemon.service", None, False) in seen
    assert ("slopemap.drivers.sim.uav", None, False) in seen
    assert ("slopemap.pipeline.report", None, True) in seen
    assert ("slopemap.drivers.sim.uav", "_cmd_sim_uav", False) in seen
    assert ("slopemap.drivers.sim.uav", "_cmd_run", False) in seen
    _, long = read_source(toy / "pipeline" / "long.py", modules)
    assert [(f.name, f.length) for f in long] == [("Stage.run", 61)]


def test_the_rules_find_every_offender_in_a_toy_project(toy):
    imports, functions = all_source(toy)
    assert sim_import_problems(imports, toy) == [
        "daemon/cli.py:4 <module> imports slopemap.drivers.sim.uav at module level",
        "daemon/cli.py:10 _cmd_run imports slopemap.drivers.sim.uav outside the sim and demo commands",
        "daemon/cli.py:12 simplify imports slopemap.drivers.sim outside the sim and demo commands",
    ]
    [cycle] = cycle_report(imports, toy)
    assert cycle.startswith("slopemap.daemon.cli <-> slopemap.daemon.service")
    assert "daemon/service.py:1 slopemap.daemon.service -> slopemap.daemon.cli" in cycle
    assert "report" not in cycle  # under TYPE_CHECKING: never runs, so no cycle through it
    assert long_functions(functions, toy) == ["pipeline/long.py:2 Stage.run 61 lines"]
    assert citations(toy / "bench" / "notes.md", toy) == [
        "bench/notes.md:1 'DESIGN" ".md'", "bench/notes.md:1 'issue " "12'"]


def test_import_linter_contracts_catch_upward_imports_in_a_toy_project(tmp_path):
    """The contracts of pyproject.toml, renamed onto a toy tree with one offender per contract."""
    conf = (ROOT / "pyproject.toml").read_text()
    section = conf[conf.index("[tool.importlinter]"):]
    tomllib.loads(section)  # the section stands alone
    _write(tmp_path, {"toy.toml": section.replace("slopemap.", "toyslope.")})
    pkgs = {"core": "", "drivers": "", "drivers/imu": "import toyslope.drivers.sim.uav\n", "drivers/mavlink": "",
            "drivers/sim": "", "pipeline": "import toyslope.drivers.imu\n", "daemon": "",
            "core/errors": "from toyslope.daemon import cli\n"}
    for name, text in pkgs.items():
        is_module = name.endswith(("errors", "cli", "uav", "x"))
        _write(tmp_path, {f"toyslope/{name}{'.py' if is_module else '/__init__.py'}": text})
    _write(tmp_path, {"toyslope/drivers/sim/uav.py": "", "toyslope/drivers/imu/x.py": "", "toyslope/daemon/cli.py": ""})
    r = run_import_linter(tmp_path / "toy.toml", tmp_path, env={"PYTHONPATH": str(tmp_path)})
    assert r.returncode == 1, r.stdout + r.stderr
    out = " ".join(r.stdout.split())
    assert "toyslope.core.errors -> toyslope.daemon.cli" in out, out
    assert "toyslope.drivers.imu -> toyslope.drivers.sim.uav" in out, out
    assert "toyslope.pipeline is not allowed to import toyslope.drivers.sim" in out, out
    assert "BROKEN" in out and "3 broken" in out, out
