"""One torch step against one DART step from DART's own states (studies.hexapod_dart.step_check):
the step API, and DART's friction rule reproducing DART's steps where Coulomb's does not."""

import numpy as np
import pytest
import torch

from tasks.hexapod.controller import joint_target_table
from tasks.hexapod.gaits import hand_made
from tasks.hexapod.torch_sim import TorchHexapodSimulator


def test_the_step_api_is_the_simulation_step_by_step():
    sim = TorchHexapodSimulator(contact="coulomb", friction_rule="dart")
    table = joint_target_table(torch.tensor(np.stack([hand_made()["tripod_forward"], hand_made()["tripod_left"]])))
    _, expected = sim.simulate(table, steps=30)
    state, impulse = sim.initial_state(2, torch.float64, "cpu"), None
    for k in range(30):
        state, impulse = sim.step(state, table[:, sim.schedule[k]], impulse)
    for a, b in zip(expected, state):
        assert torch.equal(a, b)
    assert impulse.shape == (2, 6, 3) and float(impulse[..., 2].sum()) > 0  # feet push on the floor
    with pytest.raises(ValueError, match="targets must be"):
        sim.step(state, table[:, 0, :17], impulse)
    with pytest.raises(ValueError, match="friction_rule"):
        TorchHexapodSimulator(contact="coulomb", friction_rule="pyramid")
    with pytest.raises(ValueError, match="relaxation"):
        TorchHexapodSimulator(contact="coulomb", relaxation=2.0)


class FullSweeps(TorchHexapodSimulator):
    """The frictionless solve of DART's rule with every sweep over all 18 rows (bounds 0)."""

    def _sweeps(self, kernels, problem, normals=None, frictionless=False):
        return super()._sweeps(kernels, problem, normals, False)


