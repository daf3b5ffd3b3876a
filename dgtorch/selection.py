"""Parent selection: a uniformly random filled cell, then a member drawn inside it.

A selector is a callable ``selector(container, n, generator) -> Selection`` drawing ``n``
parents per replication. Its ``in_cell(fitness_rows, counts_rows, generator)`` is the
in-cell rule alone; metrics reuse it to re-sample cells as the variant itself would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

from dgtorch.interfaces import ContainerView
from dgtorch.kernels import native_form
from dgtorch.registry import Registry
from dgtorch.scalars import constant


@dataclass(frozen=True)
class Selection:
    """Parents drawn from a container, all with leading size ``N``.

    ``genotypes (N, G)``; ``cells (N,)`` flat cell ids (replication ``r``'s cells are
    ``r*C .. r*C + C - 1``); ``slots (N,)``; ``replication (N,)``; ``valid (N,)`` is False
    for rows drawn from a replication whose container is empty (their genotype is zero).
    """

    genotypes: torch.Tensor
    cells: torch.Tensor
    slots: torch.Tensor
    replication: torch.Tensor
    valid: torch.Tensor


def uniform_filled_cells(counts: torch.Tensor, n: int,
                         generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``n`` filled cells per replication, uniformly among the filled ones.

    ``counts (R, C)`` -> flat cell ids ``(R*n,)`` (replication ``r``'s draws first) and
    ``valid (R*n,)``, False for replications with no filled cell (their id points at that
    replication's cell 0). The draw is ``floor(u * filled)`` with ``u`` a float64 uniform,
    so its bias is of order ``filled / 2^53``.
    """
    r, c = counts.shape
    cumulative = (counts > 0).cumsum(dim=1)  # (R, C)
    filled = cumulative[:, -1:]  # (R, 1)
    u = torch.rand(r, n, generator=generator, device=counts.device, dtype=torch.float64)
    k = torch.floor(u * filled).long().clamp_(max=c - 1)  # k-th filled cell, 0-based
    index = torch.searchsorted(cumulative, k + 1)  # first position holding k+1 filled cells
    valid = (filled > 0).expand(r, n)
    index = torch.where(valid, index, torch.zeros_like(index))
    offsets = torch.arange(r, device=counts.device)[:, None] * c
    return (index + offsets).reshape(-1), valid.reshape(-1)


_REPLICATION_IDS: dict[tuple[int, int, torch.device], torch.Tensor] = {}


def _replication_ids(replications: int, n: int, device: torch.device) -> torch.Tensor:
    """``(R*n,)`` replication of each row, cached: the same every generation."""
    key = (replications, n, device)
    ids = _REPLICATION_IDS.get(key)
    if ids is None:
        if len(_REPLICATION_IDS) > 64:
            _REPLICATION_IDS.clear()
        ids = _REPLICATION_IDS[key] = torch.arange(replications, device=device).repeat_interleave(n)
    return ids


def _occupied(counts_rows: torch.Tensor, depth: int) -> torch.Tensor:
    return torch.arange(depth, device=counts_rows.device) < counts_rows[:, None]


