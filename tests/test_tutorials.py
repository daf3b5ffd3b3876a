"""The tutorials run: every ```python block of each docs/tutorials/*.md, in order, in one
namespace per file, from a temporary working directory (so what a tutorial writes, there or
with ``tempfile``, lands in pytest's temporary folder). A tutorial added to the folder is picked up
without touching this file."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("*.md"))
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of each ```python block, ``line`` the 0-based line its code starts on."""
    return [(text.count("\n", 0, match.start(1)), match.group(1)) for match in BLOCK.finditer(text)]


def test_python_blocks_are_found():
    text = "intro\n```python\na = 1\n```\ntext\n```bash\nls\n```\n```python\nb = a + 1\n```\n"
    assert python_blocks(text) == [(2, "a = 1\n"), (9, "b = a + 1\n")]


def test_there_are_tutorials():
    assert len(TUTORIALS) >= 3, [p.name for p in TUTORIALS]


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(path: Path, tmp_path, monkeypatch):
    blocks = python_blocks(path.read_text())
    assert blocks, f"{path.name} has no ```python block"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # tempfile.mkdtemp() lands there too
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace = {"__name__": f"tutorial_{path.stem}"}
    for line, code in blocks:
        # padded with blank lines so that a traceback gives the line in the .md file
        exec(compile("\n" * line + code, str(path), "exec"), namespace)
