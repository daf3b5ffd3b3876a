"""Python numbers as cached 0-dim tensors, for the arithmetic of the small-batch hot paths.

On a CPU, an op between a tensor and a Python number (``x * 2.0``, ``x < rate``) wraps the
number in a float64 tensor and converts it to ``x``'s dtype on every call, two extra
dispatches that cost about as much as the op itself at a batch of a few hundred rows (the
per-generation breakdown is in docs/performance.md). The same op with a 0-dim tensor
already in ``x``'s dtype skips them and gives the same result bit for bit: the number is
rounded to that dtype either way, and the kernel is the same.

``scalar(value, like)`` returns that tensor where it is exact and cheaper (a CPU float32 or
float64 ``like``) and the number itself elsewhere: a CUDA kernel takes a Python number as
an argument with no conversion, and a half-precision op computes with the number in
float32, which a half tensor would round first. ``constant`` is the cache itself, for an
op that takes no Python number at all (``torch.nextafter``).
"""

from __future__ import annotations

import torch

_EXACT = (torch.float32, torch.float64)  # dtypes in which a 0-dim tensor stands for the number exactly
_CACHE: dict[tuple[float, torch.device, torch.dtype], torch.Tensor] = {}
_CACHE_LIMIT = 256  # distinct constants kept (the hot paths use a handful)


def constant(value: float, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``value`` as a 0-dim tensor on ``device`` in ``dtype``, built once and shared (never
    write to it)."""
    key = (value, device, dtype)
    found = _CACHE.get(key)
    if found is None:
        if len(_CACHE) >= _CACHE_LIMIT:
            _CACHE.clear()
        with torch.inference_mode(False):  # a normal tensor: usable in and out of inference mode
            found = _CACHE[key] = torch.tensor(value, device=device, dtype=dtype)
    return found


_CPU = torch.device("cpu")


def scalar(value: float, like: torch.Tensor) -> torch.Tensor | float:
    """``value`` as the operand of an op with ``like``: a cached 0-dim tensor in ``like``'s
    dtype for a CPU float32/float64 ``like``, else ``value`` itself (module docstring).
    Either gives the op the same result."""
    dtype = like.dtype
    if like.is_cpu and dtype in _EXACT:
        found = _CACHE.get((value, _CPU, dtype))
        return found if found is not None else constant(value, _CPU, dtype)
    return value


__all__ = ["constant", "scalar"]
