"""The sample cost of each controller: the tuning rounds' sums from their own fields, the
lower-bound rule, the table cell, and a trained run's env steps read from its directory."""

from __future__ import annotations

import json
import zipfile

import pytest

from fbmpc_gym.evaluation.sample_cost import (
    PRUNED_TRIAL_RUNS,
    TUNING_SAMPLE_COSTS,
    SampleCost,
    TuningRound,
    check_sample_costs,
    format_env_steps,
    training_sample_cost,
)

# docs/tuning.md: the env steps of each round as the sections report them (5-7: complete trials
# × runs × steps, pruned trials at 2 runs; 15 and 16: their "Sample cost of the tuning" tables,
# and 16's prefilter scan: 5 values × 10 validation runs of 10 s, 2 trials of the tuning runs;
# 17: 4 candidates × 18 held-out runs, then × 26, its failed runs at no steps, and the scan
# again on each; 18: the impedance baseline's scan of 5 values × 26 runs, its runs' lengths
# summed from its journal, and 2 trials of the tuning runs)
DOCUMENTED_ROUNDS = {
    "classical": [600_000, 800_000, 735_000, 160_000, 200_000, 472_900, 200_000, 568_300, 200_000,
                  250_000, 58_200, 285_000, 380_000, 450_000, 58_200, 650_000, 58_200],
    "torque": [710_000, 700_000, 714_000, 160_000, 200_000, 961_850, 200_000, 901_050, 200_000,
               250_000, 58_200, 335_000, 445_000, 450_000, 58_200, 650_000, 58_200],
    "force": [580_000, 620_000, 525_000, 160_000, 200_000, 748_200, 200_000, 979_200, 200_000,
              250_000, 58_200, 360_000, 520_000, 450_000, 58_200, 650_000, 58_200],
    "impedance": [811_400, 200_000, 1_048_500, 200_000, 360_000, 485_000, 631_717, 58_200],
}


def _steps_from_fields(r: TuningRound) -> int:
    """A round's env steps recomputed from its fields, as docs/tuning.md counts them."""
    if r.recorded_env_steps is not None:
        return r.recorded_env_steps
    return (r.complete_trials * r.runs_per_trial + r.pruned_trials * 2 - r.failed_runs) * r.steps_per_run


def test_the_tuning_costs_are_the_sums_of_their_rounds_fields():
    assert list(TUNING_SAMPLE_COSTS) == ["classical", "torque", "force", "impedance"]
    for name, cost in TUNING_SAMPLE_COSTS.items():
        per_round = [_steps_from_fields(r) for r in cost.rounds]
        assert per_round == [r.env_steps for r in cost.rounds] == DOCUMENTED_ROUNDS[name], name
        assert cost.env_steps == sum(per_round), name
    # the totals the tables show, from the sums above
    assert {n: c.env_steps for n, c in TUNING_SAMPLE_COSTS.items()} == {
        "classical": 6_125_800, "torque": 7_051_500, "force": 6_617_000, "impedance": 3_794_817}


def test_v0_rounds_with_pruned_trials_make_a_lower_bound_v1_rounds_are_exact():
    for name in ("classical", "torque", "force"):
        cost = TUNING_SAMPLE_COSTS[name]
        tuning = [r for r in cost.rounds if r.name.startswith("v0 round") and "validation" not in r.name]
        assert [r.section for r in tuning] == [5, 6, 7]
        assert all(not r.exact and r.pruned_trials > 0 for r in tuning), name
        # and section 17's validations where a candidate failed runs, counted at no steps
        failed = [r for r in cost.rounds if r.failed_runs]
        assert all(r.section == 17 and not r.exact for r in failed), name
        assert all(r.exact for r in cost.rounds if r not in tuning + failed), name
        assert cost.lower_bound
    assert not any(r.failed_runs for r in TUNING_SAMPLE_COSTS["force"].rounds)
    # hand-tuned on v0 (nothing counted), then v1 rounds, exact except a failed run
    impedance = TUNING_SAMPLE_COSTS["impedance"]
    assert [r.name for r in impedance.rounds] == ["v1 tuning", "v1 validation", "v1 round 2 tuning",
                                                  "v1 round 2 validation",
                                                  "v1 round 2 validation on two arms, 18 runs",
                                                  "v1 round 2 validation on two arms, 26 runs",
                                                  "v1 orientation-stiffness scan on two arms, 26 runs",
                                                  "v1 orientation-stiffness check"]
    assert [r.section for r in impedance.rounds] == [15, 15, 16, 16, 17, 17, 18, 18]
    assert [r.failed_runs for r in impedance.rounds] == [0, 0, 0, 0, 0, 7, 0, 0]
    assert [r.exact for r in impedance.rounds[-2:]] == [True, True]
    assert impedance.lower_bound and impedance.label == "≥ 3.7 M"
    v1 = TUNING_SAMPLE_COSTS["classical"].rounds[5]
    assert (v1.trials, v1.runs, v1.pruned_trials, v1.exact) == (40, 161, 31, True)
    assert PRUNED_TRIAL_RUNS == 2


