"""The library's extension points as typed protocols: what a new task, grid, container,
selector, evaluator, mutation or evaluation protocol must provide.

These are structural (``typing.Protocol``): a class satisfies one by having the members,
without inheriting from it. The ``runtime_checkable`` ones can be tested with
``isinstance`` (which checks that the members exist, not their signatures). Shapes use
``B`` rows of a batch, ``G`` genes, ``d`` descriptor dimensions, ``C`` cells of a grid,
``D`` slots per cell (the depth), ``R`` replications (1 for a container built without
``replications``) and ``N`` drawn parents.

Every implementation works on the device and dtype of its inputs (or, for a container, of
its own storage) and draws its random numbers only from the ``torch.Generator`` it is
passed, so that a run is reproducible from its seed.

Containers have two contracts: ``ContainerView``, the read side that selectors, metrics,
the loop and the protocols read, and ``Container``, a view that also inserts rows with
``add``. Every container is a view; ``AdaptiveGrid`` and ``ArchiveSamplingGrid``, which
fill only through their protocols' re-evaluations, are views only.

This module imports no other dgtorch module at run time; the records its signatures name
come from ``dgtorch.types`` (``Evaluation``, and the read-only protocols ``SelectionLike``,
``CellStoreLike``, ``AddResultLike`` of the records it only reads), a module at the bottom
of the library that imports nothing from it. So any module may import this one without
creating an import cycle, and it points at nothing above it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch

if TYPE_CHECKING:
    from dgtorch.types import AddResultLike, CellStoreLike, Evaluation, SelectionLike

__all__ = ["Container", "ContainerView", "EvaluationProtocol", "Evaluator", "Grid", "KeyedEvaluator", "Mutation",
           "Selector", "Task"]


@runtime_checkable
class Grid(Protocol):
    """A discretisation of the descriptor space into ``num_cells`` cells.

    ``index``: descriptors ``(B, d)`` (floating point) -> cell ids ``(B,)`` long in
    ``[0, num_cells)``, ``-1`` for a descriptor in no cell (NaN, outside the grid's box,
    outside a polar disk). Optional ``bounds`` (a ``dgtorch.bounds.Bounds``) is the box the
    grid covers, in the descriptors' units: the evaluator's out-of-range policy and noise
    clamp and the pictures read it; a grid without one covers ``[0, 1]^d``. A grid holds
    no tensors of its own state: it works on whatever device and dtype the descriptors
    come in. ``config()`` is a JSON-able dict naming its
    ``type``, from which ``dgtorch.grids.grid_from_config`` rebuilds it (checkpoints store
    it); a grid of your own is rebuilt once its class is registered with
    ``@dgtorch.grids.register_grid("type")``.
    Implementations: ``CartesianGrid``, ``PolarGrid``, ``CVTGrid``.
    """

    descriptor_dim: int
    num_cells: int

    def index(self, descriptors: torch.Tensor) -> torch.Tensor:
        """``(B, d)`` descriptors -> ``(B,)`` long cell ids, ``-1`` where there is no cell."""
        ...

    def centers(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(C, d)``: a descriptor inside each cell, which ``index`` maps back to that cell."""
        ...

    def config(self) -> dict:
        """A JSON-able description the grid can be rebuilt from."""
        ...


