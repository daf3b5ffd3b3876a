"""A user's problem, declared without writing a class: ``Problem(genotype_dim, grid, ...)``.

``Problem`` is a task (``dgtorch.interfaces.Task``) built from its parts: the genotype size
and bounds, the grid (which carries the descriptor ranges), optionally a fitness range and
an evaluation function. ``build_loop(name, problem)`` runs any variant on it, and ``AskTell``
drives one whose evaluations are answered from outside (then ``evaluate`` is not needed)::

    grid = CartesianGrid((100, 100), ranges=[(-256, 256), (-256, 256)])
    problem = Problem(genotype_dim=100, grid=grid, genotype_bounds=(-5.12, 5.12),
                      evaluate=lambda x: (fitness_of(x), measures_of(x)))
    loop = build_loop("deep-grid", problem)

A problem adds no synthetic noise: its evaluations are taken as they come (give the loop
``fitness_noise=`` / ``descriptor_noise=`` to add some).
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

import torch

from dgtorch.bounds import Bounds, BoundsSpec
from dgtorch.interfaces import Grid
from dgtorch.task import describe_callable, task_noise_arguments
from dgtorch.types import Evaluation

__all__ = ["Problem"]


class Problem:
    """A task from its parts.

    Args:
        genotype_dim: ``G``, the genes of a genotype.
        grid: the descriptor space's cells (``CartesianGrid``, ``PolarGrid``, ``CVTGrid`` or
            your own); its ``ranges`` are the descriptors' units. ``descriptor_dim`` is the
            grid's.
        evaluate: ``evaluate(genotypes (B, G))`` -> an ``Evaluation``, or a tuple
            ``(fitness (B,), descriptors (B, d))`` or ``(fitness, descriptors, valid (B,))``
            of tensors or array-likes (numpy); None for a problem answered through
            ``AskTell``. A function that takes ``generator=`` or ``keys=`` gets the loop's
            (``dgtorch.task``, "Intrinsic noise").
        genotype_bounds: the genes' box, ``(low, high)`` for every gene or one pair per gene
            (default ``[0, 1]^G``); initial genotypes are uniform in it, the mutations keep
            offspring in it and the container refuses rows outside it.
        fitness_range: ``(min, max)`` of the raw fitness, to normalise it to ``[0, 1]``
            (default None: the fitness is kept as it comes).
        phenotype: ``(B, G) -> (B, P)`` applied before ``evaluate`` (default: none).
        name: what logs and errors call it.
        deterministic: the same genotype always evaluates the same (the evaluator then asks
            for each distinct genotype of a batch once).

    Raises:
        ValueError: a non-positive ``genotype_dim``, bounds of the wrong size or order, or a
            ``fitness_range`` whose max is not above its min.
        TypeError: ``grid`` without ``index``/``descriptor_dim``/``num_cells``, or an
            ``evaluate`` or ``phenotype`` that is not callable.
    """

    def __init__(self, genotype_dim: int, grid: Grid, evaluate: Callable[..., Any] | None = None, *,
                 genotype_bounds: BoundsSpec = None, fitness_range: tuple[float, float] | None = None,
                 phenotype: Callable[[torch.Tensor], torch.Tensor] | None = None, name: str = "problem",
                 deterministic: bool = False):
        if isinstance(genotype_dim, bool) or not isinstance(genotype_dim, int) or genotype_dim < 1:
            raise ValueError(f"genotype_dim must be a positive int, got {genotype_dim!r}")
        missing = [attr for attr in ("index", "descriptor_dim", "num_cells") if not hasattr(grid, attr)]
        if missing:
            raise TypeError(f"grid must be a grid (CartesianGrid, PolarGrid, CVTGrid, ...): "
                            f"{type(grid).__name__} has no {', '.join(missing)}")
        for label, function in (("evaluate", evaluate), ("phenotype", phenotype)):
            if function is not None and not callable(function):
                raise TypeError(f"{label} must be callable, got {type(function).__name__}")
        if fitness_range is not None:
            low, high = (float(x) for x in fitness_range)
            if not high > low:
                raise ValueError(f"fitness_range must be (min, max) with max > min, got {fitness_range}")
            fitness_range = (low, high)
        self.name = str(name)
        self.genotype_dim = genotype_dim
        self.grid = grid
        self.descriptor_dim = int(grid.descriptor_dim)
        self.genotype_bounds: Bounds = Bounds.of(genotype_bounds, genotype_dim, "genotype_bounds")
        self.fitness_range = fitness_range
        self.deterministic = bool(deterministic)
        self._phenotype = phenotype
        self._function = evaluate
        if evaluate is not None:
            self.evaluate = _forwarding(evaluate, self._as_evaluation)

    def __repr__(self) -> str:
        return (f"Problem(name={self.name!r}, genotype_dim={self.genotype_dim}, genotype_bounds="
                f"{self.genotype_bounds.describe()}, grid={self.grid!r}, fitness_range={self.fitness_range})")

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, G)`` -> ``(B, P)``: the ``phenotype`` function, else the genotypes."""
        return genotypes if self._phenotype is None else self._phenotype(genotypes)

    def _as_evaluation(self, returned: Any, like: torch.Tensor) -> Evaluation:
        """What ``evaluate`` returned as an ``Evaluation`` on the device of ``like``; the
        shapes are checked by the evaluator afterwards."""
        if isinstance(returned, Evaluation):
            return returned
        if not isinstance(returned, tuple) or len(returned) not in (2, 3):
            raise TypeError(f"problem {self.name!r}: {describe_callable(self._function)} returned "
                            f"{type(returned).__name__}; return an Evaluation or a tuple (fitness, descriptors) "
                            "or (fitness, descriptors, valid)")
        dtype = like.dtype if like.is_floating_point() else torch.float32
        fitness, descriptors = (v if isinstance(v, torch.Tensor) else torch.as_tensor(v, dtype=dtype,
                                                                                       device=like.device)
                                for v in returned[:2])
        if len(returned) == 3:
            valid = torch.as_tensor(returned[2], dtype=torch.bool, device=fitness.device)
        else:
            valid = torch.ones(fitness.shape[:1], dtype=torch.bool, device=fitness.device)
        return Evaluation(fitness, descriptors, valid)


