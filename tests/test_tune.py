"""benchmarks/tune.py: its runs stay off every published grid, every run is one the env accepts,
trial 0 is each controller's shipped settings inside the search space, a trial's failure is
recorded, a study resumes after a kill, bad arguments are named."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env ids)
from fbmpc_gym import ENV_ID
from fbmpc_gym.envs.polishing_env import CONTROL_DT
from fbmpc_gym.agents.circle_start import CircleStartConfig
from fbmpc_gym.agents.estimation import EstimatorConfig
from fbmpc_gym.evaluation.experiments import EXPERIMENTS
from fbmpc_gym.evaluation.objective import TUNING_FAILED_RUN_COST
from fbmpc_gym.evaluation.studies import StudyConfig

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import touch_and_pushes  # noqa: E402
import tune  # noqa: E402

optuna = pytest.importorskip("optuna")


def _published_grids():
    """(tilts, seeds) of every published table: the study's default grid and every
    experiment's full and quick grid."""
    study = StudyConfig(out_dir="unused")
    tilts, seeds = set(study.tilts), set(study.seeds)
    for experiment in EXPERIMENTS.values():
        for grid in (experiment.grid, experiment.quick):
            if grid is not None:
                tilts |= set(grid.tilts)
                seeds |= set(grid.seeds)
    return tilts, seeds


def _published_pushes():
    """(body, start, duration, force) of every published push: the experiments' and the push
    grid of benchmarks/touch_and_pushes.py."""
    pushes = set()
    for experiment in EXPERIMENTS.values():
        for push in experiment.plant.get("disturbances", ()):
            pushes.add((push["body"], push["start"], push["duration"], tuple(push["force"])))
    for k in range(len(touch_and_pushes.PUSHES)):
        push, _, _ = touch_and_pushes.push_case(k)
        pushes.add((push.body, push.start, push.duration, push.force))
    return pushes


def _key(push):
    return push.body, push.start, push.duration, push.force


def test_tuning_runs_share_no_tilt_seed_or_push_with_anything_published():
    tilts, seeds = _published_grids()
    assert {0.0, 4.0, -4.0, 6.0, -6.0} <= tilts and set(range(10)) <= seeds  # the grids are read
    runs = tune.TUNING_RUNS
    assert not {r.tilt_deg for r in runs} & tilts
    assert not {r.seed for r in runs} & seeds
    # nor with the benchmarks' cases, the held-out validation and each other
    others = {s for _, s, _ in touch_and_pushes.EVENT_CASES + touch_and_pushes.STEADY_CASES}
    others |= {seed for *_, seed in touch_and_pushes.PUSHES}
    others |= {r.seed for r in tune.VALIDATION_RUNS}
    assert not {r.seed for r in runs} & others
    assert len({r.seed for r in runs}) == len(runs)
    published = _published_pushes()
    assert len(published) == 3 + len(touch_and_pushes.PUSHES)
    pushes = [_key(r.push) for r in runs + tune.VALIDATION_RUNS if r.push is not None]
    assert pushes and not set(pushes) & published and len(set(pushes)) == len(pushes)
    # validation: off the published grids too
    assert not {r.tilt_deg for r in tune.VALIDATION_RUNS} & tilts
    assert not {r.seed for r in tune.VALIDATION_RUNS} & seeds


def test_the_arm_validation_shares_nothing_with_the_ur3_tables_or_the_other_runs():
    tilts, seeds = _published_grids()
    arm_runs = tune.ARM_VALIDATION_RUNS
    assert {r.robot for r in arm_runs} == {"ur3"}
    assert sum(not r.pid for r in arm_runs) == 12 and len(arm_runs) == 16  # 12 actuation draws
    # the UR3's held-out tables (docs/results.md: seeds 110-112 and 120-137, tilts ±5 and ±3°)
    ur3_tables = set(range(110, 113)) | set(range(120, 138))
    others = {r.seed for r in tune.TUNING_RUNS + tune.VALIDATION_RUNS}
    assert not {r.seed for r in arm_runs} & (seeds | ur3_tables | others)
    assert not {r.tilt_deg for r in arm_runs} & (tilts | {5.0, 3.0, -3.0, -5.0})
    assert len({r.seed for r in arm_runs}) == len(arm_runs)
    others = {s for _, s, _ in touch_and_pushes.EVENT_CASES + touch_and_pushes.STEADY_CASES}
    others |= {seed for *_, seed in touch_and_pushes.PUSHES}
    assert not {r.seed for r in arm_runs} & others
    assert all(r.robot == "iiwa14" for r in tune.TUNING_RUNS + tune.VALIDATION_RUNS)


