"""Cheap validity masks used on every batch, and the schedule of the checks that cost a
host sync (``sampled_check``)."""

from __future__ import annotations

import torch


def finite(values: torch.Tensor) -> torch.Tensor:
    """``(B,)`` -> ``(B,)`` bool: not NaN and not +-inf.

    ``x - x`` is exactly 0 for finite ``x`` and NaN otherwise, and only NaN differs from
    itself: two kernels where ``torch.isfinite`` dispatches five, with no Python number
    to convert (``dgtorch.scalars``).
    """
    zero = values - values
    return zero == zero


def finite_rows(values: torch.Tensor) -> torch.Tensor:
    """``(B, k)`` -> ``(B,)`` bool: every entry of the row is finite."""
    return finite(values).all(dim=1)


CHECKS_IN_FULL = 64  # a check that costs a host sync runs on every call up to this one...
CHECK_EVERY = 32  # ... then on every 32nd (the evaluator's range checks, a container's off-grid check)


def sampled_check(call: int) -> bool:
    """Whether call number ``call`` (from 1) runs a sampled check: every call up to
    ``CHECKS_IN_FULL``, then every ``CHECK_EVERY``-th."""
    return call <= CHECKS_IN_FULL or call % CHECK_EVERY == 0
