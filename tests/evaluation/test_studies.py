"""Studies: config validation, the CLI mini-study, resume, failing policies, the pool."""

import dataclasses
import json
from pathlib import Path

import pytest

from fbmpc_gym import cli
from fbmpc_gym.evaluation.registry import ControllerSpec, resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fakes import FailingPolicy, FakePolishingEnv, ZeroTorquePolicy

SHORT = 1600  # steps: 3.2 s, so 101 circle-phase samples


def failing_factory(env):
    return FailingPolicy(env, fail_at_step=20, mode="raise")


def broken_factory(env):
    raise RuntimeError("cannot build this controller")


def fake_env_factory(spec, pid, config):
    return FakePolishingEnv(state_variant=spec.state_variant, force_offset=2.0 if pid else 5.0)


def test_config_validation_names_parameter_and_allowed_values():
    with pytest.raises(ValueError, match="--pid must be one of on, off, both"):
        StudyConfig.parse_pid("maybe")
    with pytest.raises(ValueError, match=r"^--tilts must lie in \[-15, 15\] deg, got 20.0$"):
        StudyConfig.parse_tilts("6,20")
    with pytest.raises(ValueError, match="--tilts"):
        StudyConfig.parse_tilts("six")
    assert StudyConfig.parse_tilts("6,4,-2") == (6.0, 4.0, -2.0)
    assert StudyConfig.parse_seeds("3") == (0, 1, 2)
    assert StudyConfig.parse_seeds("0,3,7") == (0, 3, 7)
    assert StudyConfig.parse_seeds("5-5") == (5,)
    with pytest.raises(ValueError, match="--seeds"):
        StudyConfig.parse_seeds("-1,2")
    with pytest.raises(ValueError, match="preset must be one of"):
        StudyConfig(out_dir="x", preset="fancy")
    with pytest.raises(ValueError, match="tilts"):
        StudyConfig(out_dir="x", tilts=(30.0,))
    with pytest.raises(ValueError, match="workers"):
        StudyConfig(out_dir="x", workers=0)
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        resolve_controller("nope")
    # The sac/td3/ppo prefixes are registered: a path without a run is rejected.
    with pytest.raises(ValueError, match="training run directory"):
        resolve_controller("sac:model.zip")
    assert StudyConfig(out_dir="x").n_runs == 3 * 2 * 7 * 10


def test_cli_rejects_bad_arguments(capsys):
    assert cli.main(["study", "--pid", "maybe", "--out", "unused"]) == 2
    assert "on, off, both" in capsys.readouterr().err
    assert cli.main(["study", "--tilts", "16", "--out", "unused"]) == 2
    assert "[-15, 15]" in capsys.readouterr().err
    assert cli.main(["episode", "--tilt", "20", "--out", "unused"]) == 2
    assert capsys.readouterr().err.strip() == "fbmpc episode: error: --tilt must lie in [-15, 15] deg, got 20.0"
    assert cli.main(["episode", "--preset", "fancy", "--out", "unused"]) == 2
    assert "--preset must be one of ('paper', 'reference'), got 'fancy'" in capsys.readouterr().err
    assert cli.main(["study", "--tilts", "nan", "--out", "unused"]) == 2
    assert "--tilts must lie in [-15, 15] deg, got nan" in capsys.readouterr().err


