"""Cheap validity masks used on every batch."""

from __future__ import annotations

import torch


def finite(values: torch.Tensor) -> torch.Tensor:
    """``(B,)`` -> ``(B,)`` bool: not NaN and not +-inf.

    ``x * 0 == 0`` holds exactly for finite ``x`` and is NaN otherwise: two kernels where
    ``torch.isfinite`` dispatches five.
    """
    return (values * 0) == 0


def finite_rows(values: torch.Tensor) -> torch.Tensor:
    """``(B, k)`` -> ``(B,)`` bool: every entry of the row is finite."""
    return ((values * 0) == 0).all(dim=1)
