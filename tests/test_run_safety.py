"""Run safety: a run folder owned by one process, checkpoints verified with the previous
good one kept, sizes refused before allocating, one-line errors from train.py.

The cases about processes use real processes: a second ``train.py`` on a folder that a
live run holds, ``kill -9`` in the middle of a checkpoint write, two signals to a run
whose evaluator hangs, a full disk on a small tmpfs (where this machine lets tests mount
one).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import pytest
import torch

import train
from dgtorch.checkpoint import (
    CheckpointError,
    read_checkpoint,
    save_checkpoint,
    verify_checkpoint_file,
)
from dgtorch.containers import MapElitesGrid
from dgtorch.experiment import Experiment, make_config
from dgtorch.grids import CartesianGrid
from dgtorch.loop import MapElitesLoop
from dgtorch.noise import NoisyEvaluator
from dgtorch.run_folder import (
    LOCK_NAME,
    RunFolderError,
    RunFolderLock,
    remove_stale_temporaries,
    run_files,
)
from dgtorch.variation import PolynomialMutation
from tasks import task_from_config

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"evals": 6000, "replications": 2, "checkpoint_every": 1000, "images": False, "n_repeat": 5}


def small_experiment(logdir, **overrides) -> Experiment:
    config = make_config(**{**SMALL, **overrides})
    return Experiment(config, task_from_config(config["task"]), logdir)


def digests(folder: Path) -> dict[str, str]:
    """Every file of a folder (recursively) -> its sha256."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def python(script: str, *, cwd=ROOT, **options) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **options)


def wait_for(condition, seconds: float = 60.0, what: str = "condition") -> None:
    end = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def error_line(capsys) -> str:
    """train.main's stderr: exactly one error line at the end, no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: "), err
    return last


# ------------------------------------------------------------------ one folder, one run
def test_a_resume_never_writes_into_a_folder_that_holds_another_run(tmp_path, capsys):
    small_experiment(tmp_path / "A", evals=2000).run(progress=False)
    small_experiment(tmp_path / "B", evals=2000, seed=7).run(progress=False)
    before = digests(tmp_path / "B")
    assert train.main(["--resume", str(tmp_path / "A"), "--logdir", str(tmp_path / "B"), "--quiet"]) == 2
    assert "already holds another run" in error_line(capsys)
    assert digests(tmp_path / "B") == before
    # into a folder that holds no run it may go, when told so explicitly
    assert train.main(["--resume", str(tmp_path / "A"), "--logdir", str(tmp_path / "C"), "--evals", "3000",
                       "--quiet"]) == 0
    assert (tmp_path / "C" / "checkpoint.pt").exists()


def test_a_new_run_refuses_a_folder_holding_a_run_but_restarts_its_own_first_attempt(tmp_path):
    small_experiment(tmp_path / "A", evals=2000).run(progress=False)
    with pytest.raises(RunFolderError, match="already holds a run"):
        small_experiment(tmp_path / "A", evals=2000)
    # a run that died before its first checkpoint left its config and events: the same
    # run may start over there, another may not
    (tmp_path / "B").mkdir()
    (tmp_path / "B" / "config.json").write_text((tmp_path / "A" / "config.json").read_text())
    with pytest.raises(RunFolderError, match="already holds a run"):
        small_experiment(tmp_path / "B", evals=2000, seed=3)
    restarted = small_experiment(tmp_path / "B", evals=2000)
    restarted.run(progress=False)
    assert (tmp_path / "B" / "metrics.json").read_bytes() == (tmp_path / "A" / "metrics.json").read_bytes()


def test_a_folder_changed_by_another_writer_after_the_resume_read_it_is_refused(tmp_path):
    first = small_experiment(tmp_path / "A")
    first.run(progress=False, stop_after_evals=2000)
    resumed = Experiment.resume(tmp_path / "A", task_from_config)
    first.run(progress=False, stop_after_evals=3000)  # another writer moves the folder on
    with pytest.raises(RunFolderError, match="changed since this run read or wrote it"):
        resumed.run(progress=False)


def test_a_second_process_is_refused_while_a_run_holds_the_folder_and_a_killed_one_leaves_no_lock(tmp_path):
    folder = tmp_path / "run"
    live = subprocess.Popen([sys.executable, "train.py", "--evals", "2e7", "--checkpoint-every", "20000",
                             "--no-images", "--quiet", "--logdir", str(folder)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (folder / "checkpoint.pt").exists() or live.poll() is not None, 120, "a checkpoint")
        assert live.poll() is None, live.stderr.read()
        for argv in (["--resume", str(folder)], ["--logdir", str(folder)]):
            second = subprocess.run([sys.executable, "train.py", *argv, "--quiet"], cwd=ROOT, capture_output=True,
                                    text=True, timeout=120, check=False)
            assert second.returncode == 2, second.stderr
            assert "Traceback" not in second.stderr
        assert f"in use by another process (pid {live.pid})" in second.stderr or "already holds a run" in second.stderr
        resumed = subprocess.run([sys.executable, "train.py", "--resume", str(folder), "--quiet"], cwd=ROOT,
                                 capture_output=True, text=True, timeout=120, check=False)
        assert resumed.returncode == 2 and f"in use by another process (pid {live.pid})" in resumed.stderr
    finally:
        live.kill()
        live.wait()
    with RunFolderLock(folder) as lock:  # the kernel dropped the dead process's lock
        assert lock.held


def test_the_lock_is_exclusive_between_processes(tmp_path):
    holder = python(f"""
        import sys, time
        from dgtorch.run_folder import RunFolderLock
        with RunFolderLock({str(tmp_path)!r}):
            print("held", flush=True)
            sys.stdin.readline()
        """, stdin=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunFolderError, match=f"in use by another process \\(pid {holder.pid}\\)"):
            RunFolderLock(tmp_path).acquire()
    finally:
        holder.communicate("\n", timeout=30)
    with RunFolderLock(tmp_path) as lock:
        assert lock.held and (tmp_path / LOCK_NAME).read_text().strip() == str(os.getpid())


# ------------------------------------------------------------------------ checkpoints
def damage(path: Path, record: str, offset: int = 16, size: int = 64) -> None:
    """Overwrite ``size`` bytes inside one record's data with random bytes."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(record)
    with open(path, "r+b") as handle:
        handle.seek(info.header_offset)
        header = handle.read(30)
        start = info.header_offset + 30 + int.from_bytes(header[26:28], "little") + int.from_bytes(header[28:30],
                                                                                                  "little")
        handle.seek(start + offset)
        handle.write(os.urandom(min(size, info.file_size - offset)))


