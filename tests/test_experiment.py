"""Experiments end to end: TensorBoard output, checkpoints, resume, train.py options."""

import json

import pytest
import torch
from qd_oracles import identical
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train
from dgtorch.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dgtorch.experiment import Experiment, make_config, metric_steps
from tasks.rastrigin import RastriginTask

SMALL = dict(evals=3000, batch_size=50, init_size=100, metrics_every=1000, n_repeat=4, checkpoint_every=1000)


def run(tmp_path, name, progress=False, **settings):
    config = make_config(**{**SMALL, **settings})
    experiment = Experiment(config, RastriginTask(), tmp_path / name)
    return experiment, experiment.run(progress=progress)


def events(logdir):
    accumulator = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    accumulator.Reload()
    return accumulator


def loop_state(experiment):
    return experiment.loop.state_dict()


def assert_same_run(a, b):
    sa, sb = loop_state(a), loop_state(b)
    for name, tensor in sa["container"]["tensors"].items():
        assert identical(tensor, sb["container"]["tensors"][name]), name
    assert torch.equal(sa["generator"], sb["generator"])
    assert torch.equal(sa["metrics_generator"], sb["metrics_generator"])
    assert sa["evaluations"].tolist() == sb["evaluations"].tolist()
    assert a.history == b.history


def test_metric_steps():
    assert metric_steps(make_config(evals=1000, metrics_every=300)) == [300, 600, 900, 1000]
    assert metric_steps(make_config(evals=2000)) == list(range(100, 2001, 100))
    assert metric_steps(make_config(evals=2000), points=4) == [500, 1000, 1500, 2000]


def test_a_costly_task_takes_fewer_metric_points_by_default(tmp_path):
    from tasks.hexapod import HexapodTask

    task = HexapodTask()
    config = make_config(task={"name": "hexapod"}, evals=100_000)
    assert task.metric_points == 4
    assert Experiment(config, task, tmp_path / "hex").steps == [25_000, 50_000, 75_000, 100_000]
    every = make_config(task={"name": "hexapod"}, evals=100_000, metrics_every=10_000)
    assert len(Experiment(every, task, tmp_path / "hex2").steps) == 10


def test_run_logs_every_metric_per_replication_and_median(tmp_path):
    experiment, summary = run(tmp_path, "tb", replications=2)
    assert summary["status"] == "finished"
    assert summary["evaluations"] == [3000, 3000]
    acc = events(tmp_path / "tb")
    tags = acc.Tags()
    for metric in ("correct_bd", "corrected_size", "corrected_quality", "coverage", "qd_score", "max_fitness"):
        for suffix in ("median", "rep_00", "rep_01"):
            steps = [e.step for e in acc.Scalars(f"{metric}/{suffix}")]
            assert steps == [1000, 2000, 3000], (metric, suffix)
    median = [e.value for e in acc.Scalars("coverage/median")]
    reps = [[e.value for e in acc.Scalars(f"coverage/rep_0{r}")] for r in range(2)]
    assert median == pytest.approx([(a + b) / 2 for a, b in zip(*reps)])
    assert {"container/best", "container/corrected", "container/mean", "container/reevaluated"} <= set(tags["images"])
    assert (tmp_path / "tb" / "containers.png").stat().st_size > 10_000  # the paper's container figure
    assert [e.step for e in acc.Images("container/best")] == [1000, 2000, 3000]
    assert "config/text_summary" in tags["tensors"]
    saved = json.loads((tmp_path / "tb" / "summary.json").read_text())
    assert saved["median"]["coverage"] == pytest.approx(median[-1])
    assert json.loads((tmp_path / "tb" / "config.json").read_text())["evals"] == 3000


@pytest.mark.parametrize("algo,replications", [("deep-grid", 1), ("map-elites", 3), ("naive-3", 1),
                                               ("adaptive", 2), ("adaptive-drift", 1), ("me-ls-4", 2),
                                               ("pas", 2), ("extract-me", 1)])
