"""The algorithm variants of the paper's Table 1, by name, with the reference's settings.

``build_loop(name, task, ...)`` returns a ready ``MapElitesLoop``. Variant names:

================  ============================================  =====  ========  ============
name              algorithm                                     depth  mutation  in-cell
================  ============================================  =====  ========  ============
deep-grid         Deep-Grid MAP-Elites                          50     0.05      roulette
map-elites        MAP-Elites, one noisy sample ("Naive 1")      1      0.1       elite
noise-free        MAP-Elites on the task without noise          1      0.1       elite
naive-N           explicit averaging over N samples (N=50)      1      0.1       elite
adaptive          adaptive sampling (Justesen et al. 2019)      1      0.1       elite
adaptive-drift    adaptive sampling with drifting elites        10     0.1       best member
================  ============================================  =====  ========  ============

Beyond the paper (the later uncertain-QD methods, docs/variants.md):

====================  ========================================  =====  ========  ========
name                  algorithm                                 depth  mutation  samples
====================  ========================================  =====  ========  ========
deep-grid-sampling-N  Deep-Grid, offspring averaged over N        32     0.05      N (8)
me-ls-N               MAP-Elites Low-Spread (Mace et al. 2023)  1      0.1       N (32)
archive-sampling      Archive-Sampling (Flageat & Cully 2023)   2      0.1       2
pas                   Parallel-Adaptive-Sampling (same paper)   2      0.1       median, <= 8
extract-me            Extract-MAP-Elites (Flageat et al. 2025)  8      0.1       2
====================  ========================================  =====  ========  ========

``deep-grid-sampling`` and ``me-ls`` stand for their default N.

A variant names its parts by the names they are registered under (``dgtorch.registry``):
its container kind (``dgtorch.containers.CONTAINERS``), its evaluation protocol
(``dgtorch.protocols.PROTOCOLS``), its in-cell selector (``dgtorch.selection.SELECTORS``;
by default the container class's ``paper_selector``, the paper's) and the loop's mutation
(``dgtorch.variation.MUTATIONS``). ``build_loop`` looks each one up: a new container kind
or protocol is one module plus its registration, and a variant entry here.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

from dgtorch.bounds import Bounds
from dgtorch.containers import container_class
from dgtorch.loop import MapElitesLoop
from dgtorch.noise import NoisyEvaluator, synthetic_noise_of
from dgtorch.protocols import PROTOCOLS
from dgtorch.selection import default_selector, make_selector
from dgtorch.variation import make_mutation

if TYPE_CHECKING:  # torch is imported where it is used (build_container)
    import torch

    from dgtorch.containers.base import CellContainer
    from dgtorch.interfaces import ContainerView, EvaluationProtocol, Task
    from dgtorch.selection import CellSelector


@dataclass(frozen=True)
class VariantSpec:
    """Settings of one variant; any field can be overridden in ``build_loop``. The fields a
    run's ``Settings`` may override (``depth``, ``mutation_rate``, ``selector``) say what
    they mean here (``field_help``)."""

    name: str
    container: str  # a container kind (dgtorch.containers.CONTAINERS)
    depth: int = field(metadata={"help": "cell depth"})
    mutation_rate: float = field(metadata={"help": "per-gene mutation probability"})
    protocol: str = "evaluate"  # an evaluation protocol (dgtorch.protocols.PROTOCOLS)
    # in-cell selector name (dgtorch.selection.SELECTORS); None: the container's paper_selector
    selector: str | None = field(default=None, metadata={"help": "in-cell selector"})
    noisy: bool = True
    samples: int = 1  # evaluations per offspring (explicit averaging when > 1)
    drift: bool = False  # adaptive sampling: cells follow the mean descriptor

    def as_dict(self) -> dict:
        return asdict(self)


VARIANTS = {
    "deep-grid": VariantSpec("deep-grid", "deep-grid", 50, 0.05),
    "map-elites": VariantSpec("map-elites", "map-elites", 1, 0.1),
    "noise-free": VariantSpec("noise-free", "map-elites", 1, 0.1, noisy=False),
    "adaptive": VariantSpec("adaptive", "adaptive", 1, 0.1, "adaptive"),
    "adaptive-drift": VariantSpec("adaptive-drift", "adaptive", 10, 0.1, "adaptive", drift=True),
    "archive-sampling": VariantSpec("archive-sampling", "archive-sampling", 2, 0.1, "archive-sampling", samples=2),
    # PAS: N from the archive's counts, at most ``samples``; Extract-ME: re-samples the
    # members extracted by rank, not all
    "pas": VariantSpec("pas", "archive-sampling", 2, 0.1, "pas", samples=8),
    "extract-me": VariantSpec("extract-me", "archive-sampling", 8, 0.1, "extract-me", samples=2),
}
# Variants with a number of samples per offspring in their name: pattern -> (spec, default N)
SAMPLED = {
    "naive": (VariantSpec("naive", "map-elites", 1, 0.1), None),
    # N = 8: the TEVC runs' (UQD analysis/config.py)
    "deep-grid-sampling": (VariantSpec("deep-grid-sampling", "deep-grid", 32, 0.05), 8),
    "me-ls": (VariantSpec("me-ls", "low-spread", 1, 0.1, "low-spread"), 32),
}
SAMPLED_NAME = re.compile(r"(naive|deep-grid-sampling|me-ls)(?:-(\d+))?$")
VARIANT_NAMES = ("deep-grid", "map-elites", "noise-free", "naive-N", "adaptive", "adaptive-drift",
                 "deep-grid-sampling-N", "me-ls-N", "archive-sampling", "pas", "extract-me")
VARYING_COST = ("adaptive", "pas")  # protocols whose evaluations per offspring vary (offspring_batch)
BEYOND_THE_PAPER = ("deep-grid-sampling", "me-ls", "archive-sampling", "pas", "extract-me")
PAPER_VARIANTS = ("noise-free", "map-elites", "naive-50", "adaptive", "adaptive-drift", "deep-grid")  # its Fig. 3


def variant_spec(name: str, **overrides: Any) -> VariantSpec:
    """The spec of variant ``name`` (``naive-N`` for any N >= 1), with ``overrides``
    (``None`` values are ignored)."""
    match = SAMPLED_NAME.match(name)
    if match and match.group(1) in SAMPLED:
        base, default = SAMPLED[match.group(1)]
        samples = default if match.group(2) is None else int(match.group(2))
        if samples is None:
            raise ValueError(f"{base.name} needs its number of samples: {base.name}-N")
        if samples < 1:
            raise ValueError(f"{base.name}-N needs N >= 1")
        spec = replace(base, name=name, samples=samples)
    elif name in VARIANTS:
        spec = VARIANTS[name]
    else:
        raise ValueError(f"unknown algorithm {name!r}; choose from {', '.join(VARIANT_NAMES)}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(overrides) - set(VariantSpec.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown variant settings: {sorted(unknown)}")
    spec = replace(spec, **overrides)
    fixed = getattr(container_class(spec.container), "fixed_depth", None)
    if fixed is not None and spec.depth != fixed:
        raise ValueError(f"{name} uses a depth-{fixed} {spec.container} container; depth {spec.depth} is not possible")
    return spec


def build_container(spec: VariantSpec, task: Task, replications: int | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> CellContainer:
    """An empty container of the kind ``spec`` names (``dgtorch.containers.CONTAINERS``), with
    the task's ``genotype_bounds`` when it declares some."""
    import torch

    bounds = task_genotype_bounds(task)
    options = {} if bounds is None else {"genotype_bounds": bounds}
    return container_class(spec.container).for_variant(spec, task.grid, task.genotype_dim, replications, device,
                                                       dtype or torch.float32, **options)


