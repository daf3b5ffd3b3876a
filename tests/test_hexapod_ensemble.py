"""The DART-ensemble scores (studies.hexapod_dart.ensemble): closed forms, their statistics on
synthetic ensembles, and the protocol end to end at a tiny size."""

import json

import numpy as np
import pytest
import torch

from dgtorch.grids import PolarGrid
from studies.hexapod_dart.agreement import cells_within
from studies.hexapod_dart.ensemble import (
    MIN_SPREAD,
    energy_score,
    leave_one_out_z,
    run_ensemble,
    slope,
    spread,
    table,
    transfer,
    wilson_interval,
)


def test_spread_and_energy_score_closed_forms():
    pair = np.array([[[0.0, 0.0], [0.02, 0.0]]])  # two members 2 cm apart
    assert spread(pair)[0] == pytest.approx(0.01)
    assert spread(np.zeros((1, 9, 2)))[0] == MIN_SPREAD
    # |e - y| averages 1 cm (between) or 9 cm (10 cm out); members are 1 cm apart on average.
    assert energy_score(pair, np.array([[0.01, 0.0]]))[0] == pytest.approx(0.01 - 0.005)
    assert energy_score(pair, np.array([[0.10, 0.0]]))[0] == pytest.approx(0.09 - 0.005)
    assert slope(np.arange(5.0), 0.8 * np.arange(5.0) + 3) == pytest.approx(0.8)


def test_an_exchangeable_outcome_is_inside_the_envelope_nine_times_in_ten():
    rng = np.random.default_rng(0)
    n = 4000
    scale = rng.uniform(0.002, 0.05, size=(n, 1, 1))  # every controller its own spread
    centre = rng.uniform(-0.5, 0.5, size=(n, 1, 2))
    draws = centre + scale * rng.standard_normal((n, 10, 2))
    ensemble, outcome = draws[:, :9], draws[:, 9]
    threshold = np.quantile(leave_one_out_z(ensemble), 0.9)
    inside = (leave_one_out_z(ensemble, outcome) <= threshold).mean()
    # 4000 controllers: the share's standard error is ~0.5 % (correlated over members: ~1 %).
    assert abs(inside - 0.9) < 0.03
    shifted = outcome + 3 * scale[:, 0] * np.array([1.0, 0.0])  # three spreads off
    assert (leave_one_out_z(ensemble, shifted) <= threshold).mean() < 0.4


def test_cells_within_widen_around_the_cell():
    grid = PolarGrid()
    d = torch.rand(200, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.8 + 0.1
    assert torch.equal(cells_within(grid, d, 0)[:, 0], grid.index(d))
    one, two = cells_within(grid, d, 1), cells_within(grid, d, 2)
    assert one.shape == (200, 9) and two.shape == (200, 25)
    assert torch.equal(one[:, 4], grid.index(d))  # the middle point is the descriptor itself
    assert all(set(one[i].tolist()) <= set(two[i].tolist()) for i in range(200))


def test_transfer_counts_cells_and_fitness():
    from tasks.hexapod.task import outcome
    pose = np.zeros((3, 7))
    pose[:, 0] = [0.3, -0.2, 0.0]
    pose[:, 1] = [0.1, 0.25, -0.3]
    found = outcome(torch.as_tensor(pose))
    moved = found.descriptors.numpy().copy()
    moved[2] += 0.3  # far away: another cell, more than 2 cells off
    result = transfer(moved, found.fitness.numpy() + np.array([0.0, 0.05, 0.5]), pose)
    assert result["same_or_neighbour_cell"] == pytest.approx(2 / 3)
    assert result["within_2_cells"] == pytest.approx(2 / 3)
    assert result["fitness_within_0.1_rad"] == pytest.approx(2 / 3)


def test_wilson_interval_matches_scipy_and_covers_at_its_level():
    from scipy.stats import binomtest
    for hits, n in ((177, 300), (0, 40), (300, 300), (5, 11)):
        expected = binomtest(hits, n).proportion_ci(0.95, method="wilson")
        low, high = wilson_interval(hits / n, n)
        assert (low, high) == pytest.approx((expected.low, expected.high), abs=1e-4)
    # Coverage at a fixed seed: 2000 samples of 300 trials with p = 0.6; the count outside the
    # interval is Binomial(2000, 0.05) for an exact 95 % interval (within 0.03-0.07 but 1e-4).
    draws = np.random.default_rng(0).binomial(300, 0.6, size=2000) / 300
    outside = sum(not (low <= 0.6 <= high) for low, high in (wilson_interval(d, 300) for d in draws))
    assert 60 <= outside <= 140
    with pytest.raises(ValueError, match="n must be positive"):
        wilson_interval(0.5, 0)


def test_the_protocol_end_to_end_at_a_tiny_size(tmp_path):
    pytest.importorskip("dartpy")
    poses = str(tmp_path / "poses")
    report = run_ensemble(n=2, elites=3, evals=120, workers=0, rows=("DART, start +5e-5 m",),
                          out=str(tmp_path), log=lambda line: None, poses_dir=poses)
    assert list(report["rows"]) == ["DART, start +5e-5 m"]
    # A second run of another row, same settings: the report holds both, in ROWS order.
    report = run_ensemble(n=2, elites=3, evals=120, workers=0, rows=("native",), out=str(tmp_path),
                          log=lambda line: None, poses_dir=poses)
    assert set(report["rows"]) == {"native", "DART, start +5e-5 m"}
    for figures in report["rows"].values():
        assert 0.0 <= figures["inside_envelope"] <= 1.0 and figures["transfer"]["n"] == 3
        assert np.isfinite(figures["median_energy_score_m"]) and figures["null_threshold"] > 0
    saved = json.loads((tmp_path / "hexapod_ensemble.json").read_text())
    assert saved["rows"]["native"]["slope_x"] == report["rows"]["native"]["slope_x"]
    assert (tmp_path / "hexapod_ensemble.png").stat().st_size > 0
    assert "inside DART's 90 % envelope" in (tmp_path / "hexapod_ensemble.md").read_text()
    assert table(report).count("\n") == 9                 # header, rule, 8 criteria
    assert "transfer: within 2 cells (95 % interval)" in table(report)