def largest_record(path: Path) -> str:
    with zipfile.ZipFile(path) as archive:
        return max(archive.infolist(), key=lambda info: info.file_size).filename


def test_damaged_tensor_bytes_are_caught_and_the_previous_checkpoint_resumes_bit_identically(tmp_path, capsys):
    whole = small_experiment(tmp_path / "whole")
    whole.run(progress=False)
    cut = small_experiment(tmp_path / "cut")
    cut.run(progress=False, stop_after_evals=4000)
    latest = tmp_path / "cut" / "checkpoint.pt"
    assert (tmp_path / "cut" / "checkpoint.prev.pt").exists()
    damage(latest, largest_record(latest), size=8192)  # 8 KB of random bytes in the genotypes
    with pytest.raises(CheckpointError, match="does not match its CRC-32"):
        verify_checkpoint_file(latest)
    loaded = read_checkpoint(tmp_path / "cut")
    assert loaded.path.name == "checkpoint.prev.pt" and "CRC-32" in loaded.passed_over[0]
    assert train.main(["--resume", str(tmp_path / "cut"), "--quiet"]) == 0
    assert "resuming from the previous checkpoint" in capsys.readouterr().err
    assert (tmp_path / "cut" / "metrics.json").read_bytes() == (tmp_path / "whole" / "metrics.json").read_bytes()


def test_changed_fitness_values_are_caught_and_two_damaged_checkpoints_are_an_error(tmp_path, capsys):
    run = small_experiment(tmp_path / "run")
    run.run(progress=False, stop_after_evals=3000)
    fitness = run.loop.container.state_dict()["tensors"]["fitness"]
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        path = tmp_path / "run" / name
        blob = path.read_bytes()
        with zipfile.ZipFile(path) as archive:  # the fitness record: the one of fitness's size
            record = next(info.filename for info in archive.infolist()
                          if info.file_size == fitness.numel() * fitness.element_size())
        damage(path, record, offset=0, size=16)
        assert path.read_bytes() != blob
    assert train.main(["--resume", str(tmp_path / "run"), "--quiet"]) == 2
    last = error_line(capsys)
    assert "no usable checkpoint" in last and "checkpoint.prev.pt" in last