def test_a_tuning_run_names_its_arm_in_the_env_and_refuses_an_unknown_one():
    run = tune.ARM_VALIDATION_RUNS[0]
    assert run.env_kwargs()["robot"] == "ur3" and run.describe()["robot"] == "ur3"
    assert "robot" not in tune.TUNING_RUNS[0].env_kwargs()
    with pytest.raises(ValueError, match="robot must be one of"):
        tune.TuningRun("slow-circle", 1.5, 150, True, robot="ur4")
    env = gym.make(ENV_ID, state_variant="classical", torque_pid=run.pid, **run.env_kwargs())
    assert env.unwrapped.robot.name == "ur3"
    env.close()


def test_the_runs_cover_every_exercise_with_and_without_the_pid():
    runs = tune.TUNING_RUNS
    assert {(r.exercise, r.pid) for r in runs} == {(e, p) for e in tune.EXERCISES for p in (True, False)}
    assert sum(not r.pid for r in runs) >= 3  # the worst of several actuation draws
    assert any(r.push is not None for r in runs)
    assert not runs[0].pid and isinstance(runs[0].gain, tuple)  # the pruner sees a hard run first


def test_every_runs_env_takes_its_task_push_and_gain():
    for run in tune.TUNING_RUNS + tune.HELD_OUT_RUNS:
        env = gym.make(ENV_ID, state_variant="classical", torque_pid=run.pid, **run.env_kwargs())
        env.reset(seed=run.seed, options=run.options)
        base = env.unwrapped
        task = EXPERIMENTS[run.exercise].task
        for name, value in task.items():
            assert getattr(base.task, name) == value
        a = base.bias_a
        assert np.all((a >= 0.8) & (a <= 1.2))
        if run.gain is not None:
            np.testing.assert_array_equal(a, np.broadcast_to(run.gain, a.shape))
        assert tuple(base.disturbances) == (() if run.push is None else (run.push,))
        if run.push is not None:  # on the arm above the F/T sensor, inside the episode
            assert run.push.body in ("iiwa_link_4", "iiwa_link_7")
            assert run.push.start + run.push.duration + 1.0 <= run.duration
        env.close()


class _RecordingTrial(tune.FixedTrial):
    """Replays parameters and records each float's range."""

    def __init__(self, params):
        super().__init__(params)
        self.ranges = {}

    def suggest_float(self, name, low, high, log=False):
        self.ranges[name] = (low, high)
        return super().suggest_float(name, low, high, log)


@pytest.mark.parametrize("controller", list(tune.CONTROLLERS))
def test_trial_zero_is_the_shipped_settings_inside_the_search_space(controller):
    params = tune.default_parameters(controller)
    trial = _RecordingTrial(params)
    settings = tune.suggest(trial, controller)
    assert settings == tune.Settings.shipped(controller)
    assert set(trial.ranges) == {k for k, v in params.items() if not isinstance(v, (bool, str))}
    for name, (low, high) in trial.ranges.items():
        assert low <= params[name] <= high, name


def test_every_controller_searches_the_shared_stages():
    # the touch stage for all four; the observer and its jump detector for the MPCs
    full = {"touch_source": "touch", "touch_threshold_n": 2.0, "observe_disturbance": True,
            "jump_detector": True, "disturbance_cutoff_hz": 1.5, "disturbance_jump_gate": 0.2,
            "filter_extra": True, "extra_cutoff_hz": 80.0}
    for controller in tune.CONTROLLERS:
        params = {**tune.default_parameters(controller), **full}
        if controller in tune.MPCS:  # what ships may have them on
            params.update(stick_split=False, circle_start=False)
        settings = tune.settings_of(controller, params)
        kind = "force" if tune.touch_signal(controller) == "force" else "signature"
        assert getattr(settings.touch, f"{kind}_threshold_n") == 2.0
        assert getattr(settings.touch, f"{kind}_release_n") < 2.0
        if controller in tune.MPCS:
            assert settings.estimator.disturbance_cutoff_hz == 1.5
            assert settings.estimator.disturbance_jump_gate == 0.2
            assert settings.estimator.disturbance_stick_speed is None
            assert settings.circle_reference.profile == "step"
            stick = tune.settings_of(controller, {**params, "stick_split": True,
                                                  "disturbance_stick_speed": 0.01, "stick_mode": "decay",
                                                  "circle_start": True, "circle_start_duration": 0.25})
            assert (stick.estimator.disturbance_stick_speed, stick.estimator.disturbance_stick_mode) == (
                0.01, "decay")
            assert (stick.circle_reference.profile, stick.circle_reference.duration) == ("smooth", 0.25)
            assert "disturbance_stick_speed=0.01" in stick.changes() and "duration=0.25" in stick.changes()
        else:
            assert settings.circle_reference is None
        scheduled = tune.settings_of(controller, {**params, "touch_source": "schedule"})
        assert scheduled.touch.source == "schedule"


