"""The library's layering, checked statically on its source (``ast``, no import needed).

- ``dgtorch`` never imports the harness (``tasks``, ``benchmarks``, ``studies``,
  ``train``): the installed wheel ships none of them. Within the harness, ``tasks`` imports
  only the library, ``benchmarks`` and ``studies`` the library and the tasks (``LAYERS``),
  and ``train.py`` anything.
- The import graph among ``dgtorch`` modules has no cycle, nor has the harness's among
  ``tasks`` modules (which never import ``train``), counting imports inside
  functions (a function-level import that "dodges" a cycle still is one) but not type-only
  imports under ``if TYPE_CHECKING:`` (they never run).
- Only ``dgtorch/kernels.py`` and ``dgtorch/native/`` import ``dgtorch.native``: the C
  kernels sit behind one seam.
- No module reads another object's private attribute (``x._name`` with ``x`` not
  ``self``/``cls``): components talk through documented attributes (e.g. a container's
  ``store``), so a container can change its internals without breaking its readers.

Each checker takes a source folder, so the ``*_detects_*`` tests run it on a small
made-up package holding the violation it looks for: a checker that can no longer fail is
caught too. ``test_report_import_depth`` prints the longest import chain (see it with
``pytest tests/test_layers.py -rP`` or ``-s``).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "dgtorch"
HARNESS = ("tasks", "benchmarks", "studies", "train")  # the harness, never imported by the library
# What each top-level package of the harness may import (besides itself): the layers point
# one way, train.py -> studies, benchmarks -> tasks -> dgtorch.
LAYERS = {"tasks": ("dgtorch",), "benchmarks": ("dgtorch", "tasks"), "studies": ("dgtorch", "tasks")}
NATIVE = "dgtorch.native"
NATIVE_IMPORTERS = ("dgtorch.kernels",)  # besides the modules of dgtorch.native itself
OWN_NAMES = ("self", "cls")

# (module, attribute) pairs allowed to read another object's private attribute, each with
# why it is legitimate. Keep it empty unless there is no public way to do the same.
PRIVATE_ACCESS_ALLOWED: dict[tuple[str, str], str] = {}


# --------------------------------------------------------------------------- scanning
@dataclass(frozen=True)
class Import:
    """One imported name: ``target`` (dotted, absolute) at ``line`` of module ``source``.

    ``in_function``: inside a function body (runs when called, not at import);
    ``type_only``: under ``if TYPE_CHECKING:`` (never runs); ``implied``: a package the
    import runs on the way to the module it names (``a.b`` for ``import a.b.c``)."""

    source: str
    target: str
    line: int
    in_function: bool
    type_only: bool
    implied: bool = False


def module_names(root: Path, package: str = PACKAGE) -> dict[str, Path]:
    """Every module of ``package`` under ``root`` -> its file (``__init__.py`` for a package)."""
    names = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


class _ImportCollector(ast.NodeVisitor):
    """Collects a module's imports, resolving relative ones, with their context."""

    def __init__(self, module: str, is_package: bool):
        self.module = module
        self.package = module if is_package else module.rpartition(".")[0]
        self.imports: list[tuple[str, list[str], int, bool, bool]] = []  # base, names, line, ctx
        self.function_depth = 0
        self.type_checking_depth = 0

    def _context(self) -> tuple[bool, bool]:
        return self.function_depth > 0, self.type_checking_depth > 0

    def visit_FunctionDef(self, node):  # noqa: N802 (ast's naming)
        self.function_depth += 1
        self.generic_visit(node)
        self.function_depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_If(self, node):  # noqa: N802
        if _is_type_checking(node.test):
            self.type_checking_depth += 1
            for child in node.body:
                self.visit(child)
            self.type_checking_depth -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def visit_Import(self, node):  # noqa: N802
        for alias in node.names:
            self.imports.append((alias.name, [], node.lineno, *self._context()))

    def visit_ImportFrom(self, node):  # noqa: N802
        base = node.module or ""
        if node.level:
            anchor = self.package.split(".")
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join(anchor + ([base] if base else []))
        self.imports.append((base, [a.name for a in node.names], node.lineno, *self._context()))


