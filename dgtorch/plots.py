"""Container images: any 2-D grid rasterised by looking up the cell under each pixel, and
grids of more dimensions as scatters of their cell centres.

Rasterising through ``grid.index`` draws Cartesian, polar and CVT grids (or any other grid)
with the same code, and the picture is exactly the binning the container uses. Axes are in
the grid's units (its ``ranges``), colour scales come from the data unless given.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from dgtorch.bounds import Bounds, bounds_of
from dgtorch.interfaces import Grid

if TYPE_CHECKING:  # optional (require imports it when called)
    from matplotlib.figure import Figure

HARNESS_EXTRA = 'pip install "dgtorch[harness]"  (in a checkout: pip install -e ".[harness]")'


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` (an optional dependency, e.g. ``matplotlib.pyplot``); if its package
    is missing, raise an ``ImportError`` saying that ``purpose`` needs it and which extra
    installs it. The library itself needs only torch and numpy."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        top = module.partition(".")[0]
        if error.name is None or error.name.partition(".")[0] != top:
            raise  # the package is there but broken: keep the original error
        raise ImportError(f"{purpose} needs {top}, which is not installed: {HARNESS_EXTRA} "
                          f"or pip install {top}") from error


def rasterise(grid: Grid, values: torch.Tensor, resolution: int = 256) -> np.ndarray:
    """``(C,)`` values per cell -> ``(resolution, resolution)`` float array over the grid's
    box (``grid.bounds``, ``[0, 1]^2`` for a grid without), NaN outside the grid or for NaN
    cells. Row 0 is the top (the box's highest y)."""
    if grid.descriptor_dim != 2:
        raise ValueError(f"only 2-D descriptor grids can be rasterised (this one has {grid.descriptor_dim}); "
                         "plot_containers draws higher ones as a scatter of their cell centres")
    values = _checked_values(grid, values)
    centres = (torch.arange(resolution, dtype=torch.float64) + 0.5) / resolution
    y, x = torch.meshgrid(centres.flip(0), centres, indexing="ij")
    unit = torch.stack([x.reshape(-1), y.reshape(-1)], dim=1)
    cells = grid.index(bounds_of(grid, 2).from_unit(unit))
    padded = torch.cat([values, torch.tensor([float("nan")], dtype=torch.float64)])
    image = padded[torch.where(cells >= 0, cells, torch.full_like(cells, grid.num_cells))]
    return image.view(resolution, resolution).numpy()


def _checked_values(grid: Grid, values: torch.Tensor) -> torch.Tensor:
    values = torch.as_tensor(values).detach().to("cpu", torch.float64)
    if values.shape != (grid.num_cells,):
        raise ValueError(f"values must have shape ({grid.num_cells},) (one per cell), got {tuple(values.shape)}")
    return values


def value_range(panels: dict[str, torch.Tensor], vmin: float | None = None,
                vmax: float | None = None) -> tuple[float, float]:
    """The colour scale of ``panels``: ``vmin``/``vmax`` where given, else the smallest and
    largest finite value of all panels (``(0, 1)`` when none is finite; a constant widened
    by 0.5 on each side)."""
    finite = [v[torch.isfinite(v)] for v in (torch.as_tensor(p).detach().to("cpu", torch.float64)
                                             for p in panels.values())]
    values = torch.cat(finite) if finite else torch.zeros(0, dtype=torch.float64)
    low = vmin if vmin is not None else (float(values.min()) if values.numel() else 0.0)
    high = vmax if vmax is not None else (float(values.max()) if values.numel() else 1.0)
    if not high > low:
        low, high = (low - 0.5, high + 0.5) if vmin is None and vmax is None else (low, low + 1.0)
    return low, high


def colourise(image: np.ndarray, vmin: float | None = 0.0, vmax: float | None = 1.0,
              cmap: str = "viridis") -> np.ndarray:
    """Float image -> ``(3, H, W)`` uint8 RGB (TensorBoard's CHW), NaN drawn white;
    ``vmin``/``vmax`` None: the image's own finite range."""
    matplotlib = require("matplotlib", "colouring container images")

    vmin, vmax = value_range({"image": torch.from_numpy(np.asarray(image, dtype=np.float64))}, vmin, vmax)
    rgba = matplotlib.colormaps[cmap]((np.clip(image, vmin, vmax) - vmin) / (vmax - vmin))
    rgba[np.isnan(image)] = 1.0
    return (rgba[..., :3] * 255).astype(np.uint8).transpose(2, 0, 1)


def plot_containers(grid: Grid, panels: dict[str, torch.Tensor], path: str | os.PathLike[str] | None = None,
                    vmin: float | None = None, vmax: float | None = None, resolution: int = 400,
                    title: str | None = None, label: str = "fitness", dims: tuple[int, int] = (0, 1)) -> Figure:
    """Side-by-side container plots, one per entry of ``panels`` (each ``(C,)``: a value
    per cell, NaN for an empty one), with a shared colour bar; saved to ``path`` when given.

    Axes are the grid's descriptor ranges (``grid.bounds``). A 2-D grid is drawn cell by
    cell (Cartesian, polar, a CVT's Voronoi cells: whatever ``grid.index`` bins); a grid of
    more dimensions as a scatter of its filled cells' centres (``grid.centers()``) projected
    on the descriptor axes ``dims``, the highest values drawn on top.

    Args:
        vmin: the colour scale's low end; None (default): the data's smallest finite value.
        vmax: its high end; None (default): the data's largest finite value.
        label: the colour bar's label.
        dims: the two descriptor axes of a scatter (grids of more than 2 dimensions).

    Returns:
        The matplotlib figure.
    """
    matplotlib = require("matplotlib", "plotting containers")
    matplotlib.use("Agg", force=False)
    plt = require("matplotlib.pyplot", "plotting containers")

    vmin, vmax = value_range(panels, vmin, vmax)
    bounds = bounds_of(grid, grid.descriptor_dim)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels) + 0.8, 3.4), squeeze=False)
    image = None
    for ax, (name, values) in zip(axes[0], panels.items()):
        if grid.descriptor_dim == 2:
            (x0, y0), (x1, y1) = bounds.low, bounds.high
            image = ax.imshow(rasterise(grid, values, resolution), extent=(x0, x1, y0, y1), vmin=vmin, vmax=vmax,
                              cmap="viridis", interpolation="nearest", aspect="auto")
        else:
            image = _scatter(ax, grid, _checked_values(grid, values), dims, vmin, vmax)
        x_axis, y_axis = dims if grid.descriptor_dim != 2 else (0, 1)
        ax.set_xticks(_ticks(bounds, x_axis))
        ax.set_yticks(_ticks(bounds, y_axis))
        ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label=label)
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig


