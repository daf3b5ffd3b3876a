"""Container images: any grid rasterised by looking up the cell under each pixel.

Rasterising through ``grid.index`` draws Cartesian and polar grids (or any other grid)
with the same code, and the picture is exactly the binning the container uses.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
import torch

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
    """``(C,)`` values per cell -> ``(resolution, resolution)`` float array, NaN outside
    the grid or for NaN cells. Row 0 is the top (descriptor y = 1)."""
    if grid.descriptor_dim != 2:
        raise ValueError("only 2-D descriptor grids can be drawn")
    values = values.detach().to("cpu", torch.float64)
    if values.shape != (grid.num_cells,):
        raise ValueError(f"values must have shape ({grid.num_cells},), got {tuple(values.shape)}")
    centres = (torch.arange(resolution, dtype=torch.float64) + 0.5) / resolution
    y, x = torch.meshgrid(centres.flip(0), centres, indexing="ij")
    cells = grid.index(torch.stack([x.reshape(-1), y.reshape(-1)], dim=1))
    padded = torch.cat([values, torch.tensor([float("nan")], dtype=torch.float64)])
    image = padded[torch.where(cells >= 0, cells, torch.full_like(cells, grid.num_cells))]
    return image.view(resolution, resolution).numpy()


def colourise(image: np.ndarray, vmin: float = 0.0, vmax: float = 1.0, cmap: str = "viridis") -> np.ndarray:
    """Float image -> ``(3, H, W)`` uint8 RGB (TensorBoard's CHW), NaN drawn white."""
    matplotlib = require("matplotlib", "colouring container images")

    rgba = matplotlib.colormaps[cmap]((np.clip(image, vmin, vmax) - vmin) / max(vmax - vmin, 1e-12))
    rgba[np.isnan(image)] = 1.0
    return (rgba[..., :3] * 255).astype(np.uint8).transpose(2, 0, 1)


def plot_containers(grid: Grid, panels: dict[str, torch.Tensor], path: str | os.PathLike[str] | None = None,
                    vmin: float = 0.0, vmax: float = 1.0, resolution: int = 400, title: str | None = None) -> Figure:
    """Side-by-side container plots (one per entry of ``panels``, each ``(C,)``) with a
    shared colour bar; saved to ``path`` when given. Returns the matplotlib figure."""
    matplotlib = require("matplotlib", "plotting containers")
    matplotlib.use("Agg", force=False)
    plt = require("matplotlib.pyplot", "plotting containers")

    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels) + 0.8, 3.4), squeeze=False)
    image = None
    for ax, (name, values) in zip(axes[0], panels.items()):
        image = ax.imshow(rasterise(grid, values, resolution), extent=(0, 1, 0, 1), vmin=vmin, vmax=vmax,
                          cmap="viridis", interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([0, 0.5, 1])
        ax.set_yticks([0, 0.5, 1])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="normalised fitness")
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig
