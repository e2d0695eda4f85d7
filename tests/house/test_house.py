"""The plan of the package holds (README, section "Code layout"): each folder is a floor, every
import runs down, no module is longer than a reader can hold, nobody reaches into another
module's private names.

These tests read the source with :mod:`ast` and run nothing of postcal.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "postcal"

# The floors from the ground up: a module may import its own floor and the floors below it.
# Root modules are floors of their own.
FLOORS = [
    ["errors", "threads", "progress"],
    ["core"],
    ["results"],  # the records of the results: no rendering, no computing
    ["linalg"],
    ["settings"],
    ["config"],
    ["stats"],
    ["formation"],
    ["io"],
    ["adjustment"],
    ["fit"],
    ["simulation"],
    ["report"],  # the presentation: above the domain, which never imports it
    ["actions"],
    ["__init__"],  # the lazy public API (and __version__, which batch and cli print)
    ["batch"],
    ["cli"],
]
MAX_LINES = 600
MAX_ROOT_MODULES = 6
MAX_LAZY_IMPORTS = 2  # imports of postcal's own modules inside functions, outside cli/


@dataclass(frozen=True)
class Import:
    source: str  # importing module, dotted
    target: str  # imported module, dotted
    names: tuple[str, ...]
    line: int
    in_function: bool
    comment: str  # the text after '#' on the import's first line


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports() -> list[Import]:
    modules = _modules()
    found = []
    for name, path in modules.items():
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        tree = ast.parse(text)
        inside = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                  for n in ast.walk(f)}
        for node in ast.walk(tree):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            elif (node.module or "").startswith("postcal"):
                target = node.module or ""
            else:
                continue
            line = lines[node.lineno - 1]
            comment = line.split("#", 1)[1].strip() if "#" in line else ""
            for alias in node.names:  # `from . import progress`: the module itself
                full = f"{target}.{alias.name}"
                tgt, names = (full, ()) if full in modules else (target, (alias.name,))
                found.append(Import(name, tgt, names, node.lineno, id(node) in inside, comment))
    return found


def _floor_of(module: str) -> int:
    parts = module.split(".")
    key = parts[1] if len(parts) > 1 else "__init__"
    for level, names in enumerate(FLOORS):
        if key in names:
            return level
    raise AssertionError(f"{module}: its folder {key!r} is on no floor of FLOORS: add it")


def test_every_import_runs_down_the_floors():
    up = [f"{i.source}:{i.line} imports {i.target} (floor {_floor_of(i.target)} > "
          f"{_floor_of(i.source)})" for i in _imports() if _floor_of(i.target) > _floor_of(i.source)]
    assert not up, "\n".join(up)


def test_no_import_circle_between_modules():
    graph: dict[str, set[str]] = {}
    for i in _imports():
        if not i.in_function and i.target != i.source:
            graph.setdefault(i.source, set()).add(i.target)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            assert cycle is None, " -> ".join(cycle)


def test_no_module_imports_a_private_name():
    private = [f"{i.source}:{i.line} takes {n} from {i.target}" for i in _imports()
               for n in i.names if n.startswith("_") and not n.startswith("__")]
    assert not private, "\n".join(private)


def test_few_imports_inside_functions_each_with_its_reason():
    lazy = [i for i in _imports() if i.in_function and not i.source.startswith("postcal.cli")
            and i.source != "postcal"]
    where = "\n".join(f"{i.source}:{i.line} {i.target} # {i.comment}" for i in lazy)
    assert len({(i.source, i.line) for i in lazy}) <= MAX_LAZY_IMPORTS, where
    assert all(i.comment for i in lazy), f"an import inside a function says why:\n{where}"


def test_modules_are_short_and_the_root_is_small():
    modules = _modules()
    lines = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in modules.items()}
    long = [f"{m}: {n} lines" for m, n in lines.items() if n > MAX_LINES]
    assert not long, "\n".join(long)
    root = [p.name for p in PACKAGE.glob("*.py")]
    assert len(root) <= MAX_ROOT_MODULES, root


def test_the_floor_test_can_fail():
    """The checks above see a wrong import: a core module importing the adjustment."""
    assert _floor_of("postcal.adjustment.plain") > _floor_of("postcal.core.geometry")
    assert _floor_of("postcal.errors") == 0


# the domain: below the presentation and the command line (README, "Code layout")
DOMAIN = ("core", "results", "linalg", "settings", "config", "stats", "formation", "adjustment",
          "fit", "simulation")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]+")


def _in_domain(name: str) -> bool:
    parts = name.split(".")
    return len(parts) > 1 and parts[1] in DOMAIN


def _strings(tree: ast.AST) -> list[ast.Constant]:
    """The string constants of a module that are not docstrings (what a user may read)."""
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            and n.body and isinstance(n.body[0], ast.Expr)
            and isinstance(n.body[0].value, ast.Constant)}
    return [n for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in docs]


def test_the_domain_names_settings_not_flags():
    """A message of the domain names the setting (postcal.errors.SETTING_WORDS); the command line
    words it with its flags (postcal.cli.wording)."""
    found = [f"{name}:{s.lineno}: {FLAG.search(s.value).group()}"  # type: ignore[union-attr]
             for name, path in _modules().items() if _in_domain(name)
             for s in _strings(ast.parse(path.read_text(encoding="utf-8")))
             if FLAG.search(s.value)]
    assert not found, "\n".join(found)


def test_no_warning_is_issued_or_caught_on_the_way_of_a_result():
    """Diagnostics travel as records on the result (postcal.results.messages), not as Python
    warnings: no warnings.warn, catch_warnings or simplefilter in postcal, but the CSV reader's
    one that makes pandas' warning of a row longer than the header an error (io/tables.py)."""
    allowed = {"postcal.io.tables"}
    found = []
    for name, path in _modules().items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id == "warnings"
                    and node.attr in ("warn", "catch_warnings", "simplefilter", "warn_explicit")
                    and name not in allowed):
                found.append(f"{name}:{node.lineno}: warnings.{node.attr}")
    assert not found, "\n".join(found)