def _enclosing_packages(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def scan_imports(root: Path, package: str = PACKAGE) -> list[Import]:
    """Every import of every module of ``package``, module- and function-level alike.

    ``from P import x`` names the module ``P.x`` when it exists (``from dgtorch import
    native``), else ``P``; importing ``a.b.c`` also runs the packages ``a.b`` that do not
    enclose the importer, so they are listed as imported too."""
    modules = module_names(root, package)
    found = []
    for module, path in modules.items():
        collector = _ImportCollector(module, path.name == "__init__.py")
        collector.visit(ast.parse(path.read_text(), str(path)))
        for base, names, line, in_function, type_only in collector.imports:
            targets = [f"{base}.{n}" if f"{base}.{n}" in modules else base for n in names] or [base]
            own = set(_enclosing_packages(module)) | {module}
            for target in dict.fromkeys(targets):
                found.append(Import(module, target, line, in_function, type_only))
                found.extend(Import(module, name, line, in_function, type_only, implied=True)
                             for name in _enclosing_packages(target) if name not in own)
    return found


def _where(root: Path, module: str, line: int, package: str = PACKAGE) -> str:
    return f"{module_names(root, package)[module].relative_to(root)}:{line}"


# ------------------------------------------------------------------------- checks
def harness_imports(root: Path, package: str = PACKAGE) -> list[str]:
    """``file:line imports name`` for every import of the harness by the library."""
    return [f"{_where(root, i.source, i.line, package)} imports {i.target}" for i in scan_imports(root, package)
            if i.target.split(".")[0] in HARNESS and not i.implied]


def import_graph(root: Path, package: str = PACKAGE, function_level: bool = True) -> dict[str, dict[str, int]]:
    """``graph[a][b]``: the first line where module ``a`` imports module ``b`` of ``package``
    (type-only imports left out; function-level ones unless ``function_level=False``)."""
    modules = module_names(root, package)
    graph: dict[str, dict[str, int]] = {m: {} for m in modules}
    for i in scan_imports(root, package):
        if i.target in modules and i.target != i.source and not i.type_only and (function_level or not i.in_function):
            graph[i.source].setdefault(i.target, i.line)
    return graph


def strongly_connected(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of ``graph`` (Tarjan), in reverse topological order."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node):  # recursion depth <= number of modules: a few dozen
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def _cycle_in(component: list[str], graph: dict[str, dict[str, int]]) -> list[str]:
    """One cycle through the first module of a strongly connected ``component``
    (breadth-first, so the shortest), closed: first == last."""
    start, members = component[0], set(component)
    parents = {start: None}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for nxt in sorted(graph[node]):
                if nxt == start:
                    path = [node]
                    while parents[path[-1]] is not None:
                        path.append(parents[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, node, start]
                if nxt in members and nxt not in parents:
                    parents[nxt] = node
                    following.append(nxt)
        frontier = following
    raise AssertionError(f"{component} is not a cycle")


def import_cycles(root: Path, package: str = PACKAGE) -> list[str]:
    """One line per import cycle: ``a (file:line) -> b (file:line) -> ... -> a``, each
    arrow's location being the import that makes it."""
    graph = import_graph(root, package)
    lines = []
    for component in strongly_connected(graph):
        if len(component) < 2:
            continue
        cycle = _cycle_in(component, graph)
        steps = [f"{a} ({_where(root, a, graph[a][b], package)})" for a, b in zip(cycle, cycle[1:])]
        among = f"{len(component)} modules" + (f": {', '.join(component)}" if len(component) > len(cycle) - 1 else "")
        lines.append(" -> ".join([*steps, cycle[-1]]) + f"   [cycle among {among}]")
    return sorted(lines)


def native_imports(root: Path, package: str = PACKAGE) -> list[str]:
    """``file:line imports name`` for every import of ``dgtorch.native`` from outside the seam."""
    offenders = []
    for i in scan_imports(root, package):
        inside = i.source == NATIVE or i.source.startswith(NATIVE + ".") or i.source in NATIVE_IMPORTERS
        if (i.target == NATIVE or i.target.startswith(NATIVE + ".")) and not inside and not i.implied:
            offenders.append(f"{_where(root, i.source, i.line, package)} imports {i.target}")
    return sorted(set(offenders))


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _is_own(value: ast.expr) -> bool:
    """``self``/``cls``, ``super()`` or ``type(self)``: the object's own attributes."""
    if isinstance(value, ast.Name):
        return value.id in OWN_NAMES
    if isinstance(value, ast.Call) and isinstance(value.func, ast.Name):
        if value.func.id == "super":
            return True
        return value.func.id == "type" and len(value.args) == 1 and _is_own(value.args[0])
    return False


def private_reads(root: Path, package: str = PACKAGE,
                  allowed: dict[tuple[str, str], str] | None = None) -> list[str]:
    """``file:line: expr._name`` for every read of another object's private attribute,
    as ``x._name`` or ``getattr/setattr/hasattr(x, "_name")``; ``allowed`` (module,
    attribute) pairs are let through."""
    allowed = PRIVATE_ACCESS_ALLOWED if allowed is None else allowed
    offenders = []
    for module, path in module_names(root, package).items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute):
                value, attr = node.value, node.attr
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                  and node.func.id in ("getattr", "setattr", "hasattr") and len(node.args) >= 2
                  and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str)):
                value, attr = node.args[0], node.args[1].value
            else:
                continue
            if _is_private(attr) and not _is_own(value) and (module, attr) not in allowed:
                offenders.append(f"{path.relative_to(root)}:{node.lineno}: {ast.unparse(value)}.{attr}")
    return sorted(offenders, key=lambda o: (o.split(":")[0], int(o.split(":")[1])))


