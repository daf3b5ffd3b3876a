"""Batched bookkeeping over rows sorted by a key: ranks and run boundaries.

These replace per-cell Python loops in the inserts: sort the batch by cell once, then
every question "how many earlier arrivals share my cell" becomes a scan.
"""

from __future__ import annotations

import torch


def rank_in_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    """``(B,)`` sorted keys -> ``(B,)`` position of each row inside its run of equal keys."""
    n = sorted_keys.shape[0]
    position = torch.arange(n, device=sorted_keys.device)
    starts = torch.ones(n, dtype=torch.bool, device=sorted_keys.device)
    starts[1:] = sorted_keys[1:] != sorted_keys[:-1]
    run_start = torch.where(starts, position, torch.zeros_like(position)).cummax(dim=0).values
    return position - run_start


def first_of_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: row opens a run of equal keys."""
    first = torch.ones(sorted_keys.shape[0], dtype=torch.bool, device=sorted_keys.device)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return first


def last_of_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: row closes a run of equal keys."""
    last = torch.ones(sorted_keys.shape[0], dtype=torch.bool, device=sorted_keys.device)
    last[:-1] = sorted_keys[:-1] != sorted_keys[1:]
    return last


def unpermute(values: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """Inverse of ``values = x[order]``: returns ``x`` (``order`` is a permutation)."""
    out = torch.empty_like(values)
    out[order] = values
    return out
