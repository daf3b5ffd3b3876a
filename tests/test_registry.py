"""The one registration mechanism (``dgtorch.registry``): its rules, and that a new container
kind, protocol, selector and mutation are each one definition plus its registration, which
``build_loop`` then finds by name."""

from __future__ import annotations

import pytest
from toy_tasks import ReadOutTask

from dgtorch.containers import CONTAINERS, DeepGrid, container_class
from dgtorch.grids import GRIDS, CartesianGrid
from dgtorch.protocols import PROTOCOLS, SingleEvaluation
from dgtorch.registry import Registry
from dgtorch.selection import SELECTORS, UniformSelector, make_selector
from dgtorch.variants import VARIANTS, build_loop
from dgtorch.variation import MUTATIONS, GaussianMutation, make_mutation


def test_register_as_decorator_or_call_and_look_up():
    things: Registry[object] = Registry("thing")

    @things.register("a")
    class A:
        pass

    b = things.register("b", object())
    assert things.get("a") is A and things.get("b") is b
    assert things.names() == ("a", "b") and list(things) == ["a", "b"] and "a" in things and len(things) == 2
    with pytest.raises(ValueError, match="unknown thing 'c'; choose from a, b"):
        things.get("c")


def test_a_taken_name_is_refused_unless_replaced():
    things: Registry[object] = Registry("thing")
    first, second = object(), object()
    things.register("x", first)
    with pytest.raises(ValueError, match="thing 'x' is already registered"):
        things.register("x", second)
    assert things.get("x") is first  # the refusal changed nothing
    assert things.register("x", second, replace=True) is second and things.get("x") is second
    assert things.register("x", second) is second  # the same entry again: fine
    with pytest.raises(ValueError, match="non-empty name"):
        things.register("", first)


def test_a_class_defined_again_under_its_name_is_the_same_entry():
    things: Registry[type] = Registry("thing")

    def define() -> type:
        class Same:  # a module imported twice defines its classes again
            pass
        return Same

    things.register("same", define())
    things.register("same", define())  # same module and qualified name: accepted
    assert things.get("same").__name__ == "Same"


def test_every_shipped_extension_is_registered():
    assert set(CONTAINERS.names()) >= {"deep-grid", "map-elites", "adaptive", "low-spread", "archive-sampling"}
    assert set(GRIDS.names()) >= {"cartesian", "polar"}
    assert set(SELECTORS.names()) == {"roulette", "elite", "uniform"}
    assert set(MUTATIONS.names()) == {"polynomial", "gaussian", "iso-line"}
    assert set(PROTOCOLS.names()) == {"evaluate", "low-spread", "adaptive", "archive-sampling", "pas", "extract-me"}
    for spec in VARIANTS.values():  # every variant names registered parts
        assert spec.container in CONTAINERS and spec.protocol in PROTOCOLS
    assert container_class("deep-grid") is DeepGrid and DeepGrid.paper_selector == "roulette"
    assert isinstance(make_mutation("gaussian", 0.1, sigma=0.2), GaussianMutation)


class CountingGrid(DeepGrid):
    """A container kind of a test's own: Deep-Grid's rule, another name and default selector."""

    kind = "test-counting"
    paper_selector = "test-first"


class FirstMember(UniformSelector):
    name = "test-first"


class OnceCounted(SingleEvaluation):
    """A protocol of a test's own: single evaluation that counts its calls."""

    name = "test-once"
    calls = 0

    def __call__(self, *args, **kwargs):
        OnceCounted.calls += 1
        return super().__call__(*args, **kwargs)


def test_build_loop_finds_a_new_container_kind_protocol_selector_and_mutation_by_name():
    SELECTORS.register("test-first", FirstMember, replace=True)
    PROTOCOLS.register("test-once", lambda spec, sampling_size: OnceCounted(), replace=True)
    MUTATIONS.register("test-gaussian", lambda rate, eta, sigma: GaussianMutation(sigma, rate), replace=True)
    assert CONTAINERS.get("test-counting") is CountingGrid  # registered when the class was defined
    loop = build_loop("deep-grid", ReadOutTask(), container="test-counting", protocol="test-once",
                      depth=3, mutation="test-gaussian", batch_size=8, init_size=16, seed=1)
    assert type(loop.container) is CountingGrid and loop.container.depth == 3
    assert type(loop.selector) is FirstMember and isinstance(loop.mutation, GaussianMutation)
    loop.run(64)
    assert OnceCounted.calls > 0 and len(loop.container) > 0
    with pytest.raises(ValueError, match="unknown container kind 'test-missing'"):
        build_loop("deep-grid", ReadOutTask(), container="test-missing")
    with pytest.raises(ValueError, match="unknown evaluation protocol 'test-missing'; choose from .*evaluate"):
        build_loop("deep-grid", ReadOutTask(), protocol="test-missing")
    with pytest.raises(ValueError, match="unknown selector 'test-missing'"):
        make_selector("test-missing")


def test_a_fixed_depth_kind_refuses_another_depth():
    with pytest.raises(ValueError, match="uses a depth-1 map-elites container; depth 4"):
        build_loop("map-elites", ReadOutTask(), depth=4)
    assert build_loop("map-elites", ReadOutTask()).container.depth == 1
    assert isinstance(build_loop("deep-grid", ReadOutTask()).container.grid, CartesianGrid)


def test_settings_take_each_search_option_from_its_one_description():
    from dataclasses import fields

    from dgtorch.settings import Settings
    from dgtorch.variants import SearchOptions, VariantSpec, field_help

    settings = {f.name: f for f in fields(Settings)}
    for option in fields(SearchOptions):  # every search option is a setting, default and meaning from here
        meta = settings[option.name].metadata["setting"]
        assert settings[option.name].default == option.default and meta.help == field_help(SearchOptions, option.name)
        assert meta.loop and meta.trajectory
    for name in ("depth", "mutation_rate", "selector"):  # the variant's own unless given
        assert settings[name].default is None
        assert settings[name].metadata["setting"].help == field_help(VariantSpec, name)


def test_build_loop_checks_its_task_and_settings_up_front():
    class NoGrid:
        genotype_dim, descriptor_dim = 3, 2

    with pytest.raises(TypeError, match="lacks grid: build_loop needs grid, genotype_dim"):
        build_loop("deep-grid", NoGrid())
    task = ReadOutTask()
    task.grid = CartesianGrid((4, 4, 4))  # 3-D cells for 2-D descriptors
    with pytest.raises(ValueError, match="grid has descriptor_dim 3 but the task's descriptors have 2"):
        build_loop("deep-grid", task)
    with pytest.raises(ValueError, match=r"unknown variant settings: \['sigma0'\]; build_loop takes .*sigma"):
        build_loop("deep-grid", ReadOutTask(), sigma0=0.1)
