"""Containers: grids of cells holding individuals, as batched tensors."""

from dgtorch.containers.adaptive import AdaptiveGrid, SampledStore
from dgtorch.containers.base import AddResult, CellContainer, CellStore
from dgtorch.containers.deep_grid import DeepGrid
from dgtorch.containers.map_elites import MapElitesGrid

__all__ = ["AdaptiveGrid", "AddResult", "CellContainer", "CellStore", "DeepGrid", "MapElitesGrid", "SampledStore"]
