"""The reproduce command end to end at a tiny budget: runs, skipping, resuming, figures,
table and the claims report."""

import json
from dataclasses import replace

import pytest

from dgtorch.experiment import Experiment
from dgtorch.variants import PAPER_VARIANTS
from studies.reproduction.report import claim_checks, describe_leads, leads
from studies.reproduction.reproduce import PROTOCOLS, collect, merge_parts, reproduce, sweep_runs
from tasks import task_from_config

TINY = {"evals": 1200, "replications": 2, "metrics_every": 600, "n_repeat": 3}


def test_reproduce_runs_skips_resumes_and_reports(tmp_path, capsys):
    root, results = tmp_path / "runs", tmp_path / "results"
    # an interrupted run of one variant: the command must resume it, not start over
    config = replace(PROTOCOLS["rastrigin"], **TINY).config("map-elites")
    partial = Experiment(config, task_from_config(config["task"]), root / "rastrigin" / "map-elites")
    assert partial.run(progress=False, stop_after_evals=600)["status"] == "stopped"

    assert reproduce(["rastrigin"], TINY, quiet=True, root=root, results=results) == 0
    for variant in PAPER_VARIANTS:
        summary = json.loads((root / "rastrigin" / variant / "summary.json").read_text())
        assert summary["status"] == "finished" and min(summary["evaluations"]) >= 1200, variant
        for name in ("metrics.json", "config.json", "summary.json", "containers.npz"):
            assert (results / "rastrigin" / variant / name).exists(), (variant, name)
    resumed = json.loads((root / "rastrigin" / "map-elites" / "metrics.json").read_text())
    assert sorted(map(int, resumed["points"])) == [600, 1200]  # the point before the stop was kept
    for figure in ("figure3.png", "containers_rastrigin.png"):
        assert (results / figure).stat().st_size > 10_000, figure
    report = (results / "results.md").read_text()
    assert "## Final values" in report and "## The paper's claims, checked" in report
    assert report.count("| rastrigin |") == 7  # the seven claims, one row each
    assert "p exact" in report and "normal" in report and "deep-grid" in report
    capsys.readouterr()

    # a second call skips every finished run, and --report-only redraws from the results alone
    assert reproduce(["rastrigin"], TINY, quiet=True, root=root, results=results) == 0
    assert capsys.readouterr().err.count("finished earlier, skipped") == len(PAPER_VARIANTS)
    (results / "results.md").unlink()
    assert reproduce(["rastrigin"], TINY, report_only=True, root=tmp_path / "none", results=results) == 0
    assert (results / "results.md").read_text() == report


def test_reach_and_claims_on_hand_made_runs():
    def run(curve, finals=None, coverage=0.5):
        points = {step: {"correct_bd": [v, v], "corrected_size": [v, v], "corrected_quality": [v, v],
                         "coverage": [coverage, coverage]} for step, v in curve.items()}
        return {"points": points, "num_cells": 100, "folder": "."}

    fast, slow = run({1: 10, 2: 95, 3: 100}), run({1: 10, 2: 50, 3: 98})
    assert leads(fast, slow, "correct_bd", ("a", "b")) == [(1, "tie"), (2, "a"), (3, "a")]
    late = run({1: 10, 2: 40, 3: 99, 4: 99})
    assert describe_leads(leads(late, run({1: 9, 2: 50, 3: 98, 4: 99}), "correct_bd", ("a", "b"))) == \
        "a 1, b 2, a 3, tie 4"
    checks = {claim: holds for claim, _, holds in claim_checks("toy", {"adaptive-drift": fast, "naive-50": slow})}
    similar = next(k for k in checks if k.startswith("Adaptive-drift and naive-50"))
    faster = next(k for k in checks if k.startswith("Adaptive-drift reaches"))
    assert checks[similar] is True and checks[faster] is True
    checks = {claim: holds for claim, _, holds in claim_checks("toy", {"adaptive-drift": slow, "naive-50": fast})}
    assert checks[faster] is False
    # MAP-Elites with 10 of its 50 filled cells correct: 20 %, not fewer
    me = run({1: 10}, coverage=0.5)
    checks = {claim: holds for claim, _, holds in claim_checks("toy", {"map-elites": me})}
    placed = next(k for k in checks if k.startswith("MAP-Elites: fewer than 20 % of its elites"))
    assert checks[placed] is False


