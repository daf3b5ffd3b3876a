"""Controller signal and servo law against hand-computed values."""

import math

import pytest
import torch

from tasks.hexapod.controller import (
    control_schedule,
    gaussian_kernel,
    joint_target_table,
    periodic_signals,
    servo_velocity,
)


def test_kernel_is_normalised_gaussian_sigma_3():
    k = gaussian_kernel()
    assert k.shape == (21,)
    assert float(k.sum()) == pytest.approx(1.0)
    assert torch.allclose(k, k.flip(0))
    assert float(k[11] / k[10]) == pytest.approx(math.exp(-1 / 18))
    assert float(k[20] / k[10]) == pytest.approx(math.exp(-100 / 18))


def _k0():
    return 1.0 / sum(math.exp(-j * j / 18) for j in range(-10, 11))


def test_square_wave_smoothing_closed_form():
    # a = 1, duty 0.5, phase 0: +1 on samples 0..49, -1 on 50..99.
    s = periodic_signals(torch.tensor(1.0), torch.tensor(0.0), torch.tensor(0.5))
    assert s.shape == (100,)
    # At sample 0 the window holds 10 samples of -1 (90..99) and 11 of +1: only k_0 is left.
    assert float(s[0]) == pytest.approx(_k0())
    assert float(s[25]) == pytest.approx(1.0)          # window entirely inside the +1 part
    assert float(s[75]) == pytest.approx(-1.0)
    assert float(s[50]) == pytest.approx(-_k0())
    # Circular convolution with a normalised kernel keeps the sum of the square wave.
    assert float(s.sum()) == pytest.approx(0.0, abs=1e-12)


def test_phase_rotates_left_and_amplitude_scales():
    base = periodic_signals(torch.tensor(0.8), torch.tensor(0.0), torch.tensor(0.3))
    rotated = periodic_signals(torch.tensor(0.8), torch.tensor(0.25), torch.tensor(0.3))
    assert torch.allclose(rotated, torch.roll(base, -25))
    assert float(rotated[0]) == pytest.approx(float(base[25]))
    assert float(base.abs().max()) <= 0.8 + 1e-6


def test_duty_uses_double_precision_floor_like_the_reference():
    # floor(100 * 0.29) is 28 in double precision: 28 samples up, 72 down.
    s = periodic_signals(torch.tensor(1.0), torch.tensor(0.0), torch.tensor(0.29, dtype=torch.float64))
    assert float(s.sum()) == pytest.approx(28 - 72)


def test_joint_targets_scalings_and_signs():
    p = torch.zeros(1, 36, dtype=torch.float64)
    p[0, 0:3] = torch.tensor([1.0, 0.0, 0.5])     # leg 0, c0
    p[0, 3:6] = torch.tensor([0.5, 0.0, 0.5])     # leg 0, c1
    table = joint_target_table(p)
    assert table.shape == (1, 100, 18)
    c0 = periodic_signals(torch.tensor(1.0), torch.tensor(0.0), torch.tensor(0.5))
    c1 = periodic_signals(torch.tensor(0.5), torch.tensor(0.0), torch.tensor(0.5))
    assert torch.allclose(table[0, :, 0], -math.pi / 8 * c0)
    assert torch.allclose(table[0, :, 1], math.pi / 4 * c1)
    assert torch.allclose(table[0, :, 2], math.pi / 4 * c1)
    assert float(table[0, :, 3:].abs().max()) == 0.0


def test_genes_rounded_to_milli():
    a = joint_target_table(torch.full((1, 36), 0.5004, dtype=torch.float64))
    b = joint_target_table(torch.full((1, 36), 0.5, dtype=torch.float64))
    assert torch.equal(a, b)


def test_nan_genes_give_nan_targets_and_bad_shapes_raise():
    p = torch.rand(2, 36)
    p[1, 7] = float("nan")
    table = joint_target_table(p)
    assert torch.isfinite(table[0]).all()
    assert torch.isnan(table[1, :, 3]).all()        # gene 7: leg 1's hip-yaw signal
    assert torch.isfinite(table[1, :, 4:]).all()
    with pytest.raises(ValueError):
        joint_target_table(torch.rand(3, 35))
    with pytest.raises(ValueError):
        joint_target_table(torch.rand(36))


def test_control_schedule_follows_accumulated_time():
    schedule = control_schedule(0.02, 3.0)
    assert len(schedule) == 150
    assert schedule[:11] == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20]
    assert schedule[11:16] == [21, 23, 25, 27, 30]    # t accumulated in double precision
    assert schedule[50] == 0 and schedule[100] == 0


def test_servo_law_formula_and_velocity_limit():
    dt = 0.02
    q = torch.tensor([0.0, 0.0, 0.1, -0.3])
    target = torch.tensor([0.1, -0.05, 0.1, 0.5])
    v = servo_velocity(target, q, dt, velocity_limit=5.0)
    expected = (target - q) / (math.pi * dt)
    assert float(v[0]) == pytest.approx(float(expected[0]))
    assert float(v[1]) == pytest.approx(float(expected[1]))
    assert float(v[2]) == 0.0
    assert float(v[3]) == 5.0                        # 0.8 / (pi 0.02) = 12.7, clipped


def test_convolution_windows_are_the_index_gather_bit_for_bit():
    # periodic_signals takes the convolution windows as unfold views of the wrapped-around
    # signal; the products and their sums are those of the direct index gather.
    g = torch.Generator().manual_seed(0)
    p = torch.round(torch.rand(64, 6, 2, 3, generator=g, dtype=torch.float64) * 1000) / 1000
    amplitude, phase, duty = p[..., 0], p[..., 1], p[..., 2]
    i = torch.arange(100, dtype=torch.float64)
    square = torch.where(i < torch.floor(100 * duty)[..., None], 1.0, -1.0) * amplitude[..., None]
    idx = (torch.arange(100)[:, None] + torch.arange(-10, 11)[None, :]) % 100
    smooth = (square[..., idx] * gaussian_kernel()).sum(dim=-1)
    shift = torch.floor(100 * phase).long()
    expected = torch.gather(smooth, -1, (torch.arange(100) + shift[..., None]) % 100)
    assert torch.equal(periodic_signals(amplitude, phase, duty), expected)
