"""Short Deep-Grid runs on the hexapod through train.py, with both simulators."""

import json

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train


def run(tmp_path, *extra):
    logdir = tmp_path / "hexapod"
    assert train.main(["--task", "hexapod", "--evals", "120", "--init-size", "40", "--batch-size", "40",
                       "--metrics-every", "80", "--n-repeat", "2", "--logdir", str(logdir), "--quiet", *extra]) == 0
    return logdir, json.loads((logdir / "summary.json").read_text())


def test_the_default_backend_on_a_cpu_is_native_and_says_so(tmp_path, capsys):
    logdir, summary = run(tmp_path)
    assert summary["evaluations"] == [120] and summary["median"]["corrected_size"] > 0
    assert json.loads((logdir / "config.json").read_text())["task"]["backend"] == "native"
    assert "hexapod backend: native (the C step, fastest on a CPU" in capsys.readouterr().err


def test_deep_grid_on_the_torch_hexapod(tmp_path):
    logdir, summary = run(tmp_path, "--hexapod-backend", "torch")
    assert summary["evaluations"] == [120] and summary["median"]["corrected_size"] > 0
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("corrected_quality/median")] == [80, 120]
    assert "container/best" in acc.Tags()["images"]
    assert json.loads((logdir / "config.json").read_text())["task"]["backend"] == "torch"


def test_deep_grid_on_the_dart_hexapod(tmp_path):
    pytest.importorskip("dartpy")
    logdir, summary = run(tmp_path, "--hexapod-backend", "dart", "--workers", "2")
    assert summary["evaluations"] == [120] and summary["median"]["corrected_size"] > 0


def test_torch_hexapod_in_worker_processes(tmp_path):
    logdir, summary = run(tmp_path, "--hexapod-backend", "torch", "--workers", "2")
    assert summary["evaluations"] == [120] and summary["median"]["corrected_size"] > 0
    task = json.loads((logdir / "config.json").read_text())["task"]
    assert task["backend"] == "torch" and task["workers"] == 2


def test_deep_grid_on_the_native_hexapod(tmp_path):
    import os
    import shutil
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler: the native hexapod step cannot be built")
    logdir, summary = run(tmp_path, "--hexapod-backend", "native", "--workers", "2")
    assert summary["evaluations"] == [120] and summary["median"]["corrected_size"] > 0
    task = json.loads((logdir / "config.json").read_text())["task"]
    assert task["backend"] == "native" and task["workers"] == 2
