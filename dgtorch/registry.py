"""Named registries: the one way an extension becomes available by name.

Grids, container kinds, in-cell selectors, mutations and evaluation protocols are each
held in a ``Registry`` (``dgtorch.grids.GRIDS``, ``dgtorch.containers.CONTAINERS``,
``dgtorch.selection.SELECTORS``, ``dgtorch.variation.MUTATIONS``,
``dgtorch.protocols.PROTOCOLS``; the harness's tasks in ``tasks.TASKS``). A new one is a
module that defines it and registers it, as a decorator or a call::

    @SELECTORS.register("tournament")
    class TournamentSelector: ...

    PROTOCOLS.register("my-protocol", lambda spec, sampling_size: MyProtocol(spec.samples))

and ``build_loop`` (``dgtorch.variants``) finds it by the name a variant gives. An unknown
name raises a ``ValueError`` listing the registered ones; registering another entry under a
taken name raises too, unless ``replace=True`` (the same class again, e.g. from a module
imported twice, is fine).
"""

from __future__ import annotations

from typing import Callable, Generic, Iterator, TypeVar, overload

Entry = TypeVar("Entry")


class Registry(Generic[Entry]):
    """Entries of one kind (``kind``: what an error calls them), by name, in registration order."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry] = {}

    @overload
    def register(self, name: str, entry: None = None, *, replace: bool = False) -> Callable[[Entry], Entry]: ...

    @overload
    def register(self, name: str, entry: Entry, *, replace: bool = False) -> Entry: ...

    def register(self, name: str, entry: Entry | None = None, *,
                 replace: bool = False) -> Entry | Callable[[Entry], Entry]:
        """Register ``entry`` under ``name`` and return it; without ``entry``, a decorator
        that does so.

        Raises:
            ValueError: ``name`` is not a non-empty string, or is taken and ``replace`` is
                False.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} is registered under a non-empty name, got {name!r}")

        def add(value: Entry) -> Entry:
            known = self._entries.get(name)
            if known is not None and not replace and _identity(known) != _identity(value):
                raise ValueError(f"{self.kind} {name!r} is already registered for {_label(known)}; pick another "
                                 f"name for {_label(value)} or pass replace=True")
            self._entries[name] = value
            return value

        return add if entry is None else add(entry)

    def get(self, name: str) -> Entry:
        """The entry registered as ``name``; a ``ValueError`` listing the names otherwise."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(f"unknown {self.kind} {name!r}; choose from {', '.join(self._entries)}") from None

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}: {', '.join(self._entries)})"


def _label(entry: object) -> str:
    name = getattr(entry, "__qualname__", None)
    return f"{entry.__module__}.{name}" if name and hasattr(entry, "__module__") else repr(entry)


def _identity(entry: object) -> object:
    """What makes two registrations the same entry: the object, or for a class or function
    its module and qualified name (a module imported twice defines it again)."""
    if hasattr(entry, "__qualname__") and hasattr(entry, "__module__"):
        return (entry.__module__, entry.__qualname__)
    return id(entry)
