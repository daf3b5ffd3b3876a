"""Discretisations of the descriptor space into cells.

A grid maps a batch of descriptors ``(B, d)`` in the user's units to cell ids ``(B,)``
(``torch.long``), with ``-1`` for a descriptor that belongs to no cell (NaN, outside the
grid's ``ranges``, outside the polar disk). Each grid covers a box, its ``bounds``
(``dgtorch.bounds.Bounds``): ``CartesianGrid(shape, ranges=[(-256, 256), (-256, 256)])``,
``PolarGrid(centre=(x, y), radius=r)``; the default is ``[0, 1]^d``, the paper's. Grids
hold no tensors of their own beyond small per-device tables: they work on whatever
device and dtype the descriptors come in.

A grid's ``config()`` names its type (``{"type": "cartesian", ...}``); ``grid_from_config``
rebuilds any grid whose class is registered under that type with ``register_grid`` (the
shipped ones are).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence, TypeVar, overload

import torch

from dgtorch.bounds import Bounds, BoundsSpec
from dgtorch.interfaces import Grid
from dgtorch.kernels import native_form
from dgtorch.registry import Registry

INVALID_CELL = -1
_REFERENCE_RADIUS = 0.5  # the reference polar grid's disk, centred at (0.5, 0.5)

GridClass = TypeVar("GridClass", bound=type)
GRIDS: Registry[type] = Registry("grid type")  # grid classes by the "type" of their config()


@overload
def register_grid(type_name: str, grid_class: None = None, *, replace: bool = False
                  ) -> Callable[[GridClass], GridClass]: ...


@overload
def register_grid(type_name: str, grid_class: GridClass, *, replace: bool = False) -> GridClass: ...


def register_grid(type_name: str, grid_class: GridClass | None = None, *, replace: bool = False
                  ) -> GridClass | Callable[[GridClass], GridClass]:
    """Register a grid class under ``type_name``, the ``"type"`` of its ``config()``, so that
    ``grid_from_config`` (and so checkpoints and ``load_container``) can rebuild it.

    As a decorator: ``@register_grid("hex")`` above the class; or called:
    ``register_grid("hex", HexGrid)``. ``grid_from_config`` calls the class's
    ``from_config(config)`` when it has one, else the class with the config's other keys
    as keyword arguments.

    Args:
        type_name: the ``"type"`` its ``config()`` returns.
        grid_class: the class; omitted, a decorator is returned.
        replace: allow replacing another class registered under ``type_name``.

    Returns:
        ``grid_class`` (or the decorator).

    Raises:
        ValueError: ``type_name`` is taken by another class (and ``replace`` is False).
    """
    if grid_class is None:
        return GRIDS.register(type_name, replace=replace)  # type: ignore[return-value]
    return GRIDS.register(type_name, grid_class, replace=replace)


def registered_grids() -> dict[str, type]:
    """The registered grid types -> their classes (a copy)."""
    return {name: GRIDS.get(name) for name in GRIDS}


def _check_descriptors(descriptors: torch.Tensor, dim: int) -> None:
    if not isinstance(descriptors, torch.Tensor):
        raise TypeError(f"descriptors must be a torch.Tensor, got {type(descriptors).__name__}")
    if descriptors.ndim != 2 or descriptors.shape[1] != dim:
        raise ValueError(f"descriptors must have shape (B, {dim}), got {tuple(descriptors.shape)}")
    if not descriptors.is_floating_point():
        raise TypeError(f"descriptors must be floating point, got {descriptors.dtype}")


def _round_half_up(x: torch.Tensor) -> torch.Tensor:
    # C's round() on non-negative numbers; torch.round rounds half to even.
    return torch.floor(x + 0.5)


@native_form("cartesian_index", reads=lambda descriptors, *tables: (descriptors,))
def cartesian_index(descriptors: torch.Tensor, scale: torch.Tensor, last: torch.Tensor, strides: torch.Tensor,
                    round_binning: bool) -> torch.Tensor:
    """The Cartesian cell of each descriptor ``(B, d)`` -> ``(B,)`` long, -1 outside
    ``[0, 1]^d`` or NaN, given the grid's ``scale (d,)`` and ``last (d,)`` (in the
    descriptors' dtype) and row-major ``strides (d,)``."""
    scaled = descriptors * scale
    if round_binning:
        coords = scaled.add_(0.5).floor_()  # C's round() for x >= 0
    else:
        coords = torch.minimum(scaled.floor_(), last)
    inside = ((descriptors >= 0) & (descriptors <= 1)).all(dim=1)  # False for NaN
    cells = (coords.long() * strides).sum(dim=1)  # garbage where outside: masked below
    return cells.masked_fill_(~inside, INVALID_CELL)


