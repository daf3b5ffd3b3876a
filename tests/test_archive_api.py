"""The containers' library face: member tables (len, data, elites, iteration, DataFrame),
dtype/device moves, restoring any kind from its state, the grid registry, and the clear
errors (non-integer sizes, mismatched batches, impossible allocations, empty samples).

Tables are compared with a sequential oracle that walks the container's counts and its
shaped views (``genotypes``, ``fitness``, ...) cell by cell and slot by slot.
"""

from __future__ import annotations

import dataclasses
import io
import re
import sys
import time

import pytest
import torch
from toy_tasks import ReadOutTask

from dgtorch.containers import (
    AdaptiveGrid,
    CellContainer,
    DeepGrid,
    MapElitesGrid,
    Member,
    SampledMember,
    load_container,
)
from dgtorch.containers import store as containers_store
from dgtorch.grids import CartesianGrid, PolarGrid, grid_from_config, register_grid, registered_grids
from dgtorch.noise import NoisyEvaluator
from dgtorch.protocols import AdaptiveSampling
from dgtorch.selection import RouletteSelector

GRID = CartesianGrid((4, 4), binning="floor")
KINDS = ["deep-grid", "map-elites", "adaptive", "adaptive-drift"]


# ------------------------------------------------------------------- helpers
def build(kind: str, replications=None, grid=GRID, dtype=torch.float32, generations=6, empty=()):
    """A container of ``kind`` filled by a few random batches (replications in ``empty``
    get nothing); genotypes are (x, y, f) as ReadOutTask reads them."""
    g = torch.Generator().manual_seed(7)
    r = replications or 1
    if kind.startswith("adaptive"):
        drift = kind == "adaptive-drift"
        container = AdaptiveGrid(grid, 3, depth=3 if drift else 1, replications=replications, dtype=dtype, drift=drift)
        task = ReadOutTask()
        task.grid = grid
        evaluator, protocol = NoisyEvaluator(task, 0.1, 0.05), AdaptiveSampling(max_burst=8)
    elif kind == "deep-grid":
        container = DeepGrid(grid, 3, depth=3, replications=replications, dtype=dtype)
    else:
        container = MapElitesGrid(grid, 3, replications=replications, dtype=dtype)
    keep = torch.tensor([i not in empty for i in range(r)])
    for _ in range(generations):
        rep = torch.arange(r).repeat_interleave(12)
        rep = rep[keep[rep]]
        genotypes = torch.rand(rep.shape[0], 3, generator=g).to(dtype)
        if kind.startswith("adaptive"):
            protocol(container, genotypes, rep if replications else None, evaluator, g)
        else:
            container.add(genotypes, genotypes[:, 2].clone(), genotypes[:, :2].clone(),
                          rep if replications else None, generator=g)
    return container


def shaped(container, name):
    """A view as ``(R, C)`` (counts) or ``(R, C, D, ...)``, with or without replications."""
    view, r, c = getattr(container, name), container.num_replications, container.num_cells
    if name == "counts":
        return view.reshape(r, c)
    cell_axes = 1 if container.replications is None else 2  # (C,) or (R, C) before the slots
    return view.reshape(r, c, container.depth, *view.shape[cell_axes + 1:])


def oracle_rows(container, elites_only=False):
    """The members (or each filled cell's best), one dict per row, walking cells and slots."""
    counts, fitness = shaped(container, "counts"), shaped(container, "fitness")
    genotypes, descriptors = shaped(container, "genotypes"), shaped(container, "descriptors")
    store, d = container.store, container.depth
    rows = []
    for r in range(container.num_replications):
        for c in range(container.num_cells):
            slots = list(range(int(counts[r, c])))
            if elites_only and slots:
                best = max(float(fitness[r, c, s]) for s in slots)
                slots = [next(s for s in slots if float(fitness[r, c, s]) == best)]  # the lowest on ties
            for s in slots:
                row = {"genotypes": genotypes[r, c, s], "fitness": fitness[r, c, s],
                       "descriptors": descriptors[r, c, s], "cell": c, "slot": s, "replication": r}
                if isinstance(container, AdaptiveGrid):
                    flat = (r * container.num_cells + c) * d + s
                    row.update(samples=store.samples[flat], uid=store.uids[flat], sum_fitness=store.sum_fitness[flat],
                               sum_descriptors=store.sum_descriptors[flat])
                rows.append(row)
    return rows


