"""A short Deep-Grid run on the arm, end to end through train.py."""

import json

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train

THREE_LINK = """<robot name="three">
  <link name="base"/><link name="a"/><link name="b"/><link name="hand"/>
  <joint name="j0" type="continuous"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/></joint>
  <joint name="j1" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.6 0 0"/><axis xyz="0 0 1"/></joint>
  <joint name="tip" type="fixed"><parent link="b"/><child link="hand"/><origin xyz="0.4 0 0"/></joint>
</robot>"""


def test_deep_grid_on_the_arm_logs_metrics_and_container_images(tmp_path):
    logdir = tmp_path / "arm"
    assert train.main(["--task", "arm", "--evals", "2000", "--metrics-every", "1000", "--n-repeat", "5",
                       "--logdir", str(logdir), "--quiet"]) == 0
    summary = json.loads((logdir / "summary.json").read_text())
    assert summary["evaluations"] == [2000]
    assert 0 < summary["median"]["corrected_size"] <= 10062
    assert summary["median"]["rejected"] == 0  # the arm's reach is the disk: nothing falls off
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("correct_bd/median")] == [1000, 2000]
    assert {"container/best", "container/corrected", "container/mean"} <= set(acc.Tags()["images"])


def test_a_user_urdf_arm_runs_from_the_command_line(tmp_path):
    urdf = tmp_path / "three.urdf"
    urdf.write_text(THREE_LINK)
    logdir = tmp_path / "urdf"
    assert train.main(["--task", "arm", "--urdf", str(urdf), "--end-link", "hand", "--algo", "map-elites",
                       "--evals", "1000", "--n-repeat", "3", "--logdir", str(logdir), "--quiet"]) == 0
    config = json.loads((logdir / "config.json").read_text())
    assert config["task"]["end_link"] == "hand" and "<robot" in config["task"]["urdf"]
    assert train.main(["--resume", str(logdir), "--evals", "1200", "--quiet"]) == 0
    assert json.loads((logdir / "summary.json").read_text())["evaluations"] == [1200]
