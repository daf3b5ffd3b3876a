"""How far apart two simulators' outcomes are in the paper's grid: the cells around a
descriptor, for the cross-check's and the ensemble's "same or neighbouring cell" counts."""

from __future__ import annotations

import math

import torch

from dgtorch.grids import PolarGrid


def cells_within(grid: PolarGrid, descriptors: torch.Tensor, steps: int = 1) -> torch.Tensor:
    """``(B, 2)`` -> ``(B, (2 steps + 1)^2)`` cells of the descriptor and of the points up to
    ``steps`` ring widths and sector arcs away (radially, tangentially and diagonally; -1
    off the grid): with ``steps=1`` its cell and its neighbours."""
    offset = torch.as_tensor(descriptors, dtype=torch.float64) - 0.5
    r = torch.linalg.vector_norm(offset, dim=1)
    t = torch.atan2(offset[:, 1], offset[:, 0])
    ring = torch.clamp(torch.floor(r / grid.ring_width + 0.5), max=grid.rings - 1).long()
    arc = 2 * math.pi / torch.tensor(grid.sectors_per_ring, dtype=torch.float64)[ring]
    cells = []
    for dr in range(-steps, steps + 1):
        for dt in range(-steps, steps + 1):
            rr = torch.clamp(r + dr * grid.ring_width, min=0.0)
            tt = t + dt * arc
            cells.append(grid.index(torch.stack([0.5 + rr * torch.cos(tt), 0.5 + rr * torch.sin(tt)], 1)))
    return torch.stack(cells, 1)