@runtime_checkable
class Task(Protocol):
    """A problem to illuminate (``dgtorch.task``; the paper's are in ``tasks/``).

    - ``name``: short identifier used in logs and checkpoints;
    - ``genotype_dim``: ``G``; genotypes live in the task's optional ``genotype_bounds``
      (default ``[0, 1]^G``);
    - ``descriptor_dim``: ``d``;
    - ``fitness_range``: ``(min, max)`` of the raw fitness, ``max > min``, used to
      normalise it to ``[0, 1]``; None (or absent, for ``build_loop``): kept raw;
    - ``grid``: the ``Grid`` its descriptors are binned on, in its ``ranges``;
    - ``phenotype``: genotypes ``(B, G)`` -> phenotypes ``(B, P)``;
    - ``evaluate``: phenotypes ``(B, P)`` -> ``Evaluation`` of raw fitness ``(B,)``,
      descriptors ``(B, d)`` in the grid's ranges and validity ``(B,)`` bool. A row may be
      invalid (``valid`` False), non-finite or have descriptors outside the ranges: it is
      then rejected and counted, not an error (``NoisyEvaluator(out_of_range="clip")``
      clamps such descriptors instead); a wrong type or shape is
      (``dgtorch.task.check_task_output``).

    The paper's synthetic noise is the evaluator's (``NoisyEvaluator``), added when the task
    declares it (``synthetic_noise``, as the paper's tasks do) or the caller asks. A task with noise of its own
    takes it from the call by declaring keyword arguments, ``evaluate(phenotypes, *,
    generator=None)`` (the loop's generator: a run stays reproducible from its seed) and/or
    ``evaluate(phenotypes, *, keys=None)`` (the int64 keys ``(B,)`` of a keyed call, as
    adaptive sampling makes: draw with ``dgtorch.noise.keyed_normal`` from keys mixed with
    a constant of the task's). ``NoisyEvaluator`` reads the signature once; a task taking
    neither is called as ``evaluate(phenotypes)`` (``dgtorch.task``, "Intrinsic noise").

    Optional ``deterministic = True`` promises that row i of ``evaluate`` depends on
    phenotype i alone, the same on every call and in any batch: ``NoisyEvaluator`` then
    asks for each distinct phenotype of a call once (a metric point asks for every elite
    50 times, naive sampling for every offspring N times). Worth declaring for a costly
    task, a simulator; it costs a sort of each batch.
    """

    name: str
    genotype_dim: int
    descriptor_dim: int
    fitness_range: tuple[float, float] | None
    grid: Grid

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, G)`` genotypes -> ``(B, P)`` phenotypes."""
        ...

    def evaluate(self, phenotypes: torch.Tensor) -> Evaluation:
        """``(B, P)`` phenotypes -> ``Evaluation`` with ``(B,)``, ``(B, d)`` and ``(B,)`` fields."""
        ...


@runtime_checkable
class ContainerView(Protocol):
    """The read side of a container: a grid of ``C`` cells of depth ``D`` holding
    individuals, for ``R`` replications at once (``dgtorch.containers``). What selectors,
    metrics, the loop and the evaluation protocols read.

    Storage (views, see ``dgtorch.containers.CellStore``): ``counts`` ``(C,)`` (``(R, C)``
    with replications) members per cell, in slots ``0 .. counts-1``; the flat views over
    all replications' cells ``flat_fitness (R*C, D)`` (NaN in empty slots) and
    ``flat_counts (R*C,)``, where replication ``r``'s cells are ``r*C .. r*C + C - 1``;
    ``store`` the flat buffers themselves (``CellStoreLike``), the one view kernels and
    protocols write through.

    ``random_filled_cells(n, generator)`` draws ``n`` filled cells per replication
    uniformly -> flat ids ``(R*n,)`` and ``valid (R*n,)`` (False for an empty
    replication). ``flat_genotypes(cells (N,), slots (N,))`` -> ``(N, G)``.

    ``state_dict()`` holds plain tensors and a config (``torch.load(weights_only=True)``
    safe); ``load_state_dict`` refuses a state of another shape or kind; ``to(device,
    dtype)`` moves and/or converts it in place. Implementations: every container;
    ``AdaptiveGrid`` and ``ArchiveSamplingGrid`` are views only (their protocols,
    ``AdaptiveSampling`` and ``ArchiveSampling``, fill them).
    """

    kind: str
    grid: Grid
    depth: int
    genotype_dim: int
    descriptor_dim: int
    num_cells: int
    replications: int | None
    num_replications: int
    dtype: torch.dtype

    @property
    def device(self) -> torch.device: ...

    @property
    def store(self) -> CellStoreLike: ...

    @property
    def counts(self) -> torch.Tensor: ...

    @property
    def flat_fitness(self) -> torch.Tensor: ...

    @property
    def flat_counts(self) -> torch.Tensor: ...

    def random_filled_cells(self, n: int, generator: torch.Generator | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` uniform filled cells per replication -> flat ids ``(R*n,)``, valid ``(R*n,)``."""
        ...

    def flat_genotypes(self, cells: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """Genotypes ``(N, G)`` at flat ``cells (N,)`` and ``slots (N,)``."""
        ...

    def filled(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) bool: the cell holds at least one member."""
        ...

    def best_fitness(self) -> torch.Tensor:
        """``(C,)`` (or ``(R, C)``) best stored fitness per cell, NaN where empty."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> ContainerView: ...


@runtime_checkable
class Container(ContainerView, Protocol):
    """A ``ContainerView`` that inserts rows: ``add(genotypes (B, G), fitness (B,),
    descriptors (B, d), replication (B,) | None, generator)`` inserts a batch exactly as if
    its rows arrived one at a time in order; ``replication`` is None for a container built
    without replications, else each row's replication (long). Rows with no cell or
    non-finite values are rejected and counted, never raised on. Returns an
    ``AddResultLike`` of ``(B,)`` bool masks (``dgtorch.containers.AddResult``).
    Implementations: ``DeepGrid``, ``MapElitesGrid``, ``LowSpreadGrid``.
    """

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None, generator: torch.Generator | None = None) -> AddResultLike:
        """Insert ``B`` rows as if one at a time, in order (see the class docstring)."""
        ...