def task_genotype_bounds(task: Any) -> Bounds | None:
    """The genotype box ``task`` declares (its ``genotype_bounds``), or None (``[0, 1]^G``,
    the paper's tasks)."""
    declared = getattr(task, "genotype_bounds", None)
    return None if declared is None else Bounds.of(declared, task.genotype_dim, "the task's genotype_bounds")


def build_evaluator(spec: VariantSpec, task: Task, fitness_noise: float | None = None,
                    descriptor_noise: float | None = None, out_of_range: str = "reject") -> NoisyEvaluator:
    """The variant's evaluator on ``task``: the noise given, or (None) the task's declared
    ``synthetic_noise`` (the paper's tasks: ``dgtorch.noise.PAPER_NOISE``; none for a task that
    declares none); a noise-free variant adds none."""
    if not spec.noisy:
        return NoisyEvaluator(task, 0.0, 0.0, out_of_range=out_of_range)
    noise = synthetic_noise_of(task, fitness_noise, descriptor_noise)
    return NoisyEvaluator(task, noise.fitness, noise.descriptors, out_of_range=out_of_range)


def build_protocol(spec: VariantSpec, sampling_size: int | None = None) -> EvaluationProtocol:
    """The evaluation protocol ``spec`` names (``dgtorch.protocols.PROTOCOLS``), built from it."""
    return PROTOCOLS.get(spec.protocol)(spec, sampling_size)