def test_a_round_counts_its_runs_and_steps():
    r = TuningRound("r", 5, complete_trials=3, runs_per_trial=4, steps_per_run=100, pruned_trials=2)
    assert (r.trials, r.runs, r.env_steps, r.exact) == (5, 16, 1600, False)
    assert r.as_dict()["env_steps"] == 1600 and r.as_dict()["exact"] is False
    assert TuningRound("v", 7, 4, 10, 5_000).exact
    recorded = TuningRound("v1", 15, 1, 10, pruned_trials=1, recorded_env_steps=77, recorded_runs=12)
    assert (recorded.env_steps, recorded.runs, recorded.exact) == (77, 12, True)
    # the runs recorded, each of the same length: counted, not bounded
    runs_known = TuningRound("v", 5, 1, 10, 100, pruned_trials=1, recorded_runs=13)
    assert (runs_known.env_steps, runs_known.exact) == (1300, True)
    # failed runs whose lengths were not kept: counted at no steps, a lower bound
    failed = TuningRound("v", 17, 4, 26, 5000, failed_runs=3)
    assert (failed.runs, failed.env_steps, failed.exact) == (104, 101 * 5000, False)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(steps_per_run=None), ValueError, "give exactly one of steps_per_run"),
    (dict(recorded_env_steps=5), ValueError, "give exactly one of steps_per_run"),
    (dict(complete_trials=-1), ValueError, "complete_trials must be an int >= 0"),
    (dict(runs_per_trial=0), ValueError, "runs_per_trial must be an int >= 1"),
    (dict(steps_per_run=2.5), TypeError, "steps_per_run must be an int"),
    (dict(section=0), ValueError, "section must be an int >= 1"),
    (dict(name=""), ValueError, "name must be a non-empty str"),
    (dict(failed_runs=-1), ValueError, "failed_runs must be an int >= 0"),
    (dict(failed_runs=99), ValueError, r"failed_runs must lie in \[0, 1\]"),
    (dict(steps_per_run=None, recorded_env_steps=5, failed_runs=1), ValueError,
     "failed_runs is for a round counted from its trials"),
])
def test_a_bad_round_names_its_parameter(kwargs, error, match):
    with pytest.raises(error, match=match):
        TuningRound(**{"name": "r", "section": 5, "complete_trials": 1, "runs_per_trial": 1,
                       "steps_per_run": 10, **kwargs})


def test_a_cost_must_agree_with_its_rounds():
    rounds = (TuningRound("a", 5, 1, 2, 10, pruned_trials=1), TuningRound("b", 6, 1, 1, 5))
    cost = SampleCost.of_rounds(rounds, "test")
    assert (cost.env_steps, cost.lower_bound, cost.label) == (45, True, "≥ 45")
    assert cost.as_dict()["rounds"][0]["runs"] == 4
    with pytest.raises(ValueError, match="env_steps and lower_bound must be the rounds' sum 45"):
        SampleCost(50, True, rounds=rounds)
    with pytest.raises(ValueError, match="env_steps must be an int >= 0"):
        SampleCost(-1)
    with pytest.raises(TypeError, match="lower_bound must be a bool"):
        SampleCost(1, lower_bound="yes")
    assert SampleCost(0).label == "0"  # hand-tuned weights


@pytest.mark.parametrize("steps, lower_bound, text", [
    (None, False, "—"), (0, False, "0"), (950, True, "≥ 950"), (1_000, False, "1 k"),
    (600_000, False, "600 k"), (472_900, False, "473 k"), (472_900, True, "≥ 472 k"),
    (999_499, False, "999 k"), (999_600, False, "1.0 M"), (999_999, True, "≥ 999 k"),
    (3_500_000, False, "3.5 M"), (3_167_900, False, "3.2 M"), (3_167_900, True, "≥ 3.1 M"),
    (12_345_678, False, "12 M"), (9_960_000, False, "10 M"), (9_960_000, True, "≥ 9.9 M"),
])
def test_env_steps_format_rounds_a_lower_bound_down(steps, lower_bound, text):
    assert format_env_steps(steps, lower_bound) == text


