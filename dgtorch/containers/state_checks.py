"""Checks of a container state or config before it is loaded: what ``load_state_dict``
and ``from_config`` refuse, each with a message naming the tensor (or key) and the first
bad cell and slot, so that nothing read from disk enters a container unchecked.
"""

from __future__ import annotations

import inspect

import torch

from dgtorch.interfaces import Grid


def check_config_keys(cls: type, config: dict) -> None:
    """Refuse config keys that ``from_config`` cannot pass to ``cls``'s constructor, and
    missing ones it needs: the accepted keys are ``kind``, ``grid``, ``dtype`` and the
    constructor's other parameters (``device`` is ``from_config``'s argument)."""
    parameters = list(inspect.signature(cls).parameters.values())[1:]  # after the grid
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return  # takes any keyword: the constructor judges
    named = [p for p in parameters if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                                 inspect.Parameter.KEYWORD_ONLY) and p.name not in ("device", "dtype")]
    accepted = ["kind", "grid", "dtype", *(p.name for p in named)]
    unknown = sorted(set(config) - set(accepted))
    if unknown:
        hint = " (the device is from_config's argument, not a config key)" if "device" in unknown else ""
        raise ValueError(f"{cls.__name__} config has unknown keys {unknown}{hint}; it accepts {accepted}")
    missing = [name for name in ("grid", *(p.name for p in named if p.default is inspect.Parameter.empty))
               if name not in config]
    if missing:
        raise ValueError(f"{cls.__name__} config lacks keys {missing}; it accepts {accepted}")


def check_cell_state(counts: torch.Tensor, filled_list: torch.Tensor, num_filled: torch.Tensor, fitness: torch.Tensor,
                     depth: int, replications: int, cells: int, uses_filled_list: bool = True) -> None:
    """Refuse container states whose counts, fitness and filled lists disagree."""
    counts = counts.view(replications, cells)
    if (counts < 0).any() or (counts > depth).any():
        raise ValueError("container state has cell counts outside [0, depth]")
    occupied = (torch.arange(depth) < counts.reshape(-1, 1).cpu()).reshape(-1)
    fitness = fitness.cpu()
    bad = torch.where(occupied, ~torch.isfinite(fitness), ~torch.isnan(fitness))
    if bool(bad.any()):
        slot = int(torch.nonzero(bad)[0, 0])
        state = "a member" if bool(occupied[slot]) else "empty"
        raise ValueError(f"container state tensor 'fitness': members must have finite fitness and empty slots NaN; "
                         f"{_slot_name(slot, depth, replications, cells)} ({state}) holds {float(fitness[slot])}")
    if not uses_filled_list:
        return
    filled = counts > 0
    if not torch.equal(num_filled, filled.sum(dim=1)):
        raise ValueError("container state: num_filled does not match the filled cells")
    lists = filled_list.view(replications, cells)
    for r in range(replications):
        listed = lists[r, : int(num_filled[r])]
        if listed.numel() and (listed.min() < 0 or listed.max() >= cells):
            raise ValueError("container state: filled list holds cell ids out of range")
        if listed.unique().numel() != listed.numel() or not bool(filled[r, listed].all()):
            raise ValueError("container state: filled list does not match the filled cells")


def check_members(genotypes: torch.Tensor, descriptors: torch.Tensor, counts: torch.Tensor, grid: Grid, depth: int,
                  replications: int, cells: int) -> None:
    """Refuse a state whose members hold what ``add`` refuses: a non-finite gene or
    descriptor, or a descriptor in no cell of ``grid`` (outside its bounds). Only occupied
    slots count: empty ones hold stale values. (Whether a member sits in the cell of its
    descriptor is not checked: an adaptive member stays in the cell of its first sample
    while its mean moves, and a descriptor rounded to the container's dtype may cross a
    cell border.)"""
    slots = torch.nonzero((torch.arange(depth, device=counts.device) < counts.reshape(-1, 1)).reshape(-1)).squeeze(1)
    if slots.numel() == 0:
        return
    genes = genotypes.index_select(0, slots.to(genotypes.device))
    points = descriptors.index_select(0, slots.to(descriptors.device))
    for name, rows in (("genotypes", genes), ("descriptors", points)):
        bad = ~torch.isfinite(rows).all(dim=1)
        if bool(bad.any()):
            row = int(torch.nonzero(bad)[0, 0])
            where = _slot_name(int(slots[row]), depth, replications, cells)
            raise ValueError(f"container state tensor {name!r}: {where} "
                             f"(a member) holds {_first_non_finite(rows[row])}, which add() refuses")
    outside = grid.index(points) < 0
    if bool(outside.any()):
        row = int(torch.nonzero(outside)[0, 0])
        where = _slot_name(int(slots[row]), depth, replications, cells)
        raise ValueError(f"container state tensor 'descriptors': {where} "
                         f"(a member) holds {points[row].tolist()}, in no cell of {grid!r} (outside its bounds), "
                         "which add() refuses")


def _slot_name(slot: int, depth: int, replications: int, cells: int) -> str:
    """``"replication r, cell c, slot s"`` of flat ``slot`` (no replication when there is one)."""
    replication, cell = divmod(slot // depth, cells)
    where = f"cell {cell}, slot {slot % depth}"
    return where if replications == 1 else f"replication {replication}, {where}"


def _first_non_finite(row: torch.Tensor) -> str:
    """``"nan at index j"``: the first non-finite entry of ``row``."""
    index = int(torch.nonzero(~torch.isfinite(row))[0, 0])
    return f"{float(row[index])} at index {index}"


__all__ = ["check_cell_state", "check_config_keys", "check_members"]
