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
