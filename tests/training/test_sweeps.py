"""``fbmpc sweep``: the search space (bad entries named), the objective's terms, a 2-trial
sweep on the pool (trial 0 = the yaml's values, the journal, the table and the plot), its
resume, and a trial cut off by a stopped driver."""

from __future__ import annotations

import dataclasses
import json
import types
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna")
yaml = pytest.importorskip("yaml")

from fbmpc_gym import ENV_ID  # noqa: E402
from fbmpc_gym.agents.rl import CONFIG_FILE  # noqa: E402
from fbmpc_gym.cli import main  # noqa: E402
from fbmpc_gym.evaluation.metrics import EpisodeMetrics  # noqa: E402
from fbmpc_gym.evaluation.objective import (  # noqa: E402
    FAILED_RUN_COST, MPC_WEIGHTS, RL_WEIGHTS, objective_value, score_run,
)
from fbmpc_gym.evaluation.studies import StudyConfig  # noqa: E402
from fbmpc_gym.training.sweeps import (  # noqa: E402
    JOURNAL_FILE, SWEEP_RUNS, SweepConfig, hyperparams_with, parse_search_space, run_sweep,
)

SPACE = """\
  search_space:
    model.learning_rate: {log_uniform: [1.0e-4, 1.0e-3]}
    model.n_epochs: {int: [1, 2]}
"""


@pytest.mark.parametrize("entry, message", [
    ({"learning_rate": {"uniform": [0, 1]}}, r"search_space\['learning_rate'\]: the path must be SECTION.KEY"),
    ({"policy.x": {"uniform": [0, 1]}}, r"with SECTION one of \('model', 'normalize', 'wrapper'\)"),
    ({"model.lr": {"normal": [0, 1]}}, r"must be one distribution \{KIND: ...\} with KIND one of \('log_uniform'"),
    ({"model.lr": {"uniform": [1, 0]}}, r"search_space\['model.lr'\]: uniform needs \[low, high\] with low < high"),
    ({"model.lr": {"log_uniform": [0, 1]}}, r"log_uniform needs low > 0, got \[0, 1\]"),
    ({"model.n": {"int": [1.5, 3]}}, r"int needs integer bounds"),
    ({"model.n": {"choice": []}}, r"choice needs a non-empty list of values"),
    ({}, r"search_space must map hyperparameter paths"),
])
def test_bad_search_space_entries_are_named(entry, message):
    with pytest.raises(ValueError, match=message):
        parse_search_space(entry, "my.yaml")


def test_hyperparams_with_sets_dotted_paths_and_drops_the_space():
    section = {"model": {"learning_rate": 3e-4, "policy_kwargs": {"net_arch": [8]}},
               "search_space": {"model.learning_rate": {"uniform": [0, 1]}}}
    out = hyperparams_with(section, {"model.learning_rate": 1e-3,
                                     "model.policy_kwargs.log_std_init": -2.0, "wrapper.decimation": 5})
    assert out == {"model": {"learning_rate": 1e-3, "policy_kwargs": {"net_arch": [8], "log_std_init": -2.0}},
                   "wrapper": {"decimation": 5}}
    assert section["model"]["learning_rate"] == 3e-4  # a copy


def test_sweep_runs_share_no_tilt_or_seed_with_the_study():
    study = StudyConfig(out_dir="unused")
    assert not {t for t, _ in SWEEP_RUNS} & set(study.tilts)
    assert not {s for _, s in SWEEP_RUNS} & set(study.seeds)


def _result(ok=True, **metrics):
    values = dict(position_mae_mm=2.0, force_mae_n=3.0, force_max_n=60.0, break_pct=0.0,
                  torque_mae_nm=1.0, n_samples=10, chatter_nm=2.0, velocity_ratio_max=10.0)
    values.update(metrics)
    m = EpisodeMetrics(**values) if ok else None
    return types.SimpleNamespace(ok=ok, metrics=m, reason=None if ok else "terminated")


def test_objective_terms_and_failure_penalty():
    # RL: E_λ + E_P only; MPC (benchmarks/tune.py): + chatter + E_τ/2 + 10 (dq ratio - 1)
    assert score_run(_result(), RL_WEIGHTS)[0] == pytest.approx(5.0)
    assert score_run(_result(), MPC_WEIGHTS)[0] == pytest.approx(5.0 + 2.0 + 0.5 + 90.0)
    value, row = score_run(_result(ok=False), RL_WEIGHTS)
    assert value == FAILED_RUN_COST and row == {"status": "failed", "reason": "terminated"}
    assert objective_value([5.0, FAILED_RUN_COST], 1) == pytest.approx(12.5 + 25.0)
    with pytest.raises(ValueError, match=r"failures must lie in \[0, 1\]"):
        objective_value([5.0], 2)


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory, tiny_ppo_text):
    """A 2-trial sweep on a 2-process pool: (its config, its outcome)."""
    root = tmp_path_factory.mktemp("pool_sweep")
    space = root / "tiny_space.yaml"
    space.write_text(tiny_ppo_text + SPACE)
    config = SweepConfig(out_dir=str(root / "sweep"), hyperparams_file=str(space), trials=2,
                         timesteps=64, score_max_steps=1600, workers=2)
    return config, run_sweep(config, progress=False, title="tiny")


