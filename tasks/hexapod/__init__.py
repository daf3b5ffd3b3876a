"""The paper's hexapod task (Flageat & Cully 2020, after Cully et al. 2015).

``HexapodTask(backend="torch" | "native" | "dart", device=None, workers=None, **model_options)``.
Modules: ``model`` (our robot description + URDF writer), ``controller`` (36-parameter
open-loop controller, servo law), ``torch_sim`` (batched torch simulator), ``native_sim``
(the same step in C, ``native/step.c``), ``dart_sim`` (DART reference backend, process pool), ``task`` (descriptor, fitness, the Task),
``crosscheck`` and ``bench`` (scripts).
"""

from tasks.hexapod.task import HexapodTask, arc_angle, arc_fitness, outcome

__all__ = ["HexapodTask", "arc_angle", "arc_fitness", "outcome"]
