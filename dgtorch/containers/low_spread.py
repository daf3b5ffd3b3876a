"""The MAP-Elites Low-Spread grid (ME-LS, Mace et al., GECCO 2023): one elite per cell,
replaced only by a newcomer that is strictly fitter and no more spread.

Each member carries its ``spread``: the mean pairwise distance between the descriptors of
its samples (``dgtorch.protocols.LowSpreadSampling`` measures it and inserts offspring;
a plain ``add`` without spread is refused). An empty cell counts as fitness -inf and
spread +inf, so any valid newcomer fills it.

The rule is that of QDax's ``MELSRepertoire.add`` (qdax/core/containers/mels_repertoire.py,
also in adaptive-intelligent-robotics/Uncertain_Quality_Diversity), applied as if the rows
arrived one at a time in order. QDax resolves several rows of one batch aiming at one cell
by an unordered scatter; here the outcome is the sequential one, which with two criteria
depends on the order: each row is compared with the elite its predecessors left.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.containers.base import AddResult, valid_rows_of, write_rows
from dgtorch.containers.map_elites import MapElitesGrid
from dgtorch.containers.members import Member
from dgtorch.grouping import first_of_runs, rank_in_runs


@dataclass(frozen=True, eq=False)
class SpreadMember(Member):
    """A member of a ``LowSpreadGrid``: ``spread`` is the mean pairwise distance of its
    sampled descriptors."""

    spread: float


class LowSpreadGrid(MapElitesGrid):
    """A depth-1 grid whose elites also carry ``spread (C, 1)`` (``(R, C, 1)``); see the
    module docstring for the rule. Parents: a uniform filled cell's elite."""

    kind = "low-spread"
    member_type = SpreadMember

    def _extra_allocate(self, device: torch.device) -> None:
        super()._extra_allocate(device)
        self._spread = torch.full((self._fitness.shape[0],), float("inf"), dtype=self.dtype, device=device)

    def _extra_bytes(self, slots: int, cells: int) -> int:
        return super()._extra_bytes(slots, cells) + slots * self.dtype.itemsize

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        return {**super()._state_tensors(), "spread": self._spread[:-1]}

    def _extra_member_columns(self, slots: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"spread": self._spread.index_select(0, slots)}

    @property
    def spread(self) -> torch.Tensor:
        """``(C, 1)`` (or ``(R, C, 1)``) spread of each elite (+inf in empty cells)."""
        return self._view(self._spread)

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        occupied = self.occupied().reshape(-1)
        spread = self._spread[:-1]
        if not bool((spread[occupied] >= 0).all()) or not bool(torch.isinf(spread[~occupied]).all()):
            raise ValueError("container state: elites need a spread >= 0 and empty cells +inf")

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None, generator: torch.Generator | None = None, *,
            spread: torch.Tensor | None = None) -> AddResult:
        """Insert a batch: genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)`` and
        ``spread (B,)`` (required; rows with a negative or non-finite spread are rejected).
        ``generator`` is accepted for a uniform container interface and not used."""
        if spread is None:
            raise TypeError("a LowSpreadGrid needs each row's spread: insert offspring with "
                            "dgtorch.protocols.LowSpreadSampling(samples)(container, genotypes, replication, "
                            "evaluator), or pass add(..., spread=(B,) tensor)")
        genotypes, fitness, descriptors, replication = self.batch_tensors(genotypes, fitness, descriptors,
                                                                          replication)
        replication = self._check_batch(genotypes, fitness, descriptors, replication)
        if not isinstance(spread, torch.Tensor) or spread.shape != fitness.shape or not spread.is_floating_point():
            raise ValueError(f"spread must be a floating tensor of shape {tuple(fitness.shape)} (one per row), got "
                             + (f"{spread.dtype} of shape {tuple(spread.shape)}" if isinstance(spread, torch.Tensor)
                                else type(spread).__name__))
        spread = spread.to(device=self.device, dtype=self.dtype)
        genotypes, cells = self.insert_cells(genotypes, fitness, descriptors, replication)
        cells = torch.where(torch.isfinite(spread) & (spread >= 0), cells, -1)  # counted as rejected
        store = self.store
        valid = valid_rows_of(store, cells, replication, genotypes, fitness)
        cells = cells.masked_fill(~valid, store.scratch_cell)
        accepted, final = _sequential_low_spread(store.fitness, self._spread, store.counts, cells, valid,
                                                 fitness.to(self.dtype), spread)
        empty = store.counts.index_select(0, cells) == 0
        targets = torch.where(final, cells, store.scratch_slot)  # depth 1: slot == cell
        write_rows(store, targets, genotypes, fitness, descriptors)
        self._spread.index_copy_(0, targets, spread)
        store.counts.index_fill_(0, cells[final], 1)
        self._register_filled(cells, final & empty, grouped=False)
        return AddResult(inserted=accepted, survived=final, rejected=~valid)


def _sequential_low_spread(stored_fitness: torch.Tensor, stored_spread: torch.Tensor, counts: torch.Tensor,
                           cells: torch.Tensor, valid: torch.Tensor, fitness: torch.Tensor, spread: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """The rule applied to the rows in order, vectorised over cells: rows sorted by cell,
    then one pass per arrival rank (a cell's k-th row meets the elite its first k-1 left).

    Returns ``accepted (B,)`` (the row became its cell's elite on arrival) and ``final
    (B,)`` (it still is after the batch)."""
    n = cells.shape[0]
    keys = torch.where(valid, cells, torch.iinfo(torch.long).max)
    order = torch.sort(keys, stable=True).indices
    order = order[valid.index_select(0, order)]  # the valid rows, by (cell, arrival)
    accepted = torch.zeros(n, dtype=torch.bool, device=cells.device)
    final = torch.zeros(n, dtype=torch.bool, device=cells.device)
    if order.numel() == 0:
        return accepted, final
    sorted_cells = cells.index_select(0, order)
    first = first_of_runs(sorted_cells)
    rank = rank_in_runs(sorted_cells, first)
    run = torch.cumsum(first.long(), 0) - 1  # the row's cell among the batch's cells
    heads = sorted_cells[first]
    filled = counts.index_select(0, heads) > 0
    elite_fitness = torch.where(filled, stored_fitness.index_select(0, heads), float("-inf"))
    elite_spread = torch.where(filled, stored_spread.index_select(0, heads), float("inf"))
    elite_row = torch.full_like(heads, -1)
    for k in range(int(rank.max()) + 1):  # ranks, not rows: a batch's busiest cell sets the count
        at_k = rank == k
        rows, where = order[at_k], run[at_k]
        wins = (fitness.index_select(0, rows) > elite_fitness.index_select(0, where)) & \
               (spread.index_select(0, rows) <= elite_spread.index_select(0, where))
        rows, where = rows[wins], where[wins]
        accepted[rows] = True
        elite_fitness[where] = fitness.index_select(0, rows)
        elite_spread[where] = spread.index_select(0, rows)
        elite_row[where] = rows
    final[elite_row[elite_row >= 0]] = True
    return accepted, final
