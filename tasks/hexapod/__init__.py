"""The paper's hexapod task (Flageat & Cully 2020, after Cully et al. 2015).

``HexapodTask(backend="torch" | "native" | "dart", device=None, workers=None, **model_options)``.

- the task: ``task`` (descriptor, fitness, the Task), ``model`` (the robot description and
  its URDF writer), ``controller`` (the 36-parameter open-loop controller, servo law),
  ``gaits`` (hand-made controllers for tests and the cross-check);
- the simulators: ``torch_sim`` (batched torch rigid bodies; ``joint_rows`` and
  ``pivoting`` its constraint rows and exact contact solve; ``torch_compiled`` the step
  through torch.compile), ``native_sim`` (the same step in C, ``native/step.c``),
  ``dart_sim`` (DART, in the process pool of ``pool``).

Their speed is measured by ``benchmarks.hexapod_bench``, their agreement with DART by the
study in ``studies/hexapod_dart``.
"""

from tasks.hexapod.task import HexapodTask, arc_angle, arc_fitness, outcome

__all__ = ["HexapodTask", "arc_angle", "arc_fitness", "outcome"]