def test_interrupted_and_resumed_run_is_bit_identical(tmp_path, algo, replications):
    whole, _ = run(tmp_path, "whole", algo=algo, replications=replications)
    config = make_config(**{**SMALL, "algo": algo, "replications": replications})
    first = Experiment(config, RastriginTask(), tmp_path / "parts")
    stopped = first.run(progress=False, stop_after_evals=1700)
    assert stopped["status"] == "stopped"
    resumed = Experiment.resume(tmp_path / "parts", lambda task: RastriginTask())
    assert resumed.loop.evaluations.tolist() == stopped["evaluations"]
    assert min(stopped["evaluations"]) >= 1700
    final = resumed.run(progress=False)
    assert final["status"] == "finished"
    assert_same_run(whole, resumed)
    # TensorBoard holds each metric point once, as an uninterrupted run does.
    # (Event files are read in name order, so sort by step.)
    acc = events(tmp_path / "parts")
    logged = sorted((e.step, e.value) for e in acc.Scalars("coverage/median"))
    expected = [(e.step, e.value) for e in events(tmp_path / "whole").Scalars("coverage/median")]
    assert logged == expected and [s for s, _ in logged] == [1000, 2000, 3000]


def test_resume_can_raise_the_budget_but_not_change_the_search(tmp_path):
    run(tmp_path, "r")
    longer = Experiment.resume(tmp_path / "r", lambda task: RastriginTask(), overrides={"evals": 4000})
    assert longer.run(progress=False)["evaluations"] == [4000]
    with pytest.raises(CheckpointError, match="seed"):
        Experiment.resume(tmp_path / "r", lambda task: RastriginTask(), overrides={"seed": 3})
    with pytest.raises(CheckpointError, match="algo"):
        Experiment.resume(tmp_path / "r" / "checkpoint.pt", lambda task: RastriginTask(),
                          overrides={"algo": "map-elites"})


def test_corrupt_foreign_and_missing_checkpoints(tmp_path):
    run(tmp_path, "c")
    path = tmp_path / "c" / "checkpoint.pt"
    data = path.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "truncated.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "garbage.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a dgtorch checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere.pt")
    state = load_checkpoint(path)
    state["loop"]["container"]["tensors"]["counts"] = state["loop"]["container"]["tensors"]["counts"][:-1]
    save_checkpoint(tmp_path / "mismatch" / "checkpoint.pt", state)
    with pytest.raises(CheckpointError, match="does not match"):
        Experiment.resume(tmp_path / "mismatch", lambda task: RastriginTask())


def test_checkpoint_is_written_atomically(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "ck.pt", {"a": torch.ones(2)})
    good = path.read_bytes()

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", explode)
    with pytest.raises(OSError):
        save_checkpoint(path, {"a": torch.zeros(2)})
    assert path.read_bytes() == good  # the previous checkpoint survives a failed write
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]  # no temporary left behind


def test_train_cli_runs_and_resumes(tmp_path, capsys):
    logdir = tmp_path / "cli"
    args = ["--evals", "1500", "--batch-size", "50", "--metrics-every", "500", "--n-repeat", "3",
            "--logdir", str(logdir), "--quiet", "--seed", "3"]
    assert train.main(args) == 0
    err = capsys.readouterr().err
    assert "finished" in err and str(logdir) in err
    assert (logdir / "checkpoint.pt").exists()
    assert train.main(args) == 2  # refuses to overwrite a run
    assert "already holds a run" in capsys.readouterr().err
    assert train.main(["--resume", str(logdir), "--evals", "2000", "--quiet"]) == 0
    assert json.loads((logdir / "summary.json").read_text())["evaluations"] == [2000]