def _option(default: Any, meaning: str) -> Any:
    """A field with its default and what it means (its ``help``: ``--help`` shows it)."""
    return field(default=default, metadata={"help": meaning})


@dataclass(frozen=True)
class SearchOptions:
    """The search options of a loop besides its variant, with the reference's defaults:
    each field's default and meaning are described here once (``field_help``), and
    ``dgtorch.settings.Settings`` derives its settings of the same names from them."""

    seed: int = _option(0, "random seed: a run is reproducible from it")
    batch_size: int = _option(100, "offspring per generation")
    sampling_size: int | None = _option(
        None, "evaluations per generation per replication (the TEVC paper's sampling size): the offspring "
              "batch becomes what is left after the method's re-evaluations, divided by its samples per "
              "offspring (naive-N, me-ls: SIZE // N); adaptive sampling, whose cost per offspring varies, "
              "takes SIZE offspring")
    init_size: int = _option(200, "initial random genotypes, uniform in the genotype bounds")
    fitness_noise: float | None = _option(
        None, "std of the synthetic Gaussian noise added to normalised fitness; default: the task's own "
              "(the paper's tasks: 0.05), none for a task that declares none")
    descriptor_noise: float | None = _option(
        None, "std of the synthetic Gaussian noise added to descriptors, in the grid's units; default: the "
              "task's own (the paper's tasks: 0.01), none for a task that declares none")
    out_of_range: str = _option("reject", "task descriptors outside the grid's ranges: reject the row (counted) "
                                          "or clip it into the edge cells")
    mutation: str = _option("polynomial", "mutation operator: polynomial, gaussian or iso-line")
    eta: float = _option(10.0, "polynomial mutation eta")
    sigma: float = _option(0.05, "gaussian mutation sigma, in the genes' units (iso-line: its isotropic sigma)")


def options_table() -> str:
    """The markdown table of ``build_loop``'s settings: each ``SearchOptions`` field and
    each ``VariantSpec`` field with a meaning, with its default and what it means (what
    docs/pyribs.md shows; a test keeps the two equal)."""
    rows = ["| setting | default | meaning |", "|---|---|---|"]
    for record in (SearchOptions, VariantSpec):
        for entry in fields(record):
            if "help" in entry.metadata:
                default = "the variant's" if record is VariantSpec else repr(entry.default)
                rows.append(f"| `{entry.name}` | {default} | {entry.metadata['help']} |")
    return "\n".join(rows)


def field_help(record: type, name: str) -> str:
    """What field ``name`` of ``record`` (``SearchOptions``, ``VariantSpec``) means."""
    return next(f for f in fields(record) if f.name == name).metadata["help"]


def build_selector(spec: VariantSpec, container: ContainerView) -> CellSelector:
    """The variant's in-cell selector: the one it names, else the paper's for ``container``."""
    return make_selector(spec.selector) if spec.selector is not None else default_selector(container)