@pytest.mark.parametrize("task", sorted(PROTOCOLS))
def test_each_protocol_builds_a_valid_config(task):
    for variant in PAPER_VARIANTS:
        config = PROTOCOLS[task].config(variant)
        assert config["algo"] == variant and config["n_repeat"] == 50 and config["seed"] == 0


def test_container_figure_nests_a_grid_of_more_dimensions(tmp_path):
    import numpy as np

    from dgtorch.grids import CartesianGrid
    from studies.reproduction.report import _image, container_figure

    grid = CartesianGrid((3, 4, 2, 5))
    values = np.arange(grid.num_cells, dtype=np.float32) / grid.num_cells
    image = _image(grid, values)
    assert image.shape == (12, 10)
    # cell (a, b, c, e): row a*4 + b from the bottom, column c*5 + e
    assert image[-1 - (2 * 4 + 1), 1 * 5 + 3] == values[((2 * 4 + 1) * 2 + 1) * 5 + 3]
    folder = tmp_path / "deep-grid"
    folder.mkdir()
    np.savez_compressed(folder / "containers.npz", grid=json.dumps(grid.config()),
                        reevaluated=values, corrected=values, best=values)
    path = container_figure("toy", {"deep-grid": {"folder": str(folder)}}, tmp_path / "c.png")
    assert path is not None and path.stat().st_size > 5_000