@runtime_checkable
class Selector(Protocol):
    """Parent selection (``dgtorch.selection``): a uniformly random filled cell, then a
    member inside it by an in-cell rule.

    ``selector(container, n, generator)`` draws ``n`` parents per replication -> a
    ``Selection`` of ``N = R*n`` rows (replication ``r``'s first), with ``valid`` False for
    rows of a replication whose container is empty.

    ``in_cell(fitness_rows (N, D), counts_rows (N,), generator)`` is the in-cell rule
    alone -> slots ``(N,)``, for rows whose slots ``0 .. count-1`` are occupied (NaN in the
    others); ``in_cell_draws(..., draws, generator)`` -> ``(N, draws)`` independent draws.
    Metrics re-sample cells with them, as the variant itself would. Implementations:
    ``RouletteSelector``, ``EliteSelector``, ``UniformSelector``.
    """

    def __call__(self, container: ContainerView, n: int, generator: torch.Generator | None = None
                 ) -> SelectionLike:
        """Draw ``n`` parents per replication of ``container``."""
        ...

    def in_cell(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """One member per row: ``(N, D), (N,) -> (N,)`` slots."""
        ...

    def in_cell_draws(self, fitness_rows: torch.Tensor, counts_rows: torch.Tensor, draws: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """``draws`` independent members per row: ``(N, D), (N,) -> (N, draws)`` slots."""
        ...


@runtime_checkable
class Evaluator(Protocol):
    """Evaluates genotypes for the search and the metrics (``dgtorch.noise.NoisyEvaluator``).

    ``evaluator(genotypes (B, G), generator)`` -> ``Evaluation`` of normalised (possibly
    noisy) fitness ``(B,)``, descriptors ``(B, d)`` in the grid's ranges and validity ``(B,)``;
    rows the task marks invalid or returns non-finite values for have ``valid`` False
    (``NoisyEvaluator`` also those whose descriptors leave the grid's ranges, by default).
    Every call counts ``B`` evaluations against the budget. Noise comes from
    ``generator`` only. The library checks what an evaluator returns where it calls one
    (``dgtorch.task.check_evaluator_output``): anything but a ``dgtorch.Evaluation`` of
    these shapes and dtypes (float, float, bool) is a ``TypeError`` or ``ValueError``.
    """

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> Evaluation:
        """``(B, G)`` genotypes -> ``Evaluation`` of ``B`` rows."""
        ...


@runtime_checkable
class KeyedEvaluator(Evaluator, Protocol):
    """An ``Evaluator`` that can also draw its noise from integer keys, as adaptive
    sampling needs (``dgtorch.protocols.adaptive``): with ``keys (B,)`` int64 each row's noise is a
    fixed function of its key (``dgtorch.noise.keyed_normal``) and ``generator`` is not
    used, so a sample re-drawn later, or in another order, is the same sample."""

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None,
                 keys: torch.Tensor | None = None) -> Evaluation:
        """``(B, G)`` genotypes (and optional ``(B,)`` keys) -> ``Evaluation`` of ``B`` rows."""
        ...


@runtime_checkable
class Mutation(Protocol):
    """A variation operator (``dgtorch.variation``): ``mutation(genotypes (B, G),
    generator)`` -> offspring ``(B, G)`` in the genotype bounds, a new tensor (parents unchanged),
    same device and dtype. Implementations: ``PolynomialMutation``, ``GaussianMutation``, ``IsoLineVariation``."""

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(B, G)`` parents -> ``(B, G)`` offspring."""
        ...


@runtime_checkable
class EvaluationProtocol(Protocol):
    """How a batch of offspring is evaluated and handed to a container
    (``dgtorch.protocols``).

    ``protocol(container, genotypes (B, G), replication (B,) long, evaluator, generator)``
    evaluates the offspring (once, N times, or adaptively), inserts them into
    ``container`` (``replication`` gives each row's replication; a container without
    replications gets ``replication=None`` in its ``add``) and returns the evaluations it
    spent per replication, ``(R,)`` long. A protocol takes the containers it names in its
    ``accepts`` class attribute (classes, or ``Container`` for any with an ``add``) and
    refuses others with a ``TypeError``. Every call of the evaluator on a genotype counts,
    re-evaluations of members already stored included: that is the budget the paper's
    comparison runs on. Implementations: ``SingleEvaluation``, ``ExplicitAveraging``,
    ``LowSpreadSampling`` (ME-LS), ``AdaptiveSampling`` (which needs a ``KeyedEvaluator`` and an
    ``AdaptiveGrid``), ``ArchiveSampling``, ``ParallelAdaptiveSampling`` and
    ``ExtractMapElites`` (an ``ArchiveSamplingGrid``).

    Each of those is written as a generator of evaluation requests, ``requests(container,
    genotypes, replication, generator)`` (``dgtorch.protocols.base.RequestProtocol``,
    ``dgtorch.requests``), which ``__call__`` drives with the evaluator; the loop's
    ``step()`` and ``AskTell`` drive ``requests`` themselves. A protocol with only a
    ``__call__`` satisfies this contract too, and runs in ``step()`` but not under ``AskTell``.
    """

    def __call__(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None) -> torch.Tensor:
        """Evaluate and insert ``B`` offspring -> ``(R,)`` long evaluations spent."""
        ...