def build_loop(name: str, task: Task, replications: int | None = None, device: torch.device | str | None = None,
               dtype: torch.dtype | None = None, **options: Any) -> MapElitesLoop:
    """A ``MapElitesLoop`` for variant ``name`` on ``task``.

    Args:
        name: a variant (``VARIANT_NAMES``; ``naive-N`` for any N >= 1).
        task: the task (``dgtorch.task``): grid, genotype size, evaluation.
        replications: ``R`` replications in one program (``None``: one, without the
            replication axis).
        device: the container's device (default: CPU).
        dtype: the container's dtype (default: float32).
        options: the search settings of ``dgtorch.settings.Settings`` that reach the loop
            (the fields of ``SearchOptions``, with its defaults), and overrides of
            the variant's ``VariantSpec`` fields (``depth``, ``mutation_rate``,
            ``selector``, ``noisy``, ...; ``None``: the variant's).

    Returns:
        A fresh (uninitialised) loop.
    """
    names = set(SearchOptions.__dataclass_fields__)
    overridable = set(VariantSpec.__dataclass_fields__) - {"name"}
    unknown = sorted(set(options) - names - overridable)
    if unknown:
        raise ValueError(f"unknown variant settings: {unknown}; build_loop takes "
                         f"{', '.join(sorted(names | overridable))}")
    check_task(task)
    search = SearchOptions(**{k: v for k, v in options.items() if k in names})
    spec = variant_spec(name, **{k: v for k, v in options.items() if k not in names})
    container = build_container(spec, task, replications, device, dtype)
    batch_size = search.batch_size if search.sampling_size is None else offspring_batch(spec, search.sampling_size)
    return MapElitesLoop(
        container=container,
        evaluator=build_evaluator(spec, task, search.fitness_noise, search.descriptor_noise, search.out_of_range),
        mutation=make_mutation(search.mutation, spec.mutation_rate, eta=search.eta, sigma=search.sigma,
                               bounds=task_genotype_bounds(task)),
        selector=build_selector(spec, container),
        protocol=build_protocol(spec, search.sampling_size),
        batch_size=batch_size, init_size=search.init_size, seed=search.seed,
    )


TASK_NEEDS = ("grid", "genotype_dim", "descriptor_dim")  # what build_loop reads of a task (fitness_range: optional)


def check_task(task: Any) -> None:
    """Up front, in plain words: what a task given to ``build_loop`` lacks, and a grid of
    another dimension than its descriptors.

    Raises:
        TypeError: attributes of ``TASK_NEEDS`` are missing (all named).
        ValueError: ``task.descriptor_dim`` differs from ``task.grid.descriptor_dim``.
    """
    missing = [name for name in TASK_NEEDS if not hasattr(task, name)]
    if missing:
        raise TypeError(f"the task ({type(task).__name__}) lacks {', '.join(missing)}: build_loop needs "
                        f"{', '.join(TASK_NEEDS)} (dgtorch.interfaces.Task; evaluate and phenotype too, unless "
                        "AskTell answers the evaluations)")
    grid_dim = getattr(task.grid, "descriptor_dim", None)
    if grid_dim != task.descriptor_dim:
        raise ValueError(f"the task's grid has descriptor_dim {grid_dim} but the task's descriptors have "
                         f"{task.descriptor_dim} dimensions: give it a grid of {task.descriptor_dim}")


def offspring_batch(spec: VariantSpec, sampling_size: int) -> int:
    """The loop's offspring per generation for a sampling size (evaluations per generation):
    ``sampling_size // samples`` for a fixed number of samples per offspring; the archive
    methods' protocols then keep what their re-evaluations leave; a protocol whose cost per
    offspring varies (``VARYING_COST``: adaptive sampling, PAS, which is offered
    ``sampling_size``) takes ``sampling_size`` offspring."""
    if spec.protocol in VARYING_COST:
        return int(sampling_size)
    return max(1, int(sampling_size) // spec.samples)
