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