@pytest.mark.parametrize("controller", list(tune.CONTROLLERS))
def test_a_trial_recorded_before_round_two_replays_as_it_ran(controller):
    # round 1's parameters have no stick split or circle-start choice: both off, as then
    params = {k: v for k, v in tune.default_parameters(controller).items()
              if k not in tune.ADDED_CHOICES}
    shipped = tune.Settings.shipped(controller)
    if shipped.estimator is not None:  # what ships may have the stick split or the prefilter on
        off = EstimatorConfig()
        shipped = dataclasses.replace(shipped, estimator=dataclasses.replace(
            shipped.estimator, disturbance_stick_speed=off.disturbance_stick_speed,
            disturbance_stick_mode=off.disturbance_stick_mode), circle_reference=CircleStartConfig())
    assert tune.settings_of(controller, params) == shipped
    with pytest.raises(KeyError):
        tune.settings_of(controller, {k: v for k, v in params.items() if k != "touch_source"})


def _short_runs():
    return (tune.TuningRun("slow-circle", 5.0, 400, False, duration=3.1),
            tune.TuningRun("force-tracking", 1.0, 403, True, duration=3.1))


def test_a_short_study_records_each_trial_and_resumes_after_a_kill(tmp_path):
    result = tune.tune("impedance", 2, 0, tmp_path, runs=_short_runs()[1:], log=lambda _: None)
    assert result["finished"] == 2 and result["default_objective"] is not None
    directory = tmp_path / "impedance"
    lines = [json.loads(line) for line in (directory / "trials.jsonl").read_text().splitlines()]
    assert [r["trial"] for r in lines] == [0, 1]
    assert lines[0]["params"] == tune.default_parameters("impedance")
    assert all(math.isfinite(r["objective"]) and len(r["runs"]) == 1 for r in lines)
    assert lines[0]["runs"][0]["exercise"] == "force-tracking"
    assert lines[0]["runs"][0]["env_steps"] == round(3.1 / CONTROL_DT)  # each run's steps
    assert len((directory / "trials.csv").read_text().splitlines()) == 3
    # a kill in the middle of a trial leaves it running in the storage
    study = tune.load_study(tmp_path, "impedance")
    killed = study.ask()
    tune.suggest(killed, "impedance")
    params = dict(killed.params)
    del study
    # and a kill cut the journal's last line short
    text = (directory / "trials.jsonl").read_text().splitlines()
    (directory / "trials.jsonl").write_text(text[0] + "\n" + text[1][:25])
    result = tune.tune("impedance", 3, 0, tmp_path, runs=_short_runs()[1:], log=lambda _: None)
    assert result["finished"] == 3
    study = tune.load_study(tmp_path, "impedance")
    assert study.trials[killed.number].state.name == "FAIL"
    rerun = [t for t in study.trials if t.number > killed.number]
    assert len(rerun) == 1 and rerun[0].params == params and rerun[0].state.name == "COMPLETE"
    assert rerun[0].user_attrs[tune.RERUN_OF] == killed.number
    lines = [json.loads(line) for line in (directory / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["trial"] for r in lines) == [0, 1, rerun[0].number]
    # nothing left to do: the same command again runs no trial
    assert tune.tune("impedance", 3, 0, tmp_path, runs=_short_runs()[1:],
                     log=lambda _: None)["finished"] == 3
    assert len(tune.load_study(tmp_path, "impedance").trials) == len(study.trials)


@pytest.mark.slow
def test_a_study_killed_by_a_signal_resumes(tmp_path):
    # a real SIGKILL of the tuning process, wherever it lands (in a trial or between two)
    import signal
    import subprocess
    import time

    script = (f"import sys; sys.path.insert(0, {str(pathlib.Path(tune.__file__).parent)!r}); "
              "import pathlib, tune; "
              "runs = (tune.TuningRun('force-tracking', 1.0, 403, True, duration=3.1),); "
              f"tune.tune('impedance', 20, 0, pathlib.Path({str(tmp_path)!r}), runs=runs)")
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL)
    journal = tmp_path / "impedance" / "trials.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (
            not journal.exists() or len(journal.read_text().splitlines()) < 2):
        time.sleep(0.2)
    time.sleep(0.7)  # into the next trial's episode
    process.send_signal(signal.SIGKILL)
    process.wait()
    before = len(journal.read_text().splitlines())
    assert before >= 2
    runs = (tune.TuningRun("force-tracking", 1.0, 403, True, duration=3.1),)
    result = tune.tune("impedance", before + 1, 0, tmp_path, runs=runs, log=lambda _: None)
    assert result["finished"] == before + 1 and result["shipped_trial"] == 0
    study = tune.load_study(tmp_path, "impedance")
    assert not [t for t in study.trials if t.state.name in ("RUNNING", "WAITING")]
    assert len(journal.read_text().splitlines()) >= before + 1