@register_grid("cartesian")
class CartesianGrid:
    """A regular grid over the box ``ranges`` (default ``[0, 1]^d``); cells are numbered in
    row-major (C) order.

    ``ranges``: ``[(low, high), ...]`` one pair per axis, or one ``(low, high)`` for every
    axis (``dgtorch.bounds``). The rules below are stated on ``[0, 1]``: a descriptor
    ``x`` is binned as ``bd = (x - low) / (high - low)``.

    ``binning="round"`` is the reference's rule ``index = round(bd * (n - 1))``: cells are
    centred on the grid nodes ``k / (n - 1)`` and the two edge cells of each axis are half
    width. ``binning="floor"`` is the usual ``index = min(floor(bd * n), n - 1)`` with
    equal-width cells centred at ``(k + 0.5) / n``.
    """

    def __init__(self, shape: Sequence[int], binning: str = "round", ranges: BoundsSpec = None):
        shape = tuple(int(s) for s in shape)
        if not shape or any(s < 1 for s in shape):
            raise ValueError(f"grid shape must be a non-empty sequence of positive ints, got {shape}")
        if binning not in ("round", "floor"):
            raise ValueError(f"binning must be 'round' or 'floor', got {binning!r}")
        if binning == "round" and any(s < 2 for s in shape):
            raise ValueError("binning='round' needs at least 2 cells per axis")
        self.shape = shape
        self.binning = binning
        self.descriptor_dim = len(shape)
        self.bounds = Bounds.of(ranges, len(shape), "ranges")
        self.num_cells = math.prod(shape)
        strides = [math.prod(shape[i + 1:]) for i in range(len(shape))]
        self._strides = tuple(strides)
        self._table_cache: dict = {}

    def _tables(self, device: torch.device, dtype: torch.dtype):
        # Scale and strides, built once per device and dtype rather than on every call.
        key = (device, dtype)
        if key not in self._table_cache:
            sizes = torch.tensor(self.shape, device=device, dtype=dtype)
            scale = sizes - 1 if self.binning == "round" else sizes
            self._table_cache[key] = (scale, sizes - 1, torch.tensor(self._strides, device=device))
        return self._table_cache[key]

    @property
    def ranges(self) -> list[tuple[float, float]]:
        """``[(low, high), ...]`` per axis, in the user's units."""
        return self.bounds.pairs()

    def __repr__(self) -> str:
        ranges = "" if self.bounds.is_unit else f", ranges={self.ranges}"
        return f"CartesianGrid(shape={self.shape}, binning={self.binning!r}{ranges})"

    def config(self) -> dict:
        config = {"type": "cartesian", "shape": list(self.shape), "binning": self.binning}
        if not self.bounds.is_unit:  # a unit grid's config is what it was before grids had ranges
            config["ranges"] = [list(pair) for pair in self.ranges]
        return config

    def index(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, d)`` descriptors -> ``(B,)`` cell ids, ``-1`` outside ``ranges`` or NaN."""
        _check_descriptors(descriptors, self.descriptor_dim)
        scale, last, strides = self._tables(descriptors.device, descriptors.dtype)
        return cartesian_index(self.bounds.to_unit(descriptors), scale, last, strides, self.binning == "round")

    def centers(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(C, d)`` descriptor at the centre of each cell, in the grid's units."""
        axes = []
        for n in self.shape:
            k = torch.arange(n, dtype=torch.float64)
            axes.append(k / (n - 1) if self.binning == "round" else (k + 0.5) / n)
        mesh = torch.meshgrid(*axes, indexing="ij")
        unit = torch.stack([m.reshape(-1) for m in mesh], dim=1)
        return self.bounds.from_unit(unit).to(device=device, dtype=dtype)


