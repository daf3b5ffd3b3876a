"""The comparison of every method (studies.beyond.beyond) end to end at a tiny budget."""

import json

from studies.beyond.beyond import METHODS, METRICS, compare


def test_every_method_runs_with_both_methodologies_and_is_reported(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "docs"
    tiny = {"evals": 600, "replications": 2, "metrics_every": 300, "n_repeat": 2, "uqd_reevals": 4}
    assert compare(["rastrigin"], tiny, quiet=True, root=root, results=results) == 0
    assert len(METHODS) == 11
    for method in METHODS:
        points = json.loads((results / "rastrigin" / method / "metrics.json").read_text())["points"]
        assert set(METRICS) <= set(points["600"]), method
    report = (results / "results.md").read_text()
    assert all(f"| {method} | 2 |" in report for method in METHODS)
    assert "p exact" in report and "normal" in report and (results / "curves_rastrigin.png").stat().st_size > 10_000
    capsys.readouterr()
    assert compare(["rastrigin"], tiny, quiet=True, root=root, results=results) == 0  # all skipped
    assert capsys.readouterr().err.count("finished earlier, skipped") == len(METHODS)


def test_methods_option_runs_only_those_methods(tmp_path, monkeypatch, capsys):
    from studies.beyond.beyond import main
    monkeypatch.chdir(tmp_path)
    tiny = ["--evals", "300", "--replications", "2", "--metrics-every", "300", "--n-repeat", "2", "--uqd-reevals", "2"]
    assert main(["rastrigin", "--methods", "me-ls", "deep-grid", "--quiet", *tiny]) == 0
    assert sorted(p.name for p in (tmp_path / "runs/beyond/rastrigin").iterdir()) == ["deep-grid", "me-ls"]
    report = (tmp_path / "studies/beyond/results/results.md").read_text()
    assert "| deep-grid | 2 |" in report and "| me-ls | 2 |" in report and "| pas |" not in report
    capsys.readouterr()
