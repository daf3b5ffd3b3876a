"""The native CPU kernels against the torch code they stand in for: bit for bit.

Every comparison runs the same calls twice from the same seeds, once through
``dgtorch.native`` and once through the batched torch code, and requires equal containers
(every state tensor), equal add results and equal parents.
"""

import warnings

import pytest
import torch

from dgtorch import native
from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.grids import CartesianGrid, PolarGrid
from dgtorch.selection import RouletteSelector, roulette_slots
from dgtorch.task import Evaluation
from dgtorch.variants import build_loop
from tasks.rastrigin import RastriginTask

pytestmark = [
    pytest.mark.skipif(native.library() is None, reason="no C compiler: native kernels not built"),
    # hostile batches give the read-out task fitness past its declared range on purpose
    pytest.mark.filterwarnings("ignore:task 'read-out' returned raw fitness outside"),
]


def through(use_native: bool, action):
    """``action()`` with the native kernels switched on or off."""
    with native.switched(use_native):
        return action()


def assert_same_state(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["config"] == sb["config"]
    for name, value in sa["tensors"].items():
        assert torch.equal(value.nan_to_num(nan=-7.0), sb["tensors"][name].nan_to_num(nan=-7.0)), name


def assert_same_result(ra, rb):
    for field in ("inserted", "survived", "rejected"):
        assert torch.equal(getattr(ra, field), getattr(rb, field)), field


def hostile_batch(n, genotype_dim, cells_used, grid_side, g, dtype):
    """Rows crowding a few cells, with invalid rows mixed in: NaN/inf fitness, descriptors
    outside [0, 1] or NaN, non-finite genotypes, tied fitness."""
    genotypes = torch.rand(n, genotype_dim, generator=g, dtype=dtype)
    fitness = torch.randint(0, 6, (n,), generator=g).to(dtype)  # many ties
    cell = torch.randint(0, cells_used, (n,), generator=g)
    descriptors = torch.stack([(cell // grid_side + 0.5) / grid_side, (cell % grid_side + 0.5) / grid_side], 1)
    descriptors = descriptors.to(dtype)
    kind = torch.randint(0, 12, (n,), generator=g)
    fitness[kind == 0] = float("nan")
    fitness[kind == 1] = float("inf")
    descriptors[kind == 2, 0] = 1.5
    descriptors[kind == 3, 1] = float("nan")
    genotypes[kind == 4, 0] = float("-inf")
    return genotypes, fitness, descriptors


CASES = [
    # container class, depth, replications, dtype
    (DeepGrid, 1, None, torch.float32),
    (DeepGrid, 3, None, torch.float32),
    (DeepGrid, 5, 3, torch.float32),
    (DeepGrid, 4, None, torch.float64),
    (MapElitesGrid, 1, None, torch.float32),
    (MapElitesGrid, 1, 3, torch.float64),
]


@pytest.mark.parametrize("cls,depth,replications,dtype", CASES)
def test_inserts_are_bit_identical(cls, depth, replications, dtype):
    grid = CartesianGrid((6, 6), binning="floor")
    kwargs = {"depth": depth} if cls is DeepGrid else {}
    containers = [cls(grid, genotype_dim=3, replications=replications, dtype=dtype, **kwargs) for _ in range(2)]
    data = torch.Generator().manual_seed(11)
    draws = [torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)]
    for step, n in enumerate([1, 7, 40, 200, 3, 500, 64]):
        batch = hostile_batch(n, 3, 5 + 4 * step, 6, data, dtype)
        rep = None if replications is None else torch.randint(0, replications, (n,), generator=data)
        if rep is not None and step == 1:
            rep.zero_()  # one replication fills first
        results = [through(use, lambda c=c, g=g: c.add(*batch, rep, generator=g))
                   for use, c, g in zip((True, False), containers, draws)]
        assert_same_result(*results)
        assert_same_state(*containers)
        assert torch.equal(draws[0].get_state(), draws[1].get_state())
    assert bool((containers[0].counts > 0).any())


def test_input_dtype_and_layout_are_converted_like_the_torch_path():
    grid = CartesianGrid((4, 4), binning="floor")
    containers = [DeepGrid(grid, depth=2, genotype_dim=4, dtype=torch.float64) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    genotypes = torch.rand(4, 30, generator=g).t()  # (30, 4), not contiguous, float32
    fitness = torch.rand(30, generator=g, dtype=torch.float64)
    descriptors = torch.rand(2, 30, generator=g).t()
    for use, c in zip((True, False), containers):
        through(use, lambda c=c: c.add(genotypes, fitness, descriptors, generator=torch.Generator().manual_seed(1)))
    assert_same_state(*containers)
    # float64 input to a float32 container: a value beyond float32's range is rejected by both
    containers = [MapElitesGrid(grid, genotype_dim=1) for _ in range(2)]
    big = torch.tensor([[1e300], [0.5]], dtype=torch.float64)
    for use, c in zip((True, False), containers):
        result = through(use, lambda c=c: c.add(big, torch.tensor([1.0, 2e300], dtype=torch.float64),
                                                torch.full((2, 2), 0.1, dtype=torch.float64)))
        assert result.rejected.tolist() == [True, True]
    assert_same_state(*containers)


def filled_deep_grid(depth, replications=None, dtype=torch.float32, seed=0, batches=30):
    grid = CartesianGrid((5, 5), binning="floor")
    container = DeepGrid(grid, depth=depth, genotype_dim=2, replications=replications, dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    for step in range(batches):
        n = 40
        fitness = torch.randn(n, generator=g, dtype=dtype)
        if step % 5 == 0:
            fitness = torch.round(fitness)  # cells whose members all tie
        rep = None if replications is None else torch.randint(0, replications - 1, (n,), generator=g)
        container.add(torch.rand(n, 2, generator=g, dtype=dtype), fitness,
                      torch.rand(n, 2, generator=g, dtype=dtype), rep, generator=g)
    return container


@pytest.mark.parametrize("depth,replications,dtype", [(1, None, torch.float32), (4, None, torch.float32),
                                                      (50, None, torch.float32), (7, 3, torch.float64)])
def test_roulette_parents_are_bit_identical(depth, replications, dtype):
    container = filled_deep_grid(depth, replications, dtype)
    selector = RouletteSelector()
    for n in (1, 5, 1000):
        picks = [through(use, lambda: selector(container, n, torch.Generator().manual_seed(n)))
                 for use in (True, False)]
        for field in ("genotypes", "cells", "slots", "replication", "valid"):
            assert torch.equal(getattr(picks[0], field), getattr(picks[1], field)), field
    if replications is not None:
        assert not bool(picks[0].valid.all())  # the last replication is empty: drawn as invalid rows


@pytest.mark.parametrize("replications,batches", [(None, 1), (None, 30), (4, 30)])
def test_filled_cell_draws_are_bit_identical(replications, batches):
    """The uniform draw of filled cells through each path: same cells and validity (the last
    replication is empty: its rows are invalid), same generator state afterwards; a negative
    count is refused by both."""
    container = filled_deep_grid(3, replications, batches=batches)
    for n in (0, 1, 7, 1000):
        generators = [torch.Generator().manual_seed(n) for _ in range(2)]
        draws = [through(use, lambda g=g: container.random_filled_cells(n, g))
                 for use, g in zip((True, False), generators)]
        assert torch.equal(draws[0][0], draws[1][0]) and torch.equal(draws[0][1], draws[1][1])
        assert torch.equal(generators[0].get_state(), generators[1].get_state())
    if replications is not None:
        assert not bool(draws[0][1].all()) and bool(draws[0][1][:n].all())
    container.num_filled[0] = -2
    for use in (True, False):
        with pytest.raises(RuntimeError):
            through(use, lambda: container.random_filled_cells(5, torch.Generator().manual_seed(0)))


def test_roulette_covers_flat_single_member_and_extreme_cells():
    """Hand-made cells: one member, all tied, a huge spread, a zero-weight worst member."""
    grid = CartesianGrid((2, 2), binning="floor")
    container = DeepGrid(grid, depth=4, genotype_dim=1)
    rows = {0: [0.5], 1: [2.0, 2.0, 2.0], 2: [-3e38, 3e38, 1.0, 0.0], 3: [1.0, 1e-30, 1.0, 2.0]}
    for cell, values in rows.items():
        d = torch.tensor([[(cell // 2 + 0.5) / 2, (cell % 2 + 0.5) / 2]]).repeat(len(values), 1)
        container.add(torch.zeros(len(values), 1), torch.tensor(values), d, generator=torch.Generator())
    cells = torch.arange(4).repeat(2000)
    rows, counts = container.flat_fitness.index_select(0, cells), container.flat_counts.index_select(0, cells)
    for seed in range(3):
        # roulette_slots draws its n uniforms first from the generator: replay them.
        u = torch.rand(cells.shape[0], 1, generator=torch.Generator().manual_seed(seed)).view(-1)
        ours = native.roulette(cells, u, container.flat_fitness, container.flat_counts)
        reference = roulette_slots(rows, counts, torch.Generator().manual_seed(seed))
        assert torch.equal(ours, reference)
    assert set(ours[cells == 0].tolist()) == {0}
    assert set(ours[cells == 1].tolist()) == {0, 1, 2}  # tied cell: uniform
    assert 1 not in set(ours[cells == 3].tolist())  # its worst member (1e-30) has weight 0


def test_roulette_rounds_as_torch_on_crafted_cells():
    """Cells where a draw lands exactly on a prefix sum, and where accumulating the prefix
    sums in float instead of double (as torch's CPU cumsum does) would move the slot."""
    grid = CartesianGrid((1, 2), binning="floor")
    container = DeepGrid(grid, depth=50, genotype_dim=1)
    cells = {0: [0.0, 1.0, 1.0, 2.0], 1: [0.0, 1.0] + [1e-8] * 48}
    for cell, values in cells.items():
        d = torch.tensor([[0.5, (cell + 0.5) / 2]]).repeat(len(values), 1)
        container.add(torch.zeros(len(values), 1), torch.tensor(values), d, generator=torch.Generator())
    u = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0 - 2 ** -24, 0.9999999, 0.99999994, 0.5, 0.1])
    rows = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1, 1])
    ours = native.roulette(rows, u, container.flat_fitness, container.flat_counts)
    reference = roulette_slots(container.flat_fitness[rows], container.flat_counts[rows], uniforms=u)
    assert torch.equal(ours, reference)
    assert ours[:5].tolist() == [1, 2, 3, 3, 3]  # weights 0, 1, 1, 2: x = 1 and x = 2 go right
    assert int(ours[5]) > 1  # the 1e-8 weights count once accumulated in double


@pytest.mark.parametrize("algo,task", [("deep-grid", "rastrigin"), ("map-elites", "rastrigin"),
                                       ("deep-grid", "polar")])
def test_whole_runs_are_bit_identical(algo, task):
    """Fifty generations of a loop (R=2) through each path: same containers, same counters."""
    rastrigin = RastriginTask()
    if task == "polar":
        rastrigin.grid = PolarGrid()  # a grid with invalid descriptors (outside the disk)
    loops = [build_loop(algo, rastrigin, replications=2, seed=3, batch_size=64) for _ in range(2)]
    for use, loop in zip((True, False), loops):
        through(use, lambda loop=loop: [loop.step() for _ in range(50)])
    assert_same_state(loops[0].container, loops[1].container)
    assert torch.equal(loops[0].evaluations, loops[1].evaluations)
    assert torch.equal(loops[0].generator.get_state(), loops[1].generator.get_state())
    assert int(loops[0].container.size().sum()) > 100


def test_switch_and_failed_build_fall_back_to_torch(monkeypatch, tmp_path):
    assert through(False, native.library) is None
    monkeypatch.setattr(native.loader, "_library", None)
    monkeypatch.setattr(native.loader, "_failure", None)
    monkeypatch.setenv("CC", "no-such-compiler-dgtorch")
    monkeypatch.setenv("DGTORCH_CACHE", str(tmp_path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert native.library() is None
        assert native.library() is None  # tried once, warned once
    assert len([w for w in caught if "native CPU kernels unavailable" in str(w.message)]) == 1
    container = DeepGrid(CartesianGrid((3, 3)), depth=2, genotype_dim=1)
    result = container.add(torch.zeros(5, 1), torch.arange(5.0), torch.full((5, 2), 0.5), generator=torch.Generator())
    assert bool(result.survived[-2:].all()) and int(container.counts.sum()) == 2


def test_build_is_cached_by_source(monkeypatch, tmp_path):
    monkeypatch.setattr(native.loader, "_library", None)
    monkeypatch.setattr(native.loader, "_failure", None)
    monkeypatch.setenv("DGTORCH_CACHE", str(tmp_path))
    assert native.library() is not None
    built = list(tmp_path.glob("kernels-*.so"))
    assert len(built) == 1 and not list(tmp_path.glob("tmp*"))
    monkeypatch.setattr(native.loader, "_library", None)
    stamp = built[0].stat().st_mtime_ns
    assert native.library() is not None and built[0].stat().st_mtime_ns == stamp  # reused, not rebuilt


@pytest.mark.parametrize("shape", [(100, 100), (7,), (3, 5, 4)])
@pytest.mark.parametrize("binning", ["round", "floor"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cartesian_index_is_bit_identical(shape, binning, dtype):
    grid = CartesianGrid(shape, binning=binning)
    d = len(shape)
    g = torch.Generator().manual_seed(len(shape))
    edges = []  # half-cell points and cell edges, and their neighbouring floats
    for n in shape:
        for k in range(n + 1):
            for x in (k / n, (k + 0.5) / (n - 1) if n > 1 else 0.5):
                x = torch.tensor(x, dtype=dtype)
                edges += [x, torch.nextafter(x, torch.tensor(0.0, dtype=dtype)),
                          torch.nextafter(x, torch.tensor(2.0, dtype=dtype))]
    edges = torch.stack(edges)
    columns = [edges[torch.randint(0, edges.numel(), (3000,), generator=g)] for _ in range(d)]
    descriptors = torch.cat([torch.stack(columns, 1), torch.rand(3000, d, generator=g, dtype=dtype) * 1.2 - 0.1])
    descriptors[::97, 0] = float("nan")
    descriptors[::89, -1] = float("inf")
    ours = grid.index(descriptors)
    reference = through(False, lambda: grid.index(descriptors))
    assert torch.equal(ours, reference)
    assert bool((ours == -1).any()) and bool((ours >= 0).any())
    assert torch.equal(grid.index(descriptors[:, :].t().contiguous().t()), ours)  # layout does not matter


@pytest.mark.parametrize("count", [1, 2, 3, 5])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_keyed_noise_is_bit_identical(count, dtype):
    from dgtorch.noise import keyed_normal

    g = torch.Generator().manual_seed(count)
    keys = torch.cat([torch.randint(-(2 ** 63), 2 ** 63 - 1, (5000,), generator=g),
                      torch.tensor([0, -1, 2 ** 63 - 1, -(2 ** 63)])])  # the wrap-around corners
    ours = keyed_normal(keys, count, dtype)
    assert torch.equal(ours, through(False, lambda: keyed_normal(keys, count, dtype)))
    assert torch.equal(keyed_normal(keys[::2], count, dtype), ours[::2])  # a strided input
    assert keyed_normal(keys[:0], count, dtype).shape == (0, count)


def test_sample_table_keeps_every_sample_through_growth():
    from dgtorch.keys import SAMPLE_BITS
    from dgtorch.native.loader import TABLE_BLOCK
    from dgtorch.native.sample_table import DEAD, SampleTable

    table = SampleTable(2, capacity=16)
    g = torch.Generator().manual_seed(3)
    uid = torch.arange(300).repeat_interleave(40)  # 40 consecutive samples of 300 individuals
    sample = torch.arange(40).repeat(300) + 5
    sample[::7] = 8 * torch.arange(sample[::7].numel()) + 3  # and many on one offset of a block
    uid[::7] += 1000
    order = torch.randperm(uid.numel(), generator=g)
    uid, sample = uid[order], sample[order]
    fitness = torch.rand(uid.numel(), generator=g)
    descriptors = torch.rand(uid.numel(), 2, generator=g)
    valid = torch.rand(uid.numel(), generator=g) > 0.1
    sums = torch.rand(uid.numel(), 2, generator=g, dtype=torch.float64)
    cells = torch.randint(-1, 50, (uid.numel(),), generator=g)
    fitness[::11] = float("nan")
    descriptors[::13, 1] = float("inf")
    for part in torch.arange(uid.numel()).chunk(37):  # fetch after fetch; the table grows
        table.add(uid[part], sample[part], fitness[part], descriptors[part], valid[part], sums[part], cells[part], 50)
    assert table.size == uid.numel() and table.key.numel() > 64 * uid.numel() // 40
    key = (uid << SAMPLE_BITS) + sample
    slot_of = {int(k): s for s, k in enumerate(table.key.tolist()) if k >= 0}
    assert len(slot_of) == key.numel() and set(slot_of) == set(key.tolist())  # each sample once
    slots = torch.tensor([slot_of[int(k)] for k in key])
    assert torch.equal(slots % TABLE_BLOCK, sample % TABLE_BLOCK)  # its offset in a block
    blocks = table.key.numel() // TABLE_BLOCK
    assert int(torch.bincount(sample % TABLE_BLOCK).max()) <= blocks // 2  # every offset's load <= 1/2
    stored_ok = valid & torch.isfinite(fitness) & torch.isfinite(descriptors).all(1)
    assert torch.equal(table.code[slots].long(), torch.where(stored_ok, cells, DEAD))  # kept through rehashes
    finite = torch.isfinite(fitness)
    assert torch.equal(table.fitness[slots][finite], fitness.double()[finite])
    assert torch.equal(table.sums[slots], sums)
    with pytest.raises(ValueError, match="sample table"):
        table.add(uid[:3], sample[:3], fitness[:2], descriptors[:3], valid[:3], sums[:3], cells[:3], 50)
    with pytest.raises(ValueError, match="cell id 50 for row 1"):
        table.add(uid[:3] + 5000, sample[:3], fitness[:3], descriptors[:3], valid[:3], sums[:3],
                  torch.tensor([3, 50, -1]), 50)
    assert table.size == uid.numel()  # refused before any write


def test_a_fetch_forms_the_running_sums_in_the_kernels_order():
    """Requests of one individual chain (each after the previous one's sums), others start
    from the sums the kernel handed over; each slot gets the grid's cell of its mean."""
    from dgtorch.native.sample_table import DEAD, SampleTable

    grid = PolarGrid(rings=4, outer_sectors=10)
    table = SampleTable(2, capacity=16)
    g = torch.Generator().manual_seed(0)
    values = torch.rand(9, 2, generator=g) * 1.2 - 0.1
    values[4, 0] = float("nan")

    def evaluator(genotypes, keys=None):
        return Evaluation(genotypes[:, 0].clone(), values[: genotypes.shape[0]].clone(),
                          torch.ones(genotypes.shape[0], dtype=torch.bool))

    uid = torch.tensor([7, 7, 7, 3, 3, 7, 9, 9, 9])
    sample = torch.tensor([3, 4, 5, 1, 2, 6, 8, 9, 10])
    pred = torch.tensor([-1, 0, 1, -1, 3, 2, -1, 6, 7])
    base = torch.rand(9, 2, generator=g, dtype=torch.float64) * 3
    table.fill(evaluator, 0, grid, grid.num_cells, uid, sample, torch.rand(9, 3, generator=g), pred, base)
    expected = torch.empty(9, 2, dtype=torch.float64)
    for i in range(9):  # sequential float64 adds, as the kernels take the samples
        before = base[i] if pred[i] < 0 else expected[pred[i]]
        expected[i] = before + values[i].double()
    slots = [int(torch.nonzero(table.key == (u << 24) + k)[0, 0]) for u, k in zip(uid.tolist(), sample.tolist())]
    assert torch.equal(table.sums[slots][[0, 1, 2, 3, 5, 6, 7, 8]], expected[[0, 1, 2, 3, 5, 6, 7, 8]])
    cells = grid.index(expected / (sample[:, None] + 1).double())
    assert torch.equal(table.code[slots].long(), torch.where(torch.arange(9) == 4, DEAD, cells))
    assert bool((cells == -1).any()) and bool((cells >= 0).any())
    with pytest.raises(RuntimeError, match="links to request"):
        table.fill(evaluator, 0, grid, grid.num_cells, uid + 100, sample, torch.rand(9, 3), torch.tensor(
            [-1, 1, 1, -1, 3, 2, -1, 6, 7]), base)


class _BrokenGrid(CartesianGrid):
    """A custom grid with a bug: one descriptor maps past the last cell."""

    def index(self, descriptors):
        cells = super().index(descriptors)
        return torch.where(descriptors[:, 0] > 0.9, self.num_cells + 3, cells)


@pytest.mark.parametrize("cls", [DeepGrid, MapElitesGrid])
def test_cell_ids_off_the_grid_are_refused_before_any_write(cls):
    kwargs = {"depth": 3} if cls is DeepGrid else {}
    container = cls(_BrokenGrid((4, 4), binning="floor"), genotype_dim=2, **kwargs)
    g = torch.Generator().manual_seed(0)
    container.add(torch.rand(20, 2, generator=g), torch.rand(20, generator=g),
                  torch.rand(20, 2, generator=g) * 0.8, generator=g)
    before = container.state_dict()
    descriptors = torch.rand(30, 2, generator=g) * 0.8
    descriptors[17, 0] = 0.95
    with pytest.raises(ValueError, match="cell id 19 for row 17"):
        container.add(torch.rand(30, 2, generator=g), torch.rand(30, generator=g), descriptors, generator=g)
    after = container.state_dict()
    for name, value in before["tensors"].items():
        assert torch.equal(value.nan_to_num(nan=-7.0), after["tensors"][name].nan_to_num(nan=-7.0)), name


class _BandGrid:
    """A user's grid (no dgtorch base class): 7 vertical bands over x, only for y below
    0.8; -1 elsewhere and for NaN."""

    descriptor_dim, num_cells = 2, 7

    def config(self):
        return {"type": "bands"}

    def index(self, descriptors):
        x, y = descriptors[:, 0], descriptors[:, 1]
        inside = (x >= 0) & (x < 1) & (y >= 0) & (y < 0.8)
        return torch.where(inside, (x.clamp(0, 0.999) * 7).long(), -1)


def _adaptive_pair(depth, replications, dtype, evaluator_kind, drift=False, grid=None):
    from toy_tasks import ReadOutTask

    from dgtorch.containers import AdaptiveGrid
    from dgtorch.noise import NoisyEvaluator, splitmix64
    from dgtorch.protocols import AdaptiveSampling

    grid = grid or CartesianGrid((5, 5), binning="floor")
    task = ReadOutTask()
    task.grid = grid
    # "drifty": members wander between cells, several per challenge, re-added in order
    inner = NoisyEvaluator(task, fitness_noise=0.1, descriptor_noise=0.25 if evaluator_kind == "drifty" else 0.06)

    def evaluator(genotypes, generator=None, keys=None):
        evaluation = inner(genotypes, keys=keys)
        if evaluator_kind == "flaky":  # one sample in 5 invalid: members and newcomers drop out
            falls = splitmix64(keys) % 5 == 0
            return type(evaluation)(evaluation.fitness, evaluation.descriptors, evaluation.valid & ~falls)
        if evaluator_kind == "nonfinite":  # NaN fitness, an infinite or NaN descriptor, still "valid"
            bad = splitmix64(keys) % 11
            fitness = torch.where(bad == 0, float("nan"), evaluation.fitness)
            descriptors = evaluation.descriptors.clone()
            descriptors[bad == 1, 1] = float("inf")
            descriptors[bad == 2, 0] = float("nan")
            return type(evaluation)(fitness, descriptors, evaluation.valid)
        if evaluator_kind == "tied":  # coarse fitness: members tie, and their order must hold
            return type(evaluation)(torch.round(evaluation.fitness * 4) / 4, evaluation.descriptors,
                                    evaluation.valid)
        return evaluation

    containers = [AdaptiveGrid(grid, 3, depth=depth, replications=replications, dtype=dtype, drift=drift)
                  for _ in range(2)]
    return containers, evaluator, AdaptiveSampling(max_burst=8)


def _insert_through_both(protocol, containers, genotypes, replication, evaluator, generators):
    """Insert one batch with the native forms on (into ``containers[0]``, drawing from
    ``generators[0]``) and off (the others); both must spend, store and draw the same.
    Returns the two calls' diagnostics (``AdaptiveStats``: native, torch)."""
    from dgtorch.protocols import AdaptiveStats

    stats = [AdaptiveStats(), AdaptiveStats()]
    spent = [through(use, lambda c=c, gen=gen, s=s: protocol(c, genotypes, replication, evaluator, gen, stats=s))
             for use, c, gen, s in zip((True, False), containers, generators, stats)]
    assert torch.equal(spent[0], spent[1])
    assert_same_state(*containers)
    assert torch.equal(generators[0].get_state(), generators[1].get_state())
    assert stats[1].rounds >= 1 and stats[1].passes == []  # the torch rounds make no optimistic passes
    return stats


@pytest.mark.parametrize("drift,depth,replications,dtype,kind", [
    (False, 1, None, torch.float32, "plain"), (False, 3, 2, torch.float32, "flaky"),
    (False, 2, None, torch.float64, "flaky"), (False, 4, None, torch.float32, "tied"),
    (True, 10, None, torch.float32, "plain"), (True, 3, 2, torch.float32, "flaky"),
    (True, 4, None, torch.float64, "tied"), (True, 10, None, torch.float32, "drifty"),
    (True, 6, 2, torch.float32, "drifty"), (False, 3, None, torch.float64, "nonfinite"),
    (True, 5, None, torch.float32, "nonfinite")])
def test_adaptive_sampling_is_bit_identical(drift, depth, replications, dtype, kind):
    """The native kernels against the batched torch rounds: same containers, counts, streams."""
    containers, evaluator, protocol = _adaptive_pair(depth, replications, dtype, kind, drift)
    r = replications or 1
    g = [torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)]
    data = torch.Generator().manual_seed(9)
    for step in range(10):
        genotypes = torch.rand(40 * r, 3, generator=data, dtype=dtype) * torch.tensor([0.6, 0.6, 1.0], dtype=dtype)
        rep = None if replications is None else torch.arange(r).repeat_interleave(40)
        _insert_through_both(protocol, containers, genotypes, rep, evaluator, g)
    assert int(containers[0].store.samples.max()) > (5 if kind == "nonfinite" else 10)
    assert (int(containers[0].num_rejected.sum()) > 0) == (kind in ("flaky", "nonfinite"))


@pytest.mark.parametrize("drift,depth,replications,dtype,kind", [
    (False, 1, None, torch.float32, "plain"), (False, 3, 2, torch.float32, "flaky"),
    (False, 2, None, torch.float64, "nonfinite"), (False, 4, None, torch.float32, "drifty"),
    (True, 10, None, torch.float32, "drifty"), (True, 3, 2, torch.float32, "flaky"),
    (True, 4, None, torch.float64, "nonfinite"), (True, 6, 2, torch.float32, "drifty"),
    (True, 5, None, torch.float32, "tied"), (False, 2, None, torch.float32, "bands"),
    (True, 4, 2, torch.float32, "bands")])
def test_adaptive_sampling_is_bit_identical_on_other_grids(drift, depth, replications, dtype, kind):
    """The kernels hold no grid arithmetic: on the polar grid (descriptors all over the
    unit square, so off the disk often, first samples and running means alike) and on a
    user's grid with nothing but ``index``, the same containers, counts and streams as the
    torch rounds."""
    grid = _BandGrid() if kind == "bands" else PolarGrid(rings=4, outer_sectors=10)
    noise = "drifty" if kind == "bands" else kind
    containers, evaluator, protocol = _adaptive_pair(depth, replications, dtype, noise, drift, grid)
    r = replications or 1
    g = [torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)]
    data = torch.Generator().manual_seed(9)
    moved = 0
    for step in range(10):
        genotypes = torch.rand(40 * r, 3, generator=data, dtype=dtype) * 1.1 - 0.05
        rep = None if replications is None else torch.arange(r).repeat_interleave(40)
        _insert_through_both(protocol, containers, genotypes, rep, evaluator, g)
        store = containers[0].store
        occupied = store.uids[:-1] >= 0
        cells = torch.arange(store.uids.numel() - 1) // depth % grid.num_cells
        means = store.sum_descriptors[:-1][occupied] / store.samples[:-1][occupied, None]
        moved += int((grid.index(means) != cells[occupied]).sum())  # without drift: first cell kept
    assert int(containers[0].store.samples.max()) >= 3  # members re-evaluated in challenges
    assert int(containers[0].num_rejected.sum()) > 0  # off the grid, at least
    assert (moved == 0) == drift  # with drift members sit in their mean's cell; without, not always


@pytest.mark.parametrize("drift", [False, True])
def test_cell_ids_off_a_users_grid_stop_the_adaptive_kernels(drift):
    """A grid that returns an id past its last cell (here for running means, not first
    samples) is refused with the id, not used to index the container."""

    class Broken(_BandGrid):
        def index(self, descriptors):
            cells = super().index(descriptors)
            return torch.where((descriptors[:, 1] > 0.3) & (descriptors[:, 1] < 0.31), 9, cells)

    containers, evaluator, protocol = _adaptive_pair(4, None, torch.float32, "drifty", drift, Broken())
    data = torch.Generator().manual_seed(1)
    with pytest.raises(ValueError, match="cell id 9"):
        for _ in range(20):
            protocol(containers[0], torch.rand(40, 3, generator=data), None, evaluator, torch.Generator())
    containers[0].load_state_dict(containers[0].state_dict())  # still a valid container


@pytest.mark.parametrize("setting", ["exact run only", "passes, then the exact run", "exact pass kept",
                                     "backup overflows"])
def test_optimistic_passes_change_nothing_but_speed(setting):
    """Drift: the guessing passes before the exact run (undone, or kept when they met no
    missing sample) give the torch rounds' containers, counts and streams whatever their
    number, and a pass whose cell backup overflows is undone as well."""
    containers, evaluator, protocol = _adaptive_pair(10, 2, torch.float32, "drifty", True)
    protocol.optimistic_passes = {"exact run only": 0, "passes, then the exact run": 2,
                                  "exact pass kept": 50, "backup overflows": 8}[setting]
    if setting == "backup overflows":
        protocol.backup_cells = 3
    g = [torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)]
    data = torch.Generator().manual_seed(9)
    seen = {"kept": 0, "undone": 0, "cut short": 0, "exact run after passes": 0}
    for step in range(10):
        genotypes = torch.rand(80, 3, generator=data) * torch.tensor([0.6, 0.6, 1.0])
        rep = torch.arange(2).repeat_interleave(40)
        passes = _insert_through_both(protocol, containers, genotypes, rep, evaluator, g)[0].passes
        for p in passes:
            seen["cut short"] += p.cut_short
            seen["kept" if p.misses == 0 and not p.cut_short else "undone"] += 1
        seen["exact run after passes"] += bool(passes) and (passes[-1].misses > 0 or passes[-1].cut_short)
    if setting == "exact run only":
        assert sum(seen.values()) == 0
    elif setting == "backup overflows":
        assert seen["cut short"] == 10
    else:  # both endings happen: a pass that met no missing sample kept, the exact run after passes
        assert seen["undone"] >= 10 and seen["kept"] >= 1 and seen["exact run after passes"] >= 1


@pytest.mark.parametrize("drift", [False, True])
def test_an_evaluator_error_inside_the_adaptive_kernels_reaches_the_caller(drift):
    containers, evaluator, protocol = _adaptive_pair(4, None, torch.float32, "plain", drift)
    g = torch.Generator().manual_seed(0)
    data = torch.Generator().manual_seed(1)
    for _ in range(3):  # fill the cells first
        protocol(containers[0], torch.rand(40, 3, generator=data) * 0.6, None, evaluator, g)
    calls = [0]

    def failing(genotypes, generator=None, keys=None):
        calls[0] += 1
        if calls[0] == 3:  # the first call is the offspring's first sample; fail inside the kernel
            raise RuntimeError("simulator crashed")
        return evaluator(genotypes, keys=keys)

    with pytest.raises(RuntimeError, match="simulator crashed"):
        protocol(containers[0], torch.rand(40, 3, generator=data) * 0.6, None, failing, g)
    container = containers[0]
    state = container.state_dict()
    container.load_state_dict(state)  # what it holds is still a valid container


@pytest.mark.parametrize("name,count", [("adaptive_advance_f32", 47), ("adaptive_drift_run_f64", 52)])
def test_a_kernel_is_called_with_exactly_its_declared_arguments(name, count):
    """The adaptive kernels' arguments go through one record per kernel, flattened in
    field order (nested records in place); a record of the wrong length is refused
    before the call (ctypes would pass extra arguments on)."""
    from dataclasses import dataclass

    from dgtorch.native.kernel_arguments import call_kernel, kernel_values

    @dataclass(frozen=True)
    class Inner:
        a: torch.Tensor
        b: int

    @dataclass(frozen=True)
    class Outer:
        x: int
        inner: Inner
        y: object

    t = torch.zeros(3)
    assert kernel_values(Outer(1, Inner(t, 2), None)) == [1, t.data_ptr(), 2, None]
    kernel = getattr(native.library(), name)
    assert len(kernel.argtypes) == count
    with pytest.raises(TypeError, match=f"takes {count} arguments, its record gives {count - 1}"):
        call_kernel(kernel, [0] * (count - 1))
