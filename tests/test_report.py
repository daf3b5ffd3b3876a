"""The report's statistics (dgtorch.report)."""

import numpy as np
import pytest


def test_rank_sum_p_is_exact_for_small_samples_without_ties():
    import itertools
    import math

    from dgtorch.report import rank_sum_p
    # Complete separation of 6 against 6: two of the C(12, 6) = 924 splits are as extreme.
    assert rank_sum_p(np.arange(6.0), np.arange(6.0) + 10) == pytest.approx(2 / 924)
    # Against every split of the pooled values (the exact test by enumeration).
    a, b = np.array([0.3, 1.2, 2.5, 0.9]), np.array([1.9, 3.1, 2.2, 4.0, 0.1])
    pooled = np.concatenate([a, b])
    ranks = pooled.argsort().argsort() + 1.0
    observed = ranks[:4].sum()
    centre = 4 * (len(pooled) + 1) / 2
    sums = [ranks[list(split)].sum() for split in itertools.combinations(range(9), 4)]
    expected = sum(abs(s - centre) >= abs(observed - centre) - 1e-9 for s in sums) / math.comb(9, 4)
    assert rank_sum_p(a, b) == pytest.approx(expected)
    # Ties, or more than 50 a side: the normal approximation (finite, in (0, 1]).
    tied = rank_sum_p(np.array([1.0, 1.0, 2.0]), np.array([1.0, 3.0, 4.0]))
    assert 0.0 < tied <= 1.0
    big = rank_sum_p(np.arange(60.0), np.arange(60.0) + 0.5)
    assert 0.5 < big <= 1.0