def longest_import_chain(root: Path = ROOT, package: str = PACKAGE) -> list[str]:
    """The longest chain of module-level imports ``a -> b -> ...`` among ``package``'s modules
    (what ``import a`` runs, deepest first); a cycle counts as one link, named ``{a|b}``."""
    graph = import_graph(root, package, function_level=False)
    components = strongly_connected(graph)  # reverse topological: imports come first
    label = {m: "{" + "|".join(c) + "}" if len(c) > 1 else c[0] for c in components for m in c}
    chain: dict[str, list[str]] = {}
    for component in components:
        best: list[str] = []
        for member in component:
            for nxt in graph[member]:
                if label[nxt] != label[member] and len(chain[label[nxt]]) > len(best):
                    best = chain[label[nxt]]
        chain[label[component[0]]] = [label[component[0]], *best]
    return max(chain.values(), key=len)


# --------------------------------------------------------------- the library's checks
def test_library_does_not_import_the_harness():
    offenders = harness_imports(ROOT)
    assert not offenders, "dgtorch must not import the harness (tasks/, train.py):\n  " + "\n  ".join(offenders)


def test_import_dgtorch_loads_no_harness_module():
    code = ("import sys, dgtorch; print(sorted(m for m in sys.modules "
            f"if m.split('.')[0] in {HARNESS!r}))")
    # From the repository root, where the harness is importable: the worst case.
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, f"`import dgtorch` failed:\n{out.stderr}"
    assert out.stdout.strip() == "[]", f"`import dgtorch` imported harness modules: {out.stdout.strip()}"


def test_import_graph_has_no_cycle():
    cycles = import_cycles(ROOT)
    assert not cycles, "import cycles among dgtorch modules (function-level imports count):\n  " + "\n  ".join(cycles)


def test_only_the_kernel_seam_imports_native():
    offenders = native_imports(ROOT)
    assert not offenders, (f"only {', '.join(NATIVE_IMPORTERS)} and {NATIVE}.* may import {NATIVE}:\n  "
                           + "\n  ".join(offenders))


def test_no_module_reads_another_objects_private_attributes():
    offenders = private_reads(ROOT)
    assert not offenders, (f"{len(offenders)} reads of another object's private attribute "
                           "(use a documented attribute instead):\n  " + "\n  ".join(offenders))


def test_interfaces_import_no_dgtorch_module_at_run_time():
    # Every module may type its signatures with dgtorch.interfaces: it must stay a leaf.
    runtime = [f"{_where(ROOT, i.source, i.line)} imports {i.target}" for i in scan_imports(ROOT)
               if i.source == "dgtorch.interfaces" and i.target.split(".")[0] == PACKAGE and not i.type_only]
    assert not runtime, "dgtorch.interfaces may import dgtorch modules only under TYPE_CHECKING:\n  " + \
        "\n  ".join(runtime)


@pytest.mark.parametrize("package", list(LAYERS))
def test_harness_import_graph_has_no_cycle(package):
    cycles = import_cycles(ROOT, package)
    assert not cycles, f"import cycles among {package}/ modules (function-level imports count):\n  " + \
        "\n  ".join(cycles)


def layer_violations(root: Path, package: str) -> list[str]:
    """``file:line imports name`` for every import by ``package`` of a first-party top-level
    package that ``LAYERS`` does not allow it."""
    allowed = (package, *LAYERS[package])
    first_party = (PACKAGE, *HARNESS)
    return [f"{_where(root, i.source, i.line, package)} imports {i.target}" for i in scan_imports(root, package)
            if i.target.split(".")[0] in first_party and i.target.split(".")[0] not in allowed and not i.implied]