def roulette_slots(fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                   generator: torch.Generator | None = None, method: str = "inverse-cdf",
                   draws: int | None = None, uniforms: torch.Tensor | None = None) -> torch.Tensor:
    """Deep-Grid's in-cell roulette: ``P(i) = (f_i - min f) / sum_j (f_j - min f)``.

    ``fitness_rows (N, D)`` with slots ``0..count-1`` occupied and NaN in the others (the
    containers keep empty slots at NaN), ``counts_rows (N,)`` -> slots ``(N,)``, or
    ``(N, draws)`` independent draws per row when ``draws`` is given. The worst member has
    probability 0; a cell whose members all have the same fitness (one member included)
    is sampled uniformly; a row with count 0 gives slot 0.

    ``method="inverse-cdf"`` compares ``u * total`` with the cumulative weights (cumsum +
    searchsorted; torch's CPU cumsum accumulates in double and rounds each prefix to the
    rows' dtype), one uniform per draw; ``"multinomial"`` calls ``torch.multinomial``. Both are exact categorical
    draws up to the dtype's rounding. ``uniforms`` ``(N,)`` (or ``(N, draws)``) in the
    rows' dtype replaces the inverse-CDF's draw from ``generator``.
    """
    if method not in ("inverse-cdf", "multinomial"):
        raise ValueError(f"unknown roulette method {method!r}; use 'inverse-cdf' or 'multinomial'")
    n = fitness_rows.shape[0]
    k = 1 if draws is None else int(draws)
    # Empty slots become +inf: ignored by the min, and the cumulative sum turns +inf at the
    # first empty slot, past every draw.
    f = torch.nan_to_num(fitness_rows, nan=float("inf"))
    cdf = f.sub_(f.amin(dim=1, keepdim=True)).cumsum_(dim=1)
    total = torch.gather(cdf, 1, (counts_rows - 1).clamp_(min=0)[:, None])
    flat = ~(total > 0)  # all members equal, or none (NaN): a uniform member
    if method == "multinomial":
        occupied = torch.arange(fitness_rows.shape[1], device=f.device) < counts_rows[:, None]
        weights = torch.where(occupied, torch.diff(cdf, dim=1, prepend=torch.zeros_like(cdf[:, :1])), 0.0)
        weights = torch.where(flat, occupied.to(weights.dtype), weights)
        weights[:, 0].masked_fill_(counts_rows == 0, 1.0)
        slots = torch.multinomial(weights, k, replacement=True, generator=generator)
    else:
        if uniforms is None:
            u = torch.rand(n, k, generator=generator, device=cdf.device, dtype=cdf.dtype)
        else:
            u = uniforms.to(cdf.dtype).reshape(n, k)
        # x < total always (u * total can round up to total), so the first cdf entry above
        # x belongs to a member of positive weight.
        x = torch.minimum(u * total, torch.nextafter(total, constant(0.0, cdf.device, cdf.dtype)))
        slots = torch.searchsorted(cdf, x, right=True)
        if cdf.device.type != "cpu" or bool(flat.any()):
            slots = torch.where(flat, (u * counts_rows[:, None]).long(), slots)
    return slots.squeeze(1) if draws is None else slots


@native_form("roulette", reads=lambda cells, uniforms, fitness, counts: (fitness,))
def roulette_in_cells(cells: torch.Tensor, uniforms: torch.Tensor, fitness: torch.Tensor,
                      counts: torch.Tensor) -> torch.Tensor:
    """The inverse-CDF roulette of ``roulette_slots`` in flat ``cells (N,)`` of a container's
    ``fitness (R*C, D)`` and ``counts (R*C,)``, with the draw's ``uniforms (N,)`` given ->
    slots ``(N,)``. (Its native form reads the rows in place: no ``(N, D)`` block.)"""
    return roulette_slots(fitness.index_select(0, cells), counts.index_select(0, cells), uniforms=uniforms)


