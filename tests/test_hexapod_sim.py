"""Both backends: dynamics port, standing still, gaits, and the cross-check floor.

The torch simulations are batched into one module-level run (each run costs a fixed
150-step loop), as are the DART ones.
"""

import math
import shutil

import numpy as np
import pytest
import torch

from studies.hexapod_dart.crosscheck import compare
from tasks.hexapod import HexapodTask
from tasks.hexapod.gaits import controllers, hand_made
from tasks.hexapod.torch_sim import TorchHexapodSimulator

N_CHECK = 100   # hand-made gaits + random controllers for the correlation floor


@pytest.fixture(scope="module")
def params():
    return controllers(N_CHECK, seed=1)


@pytest.fixture(scope="module")
def torch_poses(params):
    return TorchHexapodSimulator(contact="coulomb").run(torch.tensor(params[0], dtype=torch.float32)).double().numpy()


@pytest.fixture(scope="module")
def dart_poses(params):
    pytest.importorskip("dartpy")
    from tasks.hexapod.dart_sim import DartSimulator
    return DartSimulator().run(params[0])


def _row(params, name):
    return params[1].index(name)


def test_torch_standing_still(params, torch_poses):
    x, y, z, yaw = torch_poses[_row(params, "standing"), :4]
    assert abs(x) < 1e-3 and abs(y) < 1e-3 and abs(yaw) < 1e-3
    assert z == pytest.approx(0.129, abs=0.003)      # sunk by DART's slow penetration recovery


def test_dart_standing_still(params, dart_poses):
    x, y, z, yaw = dart_poses[_row(params, "standing"), :4]
    assert abs(x) < 1e-3 and abs(y) < 1e-3 and abs(yaw) < 1e-3
    assert z == pytest.approx(0.129, abs=0.003)


@pytest.mark.parametrize("name,column,sign", [("tripod_forward", 0, 1), ("tripod_backward", 0, -1),
                                              ("tripod_left", 3, 1), ("tripod_right", 3, -1)])
def test_gaits_move_the_same_way_in_both(params, torch_poses, dart_poses, name, column, sign):
    i = _row(params, name)
    threshold = 0.3 if column == 0 else 1.0
    assert sign * dart_poses[i, column] > threshold
    assert sign * torch_poses[i, column] > threshold
    # Straight gaits stay roughly straight, turning ones roughly in place.
    other = 1 if column == 0 else 0
    assert abs(torch_poses[i, other]) < 0.15 and abs(dart_poses[i, other]) < 0.15


def test_torch_result_does_not_depend_on_the_batch(params, torch_poses):
    # Later active-set passes run only on the controllers that need them: the other
    # controllers of a batch do not change a controller's trajectory.
    rows = [1, 3, 12, 57, 98]
    poses = TorchHexapodSimulator(contact="coulomb").run(torch.tensor(params[0][rows], dtype=torch.float32))
    assert not poses.is_inference()  # simulated in inference mode, returned as a normal tensor
    alone = poses.double().numpy()
    np.testing.assert_allclose(alone, torch_poses[rows], atol=1e-4)


def test_correlation_floor(torch_poses, dart_poses):
    stats = compare(dart_poses, torch_poses)
    assert stats["pearson_x"] >= 0.8, stats
    assert stats["pearson_y"] >= 0.8, stats
    assert stats["validity_agreement"] == 1.0


def test_dynamics_match_dart_mass_matrix_and_forces():
    pytest.importorskip("dartpy")
    from tasks.hexapod.dart_sim import DartSimulator
    sim, ds = TorchHexapodSimulator(contact="coulomb"), DartSimulator()
    rng = np.random.default_rng(0)
    pos = np.zeros(24)
    pos[:3], pos[3:6], pos[6:] = rng.uniform(-0.5, 0.5, 3), [0.1, -0.2, 0.15], rng.uniform(-0.8, 0.8, 18)
    vel = rng.uniform(-2, 2, 24)
    ds.robot.setPositions(pos)
    ds.robot.setVelocities(vel)
    frame = ds.robot.getBodyNode(0).getWorldTransform().matrix()
    t = lambda x: torch.tensor(np.array(x))[None]   # noqa: E731
    dyn = sim.dynamics(t(frame[:3, :3]), t(frame[:3, 3]), t(pos[6:]), t(vel))
    np.testing.assert_allclose(dyn.mass_matrix()[0].numpy(), ds.robot.getMassMatrix(), atol=1e-12)
    np.testing.assert_allclose(dyn.forces()[0].numpy(), -ds.robot.getCoriolisAndGravityForces(), atol=1e-10)
    jc = dyn.contact_jacobian()[0].numpy()
    for leg in range(6):
        body = ds.robot.getBodyNode(f"leg_{leg}_3")
        world = body.getWorldTransform().matrix()
        bottom = world[:3, :3] @ np.array([0.039, 0.0, -0.11095]) + world[:3, 3] - [0, 0, 0.025]
        local = np.linalg.inv(world) @ np.r_[bottom, 1.0]
        np.testing.assert_allclose(jc[leg] @ vel, body.getLinearVelocity(local[:3]), atol=1e-12)


