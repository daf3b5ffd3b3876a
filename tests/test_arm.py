"""The arm task against closed-form planar kinematics, hand-picked poses and bad input.

The closed form here is the oracle: end = sum_k L_k (cos c_k, sin c_k) with c_k the cumulative
sum of the joint angles. The task itself always goes through pytorch-kinematics.
"""

import json
import math
import pickle
import shutil

import pytest
import pytorch_kinematics as pk
import torch

from dgtorch.grids import PolarGrid
from dgtorch.noise import NoisyEvaluator
from tasks import make_task
from tasks.arm import ArmTask, planar_arm_urdf

PI = math.pi


def closed_form(angles, lengths, signs=None, yaw=0.0):
    """(B, n) angles -> (B, 2) end position of a planar arm; ``signs`` flips joint axes,
    ``yaw`` rotates the whole arm (a mounting rotation before the first joint)."""
    lengths = torch.as_tensor(lengths, dtype=angles.dtype)
    if signs is not None:
        angles = angles * torch.as_tensor(signs, dtype=angles.dtype)
    heading = yaw + torch.cumsum(angles, dim=1)
    return torch.stack([(lengths * heading.cos()).sum(1), (lengths * heading.sin()).sum(1)], dim=1)


def random_angles(n, dof=8, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(n, dof, generator=g, dtype=torch.float64) * 2 - 1) * PI).to(dtype)


@pytest.fixture(scope="module")
def arm():
    return ArmTask()


# --- the paper's arm -------------------------------------------------------------------------

def test_attributes(arm):
    assert arm.name == "arm"
    assert arm.genotype_dim == 8 and arm.descriptor_dim == 2
    assert arm.fitness_range == (-3.5, 0.0)
    assert isinstance(arm.grid, PolarGrid) and arm.grid.num_cells == 10062
    assert arm.reach == pytest.approx(1.0) and arm.planar
    assert len(arm.joint_names) == 8


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_batches_match_closed_form_float32(arm, seed):
    angles = random_angles(2000, seed=seed)
    expected = closed_form(angles.double(), [1 / 8] * 8)
    positions = arm.end_positions(angles)
    assert positions.dtype == torch.float32 and positions.shape == (2000, 3)
    assert torch.allclose(positions[:, :2].double(), expected, atol=1e-5, rtol=0)
    assert positions[:, 2].abs().max() == 0
    result = arm.evaluate(angles)
    assert torch.allclose(result.descriptors.double(), expected / 2 + 0.5, atol=1e-5, rtol=0)


@pytest.mark.parametrize("angles, position", [
    ([0.0] * 8, (1.0, 0.0)),                                   # stretched along x
    ([PI / 2] + [0.0] * 7, (0.0, 1.0)),                        # stretched along y
    ([PI] + [0.0] * 7, (-1.0, 0.0)),
    ([0.0, PI] + [0.0] * 6, (1 / 8 - 7 / 8, 0.0)),             # folded back after link 1
    ([0.0] * 4 + [PI] + [0.0] * 3, (0.0, 0.0)),                # folded in the middle
    ([PI] * 8, (0.0, 0.0)),                                    # zig-zag on the x axis
    ([PI / 4] * 8, (0.0, 0.0)),                                # closed regular octagon
    ([PI / 2, -PI] + [0.0] * 6, (0.0, 1 / 8 - 7 / 8)),
])
def test_hand_picked_poses(arm, angles, position):
    result = arm.evaluate(torch.tensor([angles]))
    expected = torch.tensor([position]) / 2 + 0.5
    assert torch.allclose(result.descriptors, expected, atol=1e-5, rtol=0)
    assert result.valid.item()


def test_zero_pose_is_on_the_disk_edge(arm):
    result = arm.evaluate(torch.zeros(1, 8))
    assert torch.allclose(result.descriptors, torch.tensor([[1.0, 0.5]]), atol=1e-6)
    assert result.fitness.item() == 0.0 and result.valid.item()
    assert arm.grid.index(result.descriptors).item() >= 0


