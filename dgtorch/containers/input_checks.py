"""The checks of what a container is given: its constructor's numbers and dtype, and the
batches passed to ``add``.

Each raises with a message that names the argument, the shape or type it must have and
what it got; none of them changes anything. (The checks a loaded state passes are
``dgtorch.containers.state_checks``'s.)
"""

from __future__ import annotations

import operator
import warnings
from typing import TYPE_CHECKING, Any

import torch

from dgtorch.checks import sampled_check

if TYPE_CHECKING:
    from dgtorch.bounds import Bounds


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
                          "this container warns once", RuntimeWarning, stacklevel=4)


def as_tensors(*values: Any, dtype: torch.dtype, device: torch.device) -> tuple[Any, ...]:
    """Each of ``values`` that is not a tensor (a numpy array, a list) as a tensor of
    ``dtype`` on ``device``, the way ``AskTell.tell`` takes its answers; tensors and None
    pass unchanged (``check_batch`` then checks them as they are)."""
    return tuple(v if v is None or isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=dtype, device=device)
                 for v in values)


OUT_OF_BOUNDS_POLICIES = ("reject", "clip")  # what a container's add does with genotypes outside its bounds


class GenotypeBounds:
    """A container's genotype box (``dgtorch.bounds.Bounds``; None, the default: any finite
    genotype, as before bounds existed) and what its ``add`` does with a row whose genotype
    leaves the box:

    - ``"reject"`` (default): the row is refused and counted in ``num_rejected``, like a row
      in no cell;
    - ``"clip"``: each gene is clamped into its bounds and the row inserted.

    NaN genes are refused under both. The first add that had such rows warns once with
    their count (checked on the adds ``dgtorch.checks.sampled_check`` picks; the rule itself
    applies to every row of every add). The library's own operators (uniform initial
    genotypes, the mutations ``build_loop`` builds) keep genotypes inside the task's
    bounds, so in such a loop neither happens. The containers that only their protocols
    fill (``AdaptiveGrid``, ``ArchiveSamplingGrid``: no ``add``) take the loop's offspring
    as they come and do not check them.
    """

    def __init__(self, bounds: "Bounds | None", policy: str = "reject") -> None:
        if policy not in OUT_OF_BOUNDS_POLICIES:
            raise ValueError(f"out_of_bounds must be one of {OUT_OF_BOUNDS_POLICIES}, got {policy!r}")
        self.bounds, self.policy = bounds, policy
        self.adds, self.warned = 0, False

    def config(self) -> dict:
        """The container config's keys for these bounds: none without bounds under the
        default policy, so that a config says what it said before bounds existed."""
        config: dict = {}
        if self.bounds is not None:
            pairs = [list(pair) for pair in self.bounds.pairs()]
            config["genotype_bounds"] = pairs[0] if all(p == pairs[0] for p in pairs) else pairs
        if self.policy != "reject":
            config["out_of_bounds"] = self.policy
        return config

    def apply(self, genotypes: torch.Tensor, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``genotypes (B, G)`` and flat ``cells (B,)`` as the insert must take them: clipped,
        or with ``cells`` at -1 for the rows outside (``"reject"``); unchanged without bounds."""
        if self.bounds is None:
            return genotypes, cells
        inside = self.bounds.contains(genotypes)  # False for NaN
        self.adds += 1
        if not self.warned and sampled_check(self.adds):
            self._warn(inside, cells, genotypes)
        if self.policy == "clip":
            return self.bounds.clamp(genotypes), cells
        return genotypes, torch.where(inside, cells, -1)

    def _warn(self, inside: torch.Tensor, cells: torch.Tensor, genotypes: torch.Tensor) -> None:
        assert self.bounds is not None  # apply() checks
        count = int(((~inside) & (cells >= 0) & ~torch.isnan(genotypes).any(dim=1)).sum())
        if not count:
            return
        self.warned = True
        what = ("were rejected (num_rejected counts them; out_of_bounds='clip' clamps them into the bounds instead)"
                if self.policy == "reject" else "were clamped into them (out_of_bounds='clip')")
        warnings.warn(f"{count} of {genotypes.shape[0]} rows of one add had genotypes outside the container's "
                      f"genotype_bounds {self.bounds.describe()} and {what}; this container warns once",
                      RuntimeWarning, stacklevel=5)