def test_a_checkpoint_write_killed_midway_leaves_the_last_good_one_and_its_temporary_is_cleaned(tmp_path):
    folder = tmp_path / "run"
    writer = python(f"""
        import os, sys, time, torch
        import dgtorch.checkpoint as checkpoint
        from dgtorch.experiment import Experiment, make_config
        from tasks import task_from_config
        config = make_config(**{SMALL!r})
        experiment = Experiment(config, task_from_config(config["task"]), {str(folder)!r})
        experiment.run(progress=False, stop_after_evals=2000)
        save = torch.save
        def slow_save(payload, handle):  # write part of the file, then hang: killed here
            handle.write(b"PK" + bytes(1 << 20))
            handle.flush()
            print("writing", flush=True)
            time.sleep(600)
        checkpoint.torch.save = slow_save
        experiment.run(progress=False, stop_after_evals=3000)
        """)
    try:
        assert writer.stdout.readline().strip() == "writing", writer.stderr.read()
        before = (folder / "checkpoint.pt").read_bytes()
        temporaries = list(folder.glob(".checkpoint.pt.*.tmp"))
        assert len(temporaries) == 1 and temporaries[0].stat().st_size > 1 << 20
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    assert (folder / "checkpoint.pt").read_bytes() == before
    resumed = Experiment.resume(folder, task_from_config)
    assert int(resumed.loop.evaluations.min()) >= 2000
    resumed.run(progress=False)
    assert not list(folder.glob(".*.tmp"))  # the dead writer's temporary is gone
    whole = small_experiment(tmp_path / "whole")
    whole.run(progress=False)
    assert (folder / "metrics.json").read_bytes() == (tmp_path / "whole" / "metrics.json").read_bytes()


def test_stale_temporaries_of_run_files_only_are_removed(tmp_path):
    for name in (".checkpoint.pt.abc.tmp", ".metrics.json.x1.tmp", ".checkpoint.prev.pt.q.tmp", ".mine.tmp", "a.tmp"):
        (tmp_path / name).write_text("x")
    assert sorted(remove_stale_temporaries(tmp_path)) == [".checkpoint.prev.pt.q.tmp", ".checkpoint.pt.abc.tmp",
                                                          ".metrics.json.x1.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".mine.tmp", "a.tmp"]


def test_save_keeps_the_previous_checkpoint_and_run_files_names_the_run(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"n": torch.tensor([1])})
    save_checkpoint(path, {"n": torch.tensor([2])})
    assert read_checkpoint(tmp_path).state["n"].item() == 2
    assert read_checkpoint(tmp_path / "checkpoint.prev.pt").state["n"].item() == 1
    path.unlink()  # a crash between the two renames: only the previous one is there
    assert read_checkpoint(tmp_path).state["n"].item() == 1
    assert run_files(tmp_path) == ["checkpoint.prev.pt"]


def test_resume_refuses_a_budget_below_what_the_run_has_spent(tmp_path, capsys):
    small_experiment(tmp_path / "A", evals=2000).run(progress=False)
    before = digests(tmp_path / "A")
    assert train.main(["--resume", str(tmp_path / "A"), "--evals", "1000", "--quiet"]) == 2
    assert "already spent 2,000 evaluations" in error_line(capsys)
    assert digests(tmp_path / "A") == before


# ------------------------------------------------------------------------------- signals
HANGING_RUN = """
    import sys, time
    import train
    import tasks.rastrigin as rastrigin
    evaluate = rastrigin.RastriginTask.evaluate
    calls = [0]
    def hanging(self, phenotypes):
        calls[0] += 1
        if calls[0] == 40:
            print("hanging", flush=True)
            while True:  # a hung evaluator
                time.sleep(0.1)
        return evaluate(self, phenotypes)
    rastrigin.RastriginTask.evaluate = hanging
    sys.exit(train.main(["--evals", "1e6", "--checkpoint-every", "1000", "--no-images", "--quiet",
                         "--logdir", sys.argv[1]]))
"""


def test_a_second_signal_stops_a_run_whose_evaluator_hangs_and_the_checkpoint_resumes(tmp_path):
    folder = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-c", textwrap.dedent(HANGING_RUN), str(folder)], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "hanging"
    process.send_signal(signal.SIGTERM)
    time.sleep(1.0)
    assert process.poll() is None  # the first asks for the end of the generation, which never comes
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "second SIGTERM: stopped at once" in err and "--resume" in err and "Traceback" not in err
    assert int(read_checkpoint(folder).state["loop"]["evaluations"].min()) >= 1000
    assert Experiment.resume(folder, task_from_config).loop.generation > 0


