"""Wrapper of the keyed noise's native integer half (noise.c)."""

from __future__ import annotations

import math

import torch

from dgtorch.native.loader import library, ptr, require


def keyed_box_muller_inputs(keys: torch.Tensor, pairs: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``dgtorch.noise.box_muller_inputs`` in one loop: ``1 - u`` and ``2 pi u'`` of each
    int64 key's ``pairs`` uniform pairs, ``(B, pairs)`` float64 each, the same bits."""
    require(keys.dtype == torch.long, f"keys must be int64, got {keys.dtype}")
    keys = keys.contiguous()
    u1 = torch.empty(keys.shape[0], pairs, dtype=torch.float64)
    angle = torch.empty(keys.shape[0], pairs, dtype=torch.float64)
    lib = library()
    assert lib is not None  # called where native.usable() holds (dgtorch.kernels.native_form)
    lib.keyed_box_muller_inputs(keys.shape[0], pairs, ptr(keys), 2 * math.pi, ptr(u1), ptr(angle))
    return u1, angle
