"""The native C step (``tasks/hexapod/native``) against the torch step it ports.

Reference: ``TorchHexapodSimulator(compute_dtype=torch.float64)``, the same model and
algorithm in float64. Single steps agree to ~1e-12 (the small inverses and sums are
rounded differently), whole 3 s runs to ~1e-12 m for almost every controller; a controller
near an active-set switch can amplify rounding, as compiled vs eager torch does, so whole
runs allow a few outliers. The torch runs are batched into module-level fixtures.
"""

import contextlib
import math
import os
import pickle
import shutil

import numpy as np
import pytest
import torch

from tasks.hexapod import HexapodTask
from tasks.hexapod.controller import joint_target_table
from tasks.hexapod.gaits import controllers
from tasks.hexapod.model import HexapodModel
from tasks.hexapod.torch_sim import TorchHexapodSimulator

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: the native hexapod step cannot be built")

MID = 60        # steps run before the mid-run comparisons (the robot walking, feet on the floor)


def native(**options):
    from tasks.hexapod.native_sim import NativeHexapodSimulator
    return NativeHexapodSimulator(**{"contact": "coulomb", **options})  # the options are written against it


def reference(**options):
    return TorchHexapodSimulator(compute_dtype=torch.float64, **{"contact": "coulomb", **options})


@contextlib.contextmanager
def one_thread():
    # Module fixtures are set up before conftest's one-thread fixture: small eager torch
    # batches run several times slower on 2 intra-op threads when the other core is busy.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def params():
    """10 hand-made gaits + 40 random controllers (float64)."""
    return torch.tensor(controllers(50, seed=4)[0])


@pytest.fixture(scope="module")
def torch_poses(params):
    with one_thread():
        return reference().run(params).numpy()


@pytest.fixture(scope="module")
def native_poses(params):
    return native(threads=2).run(params).numpy()


@pytest.fixture(scope="module")
def mid_state(params):
    """20 random controllers' table and their torch state after MID steps."""
    with one_thread():
        table = joint_target_table(params[10:30])
        _, state = reference().simulate(table, steps=MID)
    return table, state


def assert_same_state(a, b, atol=1e-9):
    for name, x, y in zip(("R", "r", "q", "v"), a, b):
        np.testing.assert_allclose(y.numpy(), x.numpy(), rtol=0, atol=atol, err_msg=name)


def test_steps_from_rest_agree_with_torch(params):
    table = joint_target_table(params[10:30])
    for steps in (1, 3, 6):   # airborne, landing (servo rows released, velocity-limit rows), standing
        _, expected = reference().simulate(table, steps=steps)
        _, got = native().simulate(table, steps=steps)
        assert_same_state(expected, got)
    _, expected = reference(start_height=0.14).simulate(table, steps=3)
    _, got = native(start_height=0.14).simulate(table, steps=3)
    assert_same_state(expected, got)


def test_steps_mid_run_agree_with_torch(mid_state):
    table, state = mid_state
    assert float(state[3].abs().max()) > 1.0          # moving joints: velocity-product terms matter
    _, expected = reference().simulate(table, state=state, start=MID, steps=4)
    _, got = native().simulate(table, state=state, start=MID, steps=4)
    assert_same_state(expected, got)


def test_whole_runs_agree_with_torch_float64(torch_poses, native_poses):
    err = np.linalg.norm(native_poses[:, :2] - torch_poses[:, :2], axis=1)
    # Same model in float64: rounding only; a controller near an active-set switch may
    # amplify it over 3 s (as compiled vs eager torch), hence the quantile and the max.
    assert np.median(err) < 1e-9 and np.percentile(err, 90) < 1e-6 and err.max() < 0.02, err
    assert np.abs(native_poses[:, 2:6] - torch_poses[:, 2:6]).max() < 0.05
    assert np.abs(native_poses[:, 6]).max() == 0.0
    # The runs are walks, not trivial: the gaits move by decimetres.
    assert np.abs(torch_poses[:, 0]).max() > 0.3


