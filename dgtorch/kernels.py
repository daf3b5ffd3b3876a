"""The one seam between the algorithms and their native CPU forms.

A rule with a hot loop (an insert, the roulette, the draw of filled cells, a grid's cell
index, the keyed noise's integer half, an adaptive-sampling protocol) is written once, in
torch, where it belongs (the container, selector, grid or protocol module), and marked
with ``@native_form(NAME)``.
That torch code is the rule: it runs on every device and dtype. Where
``dgtorch.native`` has a C loop of the same rule under ``NAME`` (same arguments, same
results bit for bit, tested in tests/test_native.py), a call with CPU tensors it can serve
goes there instead. This module is the only one outside ``dgtorch/native`` that imports it,
so no algorithm module branches on the device or on a compiler.

Switches: ``DGTORCH_NATIVE=0`` (or ``native_switched(False)``) turns every native form
off; ``without(*names)`` turns some off for a block (benchmarks measure each form's gain
in the whole loop that way, see README "Performance"). Turning a form off changes speed,
never results.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Callable, Iterator, TypeVar

import torch

from dgtorch import native

Rule = TypeVar("Rule", bound=Callable)

_disabled: set[str] = set()  # names switched off by ``without``
FORMS: dict[str, Callable] = {}  # name -> the torch rule that has a native form


def native_form(name: str, reads: Callable[..., tuple[torch.Tensor, ...]]) -> Callable[[Rule], Rule]:
    """Mark a torch rule as having the native form ``dgtorch.native.<name>``.

    ``reads(*args, **kwargs)`` returns the tensors that decide whether the native form can
    serve a call (all on the CPU, floating ones float32/float64); the native function takes
    the same arguments as the rule and returns the same values.
    """
    def mark(rule: Rule) -> Rule:
        fast = getattr(native, name)
        FORMS[name] = rule

        @functools.wraps(rule)
        def dispatch(*args: Any, **kwargs: Any) -> Any:
            if name not in _disabled and native.usable(*reads(*args, **kwargs)):
                return fast(*args, **kwargs)
            return rule(*args, **kwargs)

        return dispatch  # type: ignore[return-value]
    return mark


@contextlib.contextmanager
def without(*names: str) -> Iterator[None]:
    """``with without("roulette"): ...`` runs a block with those native forms off."""
    unknown = set(names) - set(FORMS)
    if unknown:
        raise ValueError(f"no native form named {sorted(unknown)}; known: {sorted(FORMS)}")
    before = set(_disabled)
    _disabled.update(names)
    try:
        yield
    finally:
        _disabled.clear()
        _disabled.update(before)


native_switched = native.switched  # ``with native_switched(False): ...``: every form off


def native_available() -> bool:
    """Whether the native forms are switched on and built (False without a C compiler)."""
    return native.library() is not None