def _forwarding(function: Callable[..., Any], convert: Callable[[Any, torch.Tensor], Evaluation]
                ) -> Callable[..., Evaluation]:
    """An ``evaluate`` that calls ``function`` and converts what it returns, with the noise
    keywords ``function`` takes (``generator``, ``keys``) and only those, so that the
    evaluator passes it exactly what it would pass ``function``."""
    takes_generator, takes_keys = task_noise_arguments(_Holder(function))
    if takes_generator and takes_keys:
        def evaluate(phenotypes: torch.Tensor, generator: torch.Generator | None = None,
                     keys: torch.Tensor | None = None) -> Evaluation:
            return convert(function(phenotypes, generator=generator, keys=keys), phenotypes)
    elif takes_generator:
        def evaluate(phenotypes: torch.Tensor, generator: torch.Generator | None = None) -> Evaluation:  # type: ignore[misc]
            return convert(function(phenotypes, generator=generator), phenotypes)
    elif takes_keys:
        def evaluate(phenotypes: torch.Tensor, keys: torch.Tensor | None = None) -> Evaluation:  # type: ignore[misc]
            return convert(function(phenotypes, keys=keys), phenotypes)
    else:
        def evaluate(phenotypes: torch.Tensor) -> Evaluation:  # type: ignore[misc]
            return convert(function(phenotypes), phenotypes)
    evaluate.__doc__ = inspect.getdoc(function)
    return evaluate


class _Holder:
    """``function`` where ``task_noise_arguments`` looks for it (a task's ``evaluate``)."""

    def __init__(self, function: Callable[..., Any]) -> None:
        self.evaluate = function