def test_stretched_arms_stay_valid_in_the_outer_ring(arm):
    # All-but-the-first angles zero: exactly at reach, where rounding could leave the disk.
    for dtype in (torch.float32, torch.float64):
        headings = torch.linspace(-PI, PI, 2001, dtype=dtype)
        angles = torch.zeros(2001, 8, dtype=dtype)
        angles[:, 0] = headings
        result = arm.evaluate(angles)
        assert result.valid.all()
        cells = arm.grid.index(result.descriptors)
        assert (cells >= arm.grid.ring_offsets[-1]).all()  # every one in the outer ring
        radius = (result.descriptors - 0.5).norm(dim=1)
        assert torch.allclose(radius, torch.full_like(radius, 0.5), atol=1e-6)


def test_fitness_is_minus_population_std(arm):
    angles = random_angles(500, seed=3)
    mean = angles.mean(dim=1, keepdim=True)
    expected = -((angles - mean) ** 2).mean(dim=1).sqrt()
    assert torch.allclose(arm.evaluate(angles).fitness, expected, atol=1e-6)
    folded = torch.tensor([[0.0, PI] + [0.0] * 6])
    assert arm.evaluate(folded).fitness.item() == pytest.approx(-PI * math.sqrt(7) / 8, abs=1e-6)
    extreme = torch.tensor([[-PI, PI] * 4])  # the largest spread [-pi, pi] allows
    assert arm.evaluate(extreme).fitness.item() == pytest.approx(-PI, abs=1e-6)
    lo, hi = arm.fitness_range
    assert lo <= -PI and hi == 0.0


def test_phenotype_maps_unit_interval_to_angles(arm):
    genotypes = torch.tensor([[0.0] * 8, [1.0] * 8, [0.5] * 8, [0.25] * 8], dtype=torch.float64)
    angles = arm.phenotype(genotypes)
    assert angles.dtype == torch.float64
    assert torch.allclose(angles[:, 0], torch.tensor([-PI, PI, 0.0, -PI / 2], dtype=torch.float64))


def test_descriptors_lie_on_the_grid_disk(arm):
    result = arm.evaluate(arm.phenotype(torch.rand(5000, 8, generator=torch.Generator().manual_seed(4))))
    assert result.valid.all()
    assert ((result.descriptors - 0.5).norm(dim=1) <= 0.5).all()
    assert (arm.grid.index(result.descriptors) >= 0).all()


def test_end_beyond_a_smaller_reach_is_invalid():
    # With a user reach of 0.5 the arm can leave the disk: those rows must be invalid, exactly
    # the ones the grid puts off the disk, and the rest valid.
    task = ArmTask(reach=0.5)
    angles = random_angles(4000, seed=5)
    result = task.evaluate(angles)
    distance = closed_form(angles.double(), [1 / 8] * 8).norm(dim=1)
    clear = (distance - 0.5).abs() > 1e-5
    assert torch.equal(result.valid[clear], distance[clear] <= 0.5)
    assert 0 < result.valid.sum() < len(angles)
    on_grid = task.grid.index(result.descriptors) >= 0
    assert torch.equal(on_grid, result.valid)


def test_non_finite_angles_are_invalid(arm):
    angles = torch.zeros(3, 8)
    angles[0, 3], angles[1, 0] = float("nan"), float("inf")
    assert arm.evaluate(angles).valid.tolist() == [False, False, True]


def test_invalid_rows_stay_invalid_through_the_noise_wrapper():
    task = ArmTask(reach=0.25)
    evaluator = NoisyEvaluator(task)
    genotypes = torch.rand(300, 8, generator=torch.Generator().manual_seed(6))
    raw = task.evaluate(task.phenotype(genotypes))
    noisy = evaluator(genotypes, generator=torch.Generator().manual_seed(7))
    assert torch.equal(noisy.valid, raw.valid) and not raw.valid.all()


