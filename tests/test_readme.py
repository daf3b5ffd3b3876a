"""The README's promises: its library example runs, and CI runs its test command."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_library_example_runs(capsys):
    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})
    filled, mean_best = capsys.readouterr().out.split()
    assert int(filled) > 10 and float(mean_best) <= 0


def test_ci_runs_the_readme_test_command():
    commands = re.search(r"```bash\n(.*?)```", README, re.S).group(1).strip().splitlines()
    assert len(commands) == 2 and commands[0].endswith("python train.py")
    assert commands[1] in (ROOT / ".ci" / "run").read_text()


def _layout_names() -> list[str]:
    table = README.split("## Layout\n", 1)[1].split("\n## ", 1)[0]
    return [name for row in table.splitlines() if row.startswith("| `")
            for name in re.findall(r"`([\w./]+)`", row.split("|")[1])]


def test_layout_table_matches_the_tree():
    names = _layout_names()
    for name in names:  # every path the table names exists (bare names are dgtorch modules)
        path = ROOT / name if "/" in name or (ROOT / name).is_file() else ROOT / "dgtorch" / name
        assert path.exists(), f"README layout names {name}, which does not exist"
    listed = {name if "/" in name or (ROOT / name).is_file() else f"dgtorch/{name}" for name in names}
    modules = [f"dgtorch/{p.name}" for p in (ROOT / "dgtorch").glob("*.py") if p.name != "__init__.py"]
    packages = [f"dgtorch/{p.name}/" for p in (ROOT / "dgtorch").iterdir() if (p / "__init__.py").exists()]
    missing = sorted(set(modules + packages) - listed)
    assert not missing, f"README layout table does not list {missing}"


def _module_commands() -> dict[str, str]:
    """Every ``python -m MODULE`` the README, the docs and the scripts' docstrings name,
    with a file that names it."""
    found = {}
    sources = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md")),
               *sorted((ROOT / "benchmarks").glob("*.py")), *sorted((ROOT / "studies").glob("**/*.py")),
               *sorted((ROOT / "studies").glob("*/results*/**/*.md"))]
    for path in sources:
        for module in re.findall(r"python3? -m ([\w.]+)", path.read_text()):
            found.setdefault(module, str(path.relative_to(ROOT)))
    return found


def test_every_module_command_names_a_module_that_exists():
    import importlib.util

    commands = _module_commands()
    assert "benchmarks.bench" in commands and "studies.beyond.beyond" in commands
    external = {"pytest", "pip", "mkdocs", "tensorboard", "venv", "ray"}
    missing = {module: where for module, where in commands.items()
               if module.split(".")[0] not in external and importlib.util.find_spec(module) is None}
    assert not missing, f"commands name modules that do not exist: {missing}"
