"""Benchmark tasks of the paper: Rastrigin, the redundant arm and the hexapod.

``make_task(name, **options)`` builds one by name (``TASKS``, a ``dgtorch.registry.Registry``:
a task of your own is registered there with ``TASKS.register("name", build)``); each follows
the interface described in ``dgtorch.task``. Each task's module is imported only when it is
built, so Rastrigin needs nothing beyond the library; the arm needs pytorch-kinematics (the
``harness`` extra) and the hexapod's DART backend dartpy (the ``dart`` extra).
"""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING, Any, Callable

from dgtorch.registry import Registry

if TYPE_CHECKING:
    from dgtorch.interfaces import Task

# Tasks by name: each entry builds one from its options, importing its module only then.
TASKS: Registry[Callable[..., Task]] = Registry("task")


def _missing(package: str, task: str, extra: str) -> ImportError:
    return ImportError(f"{task} needs {package}, which is not installed: pip install \"dgtorch[{extra}]\" "
                       f"(in a checkout: pip install -e \".[{extra}]\")")


@TASKS.register("rastrigin")
def _rastrigin(**options: Any) -> Task:
    from tasks.rastrigin import RastriginTask
    return RastriginTask(**options)


def _arm_module() -> Any:
    try:
        import tasks.arm as arm
        import tasks.uqd_arm as uqd_arm
    except ModuleNotFoundError as error:
        if error.name is None or error.name.partition(".")[0] != "pytorch_kinematics":
            raise
        raise _missing("pytorch-kinematics", "the arm task", "harness") from error
    return arm, uqd_arm


@TASKS.register("arm")
def _arm(**options: Any) -> Task:
    return _arm_module()[0].ArmTask(**options)


@TASKS.register("hexapod")
def _hexapod(**options: Any) -> Task:
    if options.get("backend") == "dart" and importlib.util.find_spec("dartpy") is None:
        raise _missing("dartpy", "the hexapod's DART backend", "dart")
    from tasks.hexapod import HexapodTask
    return HexapodTask(**options)


@TASKS.register("uqd-arm")
def _uqd_arm(**options: Any) -> Task:
    return _arm_module()[1].UQDArmTask(**options)


TASK_NAMES = TASKS.names()


def make_task(name: str, **options: Any) -> Task:
    """Build a task by name (``TASKS``): ``rastrigin``, ``arm``, ``hexapod`` or ``uqd-arm``
    (the UQD benchmark's noisy arms, ``noise=`` one of ``tasks.uqd_arm.NOISE_TYPES``)."""
    return TASKS.get(name)(**options)


def task_from_config(config: dict):
    """Build a task from its config (``{"name": ..., **options}``, as a run's config holds it).

    A torch or native hexapod config without ``contact`` was written before that option
    existed, when the simulators' defaults were the ``coulomb`` contact model: it keeps
    meaning that model (its explicit contact settings, if any, override it as they did)."""
    options = {k: v for k, v in config.items() if k != "name"}
    if config["name"] == "hexapod" and options.get("backend", "torch") != "dart":
        from tasks.hexapod.contact import config_contact
        options["contact"] = config_contact(options)
    return make_task(config["name"], **options)


def task_on_cores(config: dict, cores: int = 1):
    """``task_from_config(config)`` sized for a process given ``cores`` CPU cores (a Ray actor
    or sweep task): the hexapod's backends, which otherwise take every core of the machine,
    get ``cores`` threads (native) or worker processes (torch, DART); an explicit
    ``workers`` in the config is kept. The other tasks run in the caller's torch threads."""
    if config["name"] == "hexapod" and "workers" not in config:
        backend = config.get("backend", "torch")
        workers = cores if backend == "native" else (0 if cores == 1 else cores)  # 0: in this process
        config = {**config, "workers": workers}
    return task_from_config(config)