def test_the_frictionless_solve_sweeps_normal_rows_only_with_the_same_impulses():
    params = torch.rand(12, 36, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    table = joint_target_table(params)
    for options in ({"iterations": 6}, {"iterations": 9, "relaxation": 1.3, "passes": 2}):
        options = {"contact": "coulomb", "friction_rule": "dart", "friction": 1.0, **options}
        got = TorchHexapodSimulator(**options).simulate(table, steps=60)
        expected = FullSweeps(**options).simulate(table, steps=60)
        for a, b in zip(expected[1], got[1]):
            assert torch.equal(a, b)
        assert float(got[1][1][2].min()) < 0.15                 # landed and walking: contacts were solved


class RecordedPasses(TorchHexapodSimulator):
    """Records the contact problem and result of each ``_passes`` call of a step."""

    def __init__(self, **options):
        super().__init__(**options)
        self.calls = []

    def _passes(self, kernels, ctx, held, fixed, algebra, problem, normals, frictionless=False):
        out = super()._passes(kernels, ctx, held, fixed, algebra, problem, normals, frictionless)
        self.calls.append((ctx, problem, out[2]))
        return out


def test_dart_rule_starts_the_step_from_the_frictionless_normals():
    params = torch.rand(6, 36, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    table = joint_target_table(params)
    sim = RecordedPasses(friction_rule="dart", friction=1.0, iterations=8)
    state, impulse = sim.initial_state(6, torch.float64, "cpu"), None
    for k in range(20):   # landed: feet on the floor
        state, impulse = sim.step(state, table[:, sim.schedule[k]], impulse)
    sim.calls.clear()
    previous = impulse.reshape(6, 18).t()
    sim.step(state, table[:, sim.schedule[20]], impulse)
    (ctx, first, frictionless), (_, second, _) = sim.calls
    on = ctx.active.repeat_interleave(3, 0).double()
    assert float(on.sum()) > 0
    # The step proper: normal rows from the frictionless solve, friction rows from the
    # previous step, feet off the floor at zero, velocities consistent with that start.
    assert torch.equal(second.impulse[2::3], frictionless[2::3] * on[2::3])
    for axis in (0, 1):
        assert torch.equal(second.impulse[axis::3], previous[axis::3] * on[axis::3])
    torch.testing.assert_close(second.vel, second.free_vel + torch.einsum("crb,cb->rb", second.delassus_t,
                                                                           second.impulse), atol=1e-12, rtol=0)
    assert torch.equal(first.impulse, previous * on)      # the frictionless solve: the previous step's
    assert not torch.equal(second.impulse[2::3], first.impulse[2::3])


@pytest.fixture(scope="module")
def states():
    pytest.importorskip("dartpy")
    from studies.hexapod_dart.step_check import dart_states, labels
    params = np.concatenate([np.stack([hand_made()["standing"], hand_made()["tripod_forward"]]),
                             np.round(np.random.default_rng(7).random((2, 36)), 3)])
    found = dart_states(params, every=7)
    return found, labels(found, standing=0)


def test_dart_friction_rule_reproduces_dart_steps(states):
    from studies.hexapod_dart.step_check import differences, torch_step
    found, kinds = states
    assert {"standing", "sliding"} <= set(kinds.tolist()) and found["other"].sum() == 0
    moving = kinds != "standing"
    dart_rule = differences(found, *torch_step(found, friction=1.0, friction_rule="dart", iterations=200))
    coulomb = differences(found, *torch_step(found, friction=1.0, iterations=200))
    # Converged, DART's rule gives DART's next velocities (to 1 mm/s on 90 % of the states,
    # the joints' too) and its friction impulses; Coulomb's rule with the same mu does not
    # on sliding feet.
    assert np.quantile(dart_rule["base_linear"][moving], 0.9) < 1e-3
    assert np.quantile(dart_rule["joints_rms"][moving], 0.9) < 1e-3
    assert np.median(dart_rule["tangential"][moving]) < 1e-3
    sliding = kinds == "sliding"
    assert np.median(coulomb["base_linear"][sliding]) > 5 * max(np.median(dart_rule["base_linear"][sliding]), 1e-4)
    standing = differences(found, *torch_step(found))  # the default model, standing still: DART's step
    assert np.abs(standing["base_linear"][kinds == "standing"]).max() < 1e-4


def test_over_relaxation_reaches_the_same_step_in_fewer_sweeps(states):
    from studies.hexapod_dart.step_check import differences, torch_step
    found, kinds = states
    moving = kinds != "standing"
    rule = {"friction": 1.0, "friction_rule": "dart"}
    converged = differences(found, *torch_step(found, iterations=200, relaxation=1.3, **rule))
    assert np.quantile(converged["base_linear"][moving], 0.9) < 1e-3      # the same fixed point: DART's step
    plain = differences(found, *torch_step(found, iterations=15, **rule))
    relaxed = differences(found, *torch_step(found, iterations=15, relaxation=1.3, **rule))
    assert np.quantile(relaxed["base_linear"][moving], 0.9) < 0.7 * np.quantile(plain["base_linear"][moving], 0.9)


def test_pivoting_after_ten_sweeps_reaches_dart_steps(states):
    from studies.hexapod_dart.step_check import differences, torch_step
    found, kinds = states
    moving = kinds != "standing"
    rule = {"friction": 1.0, "friction_rule": "dart", "iterations": 10, "relaxation": 1.3}
    sweeps = differences(found, *torch_step(found, **rule))
    pivoting = differences(found, *torch_step(found, pivots=40, **rule))
    assert np.quantile(pivoting["base_linear"][moving], 0.9) < 1e-3      # DART's step, as 200 sweeps
    assert np.quantile(pivoting["base_linear"][moving], 0.9) < 0.5 * np.quantile(sweeps["base_linear"][moving], 0.9)


def test_relaxation_grid_tabulates_every_setting():
    pytest.importorskip("dartpy")
    from studies.hexapod_dart.step_check import relaxation_grid
    table = relaxation_grid(n_random=1, every=25, sweeps=(3, 30), factors=(1.0, 1.3)).splitlines()
    assert table[0] == "| sweeps | relaxation 1.0 | relaxation 1.3 |" and len(table) == 4
    p90 = [[float(cell.split("/")[0]) for cell in line.strip("|").split("|")[1:]] for line in table[2:]]
    assert p90[1][0] < p90[0][0] and p90[1][1] < p90[0][1]    # more sweeps: closer to DART's step
