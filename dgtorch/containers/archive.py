"""The Archive-Sampling grid (Flageat & Cully, IEEE TEVC 2023): deep cells (depth 2 by
default; 8 for Extract-MAP-Elites) whose members carry the running mean of all their
samples, and which re-sampled members and offspring re-enter together.

Members carry, as in ``AdaptiveGrid`` (whose storage this is), their number of samples,
the float64 sums of their sampled fitness and descriptors (``fitness``/``descriptors``
hold the means) and a unique id. ``reinsert`` takes some members out (all of them for
Archive-Sampling, the extracted ones for Extract-MAP-Elites) and inserts candidates: each
goes to the cell of its mean descriptor, and each cell touched keeps its ``depth``
fittest, best first (ties: the earlier). Offspring enter through the protocols of
``dgtorch.protocols.archive_sampling``: the grid has no ``add`` (a ``ContainerView``).
"""

from __future__ import annotations

from typing import Any

import torch

from dgtorch.bounds import BoundsSpec
from dgtorch.containers.adaptive import AdaptiveGrid
from dgtorch.containers.base import VariantSettings
from dgtorch.containers.members import member_slots
from dgtorch.grouping import rank_in_runs
from dgtorch.interfaces import Grid


class ArchiveSamplingGrid(AdaptiveGrid):
    """Cells of up to ``depth`` members sorted by mean fitness (``reinsert``). Parents and
    metrics read each cell's best member (the top layer, slot 0)."""

    kind = "archive-sampling"
    paper_selector = "elite"  # a cell's top layer

    def __init__(self, grid: Grid, genotype_dim: int, *, depth: int, replications: int | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                 genotype_bounds: BoundsSpec = None, out_of_bounds: str = "reject"):
        super().__init__(grid, genotype_dim, depth=depth, replications=replications, device=device, dtype=dtype,
                         drift=True, genotype_bounds=genotype_bounds, out_of_bounds=out_of_bounds)

    @classmethod
    def for_variant(cls, spec: VariantSettings, grid: Grid, genotype_dim: int, replications: int | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **genotype_options: Any) -> ArchiveSamplingGrid:
        return cls(grid, genotype_dim, depth=spec.depth, replications=replications, device=device, dtype=dtype,
                   **genotype_options)  # cells always drift

    def config(self) -> dict:
        config = super().config()
        config.pop("drift")  # cells always follow the mean descriptor here
        return config

    def occupied_slots(self, replications: torch.Tensor | None = None) -> torch.Tensor:
        """Flat slot ids ``(M,)`` of every member (of ``replications``, ``(R,)`` bool), ascending."""
        slots = member_slots(self.flat_counts, self.depth)
        if replications is not None:
            slots = slots[replications.index_select(0, self.replication_of(slots))]
        return slots

    def replication_of(self, slots: torch.Tensor) -> torch.Tensor:
        """The replication ``(M,)`` of flat slots ``(M,)``."""
        return torch.div(slots, self.depth * self.num_cells, rounding_mode="floor")

    def members(self, slots: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The state of the members at flat ``slots (M,)`` (default: every member, by
        replication, cell and slot): ``genotypes (M, G)``, ``samples (M,)``, ``uids (M,)``,
        ``sum_fitness (M,)``, ``sum_descriptors (M, d)`` and ``replication (M,)``."""
        slots = self.occupied_slots() if slots is None else slots
        return {"genotypes": self._genotypes.index_select(0, slots), "samples": self._samples.index_select(0, slots),
                "uids": self._uids.index_select(0, slots), "sum_fitness": self._sum_fitness.index_select(0, slots),
                "sum_descriptors": self._sum_descriptors.index_select(0, slots),
                "replication": self.replication_of(slots)}

    def reinsert(self, candidates: dict[str, torch.Tensor], leaving: torch.Tensor) -> torch.Tensor:
        """Take the members at flat slots ``leaving`` out, then insert ``candidates`` (the
        columns of ``members()``, in arrival order): each goes to the cell of its mean
        descriptor, and every cell a member left or a candidate aims at keeps the ``depth``
        best, by mean fitness, of the members that stayed in it (first, in slot order) and
        the candidates aiming at it (in arrival order), best first, ties to the earlier. A
        candidate with no cell or a non-finite mean is dropped. Cells nothing touches are
        left as they are (so taking out every member rebuilds the whole archive).

        Returns:
            ``(M,)`` bool: the candidate is a member afterwards.
        """
        mean_fitness, mean_descriptors = _means(candidates)
        cells = self.flat_cells(mean_descriptors.to(self.dtype), candidates["replication"])
        usable = (cells >= 0) & torch.isfinite(mean_fitness) & torch.isfinite(mean_descriptors).all(dim=1)
        depth = self.depth
        left = torch.zeros(self._counts.shape[0], dtype=torch.bool, device=self.device)
        left[torch.div(leaving, depth, rounding_mode="floor")] = True
        # A candidate no better than the worst member of a full cell nobody left cannot enter
        # it (the members that stay win ties, and newcomers only raise the bar): such a cell
        # is not touched for it.
        aim = cells.clamp(min=0)
        worst = aim * depth + depth - 1
        hopeless = (~left.index_select(0, aim) & (self._counts.index_select(0, aim) == depth)
                    & (mean_fitness <= self._sum_fitness.index_select(0, worst) / self._samples.index_select(0, worst)))
        entering = torch.nonzero(usable & ~hopeless).squeeze(1)
        touched = left.clone()
        touched[cells.index_select(0, entering)] = True
        touched_cells = torch.nonzero(touched).squeeze(1)  # (T,) ascending
        stay = self._staying(touched_cells, leaving)
        # The entering candidates by cell, then fitness (ties: arrival), and their row in stay.
        fitness = mean_fitness.index_select(0, entering)
        by_fitness = torch.sort(fitness, descending=True, stable=True).indices
        order = by_fitness[torch.sort(cells.index_select(0, entering.index_select(0, by_fitness)), stable=True).indices]
        entering, fitness = entering.index_select(0, order), fitness.index_select(0, order)
        row_of_cell = torch.full_like(self._counts, -1)
        row_of_cell[touched_cells] = torch.arange(touched_cells.shape[0], device=self.device)
        rows = row_of_cell.index_select(0, cells.index_select(0, entering))  # ascending
        # Merge each cell's two sorted lists: a candidate follows the staying members at least
        # as fit (they win ties) and the earlier candidates of its cell; staying member i
        # follows i staying members and every candidate that fewer than i + 1 of them precede.
        ahead = (stay["fitness"].index_select(0, rows) >= fitness[:, None]).sum(dim=1)  # (N,)
        candidate_rank = ahead + rank_in_runs(rows)
        behind = torch.zeros(touched_cells.shape[0], depth + 1, dtype=torch.long, device=self.device)
        behind = behind.index_put_((rows, ahead), torch.ones_like(ahead), accumulate=True).cumsum(dim=1)
        staying_rank = stay["place"] + behind[stay["row"], stay["place"]]
        moved = (staying_rank < depth) & (staying_rank != stay["column"])  # the others keep their slot
        entered = candidate_rank < depth
        members = torch.bincount(rows, minlength=touched_cells.shape[0]) + stay["count"]
        targets = torch.cat([touched_cells.index_select(0, stay["row"][moved]) * depth + staying_rank[moved],
                             touched_cells.index_select(0, rows[entered]) * depth + candidate_rank[entered]])
        newcomers = {name: column.index_select(0, entering[entered]) for name, column in candidates.items()}
        self._rewrite(touched_cells, members.clamp(max=depth), sources=stay["slot"][moved], targets=targets,
                      newcomers=newcomers)
        result = torch.zeros_like(usable)
        result[entering] = entered
        return result

    def _staying(self, cells: torch.Tensor, leaving: torch.Tensor) -> dict[str, torch.Tensor]:
        """The members of flat ``cells (T,)`` not ``leaving``, in slot order (best first: the
        cells are kept sorted): their ``row`` in ``cells``, ``column`` (their slot in the
        cell), ``place`` (their rank among those staying) and flat ``slot``, all ``(K,)``;
        ``count (T,)`` per cell; ``fitness (T, D)`` the means by place (``-inf`` after)."""
        depth = self.depth
        gone = torch.zeros(self._fitness.shape[0], dtype=torch.bool, device=self.device)
        gone[leaving] = True
        slot_table = cells[:, None] * depth + torch.arange(depth, device=self.device)  # (T, D)
        staying = (torch.arange(depth, device=self.device) < self._counts.index_select(0, cells)[:, None]) \
            & ~gone.index_select(0, slot_table.reshape(-1)).view(slot_table.shape)
        place_table = staying.cumsum(dim=1) - 1
        at = torch.nonzero(staying.reshape(-1)).squeeze(1)  # row * depth + column
        row = torch.div(at, depth, rounding_mode="floor")
        place, slot = place_table.reshape(-1).index_select(0, at), slot_table.reshape(-1).index_select(0, at)
        fitness = torch.full((cells.shape[0] * depth,), float("-inf"), dtype=torch.float64, device=self.device)
        fitness.index_copy_(0, row * depth + place,
                            self._sum_fitness.index_select(0, slot) / self._samples.index_select(0, slot))
        return {"row": row, "column": at - row * depth, "place": place, "slot": slot, "count": staying.sum(dim=1),
                "fitness": fitness.view(-1, depth)}

    def _rewrite(self, cells: torch.Tensor, counts: torch.Tensor, sources: torch.Tensor, targets: torch.Tensor,
                 newcomers: dict[str, torch.Tensor]) -> None:
        """Give flat ``cells (T,)`` their new member ``counts (T,)``: the members at
        ``sources (K,)`` move to the first K ``targets``, the ``newcomers`` (columns of
        ``members()``) take the rest, and slots past a cell's count are emptied."""
        mean_fitness, mean_descriptors = _means(newcomers)
        new_columns = ((self._genotypes, newcomers["genotypes"].to(self.dtype)),
                       (self._fitness, mean_fitness.to(self.dtype)),
                       (self._descriptors, mean_descriptors.to(self.dtype)),
                       (self._samples, newcomers["samples"]), (self._uids, newcomers["uids"]),
                       (self._sum_fitness, newcomers["sum_fitness"]),
                       (self._sum_descriptors, newcomers["sum_descriptors"]))
        moving = [column.index_select(0, sources) for column, _ in new_columns]  # before anything is written
        # Slots filled before and past the new count (the others past it are empty already).
        slots = cells[:, None] * self.depth + torch.arange(self.depth, device=self.device)
        emptied = torch.arange(self.depth, device=self.device) >= counts[:, None]
        emptied &= torch.arange(self.depth, device=self.device) < self._counts.index_select(0, cells)[:, None]
        self._clear_slots(slots[emptied])
        moved, entered = targets[:sources.shape[0]], targets[sources.shape[0]:]
        for (column, new), values in zip(new_columns, moving):
            column.index_copy_(0, moved, values)
            column.index_copy_(0, entered, new)
        self._counts[cells] = counts

    def _clear_slots(self, slots: torch.Tensor) -> None:
        """Empty the flat ``slots``: storage back to its neutral values."""
        self._fitness.index_fill_(0, slots, float("nan"))
        self._samples.index_fill_(0, slots, 0)
        self._uids.index_fill_(0, slots, -1)
        self._sum_fitness.index_fill_(0, slots, 0.0)
        self._sum_descriptors.index_fill_(0, slots, 0.0)


def _means(columns: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean fitness ``(M,)`` and descriptors ``(M, d)`` (float64) from the sums and counts."""
    samples = columns["samples"]
    return columns["sum_fitness"] / samples, columns["sum_descriptors"] / samples[:, None]