def test_first_steps_in_the_air_match_dart_exactly():
    """Before the feet touch down (2 steps), the torch step is DART's step to round-off,
    including the servo rows replaced by velocity-limit rows."""
    pytest.importorskip("dartpy")
    from tasks.hexapod.controller import joint_target_table
    from tasks.hexapod.dart_sim import DartSimulator
    p = np.round(np.random.default_rng(3).random((1, 36)), 3)
    table = joint_target_table(torch.tensor(p))
    ds = DartSimulator()
    for _ in range(2):
        t = ds.world.getTime()
        target = table[0, int(math.floor(100 * t)) % 100].numpy()
        q = ds.robot.getPositions()[6:]
        command = np.zeros(24)
        command[6:] = np.clip((target - q) / (math.pi * 0.02), -5, 5)
        ds.robot.setCommands(command)
        ds.world.step()
    sim = TorchHexapodSimulator(contact="coulomb")
    _, (rot, pos, q, v) = sim.simulate(table, steps=2)
    np.testing.assert_allclose(v[0].numpy(), ds.robot.getVelocities(), atol=1e-6)
    np.testing.assert_allclose(q[0].numpy(), ds.robot.getPositions()[6:], atol=1e-8)


def test_task_evaluates_both_backends_and_invalid_rows():
    pytest.importorskip("dartpy")
    g = torch.tensor(np.stack([hand_made()["standing"], hand_made()["tripod_forward"]]), dtype=torch.float32)
    g = torch.cat([g, torch.full((1, 36), float("nan"))])
    for backend in ("torch", "dart"):
        task = HexapodTask(backend=backend, workers=0)
        ev = task.evaluate(task.phenotype(g))
        assert ev.fitness.shape == (3,) and ev.descriptors.shape == (3, 2) and ev.valid.dtype == torch.bool
        assert ev.fitness.dtype == torch.float32
        assert ev.valid.tolist() == [True, True, False]
        # (a robot that stays at the origin has an ill-defined arc: any fitness in range)
        assert bool(((ev.fitness[:2] >= -math.pi) & (ev.fitness[:2] <= 0)).all())
        assert float(ev.fitness[1]) > -0.5                           # tripod: heading ~ arc
        assert float(ev.descriptors[1, 0]) > 0.8                     # walked > 0.3 m forward
        task.close()


def test_dart_feet_only_contacts_drop_every_other_shape():
    pytest.importorskip("dartpy")
    from tasks.hexapod.dart_sim import DartSimulator
    standing = hand_made()["standing"][None]
    feet = DartSimulator(contacts="feet", start_height=0.05, duration=0.4)
    shapes = [feet.robot.getBodyNode(b).getShapeNode(k) for b in range(feet.robot.getNumBodyNodes())
              for k in range(feet.robot.getBodyNode(b).getNumShapeNodes())]
    colliding = [s.getShape().getType() for s in shapes if s.hasCollisionAspect()]
    assert colliding == ["SphereShape"] * 6 and not feet.robot.getSelfCollisionCheck()
    # Started 5 cm high (feet through the floor), the reference stands on its boxes; with the
    # feet alone the robot falls through: the other shapes were the ones holding it.
    assert DartSimulator(start_height=0.05, duration=0.4).run(standing)[0, 2] > 0.04
    assert feet.run(standing)[0, 2] < -0.5
    np.testing.assert_array_equal(DartSimulator(contacts="feet").run(standing), DartSimulator().run(standing))
    with pytest.raises(ValueError, match="contacts must be"):
        DartSimulator(contacts="boxes")


def test_dart_pool_matches_single_process():
    pytest.importorskip("dartpy")
    from tasks.hexapod.dart_sim import DartPool, DartSimulator
    p = np.round(np.random.default_rng(7).random((4, 36)), 3)
    pool = DartPool(workers=2)
    try:
        np.testing.assert_allclose(pool.run(p), DartSimulator().run(p), atol=1e-12)
    finally:
        pool.close()


