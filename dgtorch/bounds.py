"""Boxes in the user's units: a grid's descriptor ranges and a problem's genotype bounds.

``Bounds`` is ``low (n,)`` and ``high (n,)``, one pair per dimension. The unit box
``[0, 1]^n`` is the default everywhere (the paper's tasks live in it), and code on a hot
path asks ``is_unit`` to keep the paper's exact arithmetic there: ``to_unit`` and
``from_unit`` return their input unchanged on the unit box.

A spec is what users write (``Bounds.of``):

- ``None``: the unit box;
- ``(low, high)``: the same pair for every dimension (``(-5.12, 5.12)``);
- ``[(low_0, high_0), ..., (low_n-1, high_n-1)]``: a pair per dimension (pyribs' ``ranges``);
- a ``Bounds``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

BoundsSpec = Any  # None, (low, high), a sequence of (low, high) pairs, or a Bounds


@dataclass(frozen=True)
class Bounds:
    """A box ``[low_i, high_i]`` per dimension, ``low_i < high_i``, all finite."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    _tables: dict = field(default_factory=dict, compare=False, repr=False, hash=False)
    _unit: bool = field(default=False, init=False, compare=False, repr=False, hash=False)

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high) or not self.low:
            raise ValueError(f"bounds need as many lows as highs, at least one: got {self.low} and {self.high}")
        for i, (low, high) in enumerate(zip(self.low, self.high)):
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"bounds of dimension {i} must be finite with low < high, got ({low}, {high})")
        # asked on every call of the hot paths: computed once
        object.__setattr__(self, "_unit", all(low == 0.0 for low in self.low) and all(h == 1.0 for h in self.high))

    @classmethod
    def unit(cls, dim: int) -> "Bounds":
        return cls((0.0,) * dim, (1.0,) * dim)

    @classmethod
    def of(cls, spec: BoundsSpec, dim: int, what: str = "bounds") -> "Bounds":
        """The box a user's ``spec`` (module docstring) gives ``dim`` dimensions.

        Raises:
            ValueError: not a spec, a pair count other than ``dim``, or a pair with
                ``low >= high`` or a non-finite end; ``what`` names the argument.
        """
        if spec is None:
            return cls.unit(dim)
        if isinstance(spec, Bounds):
            if spec.dim != dim:
                raise ValueError(f"{what} have {spec.dim} dimensions, expected {dim}")
            return spec
        pairs = _pairs(spec, dim, what)
        try:
            return cls(tuple(float(p[0]) for p in pairs), tuple(float(p[1]) for p in pairs))
        except ValueError as error:
            raise ValueError(f"{what}: {error}") from None

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def is_unit(self) -> bool:
        """The box is ``[0, 1]^n``."""
        return self._unit

    def pairs(self) -> list[tuple[float, float]]:
        """``[(low_i, high_i), ...]``, what ``config()``s carry."""
        return list(zip(self.low, self.high))

    def tensors(self, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``low (n,)``, ``high (n,)`` and ``high - low (n,)`` on ``device`` in ``dtype``,
        built once per device and dtype."""
        key = (device, dtype)
        if key not in self._tables:
            low = torch.tensor(self.low, device=device, dtype=dtype)
            high = torch.tensor(self.high, device=device, dtype=dtype)
            self._tables[key] = (low, high, high - low)
        return self._tables[key]

    def to_unit(self, values: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` in these bounds -> ``(B, n)`` in ``[0, 1]`` (``(x - low) / (high - low)``;
        the input itself on the unit box)."""
        if self.is_unit:
            return values
        low, _, width = self.tensors(values.device, values.dtype)
        return (values - low) / width

    def from_unit(self, values: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` in ``[0, 1]`` -> ``(B, n)`` in these bounds (``low + u (high - low)``;
        the input itself on the unit box)."""
        if self.is_unit:
            return values
        low, _, width = self.tensors(values.device, values.dtype)
        return low + values * width

    def clamp(self, values: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` clamped into the box (NaN stays NaN)."""
        if self.is_unit:
            return torch.clamp(values, 0.0, 1.0)
        low, high, _ = self.tensors(values.device, values.dtype)
        return torch.clamp(values, low, high)

    def contains(self, values: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` -> ``(B,)`` bool: every component lies in the box; False for NaN and
        +-inf. (Clamping changes exactly the components outside, and NaN never equals
        itself.)"""
        return (self.clamp(values) == values).all(dim=1)

    def describe(self) -> str:
        """``[0, 1]^3`` or ``[-5, 5] x [0, 2]``, for messages."""
        if len(set(self.pairs())) == 1:
            low, high = self.pairs()[0]
            return f"[{low:g}, {high:g}]^{self.dim}"
        return " x ".join(f"[{low:g}, {high:g}]" for low, high in self.pairs())


def _pairs(spec: Any, dim: int, what: str) -> Sequence[Sequence[Any]]:
    """``spec`` as ``dim`` (low, high) pairs: one pair repeated, or one per dimension."""
    message = (f"{what} must be (low, high) for every dimension or one (low, high) pair per dimension "
               f"({dim}), got {spec!r}")
    if hasattr(spec, "tolist") and not isinstance(spec, (list, tuple)):  # a tensor or numpy array
        spec = spec.tolist()
    if not isinstance(spec, Sequence) or isinstance(spec, str) or len(spec) == 0:
        raise ValueError(message)
    if all(not isinstance(x, Sequence) for x in spec):
        if len(spec) != 2:
            raise ValueError(message)
        return [spec] * dim
    if len(spec) != dim or any(not isinstance(p, Sequence) or len(p) != 2 for p in spec):
        raise ValueError(message)
    return spec


def bounds_of(obj: object, dim: int) -> Bounds:
    """``obj.bounds`` (a grid's descriptor box), or the unit box for a grid without one."""
    found = getattr(obj, "bounds", None)
    return found if isinstance(found, Bounds) else Bounds.unit(dim)


__all__ = ["Bounds", "BoundsSpec", "bounds_of"]