def assert_table_equals(table, rows, container):
    expected_keys = {"genotypes", "fitness", "descriptors", "cell", "slot", "replication"}
    if isinstance(container, AdaptiveGrid):
        expected_keys |= {"samples", "uid", "sum_fitness", "sum_descriptors"}
    assert set(table) == expected_keys
    assert all(value.shape[0] == len(rows) for value in table.values())
    assert table["genotypes"].shape == (len(rows), container.genotype_dim)
    assert table["descriptors"].shape == (len(rows), container.descriptor_dim)
    assert table["fitness"].dtype == container.dtype and table["cell"].dtype == torch.long
    for name, value in table.items():
        if not rows:
            continue
        expected = torch.stack([torch.as_tensor(row[name]) for row in rows]).to(value.dtype)
        assert torch.equal(value, expected), name


def state_equal(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["config"] == sb["config"]
    assert sa["tensors"].keys() == sb["tensors"].keys()
    for name, tensor in sa["tensors"].items():
        other = sb["tensors"][name]
        assert tensor.dtype == other.dtype and torch.equal(tensor.nan_to_num(-7.0), other.nan_to_num(-7.0)), name


# ------------------------------------------------------------ member tables
@pytest.mark.parametrize("replications", [None, 3])
@pytest.mark.parametrize("kind", KINDS)
def test_data_and_elites_match_the_sequential_oracle(kind, replications):
    container = build(kind, replications, empty=(1,) if replications else ())
    rows = oracle_rows(container)
    assert len(rows) > 10 and len(container) == len(rows) == int(container.counts.sum())
    assert_table_equals(container.data(), rows, container)
    elites = oracle_rows(container, elites_only=True)
    assert len(elites) == int(container.filled().sum())
    assert_table_equals(container.elites(), elites, container)
    if replications:
        assert 1 not in container.data()["replication"].tolist()
    else:
        assert (container.data()["replication"] == 0).all()
    if kind == "deep-grid":
        assert (container.data()["slot"] > 0).any() and len(elites) < len(rows)


@pytest.mark.parametrize("kind", KINDS)
def test_elites_agree_with_best_members(kind):
    container = build(kind, replications=2)
    genotypes, fitness = container.best_members()
    elites, filled = container.elites(), container.filled().reshape(-1)
    assert torch.equal(elites["fitness"], fitness.reshape(-1)[filled])
    assert torch.equal(elites["genotypes"], genotypes.reshape(-1, 3)[filled])
    assert torch.equal(elites["replication"] * container.num_cells + elites["cell"], torch.nonzero(filled).squeeze(1))


def test_elites_break_ties_on_the_lowest_slot():
    container = DeepGrid(GRID, 1, depth=3)
    container.add(torch.tensor([[1.0], [2.0], [3.0]]), torch.tensor([0.5, 0.9, 0.9]), torch.full((3, 2), 0.1))
    elite = container.elites()
    assert elite["slot"].tolist() == [1] and elite["genotypes"].tolist() == [[2.0]]


@pytest.mark.parametrize("kind", ["deep-grid", "adaptive-drift"])
def test_iteration_yields_frozen_records_of_data(kind):
    container = build(kind, replications=2)
    members, table = list(container), container.data()
    member_type = SampledMember if kind.startswith("adaptive") else Member
    assert len(members) == len(container) and all(type(m) is member_type for m in members)
    assert [f.name for f in dataclasses.fields(member_type)] and \
        {f.name for f in dataclasses.fields(member_type)} == set(table)
    for i, member in enumerate(members):
        for name, column in table.items():
            value = getattr(member, name)
            if column.ndim == 2:
                assert isinstance(value, torch.Tensor) and torch.equal(value, column[i]), name
            else:
                assert not isinstance(value, torch.Tensor) and value == column[i].item(), name
    with pytest.raises(dataclasses.FrozenInstanceError):
        members[0].fitness = 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_empty_containers_give_empty_tables(kind):
    container = build(kind, replications=2, generations=0)
    assert len(container) == 0 and list(container) == []
    for table in (container.data(), container.elites()):
        assert table["genotypes"].shape == (0, 3) and table["descriptors"].shape == (0, 2)
        assert table["fitness"].shape == (0,) and table["fitness"].dtype == torch.float32
    assert bool(container) is False  # a sized container is falsy when empty, as a list


def test_to_pandas_columns_and_values():
    pandas = pytest.importorskip("pandas")
    for kind in ("deep-grid", "adaptive"):
        container = build(kind, replications=2)
        frame, table = container.to_pandas(), container.data()
        assert isinstance(frame, pandas.DataFrame) and len(frame) == len(container)
        columns = ["replication", "cell", "slot", "fitness", "genotype_0", "genotype_1", "genotype_2",
                   "descriptor_0", "descriptor_1"]
        if kind == "adaptive":
            columns += ["samples", "uid", "sum_fitness", "sum_descriptor_0", "sum_descriptor_1"]
        assert list(frame.columns) == columns
        assert frame["cell"].tolist() == table["cell"].tolist()
        assert frame["genotype_2"].tolist() == table["genotypes"][:, 2].tolist()
        assert frame["fitness"].tolist() == table["fitness"].tolist()


def test_to_pandas_without_pandas_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # `import pandas` now raises ImportError
    with pytest.raises(ImportError, match=re.escape("DeepGrid.to_pandas() needs pandas: pip install pandas")):
        build("deep-grid").to_pandas()


# ------------------------------------------------------------- dtype, device
@pytest.mark.parametrize("kind", KINDS)
def test_to_dtype_converts_the_floating_storage_and_back(kind):
    container = build(kind, replications=2)
    before = load_container(container.state_dict())
    assert container.to(dtype=torch.float64) is container
    assert container.dtype == torch.float64 and container.config()["dtype"] == "float64"
    store = container.store
    assert store.genotypes.dtype == store.fitness.dtype == store.descriptors.dtype == torch.float64
    assert torch.equal(container.data()["fitness"], before.data()["fitness"].double())
    if kind.startswith("adaptive"):
        assert store.sum_fitness.dtype == torch.float64 and store.samples.dtype == torch.long
    container.to(dtype=torch.float32)
    state_equal(container, before)  # float32 -> float64 -> float32 is exact


@pytest.mark.parametrize("kind", ["deep-grid", "map-elites"])
def test_inserts_work_after_a_dtype_change(kind):
    narrow = build(kind, replications=2)
    wide = load_container(narrow.state_dict()).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    genotypes = torch.rand(40, 3, generator=g)  # float32 values: exact in both
    rep = torch.randint(0, 2, (40,), generator=g)
    for container in (narrow, wide):
        g.manual_seed(11)
        x = genotypes.to(container.dtype)
        container.add(x, x[:, 2].clone(), x[:, :2].clone(), rep, generator=g)
    assert len(wide) == len(narrow)
    state_equal(wide.to(dtype=torch.float32), narrow)


def test_adaptive_float64_sums_stay_float64_in_a_narrower_container():
    container = build("adaptive", dtype=torch.float64)
    sums = container.store.sum_fitness.clone()
    container.to(dtype=torch.float32)
    assert container.store.fitness.dtype == torch.float32 and container.store.sum_fitness.dtype == torch.float64
    assert torch.equal(container.store.sum_fitness[:-1], sums[:-1])


def test_to_moves_every_tensor_and_a_refused_move_changes_nothing(monkeypatch):
    container = build("map-elites", replications=2)
    before = load_container(container.state_dict())
    monkeypatch.setattr(containers_store, "device_memory_bytes", lambda device: 100)
    with pytest.raises(MemoryError, match="more than the 0.00 GiB free on cpu"):
        container.to(dtype=torch.float64)
    assert container.dtype == torch.float32
    state_equal(container, before)
    monkeypatch.undo()
    assert container.to("cpu") is container and container.to() is container
    container.to("meta")
    assert container.device.type == "meta"
    assert all(t.device.type == "meta" for t in dataclasses.astuple(container.store) if isinstance(t, torch.Tensor))
    with pytest.raises(TypeError, match="floating point dtype"):
        container.to(dtype=torch.int32)


# ---------------------------------------------------------------- restoring
def test_every_kind_round_trips_through_load_container_with_replications():
    for kind in KINDS:
        container = build(kind, replications=3, empty=(2,))
        buffer = io.BytesIO()
        torch.save(container.state_dict(), buffer)
        buffer.seek(0)
        state = torch.load(buffer, weights_only=True)
        for restore in (load_container, CellContainer.from_state_dict, type(container).from_state_dict):
            copy = restore(state)
            assert type(copy) is type(container) and copy.replications == 3
            state_equal(copy, container)
            assert_table_equals(copy.data(), oracle_rows(container), container)
        if kind.startswith("adaptive"):
            assert copy.drift == (kind == "adaptive-drift")


def test_a_state_of_another_kind_is_refused():
    state = build("map-elites").state_dict()
    with pytest.raises(ValueError, match=r"holds a 'map-elites' container \(MapElitesGrid\), not a DeepGrid"):
        DeepGrid.from_state_dict(state)
    with pytest.raises(ValueError, match="unknown container kind 'tree'"):
        load_container({"config": {**state["config"], "kind": "tree"}, "tensors": state["tensors"]})
    with pytest.raises(ValueError, match="not a container state_dict"):
        load_container({"tensors": {}})


def test_a_subclass_without_its_own_kind_restores_as_itself():
    class Tagged(DeepGrid):
        pass

    state = build("deep-grid").state_dict()
    assert type(Tagged.from_state_dict(state)) is Tagged
    assert type(load_container(state)) is DeepGrid


class TaggedDeepGrid(DeepGrid):
    """A user's container kind: registered by defining it, restored by ``load_container``."""

    kind = "test-tagged-deep-grid"


def test_a_custom_container_kind_round_trips_and_kinds_are_unique():
    container = TaggedDeepGrid(GRID, 3, depth=2, replications=2)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(30, 3, generator=g)
    container.add(x, x[:, 2].clone(), x[:, :2].clone(), torch.randint(0, 2, (30,), generator=g), generator=g)
    copy = load_container(container.state_dict())
    assert type(copy) is TaggedDeepGrid and len(copy) == len(container) > 5
    state_equal(copy, container)
    with pytest.raises(ValueError, match="container kind 'deep-grid' is already registered for "
                                         "dgtorch.containers.deep_grid.DeepGrid"):
        type("Clash", (DeepGrid,), {"kind": "deep-grid"})


@register_grid("test-stripes")
class StripeGrid:
    """Vertical stripes of a 2-D descriptor space: the cell is the stripe of x."""

    def __init__(self, stripes: int):
        self.stripes, self.descriptor_dim, self.num_cells = stripes, 2, stripes

    def index(self, descriptors):
        x = descriptors[:, 0]
        cells = torch.clamp(torch.floor(x * self.stripes), max=self.stripes - 1).long()
        inside = ((descriptors >= 0) & (descriptors <= 1)).all(dim=1)
        return torch.where(inside, cells, -1)

    def centers(self, device=None, dtype=torch.float32):
        x = (torch.arange(self.stripes, dtype=torch.float64) + 0.5) / self.stripes
        return torch.stack([x, torch.full_like(x, 0.5)], 1).to(device=device, dtype=dtype)

    def config(self):
        return {"type": "test-stripes", "stripes": self.stripes}


class RingGrid(PolarGrid):
    """A polar grid with its own config layout, rebuilt through ``from_config``."""

    def config(self):
        return {"type": "test-rings", "layout": [self.rings, self.outer_sectors]}

    @classmethod
    def from_config(cls, config):
        return cls(*config["layout"])


register_grid("test-rings", RingGrid)


@pytest.mark.parametrize("grid", [StripeGrid(5), RingGrid(4, 12)], ids=["kwargs", "from_config"])
@pytest.mark.parametrize("kind", ["deep-grid", "adaptive-drift"])
def test_a_registered_custom_grid_round_trips(kind, grid):
    container = build(kind, replications=2, grid=grid)
    assert len(container) > 5
    copy = load_container(container.state_dict())
    assert type(copy.grid) is type(grid) and copy.grid.config() == grid.config()
    state_equal(copy, container)


def test_grid_registry_errors():
    with pytest.raises(ValueError, match=r"unknown grid type 'hexagons' .*register_grid\('hexagons'\)"):
        grid_from_config({"type": "hexagons", "size": 3})
    with pytest.raises(ValueError, match=r"cannot rebuild a 'test-stripes' grid \(StripeGrid\).*from_config"):
        grid_from_config({"type": "test-stripes", "bands": 3})
    with pytest.raises(ValueError, match="'cartesian' is already registered for dgtorch.grids.CartesianGrid"):
        register_grid("cartesian", StripeGrid)
    assert register_grid("test-stripes", StripeGrid) is StripeGrid  # the same class again: fine
    assert registered_grids()["cartesian"] is CartesianGrid and registered_grids()["polar"] is PolarGrid
    container = DeepGrid(StripeGrid(3), 1, depth=2)
    state = container.state_dict()
    state["config"]["grid"] = {"type": "unregistered-grid"}
    with pytest.raises(ValueError, match="unknown grid type 'unregistered-grid'"):
        load_container(state)


# ------------------------------------------------------------------- errors
@pytest.mark.parametrize("arguments,name,given", [
    ({"depth": 2.5}, "depth", "2.5 (float)"), ({"genotype_dim": 2.5}, "genotype_dim", "2.5 (float)"),
    ({"replications": 2.5}, "replications", "2.5 (float)"), ({"replications": True}, "replications", "the bool True"),
    ({"depth": True}, "depth", "the bool True"), ({"genotype_dim": "3"}, "genotype_dim", "'3' (str)"),
])
def test_non_integer_sizes_are_type_errors(arguments, name, given):
    with pytest.raises(TypeError, match=re.escape(f"{name} must be an int, got {given}")):
        DeepGrid(GRID, **{"depth": 2, "genotype_dim": 3, **arguments})
    if name != "depth":
        with pytest.raises(TypeError, match=re.escape(f"{name} must be an int, got {given}")):
            MapElitesGrid(GRID, **{"genotype_dim": 3, **arguments})
    assert DeepGrid(GRID, 3, depth=torch.tensor(2)).depth == 2  # integral values are fine


def test_batch_errors_name_the_tensor_that_disagrees_with_genotypes():
    container = DeepGrid(GRID, 12, depth=2, replications=2)
    genotypes, fitness, descriptors = torch.rand(10, 12), torch.rand(10), torch.rand(10, 2)
    rep = torch.zeros(10, dtype=torch.long)
    cases = [
        ((genotypes, torch.rand(9), descriptors, rep), "fitness must have shape (10,) to match genotypes (10, 12), "
                                                       "got (9,)"),
        ((genotypes, fitness, torch.rand(9, 2), rep), "descriptors must have shape (10, 2) to match genotypes "
                                                      "(10, 12), got (9, 2)"),
        ((genotypes, fitness, torch.rand(10, 3), rep), "descriptors must have shape (10, 2) to match genotypes "
                                                       "(10, 12), got (10, 3)"),
        ((genotypes, fitness, descriptors, rep[:9]), "replication must be a long tensor of shape (10,) to match "
                                                     "genotypes (10, 12), got int64 (9,)"),
        ((genotypes, fitness, descriptors, rep.int()), "replication must be a long tensor of shape (10,) to match "
                                                       "genotypes (10, 12), got int32 (10,)"),
        ((genotypes, fitness, descriptors, [0] * 9), "replication must be a long tensor of shape (10,)"),
        ((torch.rand(10, 11), fitness, descriptors, rep), "genotypes must have shape (10, 12)"),
        ((torch.rand(12), fitness, descriptors, rep), "genotypes must have shape (B, 12)"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=re.escape(message)):
            container.add(*args)
    assert len(container) == 0


def test_an_impossible_allocation_fails_fast_and_names_the_sizes():
    start = time.perf_counter()
    grid = CartesianGrid((1000, 1000, 1000))
    assert grid.num_cells == 10 ** 9
    assert all(not isinstance(v, torch.Tensor) or v.numel() <= 3 for v in vars(grid).values())
    with pytest.raises(MemoryError) as raised:
        DeepGrid(grid, 6, depth=50)
    assert time.perf_counter() - start < 1.0
    message = str(raised.value)
    needed = (10 ** 9 * 50 + 1) * 4 * (6 + 1 + 3 + 1) + (10 ** 9 + 1) * 16 + 16  # floats, writer, counts, lists
    for part in ("DeepGrid of 1000000000 cells", "depth 50", "1 replication(s)", "genotypes of 6 genes",
                 f"needs {needed / 2 ** 30:.2f} GiB", "GiB free on cpu"):
        assert part in message, (part, message)
    with pytest.raises(MemoryError, match=r"x 4 replication\(s\)"):
        AdaptiveGrid(grid, 6, depth=10, replications=4, drift=True)


def test_free_gpu_memory_is_the_limit_on_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (1 << 30, 8 << 30))
    assert containers_store.device_memory_bytes(torch.device("cuda")) == 1 << 30  # free, not total
    with pytest.raises(MemoryError, match="more than the 1.00 GiB free on cuda"):
        MapElitesGrid(CartesianGrid((100, 100, 100)), 3000, device="cuda")  # 12 GB


@pytest.mark.parametrize("kind", KINDS)
def test_nbytes_counts_every_tensor_the_container_holds(kind):
    for replications in (None, 3):
        container = build(kind, replications, generations=1)
        storages = {}  # each storage once: views (the store record, the flat views) allocate nothing
        for value in vars(container).values():
            fields = dataclasses.fields(value) if dataclasses.is_dataclass(value) else ()
            for t in [getattr(value, f.name) for f in fields] if fields else [value]:
                if isinstance(t, torch.Tensor):
                    storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        assert container.nbytes == sum(storages.values())


def test_sampling_an_empty_replication_is_an_error():
    with pytest.raises(ValueError, match=r"cannot sample from this MapElitesGrid: it holds no member .*valid=False"):
        MapElitesGrid(GRID, 3).sample(4)
    container = build("deep-grid", replications=4, empty=(1, 3))
    with pytest.raises(ValueError, match=re.escape("replications [1, 3] of 4 hold no member")):
        container.sample(4, torch.Generator().manual_seed(0))
    selection = RouletteSelector()(container, 4, torch.Generator().manual_seed(0))  # the loop's path
    assert selection.valid.tolist() == [True] * 4 + [False] * 4 + [True] * 4 + [False] * 4
    full = build("adaptive", replications=2)
    assert full.sample(5, torch.Generator().manual_seed(0)).valid.all()
