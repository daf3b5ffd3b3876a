"""Batched bookkeeping over rows sorted by a key: ranks and run boundaries.

These replace per-cell Python loops in the inserts: sort the batch by cell once, then
every question "how many earlier arrivals share my cell" becomes a scan.
"""

from __future__ import annotations

import torch


def rank_in_runs(sorted_keys: torch.Tensor, first: torch.Tensor | None = None) -> torch.Tensor:
    """``(B,)`` sorted keys -> ``(B,)`` position of each row inside its run of equal keys.

    ``first`` (``first_of_runs(sorted_keys)``) can be passed when already computed."""
    if first is None:
        first = first_of_runs(sorted_keys)
    position = torch.arange(sorted_keys.shape[0], device=sorted_keys.device)
    run_start = (position * first).cummax(dim=0).values
    return position - run_start


def first_of_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: row opens a run of equal keys."""
    first = sorted_keys != sorted_keys.roll(1)
    first[:1] = True  # row 0 opens a run even when all keys are equal
    return first


def last_of_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: row closes a run of equal keys."""
    last = torch.ones(sorted_keys.shape[0], dtype=torch.bool, device=sorted_keys.device)
    last[:-1] = sorted_keys[:-1] != sorted_keys[1:]
    return last


def unpermute(values: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """Inverse of ``values = x[order]``: returns ``x`` (``order`` is a permutation)."""
    return torch.empty_like(values).index_copy_(0, order, values)