def _ticks(bounds: Bounds, axis: int) -> list[float]:
    low, high = bounds.low[axis], bounds.high[axis]
    return [low, (low + high) / 2, high]


def _scatter(ax: Any, grid: Grid, values: torch.Tensor, dims: tuple[int, int], vmin: float, vmax: float) -> Any:
    """A grid of more than 2 dimensions on ``ax``: its filled cells' centres on axes ``dims``."""
    if len(dims) != 2 or not all(0 <= d < grid.descriptor_dim for d in dims) or dims[0] == dims[1]:
        raise ValueError(f"dims must be two different descriptor axes of 0..{grid.descriptor_dim - 1}, got {dims}")
    centers = getattr(grid, "centers", None)
    if centers is None:
        raise ValueError(f"a {grid.descriptor_dim}-D {type(grid).__name__} is drawn from its cell centres: "
                         "give it a centers() method")
    points = centers(dtype=torch.float64)
    filled = torch.isfinite(values)
    order = torch.argsort(values[filled])  # the best drawn last, on top
    shown, colours = points[filled][order], values[filled][order]
    bounds = bounds_of(grid, grid.descriptor_dim)
    ax.set_xlim(bounds.low[dims[0]], bounds.high[dims[0]])
    ax.set_ylim(bounds.low[dims[1]], bounds.high[dims[1]])
    ax.set_xlabel(f"descriptor {dims[0]}", fontsize=8)
    ax.set_ylabel(f"descriptor {dims[1]}", fontsize=8)
    return ax.scatter(shown[:, dims[0]].numpy(), shown[:, dims[1]].numpy(), c=colours.numpy(), s=6,
                      vmin=vmin, vmax=vmax, cmap="viridis", linewidths=0)