def test_a_killed_trial_zero_is_run_again_as_the_shipped_settings(tmp_path):
    directory = tmp_path / "impedance"
    directory.mkdir()
    study = optuna.create_study(study_name="fbmpc-impedance", storage=tune.storage_url(directory))
    study.enqueue_trial(tune.default_parameters("impedance"), user_attrs={tune.SHIPPED: True})
    tune.suggest(study.ask(), "impedance")  # trial 0 starts, and the process is killed
    result = tune.tune("impedance", 1, 0, tmp_path, runs=_short_runs()[:1], log=lambda _: None)
    assert result["finished"] == 1 and result["shipped_trial"] == 1
    assert result["default_objective"] == result["best_objective"]
    assert result["best_params"] == tune.default_parameters("impedance")


def test_parameters_that_end_the_process_twice_fail_for_good(tmp_path):
    directory = tmp_path / "impedance"
    directory.mkdir()
    study = optuna.create_study(study_name="fbmpc-impedance", storage=tune.storage_url(directory))
    study.enqueue_trial(tune.default_parameters("impedance"), user_attrs={tune.SHIPPED: True})
    tune.suggest(study.ask(), "impedance")  # trial 0 dies with its process
    assert tune._requeue_interrupted(study) == 1
    tune.suggest(study.ask(), "impedance")  # and its re-run, trial 1, too
    assert tune._requeue_interrupted(study) == 0
    trial = study.trials[1]
    assert trial.state.name == "FAIL" and "ended twice" in trial.user_attrs["error"]
    assert [t.number for t in tune._finished(study)] == [1]


def test_a_failing_run_is_recorded_not_raised(tmp_path, monkeypatch):
    def explode(self, env):
        raise FloatingPointError("overflow in the plan")

    monkeypatch.setattr(tune.Settings, "build", explode)
    result = tune.tune("impedance", 1, 0, tmp_path, runs=_short_runs()[:1], log=lambda _: None)
    assert result["complete"] == 1
    line = json.loads((tmp_path / "impedance" / "trials.jsonl").read_text())
    run = line["runs"][0]
    assert run["status"] == "failed" and run["share"] == TUNING_FAILED_RUN_COST
    assert run["reason"] == "FloatingPointError: overflow in the plan"
    assert run["env_steps"] == 0  # no episode ran
    assert line["failed"] == 1 and line["objective"] > TUNING_FAILED_RUN_COST


def test_a_trial_that_raises_is_recorded_and_counted(tmp_path, monkeypatch):
    def broken(trial, controller):
        raise ValueError("touch_threshold_n out of range")

    monkeypatch.setattr(tune, "suggest", broken)
    result = tune.tune("impedance", 2, 0, tmp_path, runs=_short_runs()[:1], log=lambda _: None)
    assert result["finished"] == 2 and result["complete"] == 0
    lines = [json.loads(x) for x in (tmp_path / "impedance" / "trials.jsonl").read_text().splitlines()]
    assert [r["state"] for r in lines] == ["fail", "fail"]
    assert "touch_threshold_n out of range" in lines[0]["fail_reason"]


