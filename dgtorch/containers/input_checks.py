"""The checks of what a container is given: its constructor's numbers and dtype, and the
batches passed to ``add``.

Each raises with a message that names the argument, the shape or type it must have and
what it got; none of them changes anything. (The checks a loaded state passes are
``dgtorch.containers.state_checks``'s.)
"""

from __future__ import annotations

import operator
import warnings
from typing import Any

import torch

from dgtorch.checks import sampled_check


def whole_number(name: str, value: Any) -> int:
    """``value`` as an int; TypeError for a float, a bool or anything not integral."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an int, got the bool {value}")
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an int, got {value!r} ({type(value).__name__})") from None


def check_float_dtype(dtype: torch.dtype) -> None:
    """TypeError unless ``dtype`` is a floating point ``torch.dtype``."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating point dtype, got {dtype}")


def check_batch(genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
                replication: torch.Tensor | None, *, genotype_dim: int, descriptor_dim: int,
                device: torch.device, replications: int | None) -> torch.Tensor | None:
    """Validate shapes, dtypes and devices of an ``add`` batch for a container of
    ``genotype_dim`` genes, ``descriptor_dim`` descriptor dimensions and ``replications``
    (None: none) on ``device``.

    Args:
        genotypes: ``(B, G)`` floating point.
        fitness: ``(B,)`` floating point.
        descriptors: ``(B, d)`` floating point.
        replication: ``(B,)`` long indices in ``[0, R)``, or None for a container without
            replications.

    Returns:
        ``replication`` (None without replications).

    Raises:
        TypeError: a batch tensor that is not a floating point tensor.
        ValueError: a wrong shape or device, or ``replication`` missing, superfluous or out
            of range.
    """
    for name, value in (("genotypes", genotypes), ("fitness", fitness), ("descriptors", descriptors)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if not value.is_floating_point():
            raise TypeError(f"{name} must be floating point, got {value.dtype}")
        if value.device != device:
            raise ValueError(f"{name} is on {value.device} but the container is on {device}")
    if genotypes.ndim != 2 or genotypes.shape[1] != genotype_dim:
        rows = genotypes.shape[0] if genotypes.ndim == 2 else "B"
        raise ValueError(f"genotypes must have shape ({rows}, {genotype_dim}) (one row of "
                         f"genotype_dim={genotype_dim} genes per individual), got {tuple(genotypes.shape)}")
    b = genotypes.shape[0]  # the batch size: the other tensors must agree with genotypes
    matching = f"to match genotypes {tuple(genotypes.shape)}"
    if fitness.shape != (b,):
        raise ValueError(f"fitness must have shape ({b},) {matching}, got {tuple(fitness.shape)}")
    if descriptors.shape != (b, descriptor_dim):
        raise ValueError(f"descriptors must have shape ({b}, {descriptor_dim}) {matching}, "
                         f"got {tuple(descriptors.shape)}")
    if replication is None:
        if replications is not None:
            raise ValueError("this container holds several replications: pass replication=(B,) indices")
        return None
    if replications is None:
        raise ValueError("this container has no replications: call add without replication")
    if not isinstance(replication, torch.Tensor) or replication.dtype != torch.long or replication.shape != (b,):
        given = (f"{str(replication.dtype).removeprefix('torch.')} {tuple(replication.shape)}"
                 if isinstance(replication, torch.Tensor) else type(replication).__name__)
        raise ValueError(f"replication must be a long tensor of shape ({b},) {matching}, got {given}")
    if replication.device != device:
        raise ValueError(f"replication is on {replication.device} but the container is on {device}")
    if bool(((replication < 0) | (replication >= replications)).any()):
        raise ValueError(f"replication indices must lie in [0, {replications})")
    return replication


class OffGridWarning:
    """A container's warning, once, when an add has rows with a finite fitness whose
    descriptors are in no cell (outside the grid, or NaN): rejected and counted in
    ``num_rejected``. Called with ``(cells, fitness)`` on each add; it checks the adds
    ``dgtorch.checks.sampled_check`` picks (each check a host sync)."""

    def __init__(self, grid_name: str) -> None:
        self.grid_name, self.adds, self.warned = grid_name, 0, False

    def __call__(self, cells: torch.Tensor, fitness: torch.Tensor) -> None:
        self.adds += 1
        if self.warned or not sampled_check(self.adds):
            return
        count = int(((cells < 0) & torch.isfinite(fitness)).sum())
        if count:
            self.warned = True
            warnings.warn(f"{count} of {cells.shape[0]} rows of one add had descriptors in no cell of the "
                          f"{self.grid_name} (outside it, or NaN) and were rejected (num_rejected counts them); "
                          "scale the descriptors into the grid, or clip them (NoisyEvaluator(out_of_range='clip')); "
                          "this container warns once", RuntimeWarning, stacklevel=3)


def as_tensors(*values: Any, dtype: torch.dtype, device: torch.device) -> tuple[Any, ...]:
    """Each of ``values`` that is not a tensor (a numpy array, a list) as a tensor of
    ``dtype`` on ``device``, the way ``AskTell.tell`` takes its answers; tensors and None
    pass unchanged (``check_batch`` then checks them as they are)."""
    return tuple(v if v is None or isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=dtype, device=device)
                 for v in values)