def test_noise_free_wrapper_normalises_fitness(arm):
    genotypes = torch.rand(64, 8, generator=torch.Generator().manual_seed(8))
    raw = arm.evaluate(arm.phenotype(genotypes))
    out = NoisyEvaluator(arm, fitness_noise=0.0, descriptor_noise=0.0)(genotypes)
    assert torch.allclose(out.fitness, (raw.fitness + 3.5) / 3.5)
    assert torch.equal(out.descriptors, raw.descriptors)


def test_float64_follows_input_and_chains_are_reused():
    task = ArmTask()
    angles = random_angles(1000, dtype=torch.float64, seed=9)
    result = task.evaluate(angles)
    assert result.fitness.dtype == result.descriptors.dtype == torch.float64
    expected = closed_form(angles, [1 / 8] * 8) / 2 + 0.5
    assert torch.allclose(result.descriptors, expected, atol=1e-12, rtol=0)
    chains = {key: kin.chain for key, kin in task._kinematics.items()}
    task.evaluate(angles)
    task.evaluate(angles.float())
    assert set(chains) == {(torch.device("cpu"), torch.float32), (torch.device("cpu"), torch.float64)}
    assert all(task._kinematics[key].chain is chain for key, chain in chains.items())


def test_chunked_batches_equal_one_batch():
    angles = random_angles(1000, seed=10)
    whole = ArmTask(chunk_size=4096).evaluate(angles)
    chunked = ArmTask(chunk_size=64).evaluate(angles)
    assert torch.allclose(whole.descriptors, chunked.descriptors, atol=1e-7)
    assert torch.equal(whole.fitness, chunked.fitness) and torch.equal(whole.valid, chunked.valid)


def test_empty_batch(arm):
    result = arm.evaluate(torch.zeros(0, 8))
    assert result.fitness.shape == (0,) and result.descriptors.shape == (0, 2) and result.valid.shape == (0,)


def test_other_dof_and_link_lengths():
    task = ArmTask(dof=3, link_lengths=[0.5, 0.3, 0.2])
    angles = random_angles(200, dof=3, seed=11)
    expected = closed_form(angles.double(), [0.5, 0.3, 0.2]) / 2 + 0.5
    assert torch.allclose(task.evaluate(angles).descriptors.double(), expected, atol=1e-6)
    assert ArmTask(dof=5).reach == pytest.approx(1.0)


@pytest.mark.parametrize("bad, error, match", [
    (torch.zeros(4, 7), ValueError, r"\(B, 8\)"),
    (torch.zeros(8), ValueError, r"\(B, 8\)"),
    (torch.zeros(2, 4, 8), ValueError, r"\(B, 8\)"),
    (torch.zeros(4, 8, dtype=torch.int64), TypeError, "float32 or float64"),
    (torch.zeros(4, 8, dtype=torch.float16), TypeError, "float32 or float64"),
    ([[0.0] * 8], TypeError, "torch.Tensor"),
])
def test_bad_input_is_rejected(arm, bad, error, match):
    with pytest.raises(error, match=match):
        arm.evaluate(bad)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="link_lengths"):
        ArmTask(dof=3, link_lengths=[0.5, 0.5])
    with pytest.raises(ValueError, match="positive"):
        ArmTask(link_lengths=[0.5, -0.5])
    with pytest.raises(ValueError, match="positive"):
        ArmTask(dof=0)
    with pytest.raises(ValueError, match="end_link"):
        ArmTask(urdf=planar_arm_urdf([1.0]))


def test_config_is_json_and_rebuilds(arm):
    config = json.loads(json.dumps(arm.config()))
    assert config["name"] == "arm"
    rebuilt = make_task("arm", **{k: v for k, v in config.items() if k != "name"})
    angles = random_angles(50, seed=12)
    assert torch.equal(rebuilt.evaluate(angles).descriptors, arm.evaluate(angles).descriptors)