@register_grid("polar")
class PolarGrid:
    """The reference's polar grid on the disk of radius ``radius`` (0.5) centred at
    ``centre`` ((0.5, 0.5)); its ``bounds`` are the disk's bounding box.

    The rules below are stated for the reference's disk: another disk is its image under
    ``x -> centre + (x - (0.5, 0.5)) * radius / 0.5``. ``rings`` rings of width
    ``0.5 / (rings - 0.5)``; ring ``k`` holds
    ``round(sectors_outer * (k + 0.5) / (rings - 0.5))`` sectors. The defaults (57 rings,
    350 outer sectors) give the paper's 10062 cells. A descriptor farther than 0.5 from
    the centre is invalid. Cells are numbered ring by ring outwards, sectors
    counter-clockwise from the +x axis.
    """

    def __init__(self, rings: int = 57, outer_sectors: int = 350, centre: Sequence[float] = (0.5, 0.5),
                 radius: float = 0.5):
        if rings < 1 or outer_sectors < 1:
            raise ValueError("rings and outer_sectors must be positive")
        centre = tuple(float(x) for x in centre)
        if len(centre) != 2 or not all(math.isfinite(x) for x in centre):
            raise ValueError(f"centre must be a finite (x, y), got {centre}")
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be finite and > 0, got {radius}")
        self.rings = int(rings)
        self.outer_sectors = int(outer_sectors)
        self.descriptor_dim = 2
        self.centre, self.radius = centre, float(radius)
        self.bounds = Bounds(tuple(x - radius for x in centre), tuple(x + radius for x in centre))
        self._reference_disk = centre == (0.5, 0.5) and radius == 0.5
        self.ring_width = _REFERENCE_RADIUS / (self.rings - 0.5)  # on the reference disk
        self.sectors_per_ring = tuple(
            max(1, int(math.floor(self.outer_sectors * (k + 0.5) / (self.rings - 0.5) + 0.5)))
            for k in range(self.rings)
        )
        offsets = [0]
        for s in self.sectors_per_ring:
            offsets.append(offsets[-1] + s)
        self.ring_offsets = tuple(offsets[:-1])
        self.num_cells = offsets[-1]
        self._table_cache: dict = {}

    def _tables(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        # Small lookup tables, built once per device rather than on every call.
        if device not in self._table_cache:
            self._table_cache[device] = (
                torch.tensor(self.sectors_per_ring, device=device),
                torch.tensor(self.ring_offsets, device=device),
            )
        return self._table_cache[device]

    def __repr__(self) -> str:
        disk = "" if self._reference_disk else f", centre={self.centre}, radius={self.radius}"
        return f"PolarGrid(rings={self.rings}, outer_sectors={self.outer_sectors}{disk})"

    def config(self) -> dict:
        config = {"type": "polar", "rings": self.rings, "outer_sectors": self.outer_sectors}
        if not self._reference_disk:  # the reference disk's config is what it was before disks moved
            config.update(centre=list(self.centre), radius=self.radius)
        return config

    def _to_reference(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, 2)`` points of this disk -> the reference disk's (the points themselves there)."""
        if self._reference_disk:
            return points
        centre = torch.tensor(self.centre, device=points.device, dtype=points.dtype)
        return (points - centre) * (0.5 / self.radius) + 0.5

    def _from_reference(self, points: torch.Tensor) -> torch.Tensor:
        if self._reference_disk:
            return points
        centre = torch.tensor(self.centre, device=points.device, dtype=points.dtype)
        return (points - 0.5) * (self.radius / 0.5) + centre

    def index(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, 2)`` descriptors -> ``(B,)`` cell ids, ``-1`` off the disk or NaN."""
        _check_descriptors(descriptors, 2)
        dev = descriptors.device
        offset = self._to_reference(descriptors) - 0.5
        r = torch.linalg.vector_norm(offset, dim=1)
        t = torch.atan2(offset[:, 1], offset[:, 0])
        t = torch.where(t < 0, t + 2 * math.pi, t)
        ring = torch.clamp(_round_half_up(r / self.ring_width), max=self.rings - 1)
        valid = r <= _REFERENCE_RADIUS  # False for NaN
        ring = torch.where(valid, ring, torch.zeros_like(ring)).long()
        sectors_table, offsets_table = self._tables(dev)
        sectors = sectors_table.index_select(0, ring)
        sector = _round_half_up(t * sectors.to(t.dtype) / (2 * math.pi)).long() % sectors
        cells = offsets_table.index_select(0, ring) + sector
        return torch.where(valid, cells, torch.full_like(cells, INVALID_CELL))

    def centers(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(C, 2)`` descriptor at the centre of each cell.

        Ring 0's nominal radius is 0, where all its sectors meet; its centres are placed at a
        quarter ring width so that each maps back to its own sector.
        """
        radii, angles = [], []
        for k, s in enumerate(self.sectors_per_ring):
            radius = k * self.ring_width if k > 0 else 0.25 * self.ring_width
            radii.append(torch.full((s,), radius, dtype=torch.float64))
            angles.append(torch.arange(s, dtype=torch.float64) * (2 * math.pi / s))
        r, a = torch.cat(radii), torch.cat(angles)
        xy = torch.stack([0.5 + r * torch.cos(a), 0.5 + r * torch.sin(a)], dim=1)
        return self._from_reference(xy).to(device=device, dtype=dtype)


def grid_from_config(config: dict) -> Grid:
    """Rebuild a grid from its ``config()`` dict (used by checkpoints): the class registered
    under ``config["type"]`` (``register_grid``), from its ``from_config(config)`` when it
    has one, else called with the config's other keys as keyword arguments.

    Raises:
        ValueError: the type is not registered, or the class does not accept the config.
    """
    if not isinstance(config, dict):
        raise ValueError(f"a grid config is a dict with a 'type', got {config!r}")
    kind = config.get("type")
    if kind not in GRIDS:
        raise ValueError(f"unknown grid type {kind!r} (registered: {', '.join(sorted(GRIDS))}): register "
                         f"its class with @dgtorch.grids.register_grid({kind!r}) before rebuilding it")
    grid_class = GRIDS.get(str(kind))
    build: Callable | None = getattr(grid_class, "from_config", None)
    if build is not None:
        return build(config)
    arguments = {k: v for k, v in config.items() if k != "type"}
    try:
        return grid_class(**arguments)
    except TypeError as error:
        raise ValueError(f"cannot rebuild a {kind!r} grid ({grid_class.__qualname__}) from its config {config}: "
                         f"{error}; give the class a from_config(config) classmethod, or make config()'s keys "
                         "its constructor's arguments") from error