def test_standing_still(params, native_poses):
    x, y, z, yaw = native_poses[0, :4]          # row 0: the standing gait
    assert abs(x) < 1e-3 and abs(y) < 1e-3 and abs(yaw) < 1e-3
    assert z == pytest.approx(0.129, abs=0.003)


def test_result_does_not_depend_on_batch_or_threads(params, native_poses):
    rows = [1, 3, 12, 33, 49]
    alone = native(threads=1).run(params[rows]).numpy()
    np.testing.assert_array_equal(alone, native_poses[rows])
    many = native(threads=3).run(params).numpy()
    np.testing.assert_array_equal(many, native_poses)
    # Chunks of at most 32 controllers: a batch of 70 is cut differently.
    draws = torch.rand(20, 36, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    others = torch.round(draws, decimals=3)
    big = native(threads=2).run(torch.cat([params, others])).numpy()
    np.testing.assert_array_equal(big[:50], native_poses)
    np.testing.assert_array_equal(big[50:], native(threads=1).run(others).numpy())


def test_the_native_task_simulates_identical_controllers_once(params, native_poses, monkeypatch):
    from dgtorch.noise import NoisyEvaluator
    task = HexapodTask(backend="native", workers=1)
    assert task.deterministic and not HexapodTask(backend="torch").deterministic
    simulated = []
    inner = task.simulator.run
    monkeypatch.setattr(task.simulator, "run", lambda genes: simulated.append(genes.shape[0]) or inner(genes))
    rows = torch.tensor([4, 4, 0, 9, 4, 0, 17, 9])
    evaluator = NoisyEvaluator(task, 0.0, 0.0)
    got = evaluator(params[rows].float(), torch.Generator().manual_seed(0))
    assert simulated == [4]
    evaluator.distinct_once = False
    expected = evaluator(params[rows].float(), torch.Generator().manual_seed(0))
    assert simulated == [4, 8]
    for name in ("fitness", "descriptors", "valid"):
        assert torch.equal(getattr(got, name), getattr(expected, name))


@pytest.mark.parametrize("options", [{"friction": 1.0}, {"passes": 2}, {"passes": 1}, {"iterations": 3},
                                     {"velocity_limit_rows": False}, {"erp": 0.05, "max_erv": 0.01},
                                     {"dt": 0.015}, {"friction_rule": "dart"},
                                     {"friction_rule": "dart", "friction": 1.0},
                                     {"relaxation": 1.3}, {"friction_rule": "dart", "friction": 1.0, "relaxation": 1.4},
                                     {"friction_rule": "dart", "friction": 1.0, "iterations": 4, "pivots": 30},
                                     {"model": HexapodModel(hip_length=0.06, effort_limit=3.0, foot_radius=0.027)}])
def test_options_act_as_in_torch(mid_state, options):
    table, state = mid_state
    _, expected = reference(**options).simulate(table, state=state, start=MID, steps=8)
    _, got = native(**options).simulate(table, state=state, start=MID, steps=8)
    assert_same_state(expected, got)
    _, default = native().simulate(table, state=state, start=MID, steps=8)
    assert float((got[3] - default[3]).abs().max()) > 1e-6   # the option does change the steps


def test_friction_one_whole_runs_agree(params):
    p = params[:10]
    err = np.linalg.norm(native(friction=1.0).run(p).numpy()[:, :2]
                         - reference(friction=1.0).run(p).numpy()[:, :2], axis=1)
    assert np.median(err) < 1e-9 and err.max() < 0.02, err


def test_dtypes_devices_and_empty_batches(params):
    sim = native()
    p32 = params[:2].float()
    out = sim.run(p32)
    assert out.dtype == torch.float32 and out.shape == (2, 7)
    assert sim.run(params[:2]).dtype == torch.float64
    assert sim.run(torch.zeros(0, 36)).shape == (0, 7)
    assert sim.config()["threads"] == sim.threads and sim.config()["friction"] == 0.6


def test_bad_input_and_non_finite_genes(params):
    sim = native(threads=2)
    with pytest.raises(ValueError, match="shape"):
        sim.run(torch.zeros(3, 35))
    with pytest.raises(TypeError):
        sim.run(np.zeros((3, 36)))
    for bad in ({"passes": 0}, {"iterations": -1}, {"threads": 0}, {"relaxation": 2.0}, {"relaxation": 0.0},
                {"pivots": 3}, {"friction_rule": "dart", "pivots": -1}):
        with pytest.raises(ValueError):
            native(**bad)
    # NaN genes: NaN targets, a NaN pose, the other controllers untouched; no hang.
    p = params[:4].clone()
    p[1, 7] = float("nan")
    out = sim.run(p).numpy()
    assert np.isnan(out[1, :6]).all()
    np.testing.assert_array_equal(out[[0, 2, 3]], sim.run(params[[0, 2, 3]]).numpy())
    # Non-finite targets straight into the step: it ends.
    table = joint_target_table(params[:2]).clone()
    table[0, 5, 3], table[1, :, :] = float("inf"), float("nan")
    pose, _ = sim.simulate(table)
    assert pose.shape == (2, 7)
    # Through the task (which masks non-finite genes): invalid rows.
    task = HexapodTask(backend="native")
    g = params[:3].float().clone()
    g[1, 0], g[2, 5] = float("nan"), float("inf")
    ev = task.evaluate(task.phenotype(g))
    assert ev.valid.tolist() == [True, False, False]


def test_unbuildable_library_names_the_cause(monkeypatch, tmp_path):
    from tasks.hexapod import native_sim
    monkeypatch.setattr(native_sim, "_library", None)
    monkeypatch.setattr(native_sim, "_failure", None)
    monkeypatch.setenv("CC", "no-such-compiler-dgtorch")
    monkeypatch.setenv("DGTORCH_CACHE", str(tmp_path))
    with pytest.raises(RuntimeError, match="could not be built.*no-such-compiler-dgtorch"):
        native_sim.NativeHexapodSimulator().run(torch.zeros(1, 36))


def test_library_is_cached_beside_the_kernels(monkeypatch, tmp_path):
    from tasks.hexapod import native_sim
    monkeypatch.setattr(native_sim, "_library", None)
    monkeypatch.setattr(native_sim, "_failure", None)
    monkeypatch.setenv("DGTORCH_CACHE", str(tmp_path))
    assert native_sim.library().hexapod_state_size() == native_sim.STATE_SIZE
    assert len(list(tmp_path.glob("hexapod-*.so"))) == 1 and not list(tmp_path.glob("tmp*"))


def test_task_end_to_end(params):
    g = torch.tensor(np.stack([controllers(2)[0][0], controllers(2)[0][1]]), dtype=torch.float32)
    task = HexapodTask(backend="native", workers=2)
    try:
        ev = task.evaluate(task.phenotype(g))
        assert ev.fitness.shape == (2,) and ev.descriptors.shape == (2, 2) and ev.fitness.dtype == torch.float32
        assert ev.valid.tolist() == [True, True]
        assert float(ev.fitness[1]) > -0.5 and float(ev.descriptors[1, 0]) > 0.8   # tripod forward
        cfg = task.config()
        assert cfg["backend"] == "native" and cfg["workers"] == 2 and cfg["simulator"]["threads"] == 2
        # Same outcome as the torch backend in float64, and the task pickles (checkpoints).
        expected = HexapodTask(compute_dtype=torch.float64).evaluate(task.phenotype(g).double())
        torch.testing.assert_close(ev.descriptors.double(), expected.descriptors, atol=1e-6, rtol=0)
        again = pickle.loads(pickle.dumps(task.simulator)).run(g)
        torch.testing.assert_close(again, task.simulator.run(g), atol=0, rtol=0)
    finally:
        task.close()
    with pytest.raises(ValueError, match="workers"):
        HexapodTask(backend="native", workers=-1)
    with pytest.raises(ValueError, match="'torch', 'native' or 'dart'"):
        HexapodTask(backend="bullet")
    assert not math.isnan(float(ev.fitness[0]))