def test_the_formatter_and_the_mapping_check_name_the_parameter():
    with pytest.raises(ValueError, match="env_steps must be an int >= 0, got -5"):
        format_env_steps(-5)
    with pytest.raises(TypeError, match="env_steps must be an int"):
        format_env_steps(1.5)
    with pytest.raises(TypeError, match="lower_bound must be a bool"):
        format_env_steps(5, lower_bound=None)
    assert check_sample_costs("costs", None) is None
    assert check_sample_costs("costs", {"a": None}) == {"a": None}
    with pytest.raises(TypeError, match="costs must map controller names to SampleCost or None"):
        check_sample_costs("costs", {"a": 5})


# --------------------------------------------------------------------------- trained runs
def _fake_run(tmp_path, data, config):
    """A run directory with a ``model.zip`` holding ``data`` and a ``config.yaml``."""
    run = tmp_path / "run"
    run.mkdir()
    with zipfile.ZipFile(run / "model.zip", "w") as archive:
        archive.writestr("data", json.dumps(data))
        archive.writestr("policy.pth", b"weights")
    lines = [f"{k}: {json.dumps(v)}" for k, v in config.items()]
    (run / "config.yaml").write_text("\n".join(lines) + "\n")
    return run


def test_a_trained_run_costs_its_policy_steps_times_the_action_repeat(tmp_path):
    pytest.importorskip("yaml")
    from fbmpc_gym.agents.rl import pretrained_dir, read_run_config  # noqa: PLC0415

    shipped = training_sample_cost(pretrained_dir("v0/ppo_force"))  # the v0 tables' agent
    assert (shipped.env_steps, shipped.lower_bound, shipped.label) == (600_000, False, "600 k")
    assert "60,000 policy steps (num_timesteps) × decimation 10" in shipped.source
    assert training_sample_cost(pretrained_dir("v0/ppo_force") / "model.zip") == shipped
    plateau = training_sample_cost(pretrained_dir("ppo_force"))
    steps = read_run_config(pretrained_dir("ppo_force"))["trained_timesteps"]
    assert (plateau.env_steps, plateau.lower_bound) == (10 * steps, False)

    config = {"algo": "sac", "wrapper": {"decimation": 5}, "timesteps": 4_000,
              "trained_timesteps": 4_032}
    assert training_sample_cost(_fake_run(tmp_path, {"num_timesteps": 4_096}, config)).env_steps == 20_480


@pytest.mark.parametrize("data, config, expected", [
    ({}, {"wrapper": {"decimation": 5}, "timesteps": 4_000, "trained_timesteps": 4_032},
     (20_160, False)),
    ({}, {"wrapper": {"decimation": 5}, "timesteps": 4_000}, (20_000, True)),  # the budget
    ({}, {"wrapper": {}, "timesteps": 10}, (100, True)),  # the wrapper's default decimation, 10
    ({}, {"wrapper": {"decimation": 5}}, None),  # no count anywhere: unknown
])
def test_the_policy_steps_fall_back_to_the_config(tmp_path, data, config, expected):
    pytest.importorskip("yaml")
    cost = training_sample_cost(_fake_run(tmp_path, data, config))
    assert (None if cost is None else (cost.env_steps, cost.lower_bound)) == expected


@pytest.mark.parametrize("data, config, match", [
    ({"num_timesteps": "many"}, {"wrapper": {"decimation": 5}},
     r"model\.zip: num_timesteps must be an int >= 0 \(policy steps\), got 'many'"),
    ({}, {"wrapper": {"decimation": 5}, "timesteps": -3}, r"config\.yaml: timesteps must be an int >= 0"),
    ({"num_timesteps": 10}, {"wrapper": {"decimation": 0}},
     r"config\.yaml has wrapper\.decimation 0, not an int >= 1"),
])
def test_a_malformed_run_names_the_file_and_the_field(tmp_path, data, config, match):
    pytest.importorskip("yaml")
    with pytest.raises(ValueError, match=f"^run_dir: .*{match}"):
        training_sample_cost(_fake_run(tmp_path, data, config))