@pytest.mark.parametrize("argv,message", [
    (["--algo", "cma-me"], "unknown algorithm"),
    (["--evals", "-5"], "positive whole number"),
    (["--evals", "1.5"], "positive whole number"),
    (["--task", "chess"], "invalid choice"),
    (["--fitness-noise", "-0.1"], "must be >= 0"),
    (["--hexapod-backend", "dart"], "--task hexapod only"),
    (["--resume", "/nonexistent/run"], "does not exist"),
    (["--algo", "map-elites", "--depth", "3"], "depth-1"),
    (["--compile-fk"], "--task arm only"),
    (["--hexapod-compile"], "--task hexapod only"),
    (["--task", "hexapod", "--hexapod-backend", "dart", "--hexapod-compile"], "torch backend only"),
    (["--task", "hexapod", "--workers", "-1"], "--workers must be >= 0"),
    (["--hexapod-contact", "dart"], "--task hexapod only"),
    (["--task", "hexapod", "--hexapod-backend", "dart", "--hexapod-contact", "dart"], "torch and native backends only"),
    (["--task", "hexapod", "--hexapod-contact", "pyramid"], "invalid choice"),
    (["--task", "arm", "--urdf", "/nonexistent.urdf"], "go together"),
    (["--task", "arm", "--urdf", "/nonexistent.urdf", "--end-link", "tip"], "cannot read --urdf"),
])
def test_train_cli_rejects_bad_options(argv, message, capsys):
    try:
        code = train.main(argv + ["--quiet"])
    except SystemExit as exit:  # argparse errors
        code = exit.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_hexapod_contact_model_goes_into_the_task_config_by_name():
    from tasks import task_from_config
    from tasks.hexapod.contact import CONTACT_MODELS, DEFAULT_CONTACT
    args = train.parser().parse_args(["--task", "hexapod", "--hexapod-backend", "native", "--hexapod-contact", "dart"])
    config = train.task_config(args)
    assert config == {"name": "hexapod", "backend": "native", "contact": "dart"}
    task = task_from_config(config)
    try:
        assert task.config()["contact"] == "dart" and task.config()["simulator"]["contact"] == "dart"
        assert all(task.config()["simulator"][key] == value for key, value in CONTACT_MODELS["dart"].items())
    finally:
        task.close()
    default = train.task_config(train.parser().parse_args(["--task", "hexapod", "--hexapod-backend", "torch"]))
    assert default == {"name": "hexapod", "backend": "torch", "contact": DEFAULT_CONTACT} == \
        {"name": "hexapod", "backend": "torch", "contact": "dart-pivoting"}  # named in the config, never implied
    dart = train.task_config(train.parser().parse_args(["--task", "hexapod", "--hexapod-backend", "dart"]))
    assert dart == {"name": "hexapod", "backend": "dart"}  # DART has its own contact


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_a_hexapod_config_from_before_the_contact_option_keeps_meaning_coulomb(backend):
    from tasks import task_from_config
    from tasks.hexapod.contact import CONTACT_MODELS
    from tasks.hexapod.task import HexapodTask

    old = task_from_config({"name": "hexapod", "backend": backend, "workers": 1})
    # A run of the dart-pivoting protocol made before the option: its explicit settings stand.
    explicit = task_from_config({"name": "hexapod", "backend": backend, "workers": 1,
                                 **CONTACT_MODELS["dart-pivoting"]})
    new = HexapodTask(backend=backend, workers=1)
    try:
        settings = lambda task: {key: task.config()["simulator"][key] for key in CONTACT_MODELS["coulomb"]}  # noqa: E731
        assert old.contact == "coulomb" and settings(old) == CONTACT_MODELS["coulomb"]
        assert settings(explicit) == CONTACT_MODELS["dart-pivoting"]
        assert new.contact == "dart-pivoting" and settings(new) == CONTACT_MODELS["dart-pivoting"]
    finally:
        for task in (old, explicit, new):
            task.close()
    with pytest.raises(ValueError, match="unknown contact model 'bullet'"):
        HexapodTask(backend=backend, contact="bullet")
    with pytest.raises(ValueError, match="not contact settings"):
        from tasks.hexapod.contact import contact_settings
        contact_settings("coulomb", sweeps=3)


def test_a_config_names_the_contact_model_it_runs():
    from tasks.hexapod.contact import CONTACT_MODELS, describe_contact

    assert describe_contact({"backend": "native"}) == "coulomb"  # written before the option
    assert describe_contact({"backend": "native", **CONTACT_MODELS["dart-pivoting"]}) == "dart-pivoting"
    assert describe_contact({"backend": "torch", "contact": "dart"}) == "dart"
    assert describe_contact({"contact": "dart", "iterations": 30}) == "dart with iterations 30"
    assert describe_contact({"contact": "coulomb", "friction": 1.0, "iterations": 10}) == \
        "coulomb with friction 1.0, iterations 10"


def test_the_dart_backend_refuses_a_contact_model():
    from tasks.hexapod.task import HexapodTask
    with pytest.raises(ValueError, match="DART has its own"):
        HexapodTask(backend="dart", contact="coulomb")


def test_the_hexapod_backend_default_follows_the_device_and_the_compiler(monkeypatch, capsys):
    import tasks.hexapod.native_sim as native_sim

    def config(*flags):
        return train.task_config(train.parser().parse_args(["--task", "hexapod", *flags]))

    assert config()["backend"] == "native"  # a CPU where the C step builds
    assert config("--device", "cuda")["backend"] == "torch"
    assert config("--hexapod-compile")["backend"] == "torch"

    def no_compiler():
        raise RuntimeError("no C compiler ('cc' is not on PATH)")

    monkeypatch.setattr(native_sim, "library", no_compiler)
    assert config()["backend"] == "torch"
    said = capsys.readouterr().err.strip().splitlines()
    assert said[0].startswith("hexapod backend: native") and "on cuda" in said[1] and "--hexapod-compile" in said[2]
    assert "cannot be built here: no C compiler" in said[3]


