"""The reproduction's headline numbers, recomputed from the committed metrics.json files:
results.md is what the report code writes from them, and every median and p-value that
docs/paper_reproduction.md (the README's reproduction, in full) quotes is the table's.
Nothing is rerun; a number that drifts fails here."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from dgtorch.report import PAPER_METRICS, final_values
from studies.reproduction.report import format_value, rank_sum_ps, report_text
from studies.reproduction.reproduce import PROTOCOLS, RESULTS, load_results

ROOT = Path(__file__).resolve().parents[1]
PAPER = {task: (p.paper_evals, p.paper_replications) for task, p in PROTOCOLS.items()}
VARIANT = r"(noise-free|map-elites|naive-50|adaptive-drift|adaptive|deep-grid)"


def results(folder: Path) -> dict[str, dict]:
    return {task: load_results(task, folder) for task in PROTOCOLS}


@pytest.mark.parametrize("name", ["results", "results-coulomb"])
def test_results_md_is_what_the_committed_runs_give(name, monkeypatch):
    monkeypatch.chdir(ROOT)  # load_results reads relative folders, as the report does
    folder = ROOT / "studies" / "reproduction" / name
    notes = "adaptive_vs_reference.md" if name == "results" else "../results/adaptive_vs_reference.md"
    assert (folder / "results.md").read_text() == report_text(results(folder.relative_to(ROOT)), notes, PAPER)


def reproduction_paragraph(start: str) -> str:
    text = (ROOT / "docs" / "paper_reproduction.md").read_text()
    begin = text.index(start)
    return text[begin:text.index("\n\n", begin)]


@pytest.mark.parametrize("task, start", [("rastrigin", "**Rastrigin at the full protocol**"),
                                         ("arm", "**The arm at 2e7 x 10**"),
                                         ("hexapod", "**The hexapod at 5e5 x 10**")])
def test_quoted_medians_and_p_values_are_the_tables(task, start, monkeypatch):
    monkeypatch.chdir(ROOT)
    runs = load_results(task, RESULTS)
    paragraph = " ".join(reproduction_paragraph(start).split())
    quoted = re.findall(VARIANT + r" (\d+) / (\d+) / (\d+)", paragraph)
    assert {variant for variant, *_ in quoted} == set(runs)
    for variant, *values in quoted:
        medians = [format_value(float(np.median(final_values(runs[variant], m)))) for m in PAPER_METRICS]
        assert values == medians, (task, variant)
    # "every p against Deep-Grid is X exact and Y with the paper's test": each of every comparison
    exact, normal = re.search(r"every p against Deep-Grid is ([\d.e-]+) exact and ([\d.e-]+) with the paper's test",
                              paragraph).groups()
    ps = [rank_sum_ps(runs[v], runs["deep-grid"], m) for v in runs if v != "deep-grid" for m in PAPER_METRICS]
    assert {float(f"{p[0]:.2g}") for p in ps} == {float(exact)}
    assert {float(f"{p[1]:.2g}") for p in ps} == {float(normal)}
