"""Sequential pure-Python oracles of the container rules, written for clarity, not speed."""

from __future__ import annotations

import math

import torch


def deep_grid_sequential(state: dict, arrivals, depth: int, draw_slot) -> dict:
    """Add ``arrivals`` = [(cell, item)] one by one with the Deep-Grid rule.

    ``state``: cell -> list of items (slot order). ``draw_slot()`` gives the slot a full
    cell replaces. Arrivals with cell < 0 are skipped. Returns a new state.
    """
    state = {cell: list(items) for cell, items in state.items()}
    for cell, item in arrivals:
        if cell < 0:
            continue
        members = state.setdefault(cell, [])
        if len(members) < depth:
            members.append(item)
        else:
            members[draw_slot()] = item
    return state


def map_elites_sequential(state: dict, arrivals) -> dict:
    """Add ``arrivals`` = [(cell, fitness, item)] one by one, replacing only if strictly
    better. ``state``: cell -> (fitness, item). Non-finite fitness and cell < 0 skip."""
    state = dict(state)
    for cell, fitness, item in arrivals:
        if cell < 0 or not math.isfinite(fitness):
            continue
        if cell not in state or fitness > state[cell][0]:
            state[cell] = (fitness, item)
    return state


def roulette_probabilities(fitness: list[float]) -> list[float]:
    """Deep-Grid's in-cell roulette, exactly: (f - min) / sum(f - min), uniform if flat."""
    worst = min(fitness)
    weights = [f - worst for f in fitness]
    total = sum(weights)
    if total == 0:
        return [1 / len(fitness)] * len(fitness)
    return [w / total for w in weights]


def identical(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same shape, dtype and values, NaN equal to NaN (torch.equal says NaN != NaN)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())
    return torch.equal(a, b)
