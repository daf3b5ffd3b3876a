"""Noise keys: a sample's key is a fixed function of (seed, individual, sample number).

The integer half of the keyed noise, in plain torch and free of other dgtorch imports so
that both ``dgtorch.noise`` and the native kernels can read its constants.
"""

from __future__ import annotations

import torch


def _signed(value: int) -> int:
    """A 64-bit constant as the signed int64 torch stores."""
    return value - (1 << 64) if value >= 1 << 63 else value


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_MIX1 = _signed(0xBF58476D1CE4E5B9)
_MIX2 = _signed(0x94D049BB133111EB)


def shift_right(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic)."""
    return (x >> bits) & ((1 << (64 - bits)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """The splitmix64 finaliser on int64 tensors (wrapping arithmetic), elementwise."""
    z = x + _GOLDEN
    z = (z ^ shift_right(z, 30)) * _MIX1
    z = (z ^ shift_right(z, 27)) * _MIX2
    return z ^ shift_right(z, 31)


SAMPLE_BITS = 24  # a key holds the sample number in its low 24 bits


def key_of(seed: int, uids: torch.Tensor, samples: torch.Tensor | int) -> torch.Tensor:
    """The noise key of sample ``samples`` (< 2^24) of individuals ``uids`` (< 2^39) under
    ``seed``: distinct (uid, sample) pairs get distinct keys; ``keyed_normal`` mixes them."""
    return ((uids << SAMPLE_BITS) + samples) ^ int(seed)
