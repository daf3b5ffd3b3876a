"""The reference's 36-parameter open-loop controller and servo law, batched.

Leg ``l`` uses ``p[6l:6l+6]`` = (amplitude, phase, duty) of signal ``c0`` (hip yaw) and
(amplitude, phase, duty) of signal ``c1`` (hip pitch and knee). One periodic signal is a
square wave (+a for the first ``floor(100 d)`` of 100 samples, -a after) smoothed by circular
convolution with a normalised 21-tap Gaussian (sigma 3) and rotated left by ``floor(100 phi)``.
Joint targets: hip yaw ``-pi/8 c0``, hip pitch ``+pi/4 c1``, knee ``+pi/4 c1``; the sample
used at time t is ``floor(100 t) mod 100`` (zero-order hold).

The integer indices (``floor(100 d)``, ``floor(100 phi)``, ``floor(100 t)``) are computed in
float64 from the genes rounded to 1e-3 and from the time accumulated step by step, exactly as
the reference's double arithmetic does (e.g. ``floor(100 * 0.29) = 28`` and, at dt = 0.02,
the sample sequence 0, 2, ..., 20, 21, 23, 25, 27, 30, ...). Both backends use this module, so
they see the same joint targets.
"""

from __future__ import annotations

import math

import torch

SAMPLES = 100          # samples per 1 s period
KERNEL_HALF_WIDTH = 10
KERNEL_SIGMA = 3.0
GENOTYPE_DIM = 36
# Per joint of a leg: (signal used, scale); signal 0 = c0, 1 = c1.
JOINT_SIGNAL = (0, 1, 1)
JOINT_SCALE = (-math.pi / 8, math.pi / 4, math.pi / 4)


def gaussian_kernel(dtype=torch.float64, device=None) -> torch.Tensor:
    """``(21,)`` normalised Gaussian taps for offsets -10..10, sigma 3."""
    offsets = torch.arange(-KERNEL_HALF_WIDTH, KERNEL_HALF_WIDTH + 1, dtype=torch.float64)
    kernel = torch.exp(-offsets ** 2 / (2 * KERNEL_SIGMA ** 2))
    return (kernel / kernel.sum()).to(dtype=dtype, device=device)


def round_genes(genes: torch.Tensor) -> torch.Tensor:
    """Genes rounded to 1e-3 (float64), as the reference's phenotype."""
    return torch.round(genes.to(torch.float64) * 1000.0) / 1000.0


def periodic_signals(amplitude: torch.Tensor, phase: torch.Tensor, duty: torch.Tensor) -> torch.Tensor:
    """``(...)`` amplitude, phase, duty in [0, 1] -> ``(..., 100)`` float64 signal samples."""
    amplitude, phase, duty = (x.to(torch.float64) for x in (amplitude, phase, duty))
    i = torch.arange(SAMPLES, device=amplitude.device, dtype=torch.float64)
    up = torch.floor(SAMPLES * duty)[..., None]
    square = torch.where(i < up, 1.0, -1.0) * amplitude[..., None]
    # Circular convolution: out[i] = sum_j k[j] square[(i + j) mod 100], j = -10..10 (the
    # kernel is symmetric), as windows of the wrapped-around signal (the same products,
    # contiguous, summed in the same order as an index gather would give, and faster).
    kernel = gaussian_kernel(device=amplitude.device)
    h = KERNEL_HALF_WIDTH
    wrapped = torch.cat([square[..., SAMPLES - h:], square, square[..., :h]], -1)
    smooth = (wrapped.unfold(-1, 2 * h + 1, 1) * kernel).sum(dim=-1)
    # Rotate left by floor(100 phi): rotated[i] = smooth[(i + shift) mod 100].
    shift = torch.floor(SAMPLES * phase).long()
    gather = (torch.arange(SAMPLES, device=amplitude.device) + shift[..., None]) % SAMPLES
    return torch.gather(smooth, -1, gather)


def check_params(params: torch.Tensor) -> None:
    if not isinstance(params, torch.Tensor):
        raise TypeError(f"controller parameters must be a torch.Tensor, got {type(params).__name__}")
    if params.ndim != 2 or params.shape[1] != GENOTYPE_DIM:
        raise ValueError(f"controller parameters must have shape (B, {GENOTYPE_DIM}), got {tuple(params.shape)}")


def joint_target_table(params: torch.Tensor) -> torch.Tensor:
    """``(B, 36)`` parameters in [0, 1] -> ``(B, 100, 18)`` float64 joint targets per sample,
    joints ordered leg by leg (hip yaw, hip pitch, knee). NaN parameters give NaN targets."""
    check_params(params)
    p = round_genes(params).reshape(-1, 6, 2, 3)            # (B, leg, signal, (a, phi, d))
    signals = periodic_signals(p[..., 0], p[..., 1], p[..., 2])  # (B, 6, 2, 100)
    nan = torch.isnan(p).any(dim=-1, keepdim=True)
    signals = torch.where(nan, torch.nan, signals)
    scale = torch.tensor(JOINT_SCALE, dtype=torch.float64, device=params.device)
    targets = signals[:, :, list(JOINT_SIGNAL), :] * scale[None, None, :, None]  # (B, 6, 3, 100)
    return targets.permute(0, 3, 1, 2).reshape(params.shape[0], SAMPLES, 18)


def control_schedule(dt: float = 0.02, duration: float = 3.0) -> list[int]:
    """Sample index used at each step: the simulation runs while the accumulated time
    ``t`` (``t += dt`` per step, in double precision) is below ``duration``, and the step
    starting at ``t`` uses sample ``floor(100 t) mod 100``."""
    t, schedule = 0.0, []
    while t < duration:
        schedule.append(int(math.floor(SAMPLES * t)) % SAMPLES)
        t += dt
    return schedule


def servo_velocity(target: torch.Tensor, position: torch.Tensor, dt: float,
                   velocity_limit: float = 5.0) -> torch.Tensor:
    """Commanded joint velocity ``clip((q* - q) / (pi dt), -vmax, vmax)``, same shape as input."""
    return torch.clamp((target - position) / (math.pi * dt), -velocity_limit, velocity_limit)