@pytest.mark.parametrize("package", list(LAYERS))
def test_harness_layers_point_one_way(package):
    offenders = layer_violations(ROOT, package)
    assert not offenders, (f"{package}/ may import only {', '.join(LAYERS[package])}:\n  " + "\n  ".join(offenders))


def test_layer_check_detects_a_study_imported_by_a_task(tmp_path):
    root = _package(tmp_path, {"tasks/__init__.py": "", "tasks/a.py": "def f():\n    from studies.s import x\n",
                               "studies/__init__.py": "", "studies/s.py": "x = 1\n"})
    assert layer_violations(root, "tasks") == ["tasks/a.py:2 imports studies.s"]
    assert layer_violations(root, "studies") == []


def test_report_import_depth():
    chain = longest_import_chain()
    print(f"longest module-level import chain among dgtorch modules ({len(chain)} modules): "
          + " -> ".join(chain))
    assert chain


# ------------------------------------------------------------ the checks can fail
def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    """A made-up ``dgtorch`` package under ``tmp_path`` with ``files`` (path -> source)."""
    for name, source in {"dgtorch/__init__.py": "", **files}.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(source)
    return tmp_path


def test_harness_check_detects_a_function_level_import(tmp_path):
    root = _package(tmp_path, {"dgtorch/a.py": "import torch\n\ndef f():\n    from tasks.arm import ArmTask\n",
                               "dgtorch/b.py": "if True:\n    import train\n"})
    assert harness_imports(root) == ["dgtorch/a.py:4 imports tasks.arm", "dgtorch/b.py:2 imports train"]


def test_cycle_check_detects_cycles_through_functions_and_packages(tmp_path):
    root = _package(tmp_path, {
        "dgtorch/a.py": "from dgtorch import b\n",
        "dgtorch/b.py": "def f():\n    from . import a\n",  # relative, function-level
        "dgtorch/sub/__init__.py": "from dgtorch.sub.x import y\n",
        "dgtorch/sub/x.py": "from dgtorch.c import z\ny = 1\n",
        "dgtorch/sub/y.py": "",
        # importing dgtorch.sub.y runs dgtorch/sub/__init__.py first: c -> sub -> sub.x -> c
        "dgtorch/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from dgtorch import a\n"
                        "z = 1\ndef g():\n    import dgtorch.sub.y\n",
    })
    assert import_cycles(root) == [
        "dgtorch.a (dgtorch/a.py:1) -> dgtorch.b (dgtorch/b.py:2) -> dgtorch.a   [cycle among 2 modules]",
        "dgtorch.c (dgtorch/c.py:6) -> dgtorch.sub (dgtorch/sub/__init__.py:1) -> dgtorch.sub.x "
        "(dgtorch/sub/x.py:1) -> dgtorch.c   [cycle among 3 modules]"]


def test_type_only_imports_make_no_cycle(tmp_path):
    root = _package(tmp_path, {"dgtorch/a.py": "import dgtorch.b\n",
                               "dgtorch/b.py": "import typing\nif typing.TYPE_CHECKING:\n    import dgtorch.a\n"})
    assert import_cycles(root) == []
    assert longest_import_chain(root) == ["dgtorch.a", "dgtorch.b"]


def test_native_check_detects_imports_outside_the_seam(tmp_path):
    root = _package(tmp_path, {
        "dgtorch/native/__init__.py": "from dgtorch.native.loader import library\n",
        "dgtorch/native/loader.py": "def library():\n    return None\n",
        "dgtorch/kernels.py": "from dgtorch import native\n",
        "dgtorch/noise.py": "def f():\n    from dgtorch.native import loader\n",
        "dgtorch/grids.py": "from dgtorch import native as kernels\n",
    })
    assert native_imports(root) == ["dgtorch/grids.py:1 imports dgtorch.native",
                                    "dgtorch/noise.py:2 imports dgtorch.native.loader"]


def test_private_check_reports_every_offender(tmp_path):
    root = _package(tmp_path, {"dgtorch/a.py": (
        "class A:\n"
        "    def f(self, other):\n"
        "        self._x = other._y\n"  # line 3: other._y
        "        super()._g(); type(self)._h; cls = self; cls._i\n"
        "        return getattr(other, '_z'), other.__class__, self.store._fitness\n"  # line 5: two
    )})
    assert private_reads(root) == ["dgtorch/a.py:3: other._y", "dgtorch/a.py:5: other._z",
                                   "dgtorch/a.py:5: self.store._fitness"]
    assert private_reads(root, allowed={("dgtorch.a", "_y"): "test", ("dgtorch.a", "_z"): "test",
                                        ("dgtorch.a", "_fitness"): "test"}) == []
