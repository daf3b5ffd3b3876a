"""The library and the tasks on an accelerator: the oracle tests' rules, the loop, metrics,
keyed noise, the arm and the torch hexapod on ``cuda`` (skipped without one).

``DGTORCH_TEST_device`` names another device to test (``cpu`` runs these tests here, which
checks the tests themselves). ``python -m benchmarks.gpu_check`` runs this file and the GPU
figures in one go. A device's random stream differs from the CPU's, so the rules are checked
against the sequential oracles with the device's own draws (a twin generator replays them),
and the CPU serves as the oracle only where nothing is random.
"""

import json
import os
from collections import Counter

import pytest
import torch
from qd_oracles import deep_grid_sequential, identical, map_elites_sequential, roulette_probabilities
from scipy import stats
from test_adaptive import run_both
from test_archive_sampling import run_against_the_oracle
from test_low_spread import add_against_the_oracle

from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.grids import CartesianGrid, PolarGrid
from dgtorch.metrics import all_metrics
from dgtorch.noise import NoisyEvaluator, key_of, keyed_normal
from dgtorch.protocols import ArchiveSampling, ExtractMapElites
from dgtorch.selection import EliteSelector, roulette_slots
from dgtorch.variants import build_loop
from tasks.arm import ArmTask
from tasks.hexapod.torch_sim import TorchHexapodSimulator
from tasks.rastrigin import RastriginTask


def _available(name: str) -> bool:
    module = getattr(torch, name, None)
    return name == "cpu" or (module is not None and module.is_available())


deviceS = os.environ.get("DGTORCH_TEST_deviceS", "cpu,cuda").split(",")


@pytest.fixture(params=[pytest.param(name, marks=pytest.mark.skipif(not _available(name), reason=f"no {name} device"))
                        for name in deviceS])
def device(request) -> torch.device:
    return torch.device(request.param)


GRID = CartesianGrid((4, 4), binning="floor")