def test_pickles_without_its_chains(arm):
    arm.evaluate(torch.zeros(2, 8))
    clone = pickle.loads(pickle.dumps(arm))
    assert clone._kinematics == {}
    pose = torch.zeros(2, 8)
    assert torch.equal(clone.evaluate(pose).descriptors, arm.evaluate(pose).descriptors)


@pytest.mark.slow  # compiling takes 3 to 15 s
@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_fk_matches_closed_form():
    task = ArmTask(compile_fk=True)
    for n in (1, 3, 700):  # one graph for all sizes; 1 is padded
        angles = random_angles(n, seed=13)
        result = task.evaluate(angles)
        expected = closed_form(angles.double(), [1 / 8] * 8) / 2 + 0.5
        assert result.descriptors.shape == (n, 2)
        assert torch.allclose(result.descriptors.double(), expected, atol=1e-5, rtol=0)
        assert result.valid.all()
    assert task.config()["compile_fk"] is True


# --- any serial chain from a URDF --------------------------------------------------------------

# Three unequal links on a base mounted at an offset and turned by 0.5 rad; the middle joint's
# axis points down (-z), and a sensor frame hangs off link1 on a fixed joint.
THREE_LINK = """<robot name="three">
  <link name="world"/><link name="mount"/><link name="a"/><link name="b"/><link name="c"/>
  <link name="hand"/><link name="camera"/>
  <joint name="fix_mount" type="fixed"><parent link="world"/><child link="mount"/>
    <origin xyz="0.2 -0.1 0.3" rpy="0 0 0.5"/></joint>
  <joint name="shoulder" type="revolute"><parent link="mount"/><child link="a"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.5 0 0"/><axis xyz="0 0 -1"/></joint>
  <joint name="wrist" type="continuous"><parent link="b"/><child link="c"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 0 1"/></joint>
  <joint name="tool" type="fixed"><parent link="c"/><child link="hand"/>
    <origin xyz="0.2 0 0"/></joint>
  <joint name="camera_mount" type="fixed"><parent link="a"/><child link="camera"/>
    <origin xyz="0.1 0.1 0.1"/></joint>
</robot>"""
THREE_LENGTHS, THREE_SIGNS, THREE_YAW = [0.5, 0.3, 0.2], [1.0, -1.0, 1.0], 0.5


def test_urdf_three_link_arm_matches_closed_form():
    task = ArmTask.from_urdf(THREE_LINK, "hand")
    assert task.genotype_dim == 3 and task.joint_names == ("shoulder", "elbow", "wrist")
    assert task.reach == pytest.approx(1.0) and task.planar
    angles = random_angles(3000, dof=3, seed=14)
    relative = closed_form(angles.double(), THREE_LENGTHS, THREE_SIGNS, THREE_YAW)
    positions = task.end_positions(angles).double()
    assert torch.allclose(positions[:, :2], relative + torch.tensor([0.2, -0.1], dtype=torch.float64),
                          atol=1e-5, rtol=0)
    assert torch.allclose(positions[:, 2], torch.full((3000,), 0.3, dtype=torch.float64), atol=1e-6)
    result = task.evaluate(angles)
    assert torch.allclose(result.descriptors.double(), relative / 2 + 0.5, atol=1e-5, rtol=0)
    assert result.valid.all()
    stretched = task.evaluate(torch.zeros(1, 3))
    assert torch.allclose(stretched.descriptors, 0.5 + 0.5 * torch.tensor([[math.cos(0.5), math.sin(0.5)]]),
                          atol=1e-6)
    assert stretched.valid.item()