def test_cli_mini_study_writes_every_file_and_resumes(tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["study", "--controllers", "hold", "--pid", "both", "--tilts", "4", "--seeds", "1",
            "--workers", "1", "--out", str(out), "--max-steps", str(SHORT), "--run-figures",
            "--no-progress"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "new runs: 2, skipped (already saved): 0, failed: 0" in text
    assert "Table II" in text and "Table III" in text and "Table IV" in text
    stems = ["hold_pid-off_tilt+4.0_seed000", "hold_pid-on_tilt+4.0_seed000"]
    expected = [f"runs/{s}.{ext}" for s in stems for ext in ("json", "npz")]
    expected += [f"figures/runs/{s}.png" for s in stems]
    expected += ["table.md", "table.csv", "table.json", "runs.csv", "study.json",
                 "figures/bars.png", "figures/vs_tilt.png", "figures/traces_pid-on.png",
                 "figures/traces_pid-off.png"]
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    record = json.loads((out / "runs" / f"{stems[1]}.json").read_text())
    assert record["status"] == "ok" and record["metrics"]["n_samples"] == 101
    assert record["options"] == {"tilt_deg": 4.0} and record["seed"] == 0
    # the run's thread CPU time and preemptions beside its wall time, in the record and runs.csv
    assert 0 < record["cpu_time_s"] <= record["wall_time_s"] + 0.01
    assert isinstance(record["involuntary_context_switches"], int)
    assert record["involuntary_context_switches"] >= 0
    header = (out / "runs.csv").read_text().splitlines()[0].split(",")
    assert {"wall_time_s", "cpu_time_s", "involuntary_context_switches"} <= set(header)
    table = json.loads((out / "table.json").read_text())
    assert {g["pid"] for g in table["groups"]} == {True, False}

    mtimes = {p: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    assert cli.main(argv) == 0
    assert "new runs: 0, skipped (already saved): 2" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == mtimes

    assert cli.main(["table", str(out)]) == 0  # re-aggregates, runs nothing
    assert "Table IV" in capsys.readouterr().out

    # A different episode length in the same directory is refused, not mixed in.
    assert cli.main(argv[:-4] + ["--max-steps", "1700", "--no-progress"]) == 2
    assert "another study" in capsys.readouterr().err


def test_failing_policy_is_recorded_and_the_study_goes_on(tmp_path):
    config = StudyConfig(out_dir=str(tmp_path), controllers=("failing", "broken", "hold"),
                         pid=(True,), tilts=(0.0,), seeds=(0, 1), max_steps=SHORT)
    specs = {"failing": ControllerSpec("failing", "classical", failing_factory),
             "broken": ControllerSpec("broken", "classical", broken_factory)}
    outcome = run_study(config, specs=specs, progress=False)
    assert (outcome.n_new, outcome.n_failed) == (6, 4)
    by = {(r["controller"], r["seed"]): r for r in outcome.records}
    assert "policy raised RuntimeError: deliberate failure at step 20" in by["failing", 0]["reason"]
    assert "controller construction failed: RuntimeError" in by["broken", 1]["reason"]
    assert by["hold", 0]["status"] == by["hold", 1]["status"] == "ok"
    # a controller that was never built ran no episode: no CPU time to report
    assert by["broken", 0]["cpu_time_s"] is None and by["failing", 0]["cpu_time_s"] > 0
    assert outcome.table.group("failing", True).n_failed == 2
    assert outcome.table.group("hold", True).n_ok == 2
    md = (tmp_path / "table.md").read_text()
    assert "failed (left out): 4" in md and "deliberate failure" in md
    # Resuming skips failed runs too, unless asked to retry them.
    again = run_study(config, specs=specs, progress=False)
    assert again.n_new == 0 and again.n_skipped == 6
    retry = run_study(StudyConfig(**{**config.__dict__, "retry_failed": True}), specs=specs, progress=False)
    assert retry.n_new == 4


def test_custom_env_factory_and_seeds_reach_reset(tmp_path):
    config = StudyConfig(out_dir=str(tmp_path), controllers=("zero",), pid=(False, True),
                         tilts=(2.0, -2.0), seeds=(3, 7))
    from fakes import ZeroTorquePolicy

    specs = {"zero": ControllerSpec("zero", "force", ZeroTorquePolicy)}
    outcome = run_study(config, specs=specs, env_factory=fake_env_factory, progress=False)
    assert outcome.n_new == 8 and outcome.n_failed == 0
    # Same seed -> same bias b -> same E_τ across tilts and PID settings.
    e_tau = {}
    for r in outcome.records:
        e_tau.setdefault(r["seed"], set()).add(round(r["metrics"]["torque_mae_nm"], 12))
        assert r["options"] == {"tilt_deg": r["tilt_deg"]}
    assert all(len(v) == 1 for v in e_tau.values()) and e_tau[3] != e_tau[7]
    deltas = {d.metric: d for d in outcome.table.deltas}
    assert deltas["torque_mae_nm"].mean == pytest.approx(0.0, abs=1e-12)
    assert deltas["force_mae_n"].n_pairs == 4


def test_process_pool_study(tmp_path):
    config = StudyConfig(out_dir=str(tmp_path), controllers=("hold",), pid=(False,),
                         tilts=(4.0, -4.0), seeds=(0,), workers=2, max_steps=SHORT)
    outcome = run_study(config, progress=False)
    assert outcome.n_new == 2 and outcome.n_failed == 0
    for r in outcome.records:  # measured in the worker process
        assert 0 < r["cpu_time_s"] <= r["wall_time_s"] + 0.01
    assert sorted(p.name for p in Path(tmp_path, "runs").glob("*.json")) == [
        "hold_pid-off_tilt+4.0_seed000.json", "hold_pid-off_tilt-4.0_seed000.json"]


def test_ctrl_c_stops_a_pool_study_keeps_complete_runs_and_a_rerun_resumes(tmp_path, capsys, ctrl_c):
    out = tmp_path / "study"
    argv = ["study", "--controllers", "hold", "--pid", "on", "--tilts", "4,-4", "--seeds", "20",
            "--workers", "2", "--max-steps", str(SHORT), "--no-progress", "--out", str(out)]
    code, stderr, left = ctrl_c(argv, ready=lambda: len(list(out.glob("runs/*.json"))) >= 2,
                                cwd=tmp_path)
    assert code == 130, stderr[-2000:]
    assert left == []  # the workers do not go on with the queued runs
    saved = sorted(out.glob("runs/*.json"))
    assert 2 <= len(saved) < 40
    for path in saved:  # every saved run is complete: its record and its series
        assert json.loads(path.read_text())["status"] == "ok" and path.with_suffix(".npz").is_file()
    assert cli.main(argv) == 0
    assert f"new runs: {40 - len(saved)}, skipped (already saved): {len(saved)}, failed: 0" in \
        capsys.readouterr().out
    # a write cut off by the Ctrl-C left at most a hidden temporary file, which the re-run's
    # save of that run replaced
    assert not list(out.glob("runs/.*.tmp"))


# --------------------------------------------------------------------------- one study per directory
@pytest.fixture()
def no_figures(monkeypatch):
    """The study figures off (they take most of a tiny study's time)."""
    from fbmpc_gym.evaluation import plots

    monkeypatch.setattr(plots, "save_study_figures", lambda *args, **kwargs: [])


def _zero_study(out, **changes):
    from fakes import ZeroTorquePolicy

    fields = dict(out_dir=str(out), controllers=("zero",), pid=(True,), tilts=(0.0,), seeds=(0,),
                  max_steps=5)
    config = StudyConfig(**{**fields, **changes})
    return run_study(config, specs={"zero": ControllerSpec("zero", "classical", ZeroTorquePolicy)},
                     env_factory=lambda spec, pid, cfg: FakePolishingEnv(state_variant=spec.state_variant),
                     progress=False, title=f"preset {config.preset}")


def _snapshot(directory):
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(directory.rglob("*")) if p.is_file()}


_OTHER_STUDIES = ({"preset": "reference"}, {"contact": "mujoco_soft"}, {"max_steps": 6})


def test_refused_study_leaves_its_directory_untouched(tmp_path, no_figures):
    """The refusal comes before study.json is written: `fbmpc table` keeps the right title."""
    _zero_study(tmp_path)
    before = _snapshot(tmp_path)
    for change in _OTHER_STUDIES:
        with pytest.raises(ValueError, match="of another study"):
            _zero_study(tmp_path, **change)
        assert _snapshot(tmp_path) == before, change
    assert json.loads((tmp_path / "study.json").read_text())["preset"] == "paper"


def test_study_with_a_disjoint_grid_and_another_plant_is_refused(tmp_path, no_figures):
    """Other tilts (no saved run in the new grid) and another plant, preset or episode
    length: refused, not mixed into the aggregate under the last title."""
    _zero_study(tmp_path)
    for change in _OTHER_STUDIES:
        with pytest.raises(ValueError, match=r"holds run zero_pid-on_tilt\+0\.0_seed000 of another study"):
            _zero_study(tmp_path, tilts=(2.0,), **change)
    assert sorted(p.name for p in (tmp_path / "runs").glob("*.json")) == ["zero_pid-on_tilt+0.0_seed000.json"]


def test_study_json_of_another_study_is_refused_without_runs(tmp_path, no_figures):
    _zero_study(tmp_path)
    for path in (tmp_path / "runs").iterdir():
        path.unlink()
    with pytest.raises(ValueError, match="holds study.json of another study"):
        _zero_study(tmp_path, preset="reference")


def test_explicit_default_contact_resumes_a_study_without_one(tmp_path, no_figures):
    _zero_study(tmp_path)
    again = _zero_study(tmp_path, contact="viscoelastic")
    assert again.n_new == 0 and again.n_skipped == 1


def test_short_episodes_are_counted_as_the_table_counts_them(tmp_path, capsys, no_figures):
    """--max-steps 50 (0.1 s) leaves every run ok but without metrics: the summary line,
    runs.csv and the table agree that none is aggregated, and a warning says why up front."""
    out = tmp_path / "short"
    assert cli.main(["study", "--controllers", "hold", "--pid", "on", "--tilts", "0", "--seeds", "1",
                     "--max-steps", "50", "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert ("fbmpc study: warning: --max-steps 50 ends each episode at 0.1 s, before the metrics' "
            "window (t >= 3 s, --max-steps >= 1500): no run will have metrics") in captured.err
    assert ("new runs: 1, skipped (already saved): 0, failed: 1 (1 of them ok but without "
            "metrics: the episode ended before the circle phase)") in captured.out
    assert "Runs aggregated: 0; failed (left out): 1." in captured.out
    rows = (out / "runs.csv").read_text().splitlines()
    assert ",ok,no metrics (episode ended before the circle phase)," in rows[1]
    assert json.loads((out / "last_invocation.json").read_text())["failed_runs"] == 1


def _saved_run(out, controller, pid, e_l):
    """A finished run of ``controller`` saved in the study directory ``out``, as a study of the
    default configuration saves it (no episode run)."""
    from fbmpc_gym.evaluation.store import RunKey, write_json  # noqa: PLC0415

    config = StudyConfig(out_dir=str(out), controllers=(controller,))
    key = RunKey(controller, pid, 0.0, 0)
    metrics = dict(position_mae_mm=2.0, force_mae_n=e_l, force_max_n=60.0, break_pct=0.0,
                   torque_mae_nm=1.0)
    write_json(key.record_path(out), {**key.as_dict(), "status": "ok", "reason": None,
                                      "metrics": metrics, "env_id": config.env_id,
                                      "study": config.fingerprint()})


def test_a_finished_study_made_again_gets_the_sample_cost_row(tmp_path, capsys, no_figures):
    """Saved runs (of before the row existed) and `fbmpc study` on their directory: no run,
    the tables written again with the row; `fbmpc table` writes it too, from the names."""
    pytest.importorskip("yaml")
    for controller in ("force", "ppo:pretrained/v0/ppo_force"):
        for pid, e_l in ((False, 9.0), (True, 3.0)):
            _saved_run(tmp_path, controller, pid, e_l)
    config = StudyConfig(out_dir=str(tmp_path), controllers=("force", "ppo:pretrained/v0/ppo_force"),
                         tilts=(0.0,), seeds=(0,))
    outcome = run_study(config, progress=False)
    assert (outcome.n_new, outcome.n_skipped) == (0, 4)
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS  # noqa: PLC0415
    row = f"| env steps to make it | {TUNING_SAMPLE_COSTS['force'].label} |  | 600 k |  |"
    md = (tmp_path / "table.md").read_text()
    assert md.count(row) == 2 and md == outcome.table.to_markdown()  # Tables II and III
    csv_lines = (tmp_path / "table.csv").read_text().splitlines()
    assert csv_lines[0].endswith(",sample_cost_env_steps,sample_cost_lower_bound")
    assert json.loads((tmp_path / "table.json").read_text())["sample_costs"]["ppo:pretrained/v0/ppo_force"][
        "env_steps"] == 600_000

    (tmp_path / "table.md").write_text("stale\n")
    assert cli.main(["table", str(tmp_path)]) == 0
    assert row in capsys.readouterr().out
    assert (tmp_path / "table.md").read_text() == md


def test_saved_runs_of_a_learned_agent_made_with_another_model_are_refused(tmp_path, no_figures):
    """A name like ppo:pretrained can come to mean another model (a new agent shipped): its
    saved runs are then refused before anything is written, not reused."""
    pytest.importorskip("yaml")
    from fbmpc_gym.evaluation.store import RunKey  # noqa: PLC0415

    name = "ppo:pretrained/v0/ppo_force"
    digest = resolve_controller(name).model_digest
    assert len(digest) == 64 and digest == resolve_controller(name).model_digest
    assert resolve_controller("ppo:pretrained").model_digest != digest  # the plateau agent
    config = StudyConfig(out_dir=str(tmp_path), controllers=(name,), tilts=(0.0,), seeds=(0,),
                         pid=(True,))
    _saved_run(tmp_path, name, True, 3.0)
    path = RunKey(name, True, 0.0, 0).record_path(tmp_path)
    record = json.loads(path.read_text())
    for saved, refused in ((digest, False), ("0" * 64, True)):
        path.write_text(json.dumps({**record, "model_digest": saved}))
        before = sorted(p.name for p in tmp_path.rglob("*"))
        if refused:
            with pytest.raises(ValueError, match=r"made with another model \(model_digest 000000000000…"):
                run_study(config, progress=False)
            assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written
        else:
            outcome = run_study(config, progress=False)
            assert (outcome.n_new, outcome.n_skipped) == (0, 1)


def test_saved_runs_of_an_mpc_made_with_other_default_settings_are_refused(tmp_path, no_figures,
                                                                          monkeypatch):
    """After a new tuning ships, "force" means other weights: its saved runs are refused
    before anything is written; a record from before the digest was kept is reused."""
    import dataclasses  # noqa: PLC0415

    from fbmpc_gym.agents.mpc import ForceFeedbackMPC  # noqa: PLC0415
    from fbmpc_gym.evaluation import registry  # noqa: PLC0415
    from fbmpc_gym.evaluation.registry import settings_digest  # noqa: PLC0415
    from fbmpc_gym.evaluation.store import RunKey  # noqa: PLC0415

    config = StudyConfig(out_dir=str(tmp_path), controllers=("force",), tilts=(0.0,), seeds=(0,),
                         pid=(True,))
    _saved_run(tmp_path, "force", True, 3.0)
    path = RunKey("force", True, 0.0, 0).record_path(tmp_path)
    record = {k: v for k, v in json.loads(path.read_text()).items() if k != "settings_digest"}
    digest = resolve_controller("force").settings_digest
    path.write_text(json.dumps(record))  # no digest, an older record: reused, with a warning
    with pytest.warns(UserWarning, match=r"1 saved run\(s\) of force carry no settings_digest"):
        assert run_study(config, progress=False).n_skipped == 1
    path.write_text(json.dumps({**record, "settings_digest": digest}))  # the same: reused
    assert run_study(config, progress=False).n_skipped == 1
    # a new tuning: the class-level estimator changes, and so the digest of the registry's
    # entry (made at import, as in the next process after the tuning shipped)
    monkeypatch.setattr(ForceFeedbackMPC, "default_estimator", dataclasses.replace(
        ForceFeedbackMPC.default_estimator, disturbance_cutoff_hz=1.0))
    tuned = settings_digest(ForceFeedbackMPC)
    assert tuned != digest
    monkeypatch.setitem(registry._CONTROLLERS, "force", dataclasses.replace(
        resolve_controller("force"), settings_digest=tuned))
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(ValueError, match=r"run force_pid-on_tilt\+0\.0_seed000 of force made with "
                                         r"other default settings \(settings_digest "):
        run_study(config, progress=False)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


def test_ok_and_failed_runs_record_their_controllers_settings_digest(tmp_path, no_figures):
    """Every run record of a controller with a digest carries it: an ok run, and a run whose
    controller could not be built (the record _failed_record writes)."""
    from fbmpc_gym.evaluation.registry import ConfiguredFactory, settings_digest  # noqa: PLC0415
    from fbmpc_gym.evaluation.store import RunKey  # noqa: PLC0415

    class Broken(ZeroTorquePolicy):
        def __init__(self, env, **kwargs):
            raise RuntimeError("no controller today")

    hold = dataclasses.replace(resolve_controller("hold"), factory=ZeroTorquePolicy,
                               settings_digest=settings_digest(ZeroTorquePolicy))
    broken = ControllerSpec("broken", "classical", ConfiguredFactory(Broken, ()), (), "fails",
                            settings_digest=settings_digest(Broken))
    assert hold.settings_digest != broken.settings_digest
    config = StudyConfig(out_dir=str(tmp_path), controllers=("hold", "broken"), tilts=(0.0,),
                         seeds=(0,), pid=(True,))
    outcome = run_study(config, specs={"hold": hold, "broken": broken}, progress=False,
                        env_factory=fake_env_factory)
    assert (outcome.n_new, outcome.n_failed) == (2, 1)
    for spec, status in ((hold, "ok"), (broken, "failed")):
        record = json.loads(RunKey(spec.name, True, 0.0, 0).record_path(tmp_path).read_text())
        assert (record["status"], record["settings_digest"]) == (status, spec.settings_digest)
        assert "model_digest" not in record
