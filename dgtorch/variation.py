"""Variation operators on genotypes in ``[0, 1]^G``, batched and generator-driven."""

from __future__ import annotations

import torch


def polynomial_mutation(genotypes: torch.Tensor, rate: float, eta: float = 10.0,
                        generator: torch.Generator | None = None) -> torch.Tensor:
    """The reference's polynomial mutation, gene by gene with probability ``rate``.

    ``(B, G) -> (B, G)``. For a mutated gene, ``u ~ U[0, 1)`` and
    ``delta = (2u)^(1/(eta+1)) - 1`` if ``u < 0.5`` else ``1 - (2(1-u))^(1/(eta+1))``;
    ``g = clip(g + delta, 0, 1)``. Draws: first the ``(B, G)`` mutation mask uniforms, then
    the ``(B, G)`` ``u``.
    """
    mask = torch.rand(genotypes.shape, generator=generator, device=genotypes.device,
                      dtype=genotypes.dtype) < rate
    u = torch.rand(genotypes.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    if genotypes.numel() >= _COMPACT_FROM and genotypes.device.type == "cpu":
        # Large CPU batches: the fractional power is the costly part, and only the genes
        # that mutate need it (same values as computing it everywhere).
        flat = torch.nonzero(mask.view(-1)).squeeze(1)
        out = genotypes.clone().view(-1)
        out.index_copy_(0, flat, torch.clamp(out.index_select(0, flat) + _delta(u.view(-1).index_select(0, flat), eta),
                                             0.0, 1.0))
        return out.view(genotypes.shape)
    return torch.clamp(genotypes + _delta(u, eta) * mask, 0.0, 1.0)


_COMPACT_FROM = 8192


def _delta(u: torch.Tensor, eta: float) -> torch.Tensor:
    """The polynomial perturbation of uniforms ``u`` (any shape), both branches at once:
    with a = 2u - 1, 2u = 1 - |a| below 0.5 and 2(1 - u) = 1 - |a| above, so
    delta = sign(a) * (1 - (1 - |a|)^(1/(eta+1)))."""
    a = u * 2.0 - 1.0
    return torch.copysign(torch.rsub(torch.rsub(a.abs(), 1.0).pow_(1.0 / (eta + 1.0)), 1.0), a)


def gaussian_mutation(genotypes: torch.Tensor, sigma: float, rate: float = 1.0,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Add ``N(0, sigma^2)`` to each gene with probability ``rate``, then clip to [0, 1].

    ``(B, G) -> (B, G)``. Draws: the ``(B, G)`` mask uniforms, then the ``(B, G)`` normals.
    """
    mask = torch.rand(genotypes.shape, generator=generator, device=genotypes.device,
                      dtype=genotypes.dtype) < rate
    noise = torch.randn(genotypes.shape, generator=generator, device=genotypes.device, dtype=genotypes.dtype)
    return torch.where(mask, torch.clamp(genotypes + sigma * noise, 0.0, 1.0), genotypes)


class PolynomialMutation:
    """``polynomial_mutation`` with fixed ``rate`` and ``eta``, as a callable."""

    name = "polynomial"

    def __init__(self, rate: float, eta: float = 10.0):
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"mutation rate must lie in [0, 1], got {rate}")
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        self.rate, self.eta = float(rate), float(eta)

    def __call__(self, genotypes, generator=None):
        return polynomial_mutation(genotypes, self.rate, self.eta, generator)

    def config(self) -> dict:
        return {"name": self.name, "rate": self.rate, "eta": self.eta}


class GaussianMutation:
    """``gaussian_mutation`` with fixed ``sigma`` and ``rate``, as a callable."""

    name = "gaussian"

    def __init__(self, sigma: float, rate: float = 1.0):
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"mutation rate must lie in [0, 1], got {rate}")
        self.sigma, self.rate = float(sigma), float(rate)

    def __call__(self, genotypes, generator=None):
        return gaussian_mutation(genotypes, self.sigma, self.rate, generator)

    def config(self) -> dict:
        return {"name": self.name, "sigma": self.sigma, "rate": self.rate}


def make_mutation(name: str, rate: float, eta: float = 10.0, sigma: float = 0.05):
    if name == "polynomial":
        return PolynomialMutation(rate, eta)
    if name == "gaussian":
        return GaussianMutation(sigma, rate)
    raise ValueError(f"unknown mutation {name!r}; choose 'polynomial' or 'gaussian'")
