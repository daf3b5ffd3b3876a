"""The base of the grid containers: ``CellContainer``, cells of fixed depth over flat storage.

Every container stores, for ``R`` replications of ``C`` cells of depth ``D``:

- ``genotypes``   ``(C, D, G)``  (``(R, C, D, G)`` when built with ``replications=R``)
- ``fitness``     ``(C, D)``
- ``descriptors`` ``(C, D, d)``
- ``counts``      ``(C,)``  members per cell; slots ``0 .. counts-1`` are occupied.

The public tensors are views of flat buffers (``dgtorch.containers.store``) with one extra
"scratch" row where batched inserts aim the rows that must not land; the checks of a
container's arguments and ``add`` batches are ``dgtorch.containers.input_checks``'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import torch

from dgtorch.bounds import Bounds, BoundsSpec
from dgtorch.containers.filled import draw_filled, register_filled
from dgtorch.containers.input_checks import (
    GenotypeBounds,
    OffGridWarning,
    as_tensors,
    check_batch,
    check_float_dtype,
    whole_number,
)
from dgtorch.containers.members import Member, elite_slots, member_columns, member_slots, records, to_dataframe
from dgtorch.containers.restore import build_from_config, register_container_kind, restore_as, state_config
from dgtorch.containers.state_checks import check_cell_state, check_members
from dgtorch.containers.store import CellStore, free_memory_below

# re-exported (``x as x``): importable from here, as before the storage had its own module
from dgtorch.containers.store import device_memory_bytes as device_memory_bytes
from dgtorch.containers.store import valid_rows_of as valid_rows_of
from dgtorch.containers.store import write_rows as write_rows
from dgtorch.interfaces import Grid, Selector
from dgtorch.selection import default_selector


class VariantSettings(Protocol):
    """What ``for_variant`` reads of a variant's spec (``dgtorch.variants.VariantSpec``)."""

    @property
    def depth(self) -> int: ...

    @property
    def drift(self) -> bool: ...

GIB = 1 << 30


@dataclass(frozen=True)
class AddResult:
    """What an ``add`` did with each row of the batch, all ``(B,)``.

    ``inserted``: the row was written into the container (valid rows that won their slot
    at the moment of arrival). ``survived``: the row is still in the container after the
    whole batch (a later row of the same batch may have overwritten it). ``rejected``: the
    row was invalid (cell -1, non-finite fitness, descriptor or genotype) and not written.
    """

    inserted: torch.Tensor
    survived: torch.Tensor
    rejected: torch.Tensor


