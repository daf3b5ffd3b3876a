"""Every variant of the paper's comparison runs from train.py on every task, with metrics."""

import json

import pytest

import train
from dgtorch.variants import VARIANT_NAMES

ALGOS = [a.replace("naive-N", "naive-5") for a in VARIANT_NAMES]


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
