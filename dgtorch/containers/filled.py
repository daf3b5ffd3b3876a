"""The lists of filled cells a grid container keeps: parents are drawn from them uniformly,
at a cost that does not grow with the grid, and each insert appends the cells it filled.

``filled_list (R*C + 1,)`` holds, at ``[r*C, r*C + num_filled[r])``, replication ``r``'s
filled (local) cell ids in order of first arrival; its last entry is a scratch row that
writes of other rows aim at. ``num_filled (R,)`` counts them. The container owns both
(``CellContainer``); these functions read and update them in place.
"""

from __future__ import annotations

import torch

from dgtorch.grouping import first_of_runs
from dgtorch.kernels import native_form


@native_form("draw_filled", reads=lambda filled_rows, *rest, **options: (filled_rows,))
def draw_filled(filled_rows: torch.Tensor, filled_column: torch.Tensor, n: int,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` filled cells per replication, uniformly -> flat ids ``(R*n,)``, valid ``(R*n,)``.

    ``filled_rows (R, C)`` and ``filled_column (R, 1)`` are views of ``filled_list`` (without
    its scratch row) and of ``num_filled``. ``valid`` is False for a replication with no
    filled cell. The draw is ``floor(u * filled)`` with ``u`` a float64 uniform.
    """
    r, c = filled_rows.shape
    u = torch.rand(r, n, generator=generator, device=filled_rows.device, dtype=torch.float64)
    k = u.mul_(filled_column).long()  # truncation == floor for u >= 0
    cells = torch.gather(filled_rows, 1, k.clamp_(max=c - 1))
    if r > 1:
        cells += torch.arange(0, r * c, c, device=filled_rows.device)[:, None]
    return cells.view(-1), (filled_column > 0).expand(r, n).reshape(-1)


def register_filled(filled_list: torch.Tensor, num_filled: torch.Tensor, cells: torch.Tensor, new: torch.Tensor,
                    grouped: bool) -> None:
    """Append flat ``cells (B,)`` flagged ``new`` (newly filled, each cell once) to the
    filled lists. ``grouped``: rows are already ordered by replication. The cells of rows
    not flagged are not read: any id from -1 to the scratch cell will do."""
    if filled_list.is_cpu and not bool(new.any()):
        return  # the common case once the grid has filled up: skip the bookkeeping
    replications = num_filled.shape[0]
    scratch = filled_list.shape[0] - 1
    c = scratch // replications
    new_long = new.long()
    before = torch.cumsum(new_long, 0) - new_long  # new cells earlier in the batch
    if replications == 1:
        target = torch.where(new, before + num_filled, scratch)
        filled_list.index_copy_(0, target, cells)
        num_filled += new_long.sum()
        return
    replication = torch.div(cells, c, rounding_mode="floor").clamp_(0, replications - 1)
    if not grouped:
        order = torch.argsort(replication, stable=True)
        cells, new, replication = cells[order], new[order], replication[order]
        new_long = new.long()
        before = torch.cumsum(new_long, 0) - new_long
    start = torch.where(first_of_runs(replication), before, 0).cummax(dim=0).values
    position = replication * c + num_filled[replication] + (before - start)
    target = torch.where(new, position, scratch)
    filled_list.index_copy_(0, target, cells - replication * c)
    num_filled.index_add_(0, replication, new_long)