def test_bad_settings():
    with pytest.raises(ValueError, match="unknown experiment settings"):
        make_config(budget=10)
    with pytest.raises(ValueError, match="replications"):
        make_config(replications=0)


def test_crashed_run_resumes_from_its_last_checkpoint(tmp_path):
    import time

    whole, _ = run(tmp_path, "whole", metrics_every=500)
    config = make_config(**{**SMALL, "metrics_every": 500})
    crashing = Experiment(config, RastriginTask(), tmp_path / "crash")
    evaluate = crashing.loop.evaluator.task.evaluate
    calls = {"n": 0}

    def flaky(x):  # the task dies during the generation that would reach 2700 evaluations
        calls["n"] += 1
        if crashing.loop.evaluations.item() >= 2650 and x.shape[0] == 50:
            raise RuntimeError("simulator crashed")
        return evaluate(x)

    crashing.loop.evaluator.task.evaluate = flaky
    with pytest.raises(RuntimeError, match="simulator crashed"):
        crashing.run(progress=False)
    time.sleep(1.1)  # event files are named by the second they were opened
    resumed = Experiment.resume(tmp_path / "crash", lambda task: RastriginTask())
    assert resumed.loop.evaluations.item() == 2000  # the last checkpoint, not the crash point
    resumed.run(progress=False)
    assert_same_run(whole, resumed)
    acc = events(tmp_path / "crash")
    logged = [(e.step, e.value) for e in acc.Scalars("coverage/median")]
    assert logged == [(e.step, e.value) for e in events(tmp_path / "whole").Scalars("coverage/median")]


# ------------------------------------------------------------------ settings, described once
# The settings as they were before dgtorch.settings described them: defaults, and the keys a
# resumed run must keep. Checkpoints written then must still resume.
LEGACY_DEFAULTS = {
    "task": {"name": "rastrigin"}, "algo": "deep-grid", "evals": 2_000_000, "seed": 0, "replications": 1,
    "device": "cpu", "batch_size": 100, "init_size": 200, "metrics_every": None, "checkpoint_every": None,
    "n_repeat": 50, "fitness_noise": None, "descriptor_noise": None, "mutation": "polynomial", "eta": 10.0,
    "sigma": 0.05, "depth": None, "mutation_rate": None, "selector": None, "images": True,
    "out_of_range": "reject",  # added after the first checkpoints: those resume at this default
    "uqd_reevals": 0, "sampling_size": None,  # added later still, the same way
}
LEGACY_TRAJECTORY_KEYS = {"task", "algo", "seed", "replications", "device", "batch_size", "init_size", "n_repeat",
                          "fitness_noise", "descriptor_noise", "mutation", "eta", "sigma", "depth",
                          "mutation_rate", "selector", "out_of_range", "uqd_reevals",
                          "sampling_size"}
# A valid value other than the default, for every setting.
CHANGED = {"task": {"name": "arm"}, "algo": "adaptive-drift", "evals": 5000, "seed": 1, "replications": 2,
           "device": "cpu:0", "batch_size": 51, "init_size": 101, "metrics_every": 700, "checkpoint_every": 900,
           "n_repeat": 5, "fitness_noise": 0.1, "descriptor_noise": 0.02, "mutation": "gaussian", "eta": 5.0,
           "sigma": 0.1, "depth": 10, "mutation_rate": 0.2, "selector": "uniform", "images": False,
           "out_of_range": "clip", "uqd_reevals": 16, "sampling_size": 300}


def test_settings_defaults_and_trajectory_keys_are_the_legacy_ones():
    from dgtorch.experiment import DEFAULTS, TRAJECTORY_KEYS
    from dgtorch.settings import Settings

    assert DEFAULTS == LEGACY_DEFAULTS
    assert make_config() == LEGACY_DEFAULTS and Settings().as_config() == LEGACY_DEFAULTS
    # the noise left to the task (None) is, on the paper's tasks, the figures older configs spell out
    paper = {**LEGACY_DEFAULTS, "fitness_noise": 0.05, "descriptor_noise": 0.01}
    assert Settings().for_task(RastriginTask()).as_config() == paper
    assert set(TRAJECTORY_KEYS) == LEGACY_TRAJECTORY_KEYS
    assert set(CHANGED) == set(DEFAULTS)
    # every setting that reaches the loop shapes the search
    from dgtorch.settings import LOOP_KEYS

    assert set(LOOP_KEYS) <= set(TRAJECTORY_KEYS)


