"""The code's shape, kept by CI: modules of the library under 500 lines, no function of the
library or the harness over 80, and at least 95 % of the library's parameters annotated
(``ast``, no import needed). Each check runs on a made-up source too, so that it can fail."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULE_LINES = 500
FUNCTION_LINES = 80
ANNOTATED = 0.95


def long_modules(root: Path, package: str = "dgtorch") -> list[str]:
    return [f"{path.relative_to(root)}: {n} lines" for path in sorted((root / package).rglob("*.py"))
            if (n := len(path.read_text().splitlines())) > MODULE_LINES]


def long_functions(paths: list[Path], root: Path) -> list[str]:
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > FUNCTION_LINES:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name}: {lines} lines")
    return found


def annotated_share(paths: list[Path]) -> tuple[int, int]:
    """(annotated, all) parameters of the functions in ``paths``, ``self``/``cls`` left out."""
    annotated = total = 0
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                args = node.args
                for arg in args.posonlyargs + args.args + args.kwonlyargs + [a for a in (args.vararg, args.kwarg) if a]:
                    if arg.arg not in ("self", "cls"):
                        total += 1
                        annotated += arg.annotation is not None
    return annotated, total


def harness_and_library(root: Path) -> list[Path]:
    packages = ("dgtorch", "tasks", "benchmarks", "studies")
    paths = [path for package in packages for path in sorted((root / package).rglob("*.py"))]
    return paths + ([root / "train.py"] if (root / "train.py").exists() else [])


def test_library_modules_are_under_500_lines():
    offenders = long_modules(ROOT)
    assert not offenders, "modules of dgtorch/ over 500 lines:\n  " + "\n  ".join(offenders)


def test_no_function_is_over_80_lines():
    offenders = long_functions(harness_and_library(ROOT), ROOT)
    assert not offenders, "functions over 80 lines:\n  " + "\n  ".join(offenders)


def test_library_parameters_are_annotated():
    annotated, total = annotated_share(sorted((ROOT / "dgtorch").rglob("*.py")))
    assert annotated >= ANNOTATED * total, f"{annotated} of {total} parameters of dgtorch/ annotated (< 95 %)"


def test_the_checks_can_fail(tmp_path):
    (tmp_path / "dgtorch").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(FUNCTION_LINES))
    (tmp_path / "dgtorch" / "big.py").write_text(f"def f(a, b: int):\n{body}\n" + "\n" * MODULE_LINES)
    assert long_modules(tmp_path) == [f"dgtorch/big.py: {FUNCTION_LINES + 1 + MODULE_LINES} lines"]
    found = long_functions([tmp_path / "dgtorch" / "big.py"], tmp_path)
    assert found == [f"dgtorch/big.py:1 f: {FUNCTION_LINES + 1} lines"]
    assert annotated_share([tmp_path / "dgtorch" / "big.py"]) == (1, 2)
