"""Benchmark tasks of the paper: Rastrigin, the redundant arm and the hexapod.

``make_task(name, **options)`` builds one by name; each follows the interface described in
``dgtorch.task``.
"""

from __future__ import annotations


def make_task(name: str, **options):
    """Build a task by name: ``rastrigin``, ``arm`` or ``hexapod``."""
    if name == "rastrigin":
        from tasks.rastrigin import RastriginTask
        return RastriginTask(**options)
    if name == "arm":
        from tasks.arm import ArmTask
        return ArmTask(**options)
    if name == "hexapod":
        from tasks.hexapod import HexapodTask
        return HexapodTask(**options)
    raise ValueError(f"unknown task {name!r}; choose from {TASK_NAMES}")


TASK_NAMES = ("rastrigin", "arm", "hexapod")
