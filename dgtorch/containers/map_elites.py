"""The MAP-Elites grid: one elite per cell, replaced only by a strictly better newcomer."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.bounds import BoundsSpec
from dgtorch.containers.base import AddResult, CellContainer, CellStore, valid_rows_of, write_rows
from dgtorch.interfaces import Grid
from dgtorch.kernels import native_form


@dataclass(frozen=True)
class EliteScratch:
    """Per-cell scratch of the MAP-Elites insert, ``(R*C + 1,)`` each, kept at its neutral
    value between calls so that an insert touches only its rows' cells: the batch's best
    fitness (-inf), its earliest best row (int64 max), and the native form's writer (-1)."""

    best: torch.Tensor
    first: torch.Tensor
    writer: torch.Tensor


class MapElitesGrid(CellContainer):
    """A depth-1 grid: tensors genotypes ``(C, 1, G)``, fitness ``(C, 1)``, ...

    ``add`` keeps, per cell, the best of the current elite and the batch. That is exactly
    the sequential rule "replace only if strictly better" applied to the rows in order:
    the batch's best row wins its cell (ties go to the earliest row), and it replaces the
    elite only if strictly better. Parents: a uniform filled cell's elite.
    """

    kind = "map-elites"
    paper_selector = "elite"  # a cell's one member
    fixed_depth = 1

    def __init__(self, grid: Grid, genotype_dim: int, *, depth: int = 1, replications: int | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                 genotype_bounds: BoundsSpec = None, out_of_bounds: str = "reject"):
        if depth != 1:
            raise ValueError(f"{type(self).__name__} has depth 1, got depth={depth}")
        super().__init__(grid, genotype_dim, depth=1, replications=replications, device=device, dtype=dtype,
                         genotype_bounds=genotype_bounds, out_of_bounds=out_of_bounds)

    def _extra_allocate(self, device: torch.device) -> None:
        cells = self._counts.shape[0]
        self._scratch = EliteScratch(
            best=torch.full((cells,), float("-inf"), dtype=self.dtype, device=device),
            first=torch.full((cells,), torch.iinfo(torch.long).max, dtype=torch.long, device=device),
            writer=torch.full((cells,), -1, dtype=torch.int32, device=device))

    def _extra_bytes(self, slots: int, cells: int) -> int:
        return cells * (self.dtype.itemsize + 8 + 4)  # best, first, writer

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> AddResult:
        """Insert a batch: genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)``.

        ``generator`` is accepted for a uniform container interface and not used.
        """
        genotypes, fitness, descriptors, replication = self.batch_tensors(genotypes, fitness, descriptors,
                                                                          replication)
        replication = self._check_batch(genotypes, fitness, descriptors, replication)
        genotypes, cells = self.insert_cells(genotypes, fitness, descriptors, replication)
        valid, survived, cells, newly_filled = map_elites_insert(
            self.store, self._scratch, cells, replication, genotypes, fitness, descriptors)
        self._register_filled(cells, newly_filled, grouped=False)
        return AddResult(inserted=survived, survived=survived, rejected=~valid)


@native_form("map_elites_insert", reads=lambda store, *rest: (store.fitness,))
def map_elites_insert(store: CellStore, scratch: EliteScratch, cells: torch.Tensor,
                      replication: torch.Tensor | None, genotypes: torch.Tensor, fitness: torch.Tensor,
                      descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The MAP-Elites insert (depth 1, strictly better replaces) of ``B`` rows, batched,
    into ``store`` (in place); arguments as ``deep_grid_insert``.

    Returns ``valid (B,)``, ``survived (B,)`` (the row is its cell's elite afterwards) and
    ``(cells (B,), newly_filled (B,))``: the rows' flat cells and which of them the batch
    filled for the first time (the cells of the others are not read: the native form
    leaves -1 where this rule puts the scratch cell).
    """
    valid = valid_rows_of(store, cells, replication, genotypes, fitness)
    cells = cells.masked_fill(~valid, store.scratch_cell)
    n = fitness.shape[0]
    key = torch.where(valid, fitness.to(store.fitness.dtype), float("-inf"))
    scratch.best.scatter_reduce_(0, cells, key, reduce="amax")
    best_in_batch = valid & (key == scratch.best.index_select(0, cells))
    row = torch.arange(n, device=cells.device)
    scratch.first.scatter_reduce_(0, cells, torch.where(best_in_batch, row, n), reduce="amin")
    first_best = best_in_batch & (scratch.first.index_select(0, cells) == row)
    scratch.best.index_fill_(0, cells, float("-inf"))
    scratch.first.index_fill_(0, cells, torch.iinfo(torch.long).max)

    empty = store.counts.index_select(0, cells) == 0
    wins = first_best & (empty | (key > store.fitness.index_select(0, cells)))  # depth 1: slot == cell
    write_rows(store, torch.where(wins, cells, store.scratch_slot), genotypes, fitness, descriptors)
    store.counts.scatter_reduce_(0, cells, wins.long(), reduce="amax")  # scratch stays 0
    return valid, wins, cells, wins & empty
