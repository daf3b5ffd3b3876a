"""Every variant (the paper's and those beyond it) runs from train.py on every task, with metrics."""

import json

import pytest

import train
from dgtorch.variants import VARIANT_NAMES

ALGOS = [a.replace("naive-N", "naive-5").replace("-sampling-N", "-sampling").replace("me-ls-N", "me-ls-4")
         for a in VARIANT_NAMES]


@pytest.mark.parametrize("task", ["rastrigin", "arm"])
@pytest.mark.parametrize("algo", ALGOS)
def test_variant_runs_with_metrics(tmp_path, task, algo):
    logdir = tmp_path / f"{task}-{algo}"
    assert train.main(["--task", task, "--algo", algo, "--evals", "1500", "--batch-size", "50",
                       "--metrics-every", "750", "--n-repeat", "3", "--logdir", str(logdir), "--quiet"]) == 0
    summary = json.loads((logdir / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["evaluations"][0] >= 1500
    assert summary["metric_step"] == 1500
    for metric in ("correct_bd", "corrected_size", "corrected_quality"):
        assert summary["median"][metric] is not None
    assert summary["median"]["corrected_size"] > 0


def test_algo_all_runs_the_paper_comparison(tmp_path, capsys):
    base = tmp_path / "compare"
    assert train.main(["--algo", "all", "--evals", "600", "--batch-size", "50", "--replications", "2",
                       "--metrics-every", "300", "--n-repeat", "2", "--logdir", str(base), "--quiet"]) == 0
    table = capsys.readouterr().out
    for algo in train.PAPER_VARIANTS:
        assert algo in table and (base / algo / "metrics.json").exists()
    assert "rank-sum" in table and (base / "comparison.png").stat().st_size > 10_000


def test_report_reads_runs_and_tests_them(tmp_path, capsys):
    from dgtorch import report

    for algo, seed in (("deep-grid", 1), ("map-elites", 2)):
        assert train.main(["--algo", algo, "--evals", "800", "--batch-size", "50", "--replications", "4",
                           "--n-repeat", "2", "--seed", str(seed), "--logdir", str(tmp_path / algo),
                           "--quiet"]) == 0
    capsys.readouterr()
    assert report.main([str(tmp_path / "deep-grid"), str(tmp_path / "map-elites"),
                        "--plot", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "p=" in out and (tmp_path / "c.png").exists()
    run = report.load_run(tmp_path / "map-elites")
    assert sorted(run["points"])[-1] == 800 and len(report.final_values(run, "correct_bd")) == 4


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("flag", [None, "roulette", "elite", "uniform"])
def test_selector_flag_reaches_the_loop(tmp_path, algo, flag):
    from dgtorch.containers import container_class
    from dgtorch.selection import SELECTORS
    from dgtorch.variants import variant_spec

    argv = ["--algo", algo] + ([] if flag is None else ["--selector", flag])
    settings = train.settings_from_args(train.parser().parse_args(argv))
    experiment = train.new_experiment(settings, tmp_path / "run")
    expected = flag or container_class(variant_spec(algo).container).paper_selector
    assert type(experiment.loop.selector) is SELECTORS.get(expected)
    assert experiment.config["selector"] == flag  # the config keeps what was asked (None: the variant's)