def test_urdf_agrees_with_pytorch_kinematics_loader():
    # Our builder (origins parsed in float64) and pytorch-kinematics' own URDF loader agree.
    task = ArmTask.from_urdf(THREE_LINK, "hand")
    reference = pk.build_serial_chain_from_urdf(THREE_LINK, "hand")
    angles = random_angles(500, dof=3, seed=15)
    expected = reference.forward_kinematics(angles).get_matrix()[:, :3, 3]
    assert torch.allclose(task.end_positions(angles), expected, atol=1e-6)


def test_urdf_from_file_and_config_round_trip(tmp_path):
    path = tmp_path / "three.urdf"
    path.write_text(THREE_LINK)
    from_path = ArmTask.from_urdf(path, "hand")
    from_str_path = ArmTask.from_urdf(str(path), "hand")
    config = json.loads(json.dumps(from_path.config()))
    assert config["urdf"] == THREE_LINK and config["end_link"] == "hand" and config["dof"] == 3
    rebuilt = make_task("arm", **{k: v for k, v in config.items() if k != "name"})
    angles = random_angles(100, dof=3, seed=16)
    for task in (from_str_path, rebuilt):
        assert torch.equal(task.evaluate(angles).descriptors, from_path.evaluate(angles).descriptors)


def test_urdf_float64():
    task = ArmTask.from_urdf(THREE_LINK, "hand", dtype=torch.float64)
    angles = random_angles(200, dof=3, dtype=torch.float64, seed=17)
    relative = closed_form(angles, THREE_LENGTHS, THREE_SIGNS, THREE_YAW)
    assert torch.allclose(task.evaluate(angles).descriptors, relative / 2 + 0.5, atol=1e-12, rtol=0)


def test_reach_counts_rigid_segments_between_joints():
    # Between the two joints a rigid L: 0.3 along x, then a quarter turn and 0.4 (plus a z step
    # that does not count in the plane): that segment spans 0.5, so the reach is 0.5 + 0.2.
    urdf = """<robot name="ell">
      <link name="base"/><link name="a"/><link name="a2"/><link name="b"/><link name="tip"/>
      <joint name="j0" type="continuous"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/></joint>
      <joint name="bend" type="fixed"><parent link="a"/><child link="a2"/>
        <origin xyz="0.3 0 0.7" rpy="0 0 1.5707963267948966"/></joint>
      <joint name="j1" type="continuous"><parent link="a2"/><child link="b"/>
        <origin xyz="0.4 0 0"/><axis xyz="0 0 1"/></joint>
      <joint name="t" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="0.2 0 0"/></joint>
    </robot>"""
    task = ArmTask.from_urdf(urdf, "tip")
    assert task.reach == pytest.approx(0.7) and task.planar
    q = random_angles(500, dof=2, dtype=torch.float64, seed=18)
    c, s = q[:, 0].cos(), q[:, 0].sin()
    first = torch.stack([0.3 * c - 0.4 * s, 0.3 * s + 0.4 * c], 1)
    h = q[:, 0] + PI / 2 + q[:, 1]
    expected = first + 0.2 * torch.stack([h.cos(), h.sin()], 1)
    assert torch.allclose(task.evaluate(q.float()).descriptors.double(), expected / 1.4 + 0.5, atol=1e-5)


def test_non_planar_chain_warns_and_projects():
    urdf = """<robot name="bent">
      <link name="base"/><link name="a"/><link name="b"/><link name="tip"/>
      <joint name="yaw" type="continuous"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/></joint>
      <joint name="pitch" type="continuous"><parent link="a"/><child link="b"/>
        <origin xyz="0.5 0 0"/><axis xyz="0 1 0"/></joint>
      <joint name="t" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="0.5 0 0"/></joint>
    </robot>"""
    with pytest.warns(UserWarning, match="not planar"):
        task = ArmTask.from_urdf(urdf, "tip")
    assert not task.planar and task.reach == pytest.approx(1.0)
    q = random_angles(1000, dof=2, seed=19)
    radius = 0.5 + 0.5 * q[:, 1].cos()  # x-y distance of the tip from the yaw axis
    expected = 0.5 + 0.5 * torch.stack([radius * q[:, 0].cos(), radius * q[:, 0].sin()], 1)
    result = task.evaluate(q)
    assert torch.allclose(result.descriptors, expected, atol=1e-5) and result.valid.all()