# --------------------------------------------------------------------- sizes and errors
def test_sizes_that_cannot_fit_are_refused_before_allocating():
    grid = CartesianGrid((10, 10))
    container = MapElitesGrid(grid, 6)
    start = time.perf_counter()
    with pytest.raises(MemoryError, match="a generation of 1,000,000,000,000 genotypes"):
        MapElitesLoop(container, NoisyEvaluator(task_from_config({"name": "rastrigin"})), PolynomialMutation(0.1),
                      batch_size=10 ** 12)
    with pytest.raises(MemoryError, match=r"re-evaluating one cell 1,000,000,000,000 times \(n_repeat\)"):
        small_experiment(Path("unused"), n_repeat=10 ** 12)
    assert time.perf_counter() - start < 30  # refused, not attempted


@pytest.mark.parametrize("argv, expected", [
    (["--device", "bogus"], "device must be a torch device"),
    (["--device", "mps"], "not available"),
    (["--replications", "1000000"], "replications"),
    (["--batch-size", "1e12"], "a generation of"),
    (["--n-repeat", "1e12"], "n_repeat"),
])
def test_train_answers_impossible_settings_with_one_error_line(tmp_path, capsys, argv, expected):
    if argv[:2] == ["--device", "mps"] and torch.backends.mps.is_available():
        pytest.skip("this machine has MPS")
    assert train.main([*argv, "--evals", "1000", "--quiet", "--logdir", str(tmp_path / "x")]) == 2
    assert expected in error_line(capsys)
    assert not run_files(tmp_path / "x")


def test_train_refuses_cuda_on_a_machine_without_it(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert train.main(["--device", "cuda", "--evals", "1000", "--quiet", "--logdir", str(tmp_path / "x")]) == 2
    assert "device 'cuda' is not available" in error_line(capsys)


def test_train_refuses_a_logdir_that_is_a_file_or_under_one(tmp_path, capsys):
    (tmp_path / "file").write_text("mine")
    for logdir, expected in ((tmp_path / "file", "is a file"), (tmp_path / "file" / "run", "lies under a file")):
        assert train.main(["--evals", "1000", "--quiet", "--logdir", str(logdir)]) == 2
        assert expected in error_line(capsys)
    assert (tmp_path / "file").read_text() == "mine"


@contextlib.contextmanager
def tmpfs(mount: Path, options: str):
    """A tmpfs mounted at ``mount`` with ``options`` (root only, where mounts are allowed;
    the test is skipped elsewhere)."""
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount)], capture_output=True,
                          check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_is_one_error_line_and_the_last_checkpoint_resumes(tmp_path, capsys):
    # deep-grid's 10000 x 50 x (6 + 1 + 2) floats: 18 MB checkpoints; a write needs room for
    # three (the previous, the latest, the new): the third does not fit in 40 MiB
    argv = ["--evals", "6000", "--checkpoint-every", "2000", "--no-images", "--quiet", "--n-repeat", "5"]
    with tmpfs(tmp_path / "disk", "size=40m") as disk:
        assert train.main([*argv, "--logdir", str(disk / "run")]) == 1
        last = error_line(capsys)
        assert "No space left on device" in last and "its last checkpoint is intact" in last
        assert not list((disk / "run").glob(".*.tmp"))
        assert int(read_checkpoint(disk / "run").state["loop"]["evaluations"].min()) == 4000
        shutil.copytree(disk / "run", tmp_path / "run")  # the run moved to a disk with room
    assert train.main(["--resume", str(tmp_path / "run"), "--quiet"]) == 0
    assert train.main([*argv, "--logdir", str(tmp_path / "whole")]) == 0
    assert (tmp_path / "run" / "metrics.json").read_bytes() == (tmp_path / "whole" / "metrics.json").read_bytes()
    with tmpfs(tmp_path / "tiny", "size=2m") as disk:  # not even the first checkpoint fits
        assert train.main([*argv, "--logdir", str(disk / "run")]) == 1
        assert "no checkpoint was written yet" in error_line(capsys)


def test_a_read_only_logdir_is_one_error_line(tmp_path, capsys):
    with tmpfs(tmp_path / "ro", "ro,size=1m") as mount:
        for logdir in (mount, mount / "run"):
            assert train.main(["--evals", "1000", "--quiet", "--logdir", str(logdir)]) == 2
            assert "Read-only file system" in error_line(capsys)