def test_a_checkpoint_older_than_a_setting_resumes_at_its_default(tmp_path):
    experiment = Experiment(make_config(**{**SMALL, "evals": 200}), RastriginTask(), tmp_path / "old")
    experiment.loop.run(100)
    path = experiment.save()
    payload = torch.load(path, weights_only=True)
    del payload["state"]["config"]["out_of_range"]  # as written before the setting existed
    torch.save(payload, path)
    resumed = Experiment.resume(path, lambda task: RastriginTask(), overrides={"out_of_range": "reject"})
    assert resumed.config["out_of_range"] == "reject" and resumed.loop.evaluations.tolist() == [100]
    with pytest.raises(CheckpointError, match="out_of_range"):
        Experiment.resume(path, lambda task: RastriginTask(), overrides={"out_of_range": "clip"})


def test_every_setting_is_a_flag_of_train_with_its_default_in_the_help():
    from dgtorch.settings import DEFAULTS, SETTING_FIELDS, flag_name, settings_from_args

    cli = train.parser()
    flags = {flag: action for action in cli._actions for flag in action.option_strings}
    for name, meta in SETTING_FIELDS.items():
        action = flags[flag_name(name)]
        assert action.dest == name and action.default is None, name  # not given: keep the run's own
        assert meta.help in action.help, name
        if meta.default_help is None:
            assert f"(default: {format(DEFAULTS[name], meta.default_format)})" in action.help, name
    # every flag given reaches make_config as the setting of the same name
    argv = []
    for name, value in CHANGED.items():
        if name == "images":
            argv.append("--no-images")
        else:
            argv += [flag_name(name), value["name"] if name == "task" else str(value)]
    given = settings_from_args(cli.parse_args(argv))
    assert given == CHANGED
    assert make_config(**{**given, "task": {"name": "rastrigin"}}) == {**CHANGED, "task": {"name": "rastrigin"}}
    assert settings_from_args(cli.parse_args([])) == {}


@pytest.mark.parametrize("settings,message", [
    (dict(evals=0), "evals must be >= 1, got 0"),
    (dict(batch_size=-3), "batch_size must be >= 1"),
    (dict(n_repeat=0), "n_repeat must be >= 1"),
    (dict(metrics_every=0), "metrics_every must be >= 1 evaluations"),
    (dict(checkpoint_every=-1), "checkpoint_every must be >= 1 evaluations"),
    (dict(fitness_noise=-0.1), "fitness_noise must be a finite number >= 0"),
    (dict(descriptor_noise=float("inf")), "descriptor_noise must be a finite number >= 0"),
    (dict(task="rastrigin"), "task must be a dict with a 'name'"),
    (dict(algo="cma-me"), "unknown algorithm"),
    (dict(algo="map-elites", depth=4), "depth-1"),
    (dict(mutation="cauchy"), "mutation must be one of polynomial, gaussian"),
    (dict(selector="tournament"), "selector must be one of roulette, elite, uniform"),
])
def test_make_config_names_the_bad_setting(settings, message):
    with pytest.raises(ValueError, match=message):
        make_config(**settings)


def test_make_config_normalises_counts():
    config = make_config(evals=2e3, replications=2.0, metrics_every=500.0)
    assert (config["evals"], config["replications"], config["metrics_every"]) == (2000, 2, 500)
    assert all(type(config[k]) is int for k in ("evals", "replications", "metrics_every"))


@pytest.mark.parametrize("key", sorted(LEGACY_TRAJECTORY_KEYS))
def test_resume_refuses_any_change_of_a_trajectory_setting(tmp_path, key):
    from dgtorch.experiment import TRAJECTORY_KEYS

    assert key in TRAJECTORY_KEYS
    path = tmp_path / "ck" / "checkpoint.pt"
    if not path.exists():
        experiment = Experiment(make_config(**{**SMALL, "evals": 200}), RastriginTask(), tmp_path / "ck")
        experiment.loop.run(100)
        experiment.save()
    with pytest.raises(CheckpointError, match=f"made with {key}="):
        Experiment.resume(path, lambda task: RastriginTask(), overrides={key: CHANGED[key]})
    # the same value is no change
    same = Experiment.resume(path, lambda task: RastriginTask(), overrides={key: make_config(**SMALL)[key]})
    assert same.loop.evaluations.tolist() == [100]