def best_slots(fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """The best member of each cell (lowest slot on ties): ``(N, D), (N,) -> (N,)``."""
    occupied = _occupied(counts_rows, fitness_rows.shape[1])
    f = torch.where(occupied, fitness_rows, torch.full_like(fitness_rows, float("-inf")))
    return f.argmax(dim=1)


def uniform_slots(fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                  generator: torch.Generator | None = None, draws: int | None = None) -> torch.Tensor:
    """A uniformly random member of each cell: ``(N, D), (N,) -> (N,)`` (or ``(N, draws)``)."""
    k = 1 if draws is None else int(draws)
    u = torch.rand(counts_rows.shape[0], k, generator=generator, device=counts_rows.device,
                   dtype=torch.float64)
    slots = torch.floor(u * counts_rows[:, None]).long()
    return slots.squeeze(1) if draws is None else slots


class CellSelector:
    """Uniform filled cell, then ``in_cell`` inside it."""

    name = "cell"

    def in_cell(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """One member per cell: ``(N, D), (N,) -> (N,)`` slots."""
        raise NotImplementedError

    def in_cell_draws(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor, draws: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """``draws`` independent members per cell: ``(N, D), (N,) -> (N, draws)`` slots."""
        n = counts_rows.shape[0]
        slots = self.in_cell(fitness_rows.repeat_interleave(draws, 0), counts_rows.repeat_interleave(draws),
                             generator)
        return slots.view(n, draws)

    def __call__(self, container: ContainerView, n: int, generator: torch.Generator | None = None) -> Selection:
        """Draw ``n`` parents per replication from ``container``."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        cells, valid = container.random_filled_cells(n, generator)
        slots = self._slots(container, cells, generator)
        genotypes = container.flat_genotypes(cells, slots)
        if container.device.type != "cpu" or not bool(valid.all()):
            genotypes = genotypes.masked_fill_(~valid[:, None], 0.0)
        return Selection(genotypes, cells, slots, _replication_ids(container.num_replications, n, cells.device),
                         valid)

    def _slots(self, container: ContainerView, cells: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """``in_cell`` on the rows of flat ``cells (N,)`` -> slots ``(N,)``."""
        return self.in_cell(container.flat_fitness.index_select(0, cells),
                            container.flat_counts.index_select(0, cells), generator)

    def config(self) -> dict:
        return {"name": self.name}


class RouletteSelector(CellSelector):
    """Deep-Grid's selector: uniform filled cell, then roulette on ``f - min f``."""

    name = "roulette"

    def __init__(self, method: str = "inverse-cdf"):
        if method not in ("inverse-cdf", "multinomial"):
            raise ValueError(f"unknown roulette method {method!r}; use 'inverse-cdf' or 'multinomial'")
        self.method = method

    def in_cell(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        return roulette_slots(fitness_rows, counts_rows, generator, self.method)

    def _slots(self, container: ContainerView, cells: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        if self.method != "inverse-cdf":
            return super()._slots(container, cells, generator)
        fitness = container.flat_fitness
        # The draw roulette_slots would take: one uniform per row, in the fitness dtype.
        uniforms = torch.rand(cells.shape[0], generator=generator, device=cells.device, dtype=fitness.dtype)
        return roulette_in_cells(cells, uniforms, fitness, container.flat_counts)

    def in_cell_draws(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor, draws: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        return roulette_slots(fitness_rows, counts_rows, generator, self.method, draws=draws)

    def config(self) -> dict:
        return {"name": self.name, "method": self.method}


class EliteSelector(CellSelector):
    """Uniform filled cell, then its best member (MAP-Elites, adaptive sampling)."""

    name = "elite"

    def in_cell(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        return best_slots(fitness_rows, counts_rows)

    def _slots(self, container: ContainerView, cells: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        if container.depth == 1:  # a cell's only slot is its best (slot 0 of an empty one too)
            return torch.zeros_like(cells)
        return super()._slots(container, cells, generator)

    def in_cell_draws(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor, draws: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        return best_slots(fitness_rows, counts_rows)[:, None].expand(-1, draws)


class UniformSelector(CellSelector):
    """Uniform filled cell, then a uniformly random member."""

    name = "uniform"

    def in_cell(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        return uniform_slots(fitness_rows, counts_rows, generator)

    def in_cell_draws(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor, draws: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        return uniform_slots(fitness_rows, counts_rows, generator, draws=draws)


SELECTORS: Registry[Callable[..., CellSelector]] = Registry("selector")  # in-cell selectors by name
SELECTORS.register("roulette", RouletteSelector)
SELECTORS.register("elite", EliteSelector)
SELECTORS.register("uniform", UniformSelector)


def default_selector(container: ContainerView) -> CellSelector:
    """The in-cell selector ``container``'s kind is used with in the paper (Table 1): the
    name in its class's ``paper_selector`` (uniform for a kind that names none; a variant
    may name another, see ``dgtorch.variants``)."""
    return make_selector(getattr(container, "paper_selector", "uniform"))


def make_selector(name: str, **options: Any) -> CellSelector:
    """The selector registered as ``name`` (``SELECTORS``), built with ``options``."""
    return SELECTORS.get(name)(**options)