def test_two_trial_sweep_on_the_pool_resumes_and_marks_a_cut_off_trial(pool_sweep):
    config, outcome = pool_sweep
    out = Path(config.out_dir)
    rows = outcome.table.rows
    assert outcome.n_new == 2 and [r["state"] for r in rows] == ["COMPLETE", "COMPLETE"]
    # trial 0 is the yaml's own values; trial 1 the sampler's, written to its hyperparams.yaml
    assert (rows[0]["model.learning_rate"], rows[0]["model.n_epochs"]) == (0.0003, 1)
    trial1 = yaml.safe_load((out / "trials" / "trial_1" / "hyperparams.yaml").read_text())[ENV_ID]
    assert trial1["model"]["learning_rate"] == rows[1]["model.learning_rate"]
    assert "search_space" not in trial1 and 1e-4 <= trial1["model"]["learning_rate"] <= 1e-3
    for r in rows:  # no failed run: J = mean(E_λ + E_P) over the runs
        assert r["failed_runs"] == 0
        assert r["objective"] == pytest.approx(r["force_mae_n"] + r["position_mae_mm"])
        saved = json.loads((out / "trials" / f"trial_{r['trial']}" / "trial.json").read_text())
        assert len(saved["runs"]) == len(SWEEP_RUNS) and saved["objective"] == r["objective"]
        assert (out / "trials" / f"trial_{r['trial']}" / "model.zip").is_file()
    best = min(rows, key=lambda r: r["objective"])
    assert outcome.best_dir == best["out_dir"]
    for name in ("sweep.md", "sweep.csv", "sweep.json", "sweep.png"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "sweep.md").read_text().count("(best)") == 1
    assert len((out / "sweep.csv").read_text().splitlines()) == 3

    # a driver that stopped mid-trial leaves it RUNNING in the journal
    from optuna.storages.journal import JournalFileBackend, JournalStorage  # noqa: PLC0415

    study = optuna.load_study(study_name="fbmpc-sweep",
                              storage=JournalStorage(JournalFileBackend(str(out / JOURNAL_FILE))))
    study.ask()
    again = run_sweep(config, progress=False)
    assert again.n_new == 0  # two trials had ended: nothing to run
    states = [(r["state"], r["reason"]) for r in again.table.rows]
    assert states[:2] == [("COMPLETE", None), ("COMPLETE", None)]
    assert states[2] == ("FAIL", "interrupted: the sweep stopped before the trial ended")


@pytest.mark.slow
def test_a_sweep_on_a_local_ray_runtime_equals_it_on_the_pool(tmp_path, pool_sweep, monkeypatch):
    pytest.importorskip("ray")
    import ray  # noqa: PLC0415

    config, on_pool = pool_sweep
    # a new local runtime even where RAY_ADDRESS names a cluster
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    # one trial (the yaml's values, trial 0) keeps the test short; it goes the whole Ray path
    on_ray = run_sweep(dataclasses.replace(config, out_dir=str(tmp_path / "ray"), backend="ray",
                                           trials=1), progress=False)
    assert not ray.is_initialized()  # the runtime it started is shut down
    assert on_ray.backend_info == {"backend": "ray", "cpus": 2}
    compared = ("trial", "state", "model.learning_rate", "model.n_epochs", "objective",
                "force_mae_n", "position_mae_mm", "failed_runs")
    # seeded single-thread training and scoring: the pool's numbers, bit for bit
    assert [[r[k] for k in compared] for r in on_ray.table.rows] == \
        [[r[k] for k in compared] for r in on_pool.table.rows[:1]]
    assert on_ray.table.rows[0]["state"] == "COMPLETE"
    assert (tmp_path / "ray" / "trials" / "trial_0" / "model.zip").is_file()


def test_an_interrupted_trial_runs_again_with_its_own_parameters(tmp_path, tiny_ppo_text, monkeypatch):
    """The yaml's values (trial 0) cut off by a Ctrl-C are scored on the re-run, with trial
    0's seed, instead of being replaced by a new sample."""
    from fbmpc_gym.training import sweeps  # noqa: PLC0415

    space = tmp_path / "tiny_space.yaml"
    space.write_text(tiny_ppo_text + SPACE)
    config = SweepConfig(out_dir=str(tmp_path / "sweep"), hyperparams_file=str(space), trials=2,
                         timesteps=64, sampler_seed=7)
    started = []

    def interrupted(train_config, score_max_steps):
        started.append(train_config)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweeps, "_trial_task", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(config, progress=False)
    ran = []

    def scored(train_config, score_max_steps):
        hp = yaml.safe_load(Path(train_config.hyperparams_file).read_text())[ENV_ID]
        ran.append((train_config.seed, hp["model"]["learning_rate"], hp["model"]["n_epochs"]))
        return {"status": "done", "objective": 1.0 + len(ran), "force_mae_n": 1.0,
                "position_mae_mm": 1.0, "failed_runs": 0}

    monkeypatch.setattr(sweeps, "_trial_task", scored)
    outcome = run_sweep(config, progress=False)
    assert started[0].seed == 7 and ran[0] == (7, 0.0003, 1)  # trial 0 again: yaml values, seed
    assert len(ran) == 2 and ran[1][0] == 7 + 2  # then a new sample, trial 2
    assert [(r["trial"], r["state"]) for r in outcome.table.rows] == [
        (0, "FAIL"), (1, "COMPLETE"), (2, "COMPLETE")]
    assert outcome.table.rows[1]["model.learning_rate"] == 0.0003


