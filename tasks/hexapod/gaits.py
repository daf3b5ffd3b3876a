"""Hand-made controllers (36 parameters each) for tests and the cross-check.

Tripod groups A = legs {0, 2, 4} and B = {1, 3, 5} lift in antiphase (signal c1, phase 0
and 0.5). The hip-yaw signal c0 leads or lags the lift by a quarter period; on the left
legs (3, 4, 5, y > 0) it is flipped by half a period for straight walking (a positive
yaw swings a left leg forward but a right leg backward) and kept for turning.
"""

from __future__ import annotations

import numpy as np

LEFT_LEGS = (3, 4, 5)
GROUP_A = (0, 2, 4)


def tripod(direction: str = "forward", amplitude: float = 1.0, lift: float = 1.0,
           duty: float = 0.5) -> np.ndarray:
    """``(36,)`` tripod gait: ``direction`` forward (+x), backward, left (turn, +yaw), right."""
    lead = {"forward": 0.75, "backward": 0.25, "left": 0.75, "right": 0.25}[direction]
    straight = direction in ("forward", "backward")
    p = np.zeros(36)
    for leg in range(6):
        lift_phase = 0.0 if leg in GROUP_A else 0.5
        yaw_phase = lift_phase + lead + (0.5 if straight and leg in LEFT_LEGS else 0.0)
        p[6 * leg:6 * leg + 6] = [amplitude, yaw_phase % 1.0, duty, lift, lift_phase, duty]
    return np.round(p, 3)


def standing() -> np.ndarray:
    """All amplitudes zero: the robot lands and stands still."""
    return np.zeros(36)


def hand_made() -> dict[str, np.ndarray]:
    """Named hand-made controllers: standing, tripods forward/backward, turning, slower."""
    gaits = {"standing": standing()}
    for direction in ("forward", "backward", "left", "right"):
        gaits[f"tripod_{direction}"] = tripod(direction)
        gaits[f"tripod_{direction}_half"] = tripod(direction, amplitude=0.5, lift=0.7)
    gaits["tripod_forward_duty"] = tripod("forward", duty=0.6)
    return gaits


def controllers(n: int, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """``(n, 36)``: the hand-made gaits first, then uniform random controllers (rounded to
    1e-3 as the phenotype); and a label per row."""
    gaits = hand_made()
    names = list(gaits)[:n]
    rng = np.random.default_rng(seed)
    random = np.round(rng.random((max(0, n - len(names)), 36)), 3)
    params = np.concatenate([np.stack([gaits[k] for k in names]), random], 0)[:n]
    return params, names + ["random"] * len(random)
