"""Container kinds by name, and rebuilding any container from its ``state_dict()``.

Every ``CellContainer`` subclass that names its own ``kind`` is registered here when its
class is defined (``CellContainer.__init_subclass__``), so a state can be restored
without knowing its class: ``load_container(state)`` reads ``state["config"]["kind"]``,
builds an empty container of that class with ``from_config`` and loads the tensors.

This module imports no container module at run time (the containers import it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dgtorch.registry import Registry

if TYPE_CHECKING:
    import torch

    from dgtorch.containers.base import CellContainer

CONTAINERS: Registry[type[CellContainer]] = Registry("container kind")


def register_container_kind(container_class: type[CellContainer]) -> type[CellContainer]:
    """Register ``container_class`` under its ``kind`` (called for every subclass of
    ``CellContainer`` that sets ``kind``); returns the class.

    Raises:
        ValueError: another class already holds that kind.
    """
    return CONTAINERS.register(container_class.kind, container_class)


def container_class(kind: str | None) -> type[CellContainer]:
    """The container class registered under ``kind``.

    Raises:
        ValueError: no class is registered under ``kind`` (the message lists the known ones).
    """
    if kind not in CONTAINERS:
        raise ValueError(f"unknown container kind {kind!r} (known: {', '.join(sorted(CONTAINERS))}); a custom "
                         "container is known once its CellContainer subclass, with its own `kind`, "
                         "is defined (imported)")
    return CONTAINERS.get(str(kind))


def load_container(state: dict, device: torch.device | str | None = None) -> CellContainer:
    """Rebuild a container of any registered kind from its ``state_dict()``.

    Args:
        state: ``{"config": ..., "tensors": ...}`` as written by ``state_dict()``.
        device: where the new container lives (default: the CPU).

    Returns:
        A new container of the class named by ``state["config"]["kind"]``, holding exactly
        the state's members, counts and filled lists.

    Raises:
        ValueError: ``state`` is not a container state, names an unknown kind or grid type,
            or its tensors disagree with its config (see ``CellContainer.load_state_dict``).
        MemoryError: the container would not fit in the device's memory.
    """
    config = state_config(state)
    container = container_class(config.get("kind")).from_config(config, device=device)
    container.load_state_dict(state)
    return container


def state_config(state: object) -> dict:
    """The config of a container ``state``, checked to be one (a dict with ``config``
    and ``tensors``)."""
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict) or "tensors" not in state:
        raise ValueError("not a container state_dict (expected keys 'config' and 'tensors')")
    return state["config"]


def build_from_config(cls: type[CellContainer], config: dict, device: torch.device | str | None) -> CellContainer:
    """``cls.from_config``: an empty ``cls`` from its ``config()``. The grid comes from
    ``config["grid"]`` (``grid_from_config``), the dtype from its name, and every other key but
    ``kind`` is a keyword argument of the constructor (a subclass whose config adds keys takes
    them so, as ``AdaptiveGrid``'s ``drift``, or overrides ``from_config``)."""
    import torch

    from dgtorch.containers.state_checks import check_config_keys
    from dgtorch.grids import grid_from_config

    if config.get("kind") != cls.kind:
        raise ValueError(f"the config is of a {config.get('kind')!r} container, {cls.__name__} is {cls.kind!r}")
    check_config_keys(cls, config)
    dtype = getattr(torch, str(config.get("dtype")), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"container config has an unknown dtype {config.get('dtype')!r}")
    arguments = {k: v for k, v in config.items() if k not in ("kind", "grid", "dtype")}
    return cls(grid_from_config(config["grid"]), **arguments, device=device, dtype=dtype)


def restore_as(cls: type[CellContainer], state: dict, device: torch.device | str | None) -> CellContainer:
    """``cls.from_state_dict``: ``cls`` itself when it has the state's kind, else the class
    registered for the kind provided it is a subclass of ``cls``, built and loaded."""
    kind = state_config(state).get("kind")
    target = cls if cls.kind == kind else container_class(kind)
    if not issubclass(target, cls):
        raise ValueError(f"the state holds a {kind!r} container ({target.__name__}), not a {cls.__name__}: "
                         "restore it with dgtorch.containers.load_container(state)")
    container = target.from_config(state["config"], device=device)
    container.load_state_dict(state)
    return container
