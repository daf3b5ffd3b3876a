"""Containers: grids of cells holding individuals, as batched tensors."""

from dgtorch.containers.adaptive import AdaptiveGrid, SampledStore
from dgtorch.containers.archive import ArchiveSamplingGrid
from dgtorch.containers.base import AddResult, CellContainer, CellStore
from dgtorch.containers.deep_grid import DeepGrid
from dgtorch.containers.low_spread import LowSpreadGrid, SpreadMember
from dgtorch.containers.map_elites import MapElitesGrid
from dgtorch.containers.members import Member, SampledMember
from dgtorch.containers.restore import CONTAINERS, container_class, load_container

__all__ = ["CONTAINERS", "AdaptiveGrid", "AddResult", "ArchiveSamplingGrid", "CellContainer", "CellStore", "DeepGrid",
           "LowSpreadGrid", "MapElitesGrid", "Member", "SampledMember", "SampledStore", "SpreadMember",
           "container_class", "load_container"]