def test_resume_takes_the_settings_that_do_not_shape_the_search(tmp_path):
    experiment = Experiment(make_config(**SMALL), RastriginTask(), tmp_path / "r")
    experiment.loop.run(100)
    experiment.save()
    free = {k: CHANGED[k] for k in CHANGED if k not in LEGACY_TRAJECTORY_KEYS}
    assert set(free) == {"evals", "metrics_every", "checkpoint_every", "images"}
    resumed = Experiment.resume(tmp_path / "r", lambda task: RastriginTask(), overrides=free)
    assert {k: resumed.config[k] for k in free} == free


def test_an_experiment_accepts_settings_or_their_config():
    from dgtorch.settings import Settings

    settings = Settings(**SMALL, algo="adaptive")
    a = Experiment(settings, RastriginTask(), "/nonexistent/a")
    b = Experiment(settings.as_config(), RastriginTask(), "/nonexistent/b")
    assert a.config == b.config == make_config(**SMALL, algo="adaptive", fitness_noise=0.05, descriptor_noise=0.01)
    with pytest.raises(ValueError, match="unknown experiment settings"):
        Experiment({**SMALL, "budget": 3}, RastriginTask(), "/nonexistent/c")


# ------------------------------------------------------------------------ one budget loop
@pytest.mark.parametrize("algo,replications", [("deep-grid", 2), ("adaptive-drift", 1), ("naive-3", 1)])
def test_an_experiment_runs_the_same_search_as_a_bare_loop(tmp_path, algo, replications):
    from dgtorch.settings import Settings

    selector = "uniform" if algo == "naive-3" else None  # a variant's selector override too
    settings = Settings(**SMALL, algo=algo, replications=replications, selector=selector)
    experiment = Experiment(settings, RastriginTask(), tmp_path / "e")
    summary = experiment.run(progress=False)
    bare = settings.build_loop(RastriginTask())
    assert bare.run(settings.evals) is True
    a, b = experiment.loop.state_dict(), bare.state_dict()
    for name, tensor in a["container"]["tensors"].items():
        assert identical(tensor, b["container"]["tensors"][name]), name
    assert torch.equal(a["generator"], b["generator"])
    assert a["evaluations"].tolist() == b["evaluations"].tolist() == summary["evaluations"]
    assert experiment.loop.generation == bare.generation == summary["generations"]
    # metrics drew from their own stream only
    assert not torch.equal(a["metrics_generator"], b["metrics_generator"])


def test_stop_after_evals_stops_the_one_loop_between_generations(tmp_path):
    experiment, _ = run(tmp_path, "full")
    part = Experiment(make_config(**SMALL), RastriginTask(), tmp_path / "part")
    summary = part.run(progress=False, stop_after_evals=1234)
    assert summary["status"] == "stopped"
    assert summary["evaluations"] == [1250]  # 100 + 23 generations of 50: the first count past 1234
    assert summary["generations"] == 24
    assert sorted(part.history) == [1000]


def test_a_stop_request_interrupts_after_the_generation_with_a_checkpoint(tmp_path, monkeypatch):
    import signal

    experiment = Experiment(make_config(**SMALL), RastriginTask(), tmp_path / "sig")
    step = experiment.loop.step

    def step_then_signal(active=None):
        step(active)
        if experiment.loop.evaluations.item() == 600:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C: handled, recorded, the loop stops

    monkeypatch.setattr(experiment.loop, "step", step_then_signal)
    previous = signal.getsignal(signal.SIGINT)
    summary = experiment.run(progress=False)
    assert summary["status"] == "interrupted" and summary["evaluations"] == [600]
    assert signal.getsignal(signal.SIGINT) is previous  # handlers restored
    assert load_checkpoint(tmp_path / "sig")["loop"]["evaluations"].tolist() == [600]
    resumed = Experiment.resume(tmp_path / "sig", lambda task: RastriginTask())
    assert resumed.run(progress=False)["status"] == "finished"
    whole, _ = run(tmp_path, "whole")
    assert_same_run(whole, resumed)
