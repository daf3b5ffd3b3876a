"""Variation operators on genotypes in a box, batched and generator-driven: polynomial
and Gaussian mutation, iso+line variation, and the registry of them by name (``MUTATIONS``).

Each operator keeps genotypes inside its ``bounds`` (``dgtorch.bounds.Bounds``; None, the
default, is the paper's ``[0, 1]^G``): polynomial mutation's step is a fraction of each
gene's width, as in Deb's operator; Gaussian and iso+line steps are in the genes' own
units, as in pyribs; every result is clipped into the bounds."""

from __future__ import annotations

import math
from typing import Callable

import torch

from dgtorch.bounds import Bounds
from dgtorch.interfaces import Mutation
from dgtorch.registry import Registry
from dgtorch.scalars import scalar


def check_rate(rate: float, where: str = "mutation") -> float:
    """``rate`` as a float, or a ``ValueError`` naming it: a probability in ``[0, 1]``."""
    if not 0.0 <= rate <= 1.0:  # also False for NaN
        raise ValueError(f"{where}: rate must lie in [0, 1] (a per-gene probability), got {rate!r}")
    return float(rate)


def check_eta(eta: float, where: str = "polynomial mutation") -> float:
    """``eta`` as a float, or a ``ValueError`` naming it: the distribution index, finite and
    >= 0 (the reference's range; 0 draws the perturbation uniformly, larger is narrower)."""
    if not (0.0 <= eta < math.inf):
        raise ValueError(f"{where}: eta must be a finite number >= 0, got {eta!r}")
    return float(eta)


def check_sigma(sigma: float, where: str = "gaussian mutation") -> float:
    """``sigma`` as a float, or a ``ValueError`` naming it: a finite standard deviation >= 0."""
    if not (0.0 <= sigma < math.inf):
        raise ValueError(f"{where}: sigma must be a finite number >= 0, got {sigma!r}")
    return float(sigma)


def _clip(genotypes: torch.Tensor, bounds: Bounds | None) -> torch.Tensor:
    """``genotypes (B, G)`` clipped into ``bounds`` (None: ``[0, 1]``)."""
    return torch.clamp(genotypes, 0.0, 1.0) if bounds is None else bounds.clamp(genotypes)