class CellContainer:
    """Base of the grid containers: storage, validation, views, member tables and
    (de)serialisation.

    A subclass that sets its own ``kind`` is registered under it when defined, so that
    ``load_container`` / ``CellContainer.from_state_dict`` can rebuild it from a state.
    """

    kind = "cells"
    uses_filled_list = True  # False where cells can empty again (counts are then the truth)
    member_type: type = Member  # what iterating over the container yields (fields: data()'s keys)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:
            register_container_kind(cls)

    def __init__(self, grid: Grid, genotype_dim: int, *, depth: int, replications: int | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                 genotype_bounds: BoundsSpec = None, out_of_bounds: str = "reject"):
        depth = whole_number("depth", depth)
        genotype_dim = whole_number("genotype_dim", genotype_dim)
        replications = None if replications is None else whole_number("replications", replications)
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if genotype_dim < 1:
            raise ValueError(f"genotype_dim must be >= 1, got {genotype_dim}")
        if replications is not None and replications < 1:
            raise ValueError(f"replications must be >= 1 or None, got {replications}")
        check_float_dtype(dtype)
        self.grid = grid
        self.warn_off_grid = OffGridWarning(type(grid).__name__)  # add: rows in no cell, warned once
        self.depth = depth
        self.genotype_dim = genotype_dim
        self.genotype_bounds = None if genotype_bounds is None else Bounds.of(genotype_bounds, genotype_dim,
                                                                              "genotype_bounds")
        self.genotype_check = GenotypeBounds(self.genotype_bounds, out_of_bounds)  # add: refused or clipped
        self.descriptor_dim = grid.descriptor_dim
        self.replications = replications
        self.num_replications = 1 if replications is None else replications
        self.num_cells = grid.num_cells
        self.dtype = dtype
        self._allocate(torch.device(device) if device is not None else torch.device("cpu"))

    # ----------------------------------------------------------------- storage
    def _allocate(self, device: torch.device) -> None:
        self._check_fits(device)
        slots = self.num_replications * self.num_cells * self.depth + 1  # + scratch row
        cells = self.num_replications * self.num_cells + 1
        self._genotypes = torch.zeros(slots, self.genotype_dim, device=device, dtype=self.dtype)
        self._fitness = torch.full((slots,), float("nan"), device=device, dtype=self.dtype)
        self._descriptors = torch.zeros(slots, self.descriptor_dim, device=device, dtype=self.dtype)
        self._counts = torch.zeros(cells, device=device, dtype=torch.long)
        # Filled cells of each replication, in order of first arrival: entries
        # [r*C, r*C + num_filled[r]) hold replication r's filled (local) cell ids.
        self._filled_list = torch.zeros(cells, device=device, dtype=torch.long)
        self.num_filled = torch.zeros(self.num_replications, device=device, dtype=torch.long)
        self.num_rejected = torch.zeros(self.num_replications, device=device, dtype=torch.long)
        # The views every generation reads, built once here rather than on each read.
        self._store = CellStore(self._genotypes, self._fitness, self._descriptors, self._counts, self.num_rejected,
                                self.depth, self.num_cells)
        self._flat_fitness, self._flat_counts = self._fitness[:-1].view(-1, self.depth), self._counts[:-1]
        self._filled_rows = self._filled_list[:-1].view(self.num_replications, self.num_cells)
        self._filled_column = self.num_filled[:, None]  # (R, 1)
        self._extra_allocate(device)

    def _extra_allocate(self, device: torch.device) -> None:
        """Hook for per-individual state of subclasses (its size: ``_extra_bytes``).

        Tensors that are state belong in ``_state_tensors``; any other is scratch, at its
        neutral value between calls (``to`` allocates it afresh)."""

    def _extra_bytes(self, slots: int, cells: int) -> int:
        """Bytes ``_extra_allocate`` allocates, for ``slots`` slot rows and ``cells`` cell
        rows (scratch rows included)."""
        return 0

    @property
    def nbytes(self) -> int:
        """Bytes of the container's storage (every tensor it allocates, scratch included),
        computed from its shape: what a new container is checked against the device's memory."""
        r, c = self.num_replications, self.num_cells
        slots, cells = r * c * self.depth + 1, r * c + 1
        item = self.dtype.itemsize
        per_slot = item * (self.genotype_dim + 1 + self.descriptor_dim)  # genotypes, fitness, descriptors
        per_cell = 8 * 2  # counts, filled list
        return slots * per_slot + cells * per_cell + 8 * 2 * r + self._extra_bytes(slots, cells)

    def _check_fits(self, device: torch.device) -> None:
        """Refuse, before allocating, a container larger than the memory of ``device``."""
        needed = self.nbytes
        limit = free_memory_below(needed, device)
        if limit is None:
            return
        raise MemoryError(
            f"{type(self).__name__} of {self.num_cells} cells x depth {self.depth} x {self.num_replications} "
            f"replication(s), genotypes of {self.genotype_dim} genes, descriptors of {self.descriptor_dim} "
            f"dimensions ({str(self.dtype).removeprefix('torch.')}), needs {needed / GIB:.2f} GiB, more than the "
            f"{limit / GIB:.2f} GiB free on {device}: use a coarser grid, a smaller depth or fewer "
            "replications")

    @property
    def device(self) -> torch.device:
        return self._genotypes.device

    @property
    def store(self) -> CellStore:
        """The flat storage (see ``CellStore``)."""
        return self._store

    @property
    def scratch_cell(self) -> int:
        return self._counts.shape[0] - 1

    def _view(self, flat: torch.Tensor, *trailing: int) -> torch.Tensor:
        shape = (self.num_cells, self.depth, *trailing)
        if self.replications is not None:
            shape = (self.num_replications, *shape)
        return flat[:-1].view(shape)

    @property
    def genotypes(self) -> torch.Tensor:
        """``(C, D, G)`` (or ``(R, C, D, G)``); slots past ``counts`` hold stale values."""
        return self._view(self._genotypes, self.genotype_dim)

    @property
    def fitness(self) -> torch.Tensor:
        """``(C, D)`` (or ``(R, C, D)``); NaN in empty slots."""
        return self._view(self._fitness)

    @property
    def descriptors(self) -> torch.Tensor:
        """``(C, D, d)`` (or ``(R, C, D, d)``)."""
        return self._view(self._descriptors, self.descriptor_dim)

    @property
    def counts(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) members per cell."""
        counts = self._counts[:-1]
        return counts if self.replications is None else counts.view(self.num_replications, self.num_cells)

    # Flat views used by selectors and metrics: cells of all replications in one axis.
    @property
    def flat_fitness(self) -> torch.Tensor:
        """``(R*C, D)``."""
        return self._flat_fitness

    @property
    def flat_counts(self) -> torch.Tensor:
        """``(R*C,)``."""
        return self._flat_counts

    def flat_genotypes(self, cells: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """Genotypes ``(N, G)`` at flat ``cells (N,)`` and ``slots (N,)``."""
        if self.depth == 1:  # the only slot: slots are all 0
            return self._genotypes.index_select(0, cells)
        return self._genotypes.index_select(0, slots.add(cells, alpha=self.depth))  # cells * depth + slots

    def flat_descriptors(self, cells: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        return self._descriptors.index_select(0, slots.add(cells, alpha=self.depth))

    # -------------------------------------------------------------- sampling
    def sample(self, n: int, generator: torch.Generator | None = None, selector: Selector | None = None):
        """Draw ``n`` parents per replication -> ``Selection`` of ``R*n`` rows, with
        ``selector`` (default: the paper's for this container,
        ``dgtorch.selection.default_selector``).

        Raises:
            ValueError: a replication holds no member (a selector called directly returns
                rows with ``valid`` False for it instead).
        """
        empty = torch.nonzero(self.flat_counts.view(self.num_replications, self.num_cells).sum(dim=1) == 0)
        if empty.numel():
            where = ("it holds no member" if self.replications is None else
                     f"replications {empty.squeeze(1).tolist()} of {self.num_replications} hold no member")
            raise ValueError(f"cannot sample from this {type(self).__name__}: {where} (a selector called "
                             "directly, e.g. RouletteSelector()(container, n), returns rows with valid=False "
                             "for an empty replication instead)")
        return (selector or default_selector(self))(self, n, generator)

    def random_filled_cells(self, n: int, generator: torch.Generator | None = None):
        """``n`` filled cells per replication, uniformly -> flat ids ``(R*n,)``, valid ``(R*n,)``.

        Draws from the list of filled cells, so the cost does not grow with the grid.
        ``valid`` is False for a replication with no filled cell.
        """
        return draw_filled(self._filled_rows, self._filled_column, n, generator)

    def _register_filled(self, cells: torch.Tensor, new: torch.Tensor, grouped: bool) -> None:
        """Append flat ``cells (B,)`` flagged ``new`` (newly filled, each cell once) to the
        filled lists (``dgtorch.containers.filled``). ``grouped``: rows are already ordered by
        replication."""
        register_filled(self._filled_list, self.num_filled, cells, new, grouped)

    # ------------------------------------------------------------------ views
    def occupied(self) -> torch.Tensor:
        """``(..., C, D)`` bool: slot holds a member."""
        slots = torch.arange(self.depth, device=self.device)
        return slots < self.counts[..., None]

    def filled(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) bool: cell holds at least one member."""
        return self.counts > 0

    def best_fitness(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) best member's fitness per cell, NaN for empty cells."""
        f = self.fitness.masked_fill(~self.occupied(), float("-inf")).amax(dim=-1)
        return f.masked_fill(~self.filled(), float("nan"))

    def mean_fitness(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) mean member fitness per cell, NaN for empty cells."""
        occupied = self.occupied()
        total = self.fitness.masked_fill(~occupied, 0.0).sum(dim=-1)
        return total / self.counts.to(self.dtype)  # 0/0 = NaN for empty cells

    def best_members(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per cell, the best member's genotype ``(..., C, G)`` and fitness ``(..., C)``."""
        f = self.fitness.masked_fill(~self.occupied(), float("-inf"))
        slot = f.argmax(dim=-1, keepdim=True)
        genotypes = torch.gather(self.genotypes, -2,
                                 slot[..., None].expand(*slot.shape, self.genotype_dim)).squeeze(-2)
        return genotypes, self.best_fitness()

    def size(self) -> torch.Tensor:
        """Number of individuals stored, ``()`` (or ``(R,)``)."""
        return self.counts.sum(dim=-1)

    # --------------------------------------------------------- member tables
    def __len__(self) -> int:
        """Members stored, over all replications."""
        return int(self.flat_counts.sum())

    def data(self) -> dict[str, torch.Tensor]:
        """Every stored member, ``N`` rows ordered by (replication, cell, slot):
        ``genotypes (N, G)``, ``fitness (N,)``, ``descriptors (N, d)``, ``cell (N,)`` (in its
        replication), ``slot (N,)``, ``replication (N,)`` (zeros without replications),
        plus the kind's per-member extras (``dgtorch.containers.members``)."""
        return self._member_table(member_slots(self.flat_counts, self.depth))

    def elites(self) -> dict[str, torch.Tensor]:
        """The best member of each filled cell (ties: the lowest slot, as ``best_members``),
        in the layout of ``data()``: ``F`` rows, one per filled cell, by (replication, cell)."""
        return self._member_table(elite_slots(self.flat_fitness, self.flat_counts))

    def __iter__(self) -> Iterator[Member]:
        """One ``member_type`` record per member, in the order of ``data()``."""
        return iter(records(self.data(), self.member_type))

    def to_pandas(self):
        """``data()`` as a pandas DataFrame: columns replication, cell, slot, fitness,
        genotype_0 .. genotype_{G-1}, descriptor_0 .., then the kind's extras.

        Raises:
            ImportError: pandas is not installed (it is not a dependency of dgtorch).
        """
        return to_dataframe(self.data(), f"{type(self).__name__}.to_pandas()")

    def _member_table(self, slots: torch.Tensor) -> dict[str, torch.Tensor]:
        """The table of the members at flat ``slots (N,)``."""
        return {**member_columns(self, slots), **self._extra_member_columns(slots)}

    def _extra_member_columns(self, slots: torch.Tensor) -> dict[str, torch.Tensor]:
        """Hook: a kind's per-member columns at flat ``slots (N,)`` (fields of its ``member_type``)."""
        return {}

    # -------------------------------------------------------------- checking
    def _check_batch(self, genotypes, fitness, descriptors, replication):
        """Validate shapes, dtypes and devices of an ``add`` batch; returns ``replication``
        (``dgtorch.containers.input_checks.check_batch``)."""
        return check_batch(genotypes, fitness, descriptors, replication, genotype_dim=self.genotype_dim,
                           descriptor_dim=self.descriptor_dim, device=self.device, replications=self.replications)

    def batch_tensors(self, genotypes: Any, fitness: Any, descriptors: Any, replication: Any) -> tuple[Any, ...]:
        """An ``add`` batch given as array-likes (numpy, lists) as tensors on this container's
        device: the values in its dtype, ``replication`` as long; tensors pass unchanged."""
        tensor = torch.Tensor
        if (isinstance(genotypes, tensor) and isinstance(fitness, tensor) and isinstance(descriptors, tensor)
                and (replication is None or isinstance(replication, tensor))):
            return genotypes, fitness, descriptors, replication  # the loop's case, on every generation
        values = as_tensors(genotypes, fitness, descriptors, dtype=self.dtype, device=self.device)
        return (*values, *as_tensors(replication, dtype=torch.long, device=self.device))

    def insert_cells(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
                     replication: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """What an ``add`` inserts: the batch's ``genotypes (B, G)`` (clipped into the
        genotype bounds under ``out_of_bounds="clip"``) and flat cells ``(B,)``, -1 (rejected)
        where the descriptor has no cell or, under ``"reject"``, the genotype leaves the
        bounds; each case warned once with its count."""
        cells = self.flat_cells(descriptors, replication)
        self.warn_off_grid(cells, fitness)
        return self.genotype_check.apply(genotypes, cells)

    def flat_cells(self, descriptors: torch.Tensor, replication: torch.Tensor | None) -> torch.Tensor:
        """Flat cell ids ``(B,)`` of a batch's descriptors (``replication * C + cell``), -1
        where the descriptor has no cell."""
        cells = self.grid.index(descriptors)
        if replication is None:
            return cells
        return torch.where(cells >= 0, cells + replication * self.num_cells, cells)

    # -------------------------------------------------------- serialisation
    def config(self) -> dict:
        # the unit genotype box and the default policy are left out: a config says what it said before they existed
        return {"kind": self.kind, "grid": self.grid.config(), "depth": self.depth,
                "genotype_dim": self.genotype_dim, "replications": self.replications,
                "dtype": str(self.dtype).removeprefix("torch."), **self.genotype_check.config()}

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        """The tensors that make up the state, as views (without the scratch rows)."""
        return {"genotypes": self._genotypes[:-1], "fitness": self._fitness[:-1],
                "descriptors": self._descriptors[:-1], "counts": self._counts[:-1],
                "filled_list": self._filled_list[:-1], "num_filled": self.num_filled,
                "num_rejected": self.num_rejected}

    def state_dict(self) -> dict:
        """Plain tensors and a config dict; safe for ``torch.load(weights_only=True)``."""
        return {"config": self.config(),
                "tensors": {k: v.detach().clone() for k, v in self._state_tensors().items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore from ``state_dict()``.

        Raises:
            ValueError: the state is of another shape or kind, its counts, fitness and filled
                lists disagree, or a member holds what ``add`` refuses (a non-finite gene,
                fitness or descriptor, a descriptor in no cell of the grid); the message
                names the tensor and the first bad cell and slot. Nothing is loaded then.
        """
        if state_config(state) != self.config():
            raise ValueError(f"container state does not match this container:\n"
                             f"  state:     {state['config']}\n  container: {self.config()}")
        own = self._state_tensors()
        tensors = state["tensors"]
        if set(tensors) != set(own):
            raise ValueError(f"container state has tensors {sorted(tensors)}, expected {sorted(own)}")
        for name, target in own.items():
            value = tensors[name]
            if not isinstance(value, torch.Tensor) or value.shape != target.shape or value.dtype != target.dtype:
                raise ValueError(f"container state tensor {name!r} has the wrong shape or dtype")
        check_cell_state(tensors["counts"], tensors["filled_list"], tensors["num_filled"],
                          tensors["fitness"], self.depth, self.num_replications, self.num_cells,
                          self.uses_filled_list)
        check_members(tensors["genotypes"], tensors["descriptors"], tensors["counts"], self.grid, self.depth,
                       self.num_replications, self.num_cells)
        for name, target in own.items():
            target.copy_(tensors[name])

    @classmethod
    def for_variant(cls, spec: VariantSettings, grid: Grid, genotype_dim: int, replications: int | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **genotype_options: Any) -> "CellContainer":
        """An empty container of this kind for a variant (``dgtorch.variants.build_loop``
        builds every kind through it): ``spec`` gives its ``depth`` (a kind with settings of
        its own reads them in its override, e.g. ``AdaptiveGrid``'s ``drift``);
        ``genotype_options``: ``genotype_bounds`` and ``out_of_bounds``."""
        return cls(grid, genotype_dim, depth=spec.depth, replications=replications, device=device, dtype=dtype,
                   **genotype_options)

    @classmethod
    def from_config(cls, config: dict, device: torch.device | str | None = None) -> "CellContainer":
        """An empty container built from ``config()`` (``dgtorch.containers.restore.build_from_config``:
        the grid from ``config["grid"]``, every other key but ``kind`` and ``dtype`` a keyword
        argument of the constructor).

        Raises:
            ValueError: the config is of another kind, has an unknown dtype, or has keys
                the constructor does not take (or lacks ones it needs).
        """
        return build_from_config(cls, config, device)

    @classmethod
    def from_state_dict(cls, state: dict, device: torch.device | str | None = None) -> "CellContainer":
        """Build a container from ``state_dict()`` and load it: this class when it has the
        state's kind, else the class registered for the kind if it is a subclass of this one
        (``load_container`` does the same for any kind).

        Raises:
            ValueError: the state holds another kind of container, or is not a valid state.
        """
        return restore_as(cls, state, device)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "CellContainer":
        """Move the storage to ``device`` and/or convert its floating storage (genotypes,
        fitness, descriptors) to ``dtype``, in place; returns ``self``.

        The state (``_state_tensors``) is copied into storage allocated afresh (checked
        against the target's memory), so scratch tensors keep their neutral values and
        tensors of a fixed dtype (``AdaptiveGrid``'s float64 sums) keep it. Values are
        rounded to a narrower ``dtype``. Without a change, nothing is copied.
        """
        device = self.device if device is None else torch.device(device)
        dtype = self.dtype if dtype is None else dtype
        check_float_dtype(dtype)
        if device == self.device and dtype == self.dtype:
            return self
        state, before = self._state_tensors(), dict(vars(self))
        try:
            self.dtype = dtype
            self._allocate(device)
            for name, target in self._state_tensors().items():
                target.copy_(state[name])
        except BaseException:
            vars(self).clear()
            vars(self).update(before)
            raise
        return self

    def __repr__(self) -> str:
        reps = "" if self.replications is None else f", replications={self.replications}"
        return (f"{type(self).__name__}({self.grid!r}, genotype_dim={self.genotype_dim}, depth={self.depth}"
                f"{reps}, device={self.device})")

