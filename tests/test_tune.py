"""benchmarks/tune.py: its runs stay off the published study's grid, every run's options are
ones the env accepts, a trial's parameters rebuild the agent settings, bad arguments are named."""

from __future__ import annotations

import pathlib
import sys

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env ids)
from fbmpc_gym.evaluation.studies import StudyConfig

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import tune  # noqa: E402


def test_tuning_and_validation_runs_share_no_tilt_or_seed_with_the_study():
    study = StudyConfig(out_dir="unused")
    runs = tune.TUNING_RUNS + tune.VALIDATION_RUNS
    assert not {tilt for tilt, *_ in runs} & set(study.tilts)
    assert not {seed for _, seed, *_ in runs} & set(study.seeds)
    assert len({seed for _, seed, *_ in runs}) == len(runs)


def test_every_runs_gain_is_accepted_by_the_env_and_reaches_the_plant():
    env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant="force", torque_pid=False)
    strong = [run for run in tune.TUNING_RUNS + tune.VALIDATION_RUNS
              if isinstance(run[3], tuple)]
    assert {int(np.argmax(run[3])) for run in strong} == {1, 3}  # the shoulder A2, the elbow A4
    for tilt, seed, _, gain in tune.TUNING_RUNS + tune.VALIDATION_RUNS:
        options = {"tilt_deg": tilt} if gain is None else {"tilt_deg": tilt, "bias_a": gain}
        env.reset(seed=seed, options=options)
        a = env.unwrapped.bias_a
        assert np.all((a >= 0.8) & (a <= 1.2))
        if gain is not None:
            np.testing.assert_array_equal(a, np.broadcast_to(gain, a.shape))
    env.close()


@pytest.mark.parametrize("formulation", ["classical", "torque", "force"])
def test_trial_zero_rebuilds_the_shipped_weights_and_estimator(formulation):
    weights, estimator = tune._agent_settings(formulation, tune.default_parameters(formulation))
    cls = tune.AGENTS[formulation]
    assert weights == cls.weights_class()
    assert estimator == cls.default_estimator


def test_duration_out_of_range_is_named(capsys):
    pytest.importorskip("optuna")
    with pytest.raises(SystemExit):
        tune.main(["--duration", "2"])
    assert "--duration must lie in [3.5, 10] s, got 2.0" in capsys.readouterr().err


@pytest.mark.parametrize("scan, word", [
    ("translation_circle_rampp=0,0.1", "unknown field 'translation_circle_rampp'"),
    ("disturbance_cutoff_hz=one,2", "values must be numbers or none"),
    ("disturbance_cutoff_hz=", "needs FIELD=V1,V2"),
])
def test_scan_arguments_are_named(capsys, scan, word):
    with pytest.raises(SystemExit):
        tune.main(["--scan", scan, "--controllers", "force"])
    assert word in capsys.readouterr().err


def test_scan_sets_a_weight_or_an_estimator_field(monkeypatch, tmp_path):
    # the scan scores each value on the validation runs: here a stand-in scorer records what
    # it was given, so the test checks the plumbing, not 10 full episodes
    seen = []

    def fake_score(cls, envs, weights, estimator):
        seen.append((weights.translation_circle_ramp, estimator.disturbance_cutoff_hz))
        row = {"status": "ok", "pid": True, "force_mae_n": 1.0, "position_mae_mm": 2.0,
               "chatter_nm": 0.5, "velocity_ratio_max": 0.9}
        return 3.5, [3.5], 0, [row, {**row, "pid": False}]

    monkeypatch.setattr(tune, "score_validation", fake_score)
    tune.main(["--scan", "disturbance_cutoff_hz=none,2", "--controllers", "force",
               "--out", str(tmp_path)])
    tune.main(["--scan", "translation_circle_ramp=0.25", "--controllers", "force",
               "--out", str(tmp_path)])
    shipped_ramp = tune.AGENTS["force"].weights_class().translation_circle_ramp
    shipped_cutoff = tune.AGENTS["force"].default_estimator.disturbance_cutoff_hz
    assert seen == [(shipped_ramp, None), (shipped_ramp, 2.0), (0.25, shipped_cutoff)]
    rows = (tmp_path / "scan_disturbance_cutoff_hz.csv").read_text().splitlines()
    assert rows[0].startswith("controller,disturbance_cutoff_hz,objective") and len(rows) == 3