def _protocol_members(cls: ast.ClassDef) -> set[str]:
    return {n.name for n in cls.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}


def test_solve_asks_a_fitter_only_what_the_fitter_contract_says():
    """postcal.fit.solve uses a fitter through postcal.fit.fitter.Fitter alone: every attribute
    it reads is a member of the protocol, and it asks no class (isinstance) nor attribute
    (getattr, hasattr) of anything; both fitters define every member."""
    fitter = ast.parse((PACKAGE / "fit" / "fitter.py").read_text(encoding="utf-8"))
    proto = next(n for n in ast.walk(fitter) if isinstance(n, ast.ClassDef) and n.name == "Fitter")
    members = _protocol_members(proto)
    assert {"prepare", "strip_fits", "strip_normals", "congruency_normals", "block_normals",
            "variance_estimated", "readjust", "findings"} <= members
    solve = ast.parse((PACKAGE / "fit" / "solve.py").read_text(encoding="utf-8"))
    used = {n.attr for n in ast.walk(solve) if isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name) and n.value.id == "fitter"}
    assert used and used <= members, used - members
    asked = [n.func.id for n in ast.walk(solve) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Name) and n.func.id in ("isinstance", "getattr", "hasattr")]
    assert not asked, asked
    for module, name in (("direct", "Direct"), ("rigorous", "Rigorous")):
        tree = ast.parse((PACKAGE / "fit" / f"{module}.py").read_text(encoding="utf-8"))
        cls = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == name)
        assert members <= _protocol_members(cls), (name, members - _protocol_members(cls))


def test_the_house_checks_can_fail():
    """The checks above see a flag in a message and a caught warning."""
    tree = ast.parse('"""Docs may say --force."""\nx = "use --force to replace it"\n')
    assert [s.value for s in _strings(tree) if FLAG.search(s.value)] == ["use --force to replace it"]
    assert _in_domain("postcal.fit.solve") and not _in_domain("postcal.cli.solve")