def test_cli_sweep_errors_are_named_before_writing(tmp_path, capsys, tiny_yaml):
    out = tmp_path / "out"
    no_space = tiny_yaml
    assert main(["sweep", "--hyperparams", str(no_space), "--out", str(out)]) == 2
    assert f"hyperparams: {no_space} has no search_space in its '{ENV_ID}' section" in capsys.readouterr().err
    assert main(["sweep", "--score-steps", "100", "--out", str(out)]) == 2
    assert "score_max_steps must be an int >= 1500, got 100" in capsys.readouterr().err
    assert main(["sweep", "--trials", "0", "--out", str(out)]) == 2
    assert "trials must be an int >= 1, got 0" in capsys.readouterr().err
    assert not out.exists()


def test_sweep_search_space_key_unknown_to_training_is_refused_before_the_first_trial(
        tmp_path, capsys, tiny_ppo_text):
    space = tmp_path / "typo.yaml"
    space.write_text(tiny_ppo_text + SPACE.replace("model.learning_rate", "model.learning_rat")
                     + "    model.policy_kwargs.log_std_inti: {uniform: [-2.0, -1.0]}\n")
    out = tmp_path / "out"
    assert main(["sweep", "--hyperparams", str(space), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fbmpc sweep: error: {space}: search_space['model.learning_rat'] has the "
                          "unknown key 'learning_rat' (model.learning_rat); allowed: [")
    assert not out.exists()
    space.write_text(tiny_ppo_text + SPACE + "    model.policy_kwargs.log_std_inti: {uniform: [-2.0, -1.0]}\n")
    with pytest.raises(ValueError, match=r"search_space\['model.policy_kwargs.log_std_inti'\] has the "
                                         r"unknown key 'log_std_inti'"):
        SweepConfig(out_dir=str(out), hyperparams_file=str(space)).space()


def test_the_package_ppo_space_holds_the_shipped_values():
    from fbmpc_gym.training.sweeps import _get  # noqa: PLC0415

    config = SweepConfig(out_dir="unused")
    section, space = config.section(), config.space()
    assert {d.path for d in space} >= {"model.learning_rate", "model.n_steps"}
    for d in space:  # trial 0 of a sweep is what ships
        assert d.contains(_get(section, d.path)), d.path


@pytest.mark.slow
def test_ctrl_c_leaves_the_journal_consistent_and_a_rerun_resumes(tmp_path, tiny_ppo_text, capsys,
                                                                  ctrl_c):
    from optuna.storages.journal import JournalFileBackend, JournalStorage  # noqa: PLC0415

    space = tmp_path / "tiny_space.yaml"
    space.write_text(tiny_ppo_text + SPACE)
    out = tmp_path / "sweep"
    argv = ["sweep", "--hyperparams", str(space), "--score-steps", "1600", "--workers", "2",
            "--no-progress", "--out", str(out)]
    assert main([*argv, "--trials", "1", "--timesteps", "64"]) == 0
    capsys.readouterr()
    # trials 1 and 2 train for far longer than the test waits; config.yaml: training started
    started = [out / "trials" / f"trial_{n}" / CONFIG_FILE for n in (1, 2)]
    code, stderr, left = ctrl_c([*argv, "--trials", "3", "--timesteps", "10000000"],
                                ready=lambda: all(p.is_file() for p in started), cwd=tmp_path)
    assert code == 130, stderr[-2000:]
    assert left == []  # no worker goes on training after the Ctrl-C
    journal = optuna.load_study(study_name="fbmpc-sweep",
                                storage=JournalStorage(JournalFileBackend(str(out / JOURNAL_FILE))))
    assert [t.state.name for t in journal.trials] == ["COMPLETE", "RUNNING", "RUNNING"]
    assert not (out / "trials" / "trial_1" / "trial.json").exists()
    # the re-run marks the cut-off trials interrupted, not counted, and runs two more
    assert main([*argv, "--trials", "3", "--timesteps", "64"]) == 0
    assert "new trials: 2" in capsys.readouterr().out
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [(r["trial"], r["state"]) for r in rows] == [
        (0, "COMPLETE"), (1, "FAIL"), (2, "FAIL"), (3, "COMPLETE"), (4, "COMPLETE")]
    assert {rows[1]["reason"], rows[2]["reason"]} == {"interrupted: the sweep stopped before the trial ended"}
    # trials 3 and 4 run the cut-off trials 1 and 2 again, with their own parameters
    params = [{k: v for k, v in r.items() if k.startswith("model.")} for r in rows]
    assert params[3:] == params[1:3]