def polynomial_mutation(genotypes: torch.Tensor, rate: float, eta: float = 10.0,
                        generator: torch.Generator | None = None, bounds: Bounds | None = None) -> torch.Tensor:
    """The reference's polynomial mutation, gene by gene with probability ``rate``.

    ``(B, G) -> (B, G)``. For a mutated gene, ``u ~ U[0, 1)`` and
    ``delta = (2u)^(1/(eta+1)) - 1`` if ``u < 0.5`` else ``1 - (2(1-u))^(1/(eta+1))``;
    ``g = clip(g + delta * (high - low), low, high)`` (on ``[0, 1]``: ``clip(g + delta, 0, 1)``).

    Draws: in general the ``(B, G)`` mutation mask uniforms, then ``(B, G)`` uniforms ``u``.
    Large CPU batches at a low rate (``B*G >= 8192``, ``rate <= 0.25``, as in the paper)
    draw the mutated positions as geometric gaps between successive mutated genes, then one
    ``u`` per mutated gene (row-major): the same distribution, ~10x fewer random numbers
    (torch's CPU generator costs ~3.5 ns per number, most of a large batch's mutation).

    Args:
        genotypes: ``(B, G)`` in ``bounds``.
        rate: per-gene mutation probability in ``[0, 1]``.
        eta: distribution index, finite and >= 0.
        generator: the source of every draw.
        bounds: the genes' box (None: ``[0, 1]^G``).

    Raises:
        ValueError: ``rate`` or ``eta`` out of range (named with its value).
    """
    check_rate(rate, "polynomial_mutation")
    check_eta(eta, "polynomial_mutation")
    if bounds is not None and bounds.is_unit:
        bounds = None  # the paper's arithmetic, exactly
    numel = genotypes.numel()
    if numel >= _SPARSE_FROM and 0.0 < rate <= _SPARSE_MAX_RATE and genotypes.device.type == "cpu":
        flat = bernoulli_positions(numel, rate, generator, genotypes.device)
        u = torch.rand(flat.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
        out = genotypes.clone().view(-1)
        if bounds is None:
            out.index_copy_(0, flat, torch.clamp(out.index_select(0, flat) + _delta(u, eta), 0.0, 1.0))
        else:
            low, high, width = (t.index_select(0, flat % genotypes.shape[1])
                                for t in bounds.tensors(genotypes.device, genotypes.dtype))
            moved = out.index_select(0, flat) + _delta(u, eta) * width
            out.index_copy_(0, flat, torch.maximum(torch.minimum(moved, high), low))
        return out.view(genotypes.shape)
    # The mask as 1.0 / 0.0 in the genes' dtype (``lt_`` in place), the values a bool mask
    # takes in ``delta * mask``; the sums run in place on this call's own temporaries.
    mask = torch.rand(genotypes.shape, generator=generator, device=genotypes.device,
                      dtype=genotypes.dtype).lt_(scalar(rate, genotypes))
    u = torch.rand(genotypes.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    if bounds is None:
        return _delta(u, eta).mul_(mask).add_(genotypes).clamp_(0.0, 1.0)
    width = bounds.tensors(genotypes.device, genotypes.dtype)[2]
    return bounds.clamp(_delta(u, eta).mul_(mask).mul_(width).add_(genotypes))


_SPARSE_FROM = 8192
_SPARSE_MAX_RATE = 0.25
_MARGIN_SIGMAS = 6.0


def bernoulli_positions(n: int, rate: float, generator: torch.Generator | None = None,
                        device: torch.device | str | None = None) -> torch.Tensor:
    """The sorted positions ``(k,)`` long of the successes among ``n`` independent
    Bernoulli(``rate``) trials, ``0 < rate < 1``.

    The gap before each success is geometric: ``floor(log(v) / log(1 - rate))`` with
    ``v`` a float64 uniform in [0, 1), ``P(gap = j) = (1 - rate)^j rate``. Gaps are drawn in blocks
    sized to cover the ``n`` trials with a margin of 6 standard deviations (a second
    block is almost never needed); positions past ``n`` are dropped.
    """
    if not 0.0 < rate < 1.0:
        raise ValueError(f"rate must lie in (0, 1), got {rate}")
    log_q = math.log1p(-rate)
    blocks, last = [], -1  # last: position of the latest success drawn
    while last < n:
        remaining = (n - 1 - last) * rate
        size = max(16, int(remaining + _MARGIN_SIGMAS * math.sqrt(remaining * (1.0 - rate)) + 16))
        v = torch.rand(size, generator=generator, device=device, dtype=torch.float64)
        # P(v <= q^j) = q^j: the gap is >= j with the geometric law's probability.
        gaps = torch.log(v).div_(log_q).floor_().clamp_(max=n).long()  # clamp: no overflow at tiny rates
        positions = torch.cumsum(gaps.add_(1), 0).add_(last)
        blocks.append(positions)
        last = int(positions[-1])
    positions = torch.cat(blocks) if len(blocks) > 1 else blocks[0]
    return positions[: int(torch.searchsorted(positions, n))]  # sorted: a prefix lies below n


def _delta(u: torch.Tensor, eta: float) -> torch.Tensor:
    """The polynomial perturbation of uniforms ``u`` (any shape), both branches at once:
    with a = 2u - 1, 2u = 1 - |a| below 0.5 and 2(1 - u) = 1 - |a| above, so
    delta = sign(a) * (1 - (1 - |a|)^(1/(eta+1)))."""
    one = scalar(1.0, u)
    a = (u * scalar(2.0, u)).sub_(one)
    return torch.copysign(torch.rsub(torch.rsub(a.abs(), one).pow_(1.0 / (eta + 1.0)), one), a)


def gaussian_mutation(genotypes: torch.Tensor, sigma: float, rate: float = 1.0,
                      generator: torch.Generator | None = None, bounds: Bounds | None = None) -> torch.Tensor:
    """Add ``N(0, sigma^2)`` to each gene with probability ``rate``, then clip into ``bounds``
    (None: ``[0, 1]``); ``sigma`` is in the genes' units.

    ``(B, G) -> (B, G)``. Draws: the ``(B, G)`` mask uniforms, then the ``(B, G)`` normals.

    Raises:
        ValueError: ``sigma`` (finite, >= 0) or ``rate`` (in ``[0, 1]``) out of range.
    """
    check_sigma(sigma, "gaussian_mutation")
    check_rate(rate, "gaussian_mutation")
    mask = torch.rand(genotypes.shape, generator=generator, device=genotypes.device,
                      dtype=genotypes.dtype) < rate
    noise = torch.randn(genotypes.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    return torch.where(mask, _clip(genotypes + sigma * noise, bounds), genotypes)


class PolynomialMutation:
    """``polynomial_mutation`` with fixed ``rate``, ``eta`` and ``bounds``, as a callable."""

    name = "polynomial"

    def __init__(self, rate: float, eta: float = 10.0, bounds: Bounds | None = None):
        self.rate, self.eta = check_rate(rate, "PolynomialMutation"), check_eta(eta, "PolynomialMutation")
        self.bounds = bounds

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return polynomial_mutation(genotypes, self.rate, self.eta, generator, self.bounds)

    def config(self) -> dict:
        return {"name": self.name, "rate": self.rate, "eta": self.eta}


class GaussianMutation:
    """``gaussian_mutation`` with fixed ``sigma``, ``rate`` and ``bounds``, as a callable."""

    name = "gaussian"

    def __init__(self, sigma: float, rate: float = 1.0, bounds: Bounds | None = None):
        self.sigma, self.rate = check_sigma(sigma, "GaussianMutation"), check_rate(rate, "GaussianMutation")
        self.bounds = bounds

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return gaussian_mutation(genotypes, self.sigma, self.rate, generator, self.bounds)

    def config(self) -> dict:
        return {"name": self.name, "sigma": self.sigma, "rate": self.rate}


def iso_line_variation(genotypes: torch.Tensor, iso_sigma: float = 0.01, line_sigma: float = 0.2,
                       generator: torch.Generator | None = None, bounds: Bounds | None = None) -> torch.Tensor:
    """Iso+line variation (Vassiliades & Mouret 2018): ``x' = clip(x + iso_sigma * N(0, I) +
    line_sigma * N(0, 1) * (y - x))`` into ``bounds`` (None: ``[0, 1]``), an isotropic
    Gaussian step (``iso_sigma`` in the genes' units) plus a step along the line to a
    second parent ``y``.

    ``(B, G) -> (B, G)``. The second parent of row ``i`` is row ``pi(i)`` of the same batch
    under a random permutation ``pi``: the batch holds the selected parents, so ``y`` is a
    selected elite too. Every gene varies (no per-gene rate). Draws: the permutation, the
    ``(B, G)`` isotropic normals, then the ``(B,)`` line normals.

    Raises:
        ValueError: ``iso_sigma`` or ``line_sigma`` not finite and >= 0.
    """
    check_sigma(iso_sigma, "iso_line_variation: iso")
    check_sigma(line_sigma, "iso_line_variation: line")
    rows = genotypes.shape[0]
    partners = genotypes[torch.randperm(rows, generator=generator, device=genotypes.device)]
    iso = torch.randn(genotypes.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    line = torch.randn((rows, 1), generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    return _clip(genotypes + iso_sigma * iso + line_sigma * line * (partners - genotypes), bounds)


class IsoLineVariation:
    """``iso_line_variation`` with fixed ``iso_sigma``, ``line_sigma`` and ``bounds``, as a callable."""

    name = "iso-line"

    def __init__(self, iso_sigma: float = 0.01, line_sigma: float = 0.2, bounds: Bounds | None = None):
        self.iso_sigma = check_sigma(iso_sigma, "IsoLineVariation: iso")
        self.line_sigma = check_sigma(line_sigma, "IsoLineVariation: line")
        self.bounds = bounds

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return iso_line_variation(genotypes, self.iso_sigma, self.line_sigma, generator, self.bounds)

    def config(self) -> dict:
        return {"name": self.name, "iso_sigma": self.iso_sigma, "line_sigma": self.line_sigma}


# Mutations by name: each entry builds one from the shared settings (rate, eta, sigma) and,
# for a problem with genotype bounds, ``bounds=``.
MUTATIONS: Registry[Callable[..., Mutation]] = Registry("mutation")
MUTATIONS.register("polynomial", lambda rate, eta, sigma, bounds=None: PolynomialMutation(rate, eta, bounds))
MUTATIONS.register("gaussian", lambda rate, eta, sigma, bounds=None: GaussianMutation(sigma, rate, bounds))
# iso-line: sigma is its isotropic step, its line step the reference's 0.2; every gene varies
# (the variant's per-gene rate does not apply to it)
MUTATIONS.register("iso-line", lambda rate, eta, sigma, bounds=None: IsoLineVariation(sigma, 0.2, bounds))


def make_mutation(name: str, rate: float, eta: float = 10.0, sigma: float = 0.05,
                  bounds: Bounds | None = None) -> Mutation:
    """The mutation registered as ``name`` (``MUTATIONS``: ``polynomial``, ``gaussian``,
    ``iso-line``) with its settings, keeping genotypes inside ``bounds`` (None: ``[0, 1]^G``;
    a registered factory is given ``bounds=`` only when there are some).

    Every setting is checked, the one the other mutation uses too (``rate`` in ``[0, 1]``,
    ``eta`` and ``sigma`` finite and >= 0): a ``ValueError`` names the first one out of range.
    """
    check_rate(rate, "make_mutation")
    check_eta(eta, "make_mutation")
    check_sigma(sigma, "make_mutation")
    extra = {} if bounds is None or bounds.is_unit else {"bounds": bounds}
    return MUTATIONS.get(name)(rate=rate, eta=eta, sigma=sigma, **extra)