def test_urdf_default_axis_is_x():
    # URDF's default joint axis is x: a joint about x moves a link along x only out of the plane.
    urdf = """<robot name="r"><link name="a"/><link name="b"/><link name="tip"/>
      <joint name="j" type="revolute"><parent link="a"/><child link="b"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="t" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="0 0.5 0"/></joint>
    </robot>"""
    with pytest.warns(UserWarning, match="not planar"):
        task = ArmTask.from_urdf(urdf, "tip")
    q = torch.tensor([[0.0], [PI / 2]])
    assert torch.allclose(task.end_positions(q), torch.tensor([[0.0, 0.5, 0.0], [0.0, 0.0, 0.5]]), atol=1e-6)


def _chain(*joints, links=("base", "a", "b", "tip")):
    body = "".join(f'<link name="{name}"/>' for name in links) + "".join(joints)
    return f'<robot name="r">{body}</robot>'


REV = '<joint name="{n}" type="continuous"><parent link="{p}"/><child link="{c}"/><axis xyz="0 0 1"/></joint>'


@pytest.mark.parametrize("urdf, end_link, match", [
    (_chain(REV.format(n="j0", p="base", c="a")), "hand", "no link named 'hand'"),
    (_chain(REV.format(n="j0", p="base", c="a"),
            '<joint name="slide" type="prismatic"><parent link="a"/><child link="b"/>'
            '<limit lower="0" upper="1" effort="1" velocity="1"/></joint>'), "b", "prismatic"),
    (_chain(REV.format(n="j0", p="base", c="a"), REV.format(n="j1", p="base", c="b")), "a",
     "not a serial chain"),
    (_chain('<joint name="f" type="fixed"><parent link="base"/><child link="a"/></joint>'), "a",
     "no revolute joint"),
    (_chain(REV.format(n="j0", p="base", c="a"),
            '<joint name="j1" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>'
            '<mimic joint="j0"/></joint>'), "b", "mimic"),
    (_chain(REV.format(n="j0", p="base", c="a"), REV.format(n="j1", p="b", c="a")), "a", "not a tree"),
    ("<robot name='r'><link name='a'>", "a", "could not parse"),
])
def test_bad_urdfs_are_rejected(urdf, end_link, match):
    with pytest.raises(ValueError, match=match):
        ArmTask.from_urdf(urdf, end_link)


def test_fixed_branches_are_allowed_and_dof_must_match():
    urdf = _chain(REV.format(n="j0", p="base", c="a"),
                  '<joint name="cam" type="fixed"><parent link="base"/><child link="b"/></joint>',
                  '<joint name="t" type="fixed"><parent link="a"/><child link="tip"/>'
                  '<origin xyz="1 0 0"/></joint>')
    assert ArmTask.from_urdf(urdf, "tip").genotype_dim == 1
    assert ArmTask.from_urdf(urdf, "tip", dof=1).genotype_dim == 1
    with pytest.raises(ValueError, match="1 revolute"):
        ArmTask.from_urdf(urdf, "tip", dof=8)


def test_generated_urdf_is_the_papers_arm():
    urdf = planar_arm_urdf([1 / 8] * 8)
    chain = pk.build_serial_chain_from_urdf(urdf, "end_effector")
    assert len(chain.get_joint_parameter_names()) == 8
    angles = random_angles(300, seed=20)
    expected = closed_form(angles.double(), [1 / 8] * 8)
    positions = chain.forward_kinematics(angles).get_matrix()[:, :2, 3]
    assert torch.allclose(positions.double(), expected, atol=1e-5)
