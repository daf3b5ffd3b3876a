"""A centroidal Voronoi tessellation (CVT) of the descriptor space (Vassiliades et al. 2018).

``CVTGrid(cells, descriptor_dim, ranges=...)`` places ``cells`` centroids in the box
``ranges`` (default ``[0, 1]^d``) by a seeded k-means (Lloyd's iterations) on uniform random
samples of the box; a descriptor's cell is its nearest centroid (Euclidean distance in the
descriptors' own units, as pyribs' CVT archive; ties to the lowest id), ``-1`` outside the
box or NaN. Any dimension: the cells stay ``cells`` however many descriptors there are, where a
Cartesian grid's grow as a power of ``d``.

The grid holds its centroids: its ``config()`` carries them, so a checkpoint rebuilds the
same cells without running k-means again (``grid_from_config``).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from dgtorch.bounds import Bounds, BoundsSpec
from dgtorch.grids import INVALID_CELL, register_grid

DISTANCE_BLOCK = 1 << 22  # distances computed at once, descriptors x centroids (memory bound)


def nearest_centroid(points: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """``(B, d)`` points, ``(C, d)`` centroids -> ``(B,)`` the nearest centroid's id (ties:
    the lowest), in blocks of points so that ``B x C`` distances never sit in memory at once.
    The squared distances are summed coordinate by coordinate (not ``cdist``'s matrix-product
    form, whose rounding can pick another of two nearly equidistant centroids)."""
    rows = max(1, DISTANCE_BLOCK // max(1, centroids.shape[0]))
    out = torch.empty(points.shape[0], dtype=torch.long, device=points.device)
    for start in range(0, points.shape[0], rows):
        block = points[start:start + rows]
        distances = ((block[:, None, :] - centroids[None, :, :]) ** 2).sum(dim=2)
        out[start:start + rows] = distances.argmin(dim=1)  # argmin returns the first minimum
    return out


def kmeans_centroids(cells: int, descriptor_dim: int, samples: int, seed: int, iterations: int,
                     bounds: Bounds | None = None) -> torch.Tensor:
    """``(cells, d)`` float64 centroids: Lloyd's k-means on ``samples`` uniform points of the
    box ``bounds`` (None: ``[0, 1]^d``) drawn from a generator seeded with ``seed`` (CPU,
    float64), started from the first ``cells`` samples, at most ``iterations`` times (it stops
    once no centroid moves); a centroid whose cluster empties keeps its place. Distances are
    the box's own (its units), as the cells' are."""
    generator = torch.Generator().manual_seed(int(seed))
    points = torch.rand(samples, descriptor_dim, generator=generator, dtype=torch.float64)
    if bounds is not None:
        points = bounds.from_unit(points)
    centroids = points[:cells].clone()
    for _ in range(iterations):
        owner = _assign(points, centroids)
        sums = torch.zeros_like(centroids).index_add_(0, owner, points)
        counts = torch.bincount(owner, minlength=cells).to(torch.float64)
        moved = torch.where(counts[:, None] > 0, sums / counts.clamp(min=1)[:, None], centroids)
        if torch.equal(moved, centroids):
            break
        centroids = moved
    return centroids


def _assign(points: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """k-means' assignment step, ``(N,)`` nearest centroids, in blocks of points: ``|x - c|^2
    = |x|^2 - 2 x.c + |c|^2`` by a matrix product, which makes k-means quick; in float64 its
    rounding can only swap two centroids equidistant to ~1e-15."""
    rows = max(1, DISTANCE_BLOCK // max(1, centroids.shape[0]))
    norms = (centroids ** 2).sum(dim=1)
    owner = torch.empty(points.shape[0], dtype=torch.long)
    for start in range(0, points.shape[0], rows):
        block = points[start:start + rows]
        owner[start:start + rows] = (norms - 2 * block @ centroids.T).argmin(dim=1)  # |x|^2: the same per row
    return owner


@register_grid("cvt")
class CVTGrid:
    """``cells`` Voronoi cells of the box ``ranges`` around k-means centroids.

    Args:
        cells: the number of cells (centroids), at least 1.
        descriptor_dim: the descriptors' dimension ``d``.
        ranges: the box, ``[(low, high), ...]`` per dimension or one ``(low, high)``
            (``dgtorch.bounds``; default ``[0, 1]^d``). k-means samples it uniformly.
        samples: uniform samples k-means runs on (default ``max(10 * cells, 10_000)``; at
            least ``cells``).
        seed: the samples' seed: the same arguments give the same centroids.
        iterations: Lloyd's iterations at most (they stop early once nothing moves). k-means
            costs ``cells x samples x iterations`` distances: for large grids give fewer
            samples, or the ``centroids`` of an earlier run.
        centroids: ``(cells, d)`` centroids inside ``ranges`` to use instead of running
            k-means (how ``config()`` rebuilds the grid).
    """

    def __init__(self, cells: int, descriptor_dim: int, samples: int | None = None, seed: int = 0,
                 iterations: int = 20, centroids: Sequence[Sequence[float]] | torch.Tensor | None = None,
                 ranges: BoundsSpec = None):
        self.num_cells, self.descriptor_dim = int(cells), int(descriptor_dim)
        if self.num_cells < 1 or self.descriptor_dim < 1:
            raise ValueError(f"a CVT grid needs cells >= 1 and descriptor_dim >= 1, got {cells} and {descriptor_dim}")
        self.bounds = Bounds.of(ranges, self.descriptor_dim, "ranges")
        self.samples = int(samples) if samples is not None else max(10 * self.num_cells, 10_000)
        if self.samples < self.num_cells:
            raise ValueError(f"samples ({self.samples}) must be at least cells ({self.num_cells})")
        if int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        self.seed, self.iterations = int(seed), int(iterations)
        if centroids is None:
            self.centroids = kmeans_centroids(self.num_cells, self.descriptor_dim, self.samples, self.seed,
                                              self.iterations, self.bounds)
        else:
            self.centroids = _checked_centroids(centroids, self.num_cells, self.bounds)
        self._by_device: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    @property
    def ranges(self) -> list[tuple[float, float]]:
        """``[(low, high), ...]`` per dimension, in the user's units."""
        return self.bounds.pairs()

    def __repr__(self) -> str:
        ranges = "" if self.bounds.is_unit else f", ranges={self.ranges}"
        return f"CVTGrid(cells={self.num_cells}, descriptor_dim={self.descriptor_dim}, seed={self.seed}{ranges})"

    def config(self) -> dict:
        config = {"type": "cvt", "cells": self.num_cells, "descriptor_dim": self.descriptor_dim,
                  "samples": self.samples, "seed": self.seed, "iterations": self.iterations,
                  "centroids": self.centroids.tolist()}
        if not self.bounds.is_unit:
            config["ranges"] = [list(pair) for pair in self.ranges]
        return config

    def _centroids_on(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (device, dtype)
        if key not in self._by_device:
            self._by_device[key] = self.centroids.to(device=device, dtype=dtype)
        return self._by_device[key]

    def index(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, d)`` descriptors -> ``(B,)`` the nearest centroid's id, ``-1`` for a row
        outside ``ranges`` or with a NaN. Distances in the descriptors' dtype (float64
        for integer ones)."""
        if not isinstance(descriptors, torch.Tensor):
            raise TypeError(f"descriptors must be a torch.Tensor, got {type(descriptors).__name__}")
        if descriptors.ndim != 2 or descriptors.shape[1] != self.descriptor_dim:
            raise ValueError(f"descriptors must have shape (B, {self.descriptor_dim}), got {tuple(descriptors.shape)}")
        points = descriptors if descriptors.is_floating_point() else descriptors.to(torch.float64)
        inside = self.bounds.contains(points)  # False for NaN
        safe = torch.where(inside[:, None], points, torch.zeros_like(points))
        cells = nearest_centroid(safe, self._centroids_on(points.device, points.dtype))
        return torch.where(inside, cells, torch.full_like(cells, INVALID_CELL))

    def centers(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(C, d)`` the centroids (each maps back to its own cell)."""
        return self.centroids.to(device=device, dtype=dtype)


def _checked_centroids(values: Sequence[Sequence[float]] | torch.Tensor, cells: int, bounds: Bounds) -> torch.Tensor:
    centroids = torch.as_tensor(values, dtype=torch.float64).detach().cpu().clone()
    if centroids.shape != (cells, bounds.dim):
        raise ValueError(f"centroids must have shape ({cells}, {bounds.dim}), got {tuple(centroids.shape)}")
    if not bool(bounds.contains(centroids).all()):
        raise ValueError(f"centroids must be finite and inside the grid's ranges {bounds.describe()}")
    if math.prod(centroids.shape) and torch.unique(centroids, dim=0).shape[0] != cells:
        raise ValueError("centroids must be distinct (two equal centroids would share a cell)")
    return centroids
