"""The progress line: counts, rate and ETA, also when the last generation overshoots."""

import io
import math
import time

from dgtorch.logging import Progress, format_duration


def test_format_duration():
    assert format_duration(0) == "0:00"
    assert format_duration(75.9) == "1:15"
    assert format_duration(3 * 3600 + 62) == "3:01:02"
    assert format_duration(-5) == "0:00"
    assert format_duration(math.inf) == "?" and format_duration(math.nan) == "?"


def test_progress_line_reports_rate_and_eta():
    stream = io.StringIO()
    bar = Progress(total=1000, label="rastrigin/deep-grid", stream=stream, log_interval=0.0)
    time.sleep(0.01)
    bar.update(500, note="cov 0.5")
    bar.close(1200)  # the last generation overshoots the budget
    first, last = stream.getvalue().splitlines()
    assert "500/1.00k evals" in first and "50.0%" in first and "cov 0.5" in first
    assert "ETA ?" not in first and "ETA -" not in first
    assert "1.20k/1.00k evals" in last and "100.0%" in last and "ETA 0:00" in last


def test_disabled_progress_writes_nothing():
    stream = io.StringIO()
    bar = Progress(total=10, label="x", stream=stream, enabled=False)
    bar.update(5, force=True)
    bar.close(10)
    assert stream.getvalue() == ""


def test_progress_line_shows_the_search_rate_and_the_metric_time_apart():
    stream = io.StringIO()
    bar = Progress(total=10_000, label="x", stream=stream, log_interval=0.0)
    bar.set_clock(search_seconds=4.0, metric_seconds=1.0, count=1000)  # e.g. a resumed run
    bar.set_clock(search_seconds=5.0, metric_seconds=125.0, count=101_000)
    bar.update(101_000)
    line = stream.getvalue()
    assert "search 100.00k evals/s" in line and "metrics 2:05" in line, line
    assert bar.search_rate(101_000) == 100_000.0


def test_experiment_progress_line_reports_the_search_rate(tmp_path, capsys):
    from dgtorch.experiment import Experiment, make_config
    from tasks.rastrigin import RastriginTask

    config = make_config(algo="map-elites", evals=20_000, metrics_every=10_000, n_repeat=5, batch_size=100)
    summary = Experiment(config, RastriginTask(), tmp_path / "run").run(progress=True)
    lines = [line for line in capsys.readouterr().err.splitlines() if "search" in line and "evals/s" in line]
    assert lines, "no progress line with the search rate"
    shown = lines[-1].split("search ")[1].split(" evals/s")[0]
    rate = float(shown.rstrip("kM")) * {"k": 1e3, "M": 1e6}.get(shown[-1], 1.0)
    wall = summary["evaluations"][0] / (summary["search_seconds"] + summary["metric_seconds"])
    assert "metrics" in lines[-1]
    # the search rate, not the rate of search and metrics together
    assert 0.5 < rate / summary["search_evals_per_second"] < 2.0 and rate > wall