def test_validate_keeps_each_candidates_runs_with_their_steps(tmp_path, monkeypatch):
    tune.tune("impedance", 2, 0, tmp_path, runs=_short_runs()[1:], log=lambda _: None)
    monkeypatch.setattr(tune, "HELD_OUT_RUNS", _short_runs()[1:])
    tune.validate(tmp_path, ["impedance"], candidates=1, log=lambda _: None)
    directory = tmp_path / "impedance"
    lines = [json.loads(x) for x in (directory / "validation.jsonl").read_text().splitlines()]
    rows = (directory / "validation.csv").read_text().splitlines()
    assert [r["trial"] for r in lines] == [0, 1] and len(rows) == 3
    assert all(len(r["runs"]) == 1 and r["runs"][0]["env_steps"] == round(3.1 / CONTROL_DT)
               for r in lines)
    assert [float(row.split(",")[2]) for row in rows[1:]] == [r["validation_objective"]
                                                               for r in lines]
    # run again: the journal holds this validation's runs, as the CSV does, not both
    tune.validate(tmp_path, ["impedance"], candidates=1, log=lambda _: None)
    assert len((directory / "validation.jsonl").read_text().splitlines()) == 2


def test_a_second_process_on_the_same_study_is_refused(tmp_path):
    directory = tmp_path / "force"
    directory.mkdir()
    with tune._locked(directory):
        with pytest.raises(RuntimeError, match="another process is tuning in"):
            tune.tune("force", 1, 0, tmp_path, runs=_short_runs(), log=lambda _: None)


@pytest.mark.parametrize("controller", [
    pytest.param("classical", marks=pytest.mark.slow), pytest.param("torque", marks=pytest.mark.slow),
    "force"])
def test_one_mpc_trial_on_a_short_run(tmp_path, controller):
    result = tune.tune(controller, 1, 0, tmp_path, runs=_short_runs()[1:], log=lambda _: None)
    assert result["complete"] == 1 and result["best_trial"] == 0
    line = json.loads((tmp_path / controller / "trials.jsonl").read_text())
    assert line["runs"][0]["status"] == "ok" and line["runs"][0]["converged_pct"] > 50


@pytest.mark.parametrize("kwargs, message", [
    ({"exercise": "circle"}, "exercise must be one of"),
    ({"duration": 2.0}, r"duration must lie in \(3, 10\] s, got 2.0"),
    ({"duration": 12.0}, r"duration must lie in \(3, 10\] s, got 12.0"),
    ({"push": (1.0, 2.0)}, "push must be a Push or None"),
    ({"tilt_deg": 20.0}, r"tilt_deg must .*\[-15, 15\] deg"),
    ({"seed": -1}, "seed must be an int >= 0, got -1"),
])
def test_a_bad_run_is_named(kwargs, message):
    fields = {"exercise": "slow-circle", "tilt_deg": 1.0, "seed": 400, "pid": True, **kwargs}
    with pytest.raises((ValueError, TypeError), match=message):
        tune.TuningRun(**fields)