def test_replication_batches_run_as_parts_and_merge_per_variant(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "results"
    tiny = {**TINY, "replications": 3, "replication_batch": 2}
    protocol = replace(PROTOCOLS["rastrigin"], **tiny)
    assert protocol.parts() == [2, 1]
    runs = sweep_runs(protocol, root)
    assert [run.name for run in runs[:2]] == ["rastrigin/noise-free/part-0", "rastrigin/noise-free/part-1"]
    assert [(run.config["replications"], run.config["seed"]) for run in runs[:2]] == [(2, 0), (1, 1)]
    assert reproduce(["rastrigin"], tiny, quiet=True, root=root, results=results) == 0
    for variant in PAPER_VARIANTS:
        merged = json.loads((results / "rastrigin" / variant / "metrics.json").read_text())
        parts = [json.loads((root / "rastrigin" / variant / f"part-{k}" / "metrics.json").read_text())
                 for k in (0, 1)]
        assert merged["replications"] == 3 and list(merged["points"]) == ["600", "1200"]
        for step, values in merged["points"].items():
            for key, merged_values in values.items():
                assert merged_values == parts[0]["points"][step][key] + parts[1]["points"][step][key], key
        config = json.loads((results / "rastrigin" / variant / "config.json").read_text())
        assert config["seeds"] == [0, 1] and config["replications"] == 3
    assert "| 3 |" in (results / "results.md").read_text()  # three replications in each row


def test_hexapod_reproduction_under_another_contact_model_has_its_own_folders(tmp_path, monkeypatch):
    import train
    from studies.reproduction.reproduce import RESULTS, RUNS, contact_model_setup

    overrides, root, results = contact_model_setup("coulomb")
    assert (str(root), str(results)) == ("runs/reproduction-coulomb", "studies/reproduction/results-coulomb")
    config = replace(PROTOCOLS["hexapod"], **overrides).config("deep-grid")
    assert config["task"] == {"name": "hexapod", "backend": "native", "contact": "coulomb"}
    assert PROTOCOLS["hexapod"].config("deep-grid")["task"]["contact"] == "dart-pivoting"
    assert contact_model_setup("dart-pivoting")[1:] == (RUNS, RESULTS)  # the default model: the protocol's own
    with pytest.raises(ValueError, match="unknown contact model"):
        contact_model_setup("bullet")
    monkeypatch.chdir(tmp_path)   # the folders are relative: nothing is written into the repository
    assert train.main(["--reproduce", "hexapod", "--hexapod-contact", "coulomb", "--report-only"]) == 0
    assert (tmp_path / "studies" / "reproduction" / "results-coulomb" / "results.md").exists()
    assert not (tmp_path / "studies" / "reproduction" / "results").exists()
    assert train.main(["--reproduce", "arm", "--hexapod-contact", "coulomb", "--report-only"]) == 2


def test_reproduce_refuses_the_flags_its_protocol_would_ignore(capsys):
    import train

    assert train.main(["--reproduce", "hexapod", "--hexapod-backend", "torch", "--batch-size", "10",
                       "--report-only"]) == 2
    error = capsys.readouterr().err
    assert "would ignore --batch-size, --hexapod-backend" in error and "--n-repeat" in error
    for flags in (["--seed", "3"], ["--workers", "1"], ["--logdir", "elsewhere"], ["--task", "arm"]):
        assert train.main(["--reproduce", "arm", "--report-only", *flags]) == 2, flags
        assert flags[0] in capsys.readouterr().err
    args = train.parser().parse_args(["--reproduce", "hexapod", "--evals", "1e3", "--replications", "2",
                                      "--metrics-every", "500", "--n-repeat", "3", "--hexapod-contact", "dart"])
    assert train.reproduce_flag_error(args) is None


def test_collect_never_merges_a_subset_of_a_variants_parts(tmp_path):
    """Finished parts 2 and 3 alone (0 and 1 elsewhere) must not replace the results."""
    root, results = tmp_path / "runs", tmp_path / "results"
    for k in (2, 3):
        part = root / "hexapod" / "deep-grid" / f"part-{k}"
        part.mkdir(parents=True)
        (part / "summary.json").write_text(json.dumps({"status": "finished", "evaluations": [1]}))
        (part / "metrics.json").write_text(json.dumps({"replications": 1, "points": {"1": {"correct_bd": [k]}}}))
        (part / "config.json").write_text(json.dumps({"seed": k}))
    committed = results / "hexapod" / "deep-grid" / "metrics.json"
    committed.parent.mkdir(parents=True)
    committed.write_text("the committed results")
    for parts in (2, 4):
        collect("hexapod", root, results, ("deep-grid",), parts=parts)
        assert committed.read_text() == "the committed results"


def test_more_parts_join_results_already_merged(tmp_path):
    """Six merged replications (seeds 0, 1) and two new parts (seeds 2, 3) become ten, in
    the merged folder itself."""
    def part(folder, seeds, replications, value, parts=None):
        folder.mkdir(parents=True)
        config = {"seed": seeds[0], "replications": replications, **({"seeds": seeds, "replication_batch": 3}
                                                                      if parts else {})}
        (folder / "config.json").write_text(json.dumps(config))
        (folder / "metrics.json").write_text(json.dumps({"replications": replications,
                                                         "points": {"1": {"correct_bd": [value] * replications}}}))
        (folder / "summary.json").write_text(json.dumps({"status": "finished", "evaluations": [1] * replications,
                                                         "search_seconds": 1.0, **({"parts": parts} if parts else {})}))
        return folder

    merged = part(tmp_path / "deep-grid", [0, 1], 6, 1.0, parts=2)
    (merged / "containers.npz").write_bytes(b"panels")
    news = [part(tmp_path / "deep-grid" / "part-2", [2], 3, 2.0), part(tmp_path / "deep-grid" / "part-3", [3], 1, 3.0)]
    merge_parts([merged, *news], merged)
    config = json.loads((merged / "config.json").read_text())
    assert config["seeds"] == [0, 1, 2, 3] and config["replications"] == 10 and config["replication_batch"] == 3
    metrics = json.loads((merged / "metrics.json").read_text())
    assert metrics["points"]["1"]["correct_bd"] == [1.0] * 6 + [2.0] * 3 + [3.0]
    summary = json.loads((merged / "summary.json").read_text())
    assert summary["parts"] == 4 and summary["search_seconds"] == 3.0 and len(summary["evaluations"]) == 10
    assert (merged / "containers.npz").read_bytes() == b"panels"