def centres(cells, device) -> torch.Tensor:
    cells = torch.as_tensor(cells)
    return torch.stack([(cells // 4 + 0.5) / 4, (cells % 4 + 0.5) / 4], dim=1).float().to(device)


# ------------------------------------------------------------------------ containers
@pytest.mark.parametrize("depth", [1, 3, 50])
def test_deep_grid_add_equals_the_sequential_rule_with_the_devices_draws(depth, device):
    g = torch.Generator(device).manual_seed(depth)
    container = DeepGrid(GRID, depth=depth, genotype_dim=3, device=device)
    state, item = {}, 0
    for _ in range(30):
        n = int(torch.randint(1, 3 * depth + 8, (1,), generator=g, device=device))
        cells = torch.randint(0, 5, (n,), generator=g, device=device).tolist()
        items = list(range(item, item + n))
        item += n
        twin = torch.Generator(device).set_state(g.get_state())  # the slots add will draw
        draws = torch.randint(0, depth, (n,), generator=twin, device=device).tolist()
        for cell, it, slot in zip(cells, items, draws):
            state = deep_grid_sequential(state, [(cell, it)], depth, lambda slot=slot: slot)
        fitness = torch.tensor(items, dtype=torch.float32, device=device)
        container.add(fitness[:, None].repeat(1, 3), fitness, centres(cells, device), generator=g)
        for cell in range(16):
            k = int(container.counts[cell])
            assert [round(v) for v in container.fitness[cell, :k].tolist()] == state.get(cell, []), cell


def test_map_elites_add_equals_the_sequential_rule(device):
    g = torch.Generator().manual_seed(0)
    container = MapElitesGrid(GRID, genotype_dim=1, device=device)
    state, item = {}, 0
    for _ in range(40):
        n = int(torch.randint(1, 40, (1,), generator=g))
        cells = torch.randint(-1, 6, (n,), generator=g)
        fitness = torch.randint(0, 5, (n,), generator=g).float()
        fitness[torch.rand(n, generator=g) < 0.1] = float("nan")
        items = torch.arange(item, item + n).float()
        item += n
        descriptors = centres(cells.clamp(min=0), device)
        descriptors[(cells < 0).to(device)] = 2.0
        state = map_elites_sequential(state, list(zip(cells.tolist(), fitness.tolist(), items.tolist())))
        container.add(items[:, None].to(device), fitness.to(device), descriptors)
        for cell in range(16):
            assert int(container.counts[cell]) == (cell in state)
            if cell in state:
                assert container.fitness[cell, 0].item() == state[cell][0]
                assert container.genotypes[cell, 0, 0].item() == state[cell][1]


@pytest.mark.parametrize("replications", [None, 2])
def test_low_spread_add_equals_the_sequential_rule(replications, device):
    add_against_the_oracle(replications, device)


@pytest.mark.parametrize("method", ["archive-sampling", "extract-me"])
def test_archive_methods_equal_their_one_at_a_time_oracle(method, device):
    if method == "archive-sampling":
        run_against_the_oracle(ArchiveSampling(samples=2), 2, lambda rep, members: 2, lambda rep, members: None,
                               sit_out={4}, device=device)
    else:
        run_against_the_oracle(ExtractMapElites(samples=2), 4, lambda rep, members: 2, lambda rep, members: None,
                               extracted_of=lambda rep, evaluations: evaluations // 3, device=device)


@pytest.mark.parametrize("method", ["inverse-cdf", "multinomial"])
def test_roulette_draws_follow_the_probabilities(method, device):
    fitness, depth, n = [-5.0, 1e-6, 3.0, 3.0], 6, 60000
    rows = torch.full((n, depth), float("nan"), device=device)
    rows[:, :4] = torch.tensor(fitness, device=device)
    slots = roulette_slots(rows, torch.full((n,), 4, device=device), torch.Generator(device).manual_seed(4), method)
    observed = torch.bincount(slots, minlength=depth).tolist()
    expected = roulette_probabilities(fitness)
    assert observed[0] == 0 and sum(observed[4:]) == 0  # the worst member and empty slots: never
    support = [i for i, p in enumerate(expected) if p > 0]
    assert stats.chisquare([observed[i] for i in support], [expected[i] * n for i in support]).pvalue > 1e-3


@pytest.mark.parametrize("drift,depth", [(False, 3), (True, 10)])
@pytest.mark.parametrize("grid", [CartesianGrid((5, 5), "floor"), PolarGrid(rings=4, outer_sectors=10)],
                         ids=["cartesian", "polar"])
def test_adaptive_protocols_equal_the_sequential_oracle(grid, drift, depth, device):
    _, oracles, _ = run_both(grid, depth, drift=drift, generations=10, batch=30, replications=2, device=device)
    events = sum((o.events for o in oracles), Counter())
    assert events["challenge"] > 20 and events["inserted"] > 0


# ----------------------------------------------------------------- loop and metrics
@pytest.mark.parametrize("algo", ["deep-grid", "map-elites", "naive-5", "adaptive-drift", "me-ls-4", "pas"])
def test_a_loop_counts_exactly_resumes_exactly_and_keeps_its_cells(algo, device):
    task = RastriginTask()

    def loop_on(device):
        return build_loop(algo, task, replications=3, device=device, seed=1, batch_size=64, init_size=128)

    loop, on_cpu = loop_on(device), loop_on("cpu")
    loop.run(budget=2000)
    on_cpu.run(budget=2000)
    if algo not in ("adaptive-drift", "pas"):  # a fixed cost per offspring: counts do not depend on the draws
        assert loop.evaluations.tolist() == on_cpu.evaluations.tolist()
    assert bool((loop.evaluations >= 2000).all())
    twin = loop_on(device)
    twin.load_state_dict(loop.state_dict())
    loop.run(budget=4000)
    twin.run(budget=4000)
    a, b = loop.container.state_dict()["tensors"], twin.container.state_dict()["tensors"]
    assert all(identical(a[k], b[k]) for k in a), "a loop restored from its state on the device diverged"
    elites = loop.container.elites()  # every elite sits in the cell of its descriptor
    assert elites["fitness"].device.type == device.type and len(elites["fitness"]) > 100
    assert torch.equal(task.grid.index(elites["descriptors"].cpu()), elites["cell"].cpu())


def test_metrics_on_the_device_equal_the_cpus_when_nothing_is_random(device):
    loop = build_loop("map-elites", RastriginTask(), replications=2, seed=3, batch_size=100)
    loop.run(budget=3000)
    evaluator = NoisyEvaluator(RastriginTask(), 0.0, 0.0)
    expected = all_metrics(loop.container, EliteSelector(), evaluator, n_repeat=4, generator=torch.Generator())
    there = loop.container.to(device)  # in place
    got = all_metrics(there, EliteSelector(), evaluator, n_repeat=4, generator=torch.Generator(device))
    for key, value in expected.items():
        torch.testing.assert_close(got[key].cpu().double(), value.double(), rtol=1e-5, atol=1e-5, msg=key)


def test_keyed_noise_is_the_same_function_of_its_key_on_the_device(device):
    keys = key_of(99, torch.arange(50000), 3)
    device_keys = key_of(99, torch.arange(50000, device=device), 3)
    assert torch.equal(device_keys.cpu(), keys)  # integer hashing: bit for bit
    for dtype, tolerance in ((torch.float32, 1e-5), (torch.float64, 1e-12)):
        torch.testing.assert_close(keyed_normal(device_keys, 3, dtype).cpu(), keyed_normal(keys, 3, dtype),
                                   rtol=tolerance, atol=tolerance)


# -------------------------------------------------------------------------- tasks
@pytest.mark.parametrize("dtype,tolerance", [(torch.float32, 2e-5), (torch.float64, 1e-12)])
def test_arm_on_the_device_matches_the_closed_form(dtype, tolerance, device):
    g = torch.Generator().manual_seed(0)
    angles = ((torch.rand(4096, 8, generator=g, dtype=torch.float64) * 2 - 1) * torch.pi).to(dtype)
    heading = torch.cumsum(angles.double(), dim=1)
    end = torch.stack([(heading.cos() / 8).sum(1), (heading.sin() / 8).sum(1)], dim=1)
    result = ArmTask().evaluate(angles.to(device))
    assert result.descriptors.device.type == device.type and result.descriptors.dtype == dtype
    torch.testing.assert_close(result.descriptors.cpu().double(), (end + 1) / 2, rtol=0, atol=tolerance)


def test_torch_hexapod_on_the_device_follows_the_cpu(device):
    params = torch.rand(64, 36, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    short = TorchHexapodSimulator(duration=0.2)  # 10 steps: too short for chaos to grow
    torch.testing.assert_close(short.run(params.to(device)).cpu(), short.run(params), rtol=0, atol=1e-9)
    whole = TorchHexapodSimulator()
    here, there = whole.run(params), whole.run(params.to(device)).cpu()
    distance = (here[:, :2] - there[:, :2]).norm(dim=1)
    assert float(distance.median()) < 1e-3, f"final positions differ by {distance.tolist()} m"


def test_the_gpu_check_script_runs_its_phases_at_smoke_sizes(tmp_path, capsys):
    from benchmarks import gpu_check

    assert gpu_check.main(["--device", "cpu", "--smoke", "--seconds", "0.05", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "gpu_check.json").read_text())
    assert len(result["loops"]) == 8 and all(row["evals_per_s"] > 0 for row in result["loops"])
    assert [row["figure"].split(",")[0] for row in result["hexapod"]] == ["torch hexapod (float32)"] * 2 + \
        ["torch hexapod dart-pivoting (float32)", "native hexapod (C)"]
    assert result["hexapod"][2]["ratio_to_default"] > 0
    assert "## Figures" in (tmp_path / "gpu_check.md").read_text()
    capsys.readouterr()