@pytest.mark.parametrize("argv, message", [
    (["--trials", "0"], "--trials must be >= 1, got 0"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--controllers", "lqr"], "--controllers: unknown ['lqr']"),
    (["--scan", "translation_circle_rampp=0,0.1", "--controllers", "force"],
     "unknown field 'translation_circle_rampp'"),
    (["--scan", "disturbance_cutoff_hz=one,2", "--controllers", "force"],
     "values must be numbers or none"),
    (["--scan", "disturbance_cutoff_hz=", "--controllers", "force"], "needs FIELD=V1,V2"),
    (["--validate", "/nonexistent/tune", "--controllers", "force"], "no study of 'force'"),
])
def test_bad_arguments_are_named(capsys, argv, message):
    with pytest.raises(SystemExit):
        tune.main(argv)
    assert message in capsys.readouterr().err


def test_each_process_adds_its_controller_to_the_summary(monkeypatch, tmp_path):
    # one process per controller: each writes its own summary, and the merged one holds all
    def fake_tune(controller, trials, seed, out, **_):
        return {"controller": controller, "finished": trials, "complete": trials, "pruned": 0,
                "default_objective": 2.0, "best_objective": 1.0, "best_trial": 3}

    monkeypatch.setattr(tune, "tune", fake_tune)
    for controller in ("force", "impedance"):
        (tmp_path / controller).mkdir()
        tune.main(["--controllers", controller, "--trials", "4", "--out", str(tmp_path)])
    merged = json.loads((tmp_path / "summary.json").read_text())
    assert [r["controller"] for r in merged] == ["force", "impedance"]
    assert json.loads((tmp_path / "force" / "summary.json").read_text())["finished"] == 4


def test_scan_sets_a_weight_an_estimator_or_a_touch_field(monkeypatch, tmp_path):
    # the scan scores each value on the held-out runs: here a stand-in scorer records what
    # it was given, so the test checks the plumbing, not 26 full episodes
    seen = []

    def fake_score(self, settings, report=None, records=None):
        seen.append((settings.weights.translation_circle_ramp,
                     settings.estimator.disturbance_cutoff_hz, settings.touch.force_threshold_n))
        return 3.5, [{"status": "ok", "share": 3.5, "force_mae_n": 1.0}]

    monkeypatch.setattr(tune.Runner, "score", fake_score)
    tune.main(["--scan", "disturbance_cutoff_hz=none,2", "--controllers", "force",
               "--out", str(tmp_path)])
    tune.main(["--scan", "translation_circle_ramp=0.25", "--controllers", "force",
               "--out", str(tmp_path)])
    tune.main(["--scan", "force_threshold_n=2", "--controllers", "force", "--out", str(tmp_path)])
    shipped = tune.Settings.shipped("force")
    ramp, cutoff = shipped.weights.translation_circle_ramp, shipped.estimator.disturbance_cutoff_hz
    threshold = shipped.touch.force_threshold_n
    assert seen == [(ramp, None, threshold), (ramp, 2.0, threshold), (0.25, cutoff, threshold),
                    (ramp, cutoff, 2.0)]
    rows = (tmp_path / "scan_disturbance_cutoff_hz.csv").read_text().splitlines()
    assert rows[0].startswith("controller,disturbance_cutoff_hz,objective") and len(rows) == 3
    # the MPCs' circle-start prefilter: none is the step, a number its smooth start's T
    circles = []
    monkeypatch.setattr(tune.Runner, "score", lambda self, settings, report=None, records=None: (
        circles.append(settings.circle_reference) or 3.5, [{"status": "ok", "share": 3.5}]))
    tune.main(["--scan", "circle_start_duration=none,0.2", "--controllers", "classical,force",
               "--out", str(tmp_path)])
    assert [(c.profile, c.duration) for c in circles] == [("step", 0.2), ("smooth", 0.2)] * 2
    assert "circle_start_duration" not in tune.scan_fields("impedance")


def test_scan_scores_the_held_out_runs_or_on_request_the_tuning_runs(monkeypatch, tmp_path):
    scored = []
    monkeypatch.setattr(tune.Runner, "score", lambda self, settings, report=None, records=None: (
        scored.append(self.runs) or 3.5, [{"status": "ok", "share": 3.5}]))
    tune.main(["--scan", "circle_start_duration=0.1", "--controllers", "force",
               "--out", str(tmp_path)])
    tune.main(["--scan", "circle_start_duration=0.1", "--controllers", "force",
               "--scan-runs", "tuning", "--out", str(tmp_path)])
    assert scored == [tune.HELD_OUT_RUNS, tune.TUNING_RUNS]
    assert (tmp_path / "scan_circle_start_duration.csv").exists()
    assert (tmp_path / "scan_circle_start_duration_tuning.csv").exists()
    kept = json.loads((tmp_path / "scan_circle_start_duration_tuning.jsonl").read_text())
    assert kept["circle_start_duration"] == 0.1 and kept["runs"] == [{"status": "ok", "share": 3.5}]
    tune.main(["--scan", "circle_start_duration=0.1,0.2", "--controllers", "force",
               "--scan-runs", "tuning", "--out", str(tmp_path)])  # again: this scan's runs only
    lines = (tmp_path / "scan_circle_start_duration_tuning.jsonl").read_text().splitlines()
    assert [json.loads(x)["circle_start_duration"] for x in lines] == [0.1, 0.2]
    with pytest.raises(SystemExit):
        tune.main(["--scan", "circle_start_duration=0.1", "--scan-runs", "tilts"])
    with pytest.raises(SystemExit):  # alone it would start a tuning
        tune.main(["--scan-runs", "tuning", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="runs must be one of"):
        tune.scan("circle_start_duration", [0.1], ["force"], tmp_path, runs="tilts")


def test_the_sample_cost_counts_a_tuning_trial_as_the_tuning_runs_are():
    from fbmpc_gym.evaluation import sample_cost  # noqa: PLC0415

    assert sample_cost._V1_TUNING_RUNS == len(tune.TUNING_RUNS)
    assert sample_cost._V1_TUNING_TRIAL_STEPS == sum(round(r.duration / CONTROL_DT)
                                                     for r in tune.TUNING_RUNS)
    assert all(r.duration == 10.0 for r in tune.HELD_OUT_RUNS)  # 5,000 steps each
    assert sample_cost._VALIDATION_RUNS == len(tune.VALIDATION_RUNS)
    assert sample_cost._HELD_OUT_RUNS == len(tune.HELD_OUT_RUNS)
