"""dgtorch: Deep-Grid MAP-Elites and noisy Quality-Diversity on PyTorch tensors.

The pieces, each usable on its own on any torch device:

- your problem without a class: ``Problem(genotype_dim, grid, evaluate, genotype_bounds=...)``
- grids, in your units (``ranges=``): ``CartesianGrid``, ``PolarGrid``, ``CVTGrid`` (k-means
  centroids, any dimension); boxes: ``Bounds``
- containers: ``DeepGrid``, ``MapElitesGrid``, ``AdaptiveGrid``, ``LowSpreadGrid`` (ME-LS),
  ``ArchiveSamplingGrid``; their storage ``CellStore``;
  members as tables (``data()``, ``elites()``, ``to_pandas()``) or ``Member`` records;
  ``load_container(state)`` restores any of them; ``register_grid`` for your own grids
- selection: ``RouletteSelector``, ``EliteSelector``, ``UniformSelector``
- variation: ``polynomial_mutation``, ``gaussian_mutation``, ``iso_line_variation`` (and callables)
- noise: ``NoisyEvaluator`` (no synthetic noise unless asked; the paper's is ``PAPER_NOISE``);
  tasks return an ``Evaluation``
- evaluation protocols: ``SingleEvaluation``, ``ExplicitAveraging``, ``AdaptiveSampling``,
  ``LowSpreadSampling``, ``ArchiveSampling``, ``ParallelAdaptiveSampling``, ``ExtractMapElites``
- the loop: ``MapElitesLoop``; driven from outside: ``AskTell``; variants by name:
  ``build_loop``; experiments: ``Settings``
- evaluation on Ray actors: ``RayTask``; whole runs here or on Ray: ``run_sweep``
  (``pip install "dgtorch[ray]"``)
- metrics: ``raw_metrics``, ``estimate_cells``, ``corrected_metrics``, ``all_metrics``, and the
  TEVC paper's ``uqd_metrics``
- extension points, as typed protocols (``dgtorch.interfaces``): ``Task``, ``Grid``,
  ``ContainerView``, ``Container``, ``Selector``, ``Evaluator``, ``Mutation``, ``EvaluationProtocol``
"""

from dgtorch.ask_tell import AskTell, Request
from dgtorch.bounds import Bounds
from dgtorch.containers import (
                                AdaptiveGrid,
                                AddResult,
                                ArchiveSamplingGrid,
                                CellContainer,
                                CellStore,
                                DeepGrid,
                                LowSpreadGrid,
                                MapElitesGrid,
                                Member,
                                SampledMember,
                                load_container,
)
from dgtorch.cvt import CVTGrid
from dgtorch.distributed import RayEvaluationError, RayTask  # ray is imported only when a RayTask is built
from dgtorch.grids import CartesianGrid, PolarGrid, grid_from_config, register_grid
from dgtorch.interfaces import (
                                Container,
                                ContainerView,
                                EvaluationProtocol,
                                Evaluator,
                                Grid,
                                KeyedEvaluator,
                                Mutation,
                                Selector,
                                Task,
)
from dgtorch.loop import MapElitesLoop
from dgtorch.metrics import (
                                all_metrics,
                                corrected_container,
                                corrected_metrics,
                                estimate_cells,
                                raw_metrics,
                                uqd_metrics,
)
from dgtorch.noise import PAPER_NOISE, NoisyEvaluator
from dgtorch.problem import Problem
from dgtorch.protocols import (
                                AdaptiveSampling,
                                ArchiveSampling,
                                ExplicitAveraging,
                                ExtractMapElites,
                                LowSpreadSampling,
                                ParallelAdaptiveSampling,
                                SingleEvaluation,
)
from dgtorch.selection import EliteSelector, RouletteSelector, Selection, UniformSelector
from dgtorch.settings import Settings
from dgtorch.sweep import SweepRun, run_sweep
from dgtorch.task import Evaluation
from dgtorch.variants import VARIANTS, build_loop, variant_spec
from dgtorch.variation import (
                                GaussianMutation,
                                IsoLineVariation,
                                PolynomialMutation,
                                gaussian_mutation,
                                iso_line_variation,
                                polynomial_mutation,
)

__version__ = "0.1.0"

__all__ = [
    "CVTGrid",
    "AdaptiveGrid", "AdaptiveSampling", "AskTell", "CellStore", "Member", "Request", "SampledMember", "Settings",
    "grid_from_config", "load_container", "register_grid", "RayEvaluationError", "RayTask",
    "AddResult", "CartesianGrid", "CellContainer", "Container", "ContainerView", "DeepGrid", "EliteSelector",
    "Evaluation",
    "EvaluationProtocol", "Evaluator", "ExplicitAveraging", "GaussianMutation", "Grid", "KeyedEvaluator",
    "MapElitesGrid", "MapElitesLoop", "Mutation", "NoisyEvaluator", "PolarGrid", "PolynomialMutation",
    "RouletteSelector", "Selection", "Selector", "SingleEvaluation", "Task", "UniformSelector", "VARIANTS",
    "all_metrics", "build_loop", "corrected_container", "corrected_metrics", "estimate_cells",
    "gaussian_mutation", "polynomial_mutation", "raw_metrics", "variant_spec",
    "ArchiveSampling", "ArchiveSamplingGrid", "ExtractMapElites", "LowSpreadGrid", "LowSpreadSampling",
    "ParallelAdaptiveSampling", "SweepRun", "run_sweep", "uqd_metrics",
    "Bounds", "IsoLineVariation", "PAPER_NOISE", "Problem", "iso_line_variation",
]