def test_torch_pool_matches_the_simulator_on_each_part(params, torch_poses):
    from tasks.hexapod.torch_sim import TorchPool
    p = np.asarray(params[0][:9], dtype=np.float32)
    pool = TorchPool(workers=2, contact="coulomb")
    try:
        assert [(s.start, s.stop) for s in pool.chunks(9)] == [(0, 5), (5, 9)]
        got = pool.run(p)
        assert got.dtype == np.float32 and got.shape == (9, 7)
        simulator = TorchHexapodSimulator(contact="coulomb")
        for part in pool.chunks(9):  # each worker simulates its part as the simulator would
            np.testing.assert_array_equal(got[part], simulator.run(torch.from_numpy(p[part])).numpy())
        np.testing.assert_allclose(got, torch_poses[:9], atol=1e-4)
        assert pool.run(np.zeros((0, 36), dtype=np.float32)).shape == (0, 7)
    finally:
        pool.close()


def test_pool_chunks_cover_the_batch_in_order():
    from tasks.hexapod.dart_sim import DartPool
    from tasks.hexapod.pool import SimulatorPool
    for pool, n in ((SimulatorPool(dict, workers=3), 10), (SimulatorPool(dict, workers=2), 1),
                    (DartPool(workers=2), 1000), (DartPool(workers=2), 3)):
        parts = pool.chunks(n)
        assert parts[0].start == 0 and parts[-1].stop == n
        assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
        assert all(s.stop > s.start for s in parts)
    assert len(SimulatorPool(dict, workers=3).chunks(10)) == 3
    assert max(s.stop - s.start for s in DartPool(workers=2).chunks(1000)) <= 64
    with pytest.raises(ValueError, match="workers"):
        SimulatorPool(dict, workers=-1)


def test_torch_task_with_workers(params):
    task, pooled = HexapodTask(), HexapodTask(workers=2)
    try:
        x = torch.tensor(params[0][:6], dtype=torch.float32)
        a, b = task.evaluate(x), pooled.evaluate(x)
        torch.testing.assert_close(b.descriptors, a.descriptors, atol=1e-4, rtol=0)
        assert torch.equal(a.valid, b.valid) and b.fitness.dtype == torch.float32
        assert pooled.config()["workers"] == 2 and pooled.config()["simulator"]["workers"] == 2
        assert task.config()["workers"] == 0
    finally:
        pooled.close()
    with pytest.raises(ValueError, match="workers"):
        HexapodTask(workers=-1)


@pytest.mark.slow  # compiles for ~2 min on a 2-core CPU the first time, ~20 s from inductor's cache
@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_step_matches_eager(request, params):
    if "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("compiles the step (minutes when inductor's cache is cold): run with -m slow")
    from torch._dynamo.utils import counters
    eager = TorchHexapodSimulator(contact="coulomb")
    compiled = TorchHexapodSimulator(contact="coulomb", compile=True)
    p = torch.tensor(params[0][:40], dtype=torch.float32)
    expected = eager.run(p).double().numpy()
    got = compiled.run(p).double().numpy()
    err = np.abs(got[:, :2] - expected[:, :2]).max(1)
    # The same functions (HexapodStep), fused by inductor: float32 rounding differs, and a few
    # controllers near an active-set switch amplify it to millimetres over 3 s.
    assert np.median(err) < 1e-5 and np.percentile(err, 90) < 1e-3 and err.max() < 0.02, err
    assert np.abs(got[:, 3] - expected[:, 3]).max() < 0.05
    graphs = counters["stats"]["unique_graphs"]
    for n in (1, 3, 33):   # other batch sizes (padded): no new compilation
        sub = compiled.run(p[:n]).double().numpy()
        assert sub.shape == (n, 7)
        assert np.abs(sub - got[:n]).max() < 1e-4
    with torch.no_grad():  # the caller's grad mode does not matter: no new graph either
        torch.testing.assert_close(compiled.run(p[:3]), torch.from_numpy(got[:3]).float(), atol=1e-4, rtol=0)
    with torch.inference_mode():
        assert compiled.run(p[:3]).shape == (3, 7)
    assert counters["stats"]["unique_graphs"] == graphs
    assert compiled.config()["compile"] is True


def test_dart_ceiling_compares_dart_with_itself():
    """The ceiling diagnostic: a 1e-9 m change of the start leaves DART's outcomes as they
    are (it is deterministic and smooth there); another collision detector moves them."""
    from studies.hexapod_dart.crosscheck import CEILING_VARIANTS, dart_ceiling

    report = dart_ceiling(n=12, workers=0, out=None)
    assert set(report["variants"]) == set(CEILING_VARIANTS)
    tiny = report["variants"]["start 1e-9 m higher"]
    assert tiny["median_position_error_m"] < 1e-6 and tiny["same_cell"] == 1.0
    other = report["variants"]["DART's collision detector"]
    assert other["p90_position_error_m"] > 1e-4
