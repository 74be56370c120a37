"""Experiments as data: definitions, loading, configured controllers and the metrics of the
tables (fast tests; the --quick runs are in test_experiments_quick.py)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from fbmpc_gym.evaluation.episodes import EpisodeResult, EpisodeSeries
from fbmpc_gym.evaluation.experiment_tables import run_values
from fbmpc_gym.evaluation.experiments import (
    EXPERIMENTS,
    Experiment,
    Grid,
    Variant,
    experiment_from_dict,
    load_experiment,
    missing_features,
    resolve_experiment,
    sweep,
)
from fbmpc_gym.evaluation.registry import ConfiguredFactory, ControllerSpec, resolve_controller

PAPER_EXPERIMENTS = ("force-tracking", "slow-circle", "slow-circle-tilt", "fast-circle-tilt",
                     "fast-circle-pushes", "horizon", "stiffness", "hardware-effects")


def test_the_papers_eight_experiments_with_quick_grids():
    assert tuple(EXPERIMENTS) == PAPER_EXPERIMENTS
    for e in EXPERIMENTS.values():
        assert e.quick is not None and e.paper_ref
    hw = EXPERIMENTS["force-tracking"].hardware_values
    assert {c: v["force_mae_n"] for c, v in hw.items()} == {
        "classical": (2.76, None), "torque": (2.70, None), "force": (2.16, None)}


def test_horizon_and_stiffness_grids_are_the_issues():
    horizon = EXPERIMENTS["horizon"].grid.variants
    pairs = [(v.agent["horizon"], v.agent["node_dt"]) for v in horizon]
    assert pairs == [(1, 0.003), (2, 0.003), (5, 0.003), (10, 0.003), (20, 0.003),
                     (3, 0.005), (2, 0.010), (1, 0.015)]
    stiffness = EXPERIMENTS["stiffness"].grid.variants
    assert len(stiffness) == 15
    assert {v.agent["contact_stiffness"] for v in stiffness} == {1e2, 3e2, 1e3, 3e3, 1e4}
    assert {v.plant["contact_stiffness"] for v in stiffness} == {3e3, 1e4, 1.4e4}


def test_sweep_is_the_cartesian_product_with_labels():
    variants = sweep({"agent.horizon": [1, 5], "plant.contact_stiffness": [3e3]})
    assert [v.label for v in variants] == ["horizon=1,contact_stiffness=3000",
                                           "horizon=5,contact_stiffness=3000"]
    assert variants[1].agent == {"horizon": 5} and variants[1].plant == {"contact_stiffness": 3e3}
    assert variants[1].value("agent.horizon") == 5 and variants[1].value("task.duration") is None
    with pytest.raises(ValueError, match="sweep axis must be 'agent.<option>'"):
        sweep({"horizon": [1]})
    with pytest.raises(ValueError, match="must list at least one value"):
        sweep({"agent.horizon": []})


@pytest.mark.parametrize("data, message", [
    ({"name": "x", "paper_ref": "-", "colour": 1}, r"unknown fields \['colour'\]"),
    ({"name": "x"}, r"missing required fields \['paper_ref'\]"),
    ({"name": "x", "paper_ref": "-", "metrics": ["speed"]}, r"unknown \['speed'\]"),
    ({"name": "x", "paper_ref": "-", "layout": "pie"}, "layout must be one of"),
    ({"name": "x", "paper_ref": "-", "layout": "heatmap"}, "heatmap layout needs a sweep over two axes"),
    ({"name": "x", "paper_ref": "-", "grid": {"tilts": [95.0]}}, "tilts"),
    ({"name": "x", "paper_ref": "-", "grid": {"seeds": 3}}, "grid.seeds must be a list"),
    ({"name": "x", "paper_ref": "-", "grid": {"speed": 3}}, r"grid: unknown fields \['speed'\]"),
    ({"name": "x", "paper_ref": "-", "hardware_values": {"force": {"force_mae_n": "a"}}},
     "must be a number or \\[mean, std\\]"),
    ({"name": "a b", "paper_ref": "-"}, "without spaces"),
])
def test_malformed_experiments_are_refused_naming_the_field(data, message):
    with pytest.raises(ValueError, match=message):
        experiment_from_dict(data)


def test_no_quick_grid_and_unknown_names_are_clear_errors(tmp_path):
    e = Experiment("mine", "-")
    with pytest.raises(ValueError, match="--quick: experiment 'mine' defines no quick grid"):
        e.grid_for(True)
    with pytest.raises(ValueError, match="unknown experiment 'nope'; built in: force-tracking"):
        resolve_experiment("nope")
    with pytest.raises(ValueError, match="no experiment file"):
        resolve_experiment(str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_experiment(bad)


def test_definition_round_trips_through_json(tmp_path):
    for e in EXPERIMENTS.values():
        path = tmp_path / f"{e.name}.json"
        path.write_text(json.dumps(e.to_dict()))
        assert load_experiment(path).to_dict() == e.to_dict()


def test_env_kwargs_of_a_variant():
    e = Experiment("mine", "-", task={"circle_angular_speed": 6.0}, plant={"contact_stiffness": 3e3},
                   grid=Grid(circles=2))
    kwargs = e.env_kwargs(Variant("v", plant={"contact_stiffness": 1e4}), e.grid)
    duration = 3.0 + 2 * 2 * math.pi / 6.0
    assert kwargs["contact_stiffness"] == 1e4  # the variant's over the experiment's
    assert kwargs["task"] == {"circle_angular_speed": 6.0, "duration": pytest.approx(duration)}
    assert kwargs["max_episode_steps"] == math.ceil(duration / 0.002)
    # on the default task nothing task-related is passed: it runs on any env
    assert Experiment("d", "-").env_kwargs(Variant(), Grid()) == {}


def test_missing_features_name_what_the_env_lacks():
    e = experiment_from_dict({"name": "x", "paper_ref": "-", "task": {"no_such_field": 1},
                              "plant": {"no_such_plant_parameter": 1.0}})
    missing = missing_features(e)
    assert "PolishingTask.no_such_field" in missing
    assert "the env's no_such_plant_parameter= argument" in missing
    assert missing_features(EXPERIMENTS["horizon"], quick=True) == []
    assert missing_features(EXPERIMENTS["stiffness"]) == []


class _Factory:
    """A stand-in controller factory with one option."""

    def __init__(self, env, *, gain: float = 1.0):
        self.env, self.gain = env, gain


def test_configured_controller_passes_options_and_compares_by_value():
    base = ControllerSpec("fake", "classical", _Factory, (("contact_stiffness", 1e3),))
    a = base.configured("fake@g2", agent_kwargs={"gain": 2.0}, env_kwargs={"contact_damping": 50.0})
    b = base.configured("fake@g2", agent_kwargs={"gain": 2.0}, env_kwargs={"contact_damping": 50.0})
    assert a.name == "fake@g2"
    assert dict(a.env_kwargs) == {"contact_stiffness": 1e3, "contact_damping": 50.0}
    assert isinstance(a.factory, ConfiguredFactory) and a.factory == b.factory
    assert hash(a.factory) == hash(b.factory)  # one cached policy per worker for all its runs
    assert a.factory("env").gain == 2.0
    with pytest.raises(ValueError, match=r"agent options \['gian'\] do not apply to controller 'fake'"):
        base.configured("x", agent_kwargs={"gian": 2.0})


def test_agent_options_are_checked_against_the_mpc_classes():
    force = resolve_controller("force").configured("f", agent_kwargs={"contact_stiffness": 3e2, "horizon": 1})
    assert dict(force.factory.kwargs) == {"contact_stiffness": 3e2, "horizon": 1}
    with pytest.raises(ValueError, match=r"\['contact_stiffness'\] do not apply to controller 'classical'"):
        resolve_controller("classical").configured("c", agent_kwargs={"contact_stiffness": 3e2})
    with pytest.raises(ValueError, match=r"\['horizon'\] do not apply to controller 'impedance'"):
        resolve_controller("impedance").configured("i", agent_kwargs={"horizon": 1})


def _result(time, force, reference, error_mm, status="ok"):
    n = len(time)
    series = EpisodeSeries(
        time=np.asarray(time, float), force=np.zeros((n, 3)), force_normal=np.asarray(force, float),
        force_reference=np.asarray(reference, float), tool_position=np.zeros((n, 3)),
        position_reference=np.zeros((n, 3)),
        tangential_error=np.column_stack([np.asarray(error_mm, float) / 1000.0, np.zeros(n)]),
        desired_torque=np.zeros((n, 1)), applied_torque=np.zeros((n, 1)), phase=np.zeros(n, int),
        in_contact=np.ones(n, bool), joint_velocity_ratio=np.zeros((n, 1)),
    )
    return EpisodeResult(series, None, status)


def test_per_circle_metrics_split_at_the_period():
    # circles of 1 s from t = 1 s (ω = 2π): force error 1 N in the first, 3 N in the second,
    # and the incomplete third circle is left out
    t = np.arange(0.0, 3.5, 0.01)
    error = np.where(t < 2.0 - 1e-9, 1.0, np.where(t < 3.0 - 1e-9, 3.0, 100.0))
    result = _result(t, 50.0 + error, np.full_like(t, 50.0), np.full_like(t, 2.0))
    values = run_values(result, {"status": "ok"}, "circles", 1.0, 2.0 * math.pi)["values"]
    assert values["force_mae_n"] == pytest.approx([1.0, 3.0])
    assert values["position_mae_mm"] == pytest.approx([2.0, 2.0])


def test_push_metrics_inside_and_outside_the_windows():
    t = np.arange(0.0, 4.0, 0.01)
    inside = (t >= 2.0 - 1e-9) & (t < 2.5 - 1e-9)
    force = np.where(inside, 70.0, 51.0)
    out = run_values(_result(t, force, np.full_like(t, 50.0), np.zeros_like(t)), {"status": "ok"},
                     "pushes", 1.0, 1.0, [(2.0, 2.5)])
    assert out["values"]["force_mae_n@in"] == pytest.approx([20.0])
    assert out["values"]["force_mae_n@out"] == pytest.approx([1.0])
    assert out["values"]["force_max_n@in"] == pytest.approx([70.0])
    assert out["stable"] is True


def test_stability_needs_contact_and_bounded_force():
    t = np.arange(0.0, 2.0, 0.01)
    ref = np.full_like(t, 50.0)
    lifted = np.where((t > 1.5) & (t < 1.6), 0.0, 50.0)  # 10 % of the window off the table
    assert run_values(_result(t, lifted, ref, 0 * t), {"status": "ok"}, "controllers", 1.0, 1.0)["stable"] is False
    spike = np.where(np.isclose(t, 1.5), 101.0, 50.0)
    assert run_values(_result(t, spike, ref, 0 * t), {"status": "ok"}, "controllers", 1.0, 1.0)["stable"] is False
    steady = run_values(_result(t, ref, ref, 0 * t), {"status": "ok"}, "controllers", 1.0, 1.0)
    assert steady["stable"] is True and steady["values"]["force_mae_n"] == [0.0]
    failed = run_values(_result(t, ref, ref, 0 * t, "failed"), {"status": "failed"}, "controllers", 1.0, 1.0)
    assert failed == {"ok": False, "stable": False, "values": {}}


_BAD_AXIS = """\
name: bad-axis
paper_ref: "user example"
description: a plant axis with a value the env refuses
controllers: [hold]
layout: sweep
metrics: [force_mae_n]
grid:
  pid: [true]
  tilts: [0.0]
  seeds: [0]
  max_steps: 10
  sweep:
    AXIS: VALUES
"""


@pytest.mark.parametrize("axis, values, message", [
    ("plant.contact_stiffness", "[-5.0, 10000.0]",
     r"variant 'contact_stiffness=-5': contact_stiffness must be a finite number > 0.0, got -5.0"),
    ("plant.contact_stiffness", "[abc, 10000.0]",
     r"variant 'contact_stiffness=abc': contact_stiffness must be a real number > 0.0, got str 'abc'"),
    ("plant.contact_stiffness", "[.nan]", r"contact_stiffness must be a finite number > 0.0, got nan"),
    ("task.circle_radius", "[.nan, 0.07]", r"variant 'circle_radius=nan': circle_radius must be a finite"),
])
def test_experiment_axis_values_are_checked_before_any_run(tmp_path, capsys, axis, values, message):
    pytest.importorskip("yaml")
    from fbmpc_gym.cli import main

    path = tmp_path / "bad.yaml"
    path.write_text(_BAD_AXIS.replace("AXIS", axis).replace("VALUES", values))
    out = tmp_path / "out"
    assert main(["experiment", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fbmpc experiment: error: experiment 'bad-axis', variant ") and \
        len(err.splitlines()) == 1, err
    assert re.search(message, err), err
    assert not out.exists()


# --------------------------------------------------------------------------- sample cost
def _experiment_table(layout, sample_costs, axes=(), variants=(("", {}),)):
    from fbmpc_gym.evaluation.experiment_tables import ExperimentTable, GroupRow  # noqa: PLC0415

    stats = {"force_mae_n": {"mean": 2.0, "std": 0.5, "max": 3.0, "n": 2}}
    groups = tuple(GroupRow(c, label, True, params, 2, 0, stats)
                   for label, params in variants for c in ("force", "ppo:pretrained"))
    return ExperimentTable("probe", layout, "probe", ("force_mae_n",), axes, groups,
                           {"force": {"force_mae_n": (2.16, None)}}, "the paper", sample_costs)


def test_experiment_tables_end_with_the_sample_cost_row():
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS, SampleCost  # noqa: PLC0415

    costs = {"force": TUNING_SAMPLE_COSTS["force"], "ppo:pretrained": SampleCost(600_000)}
    force = TUNING_SAMPLE_COSTS["force"]
    assert force.label.startswith("≥ ")  # the v0 rounds make it a lower bound
    md = _experiment_table("controllers", costs).to_markdown()
    assert ("| runs ok / failed | 2 / 0 |  | 2 / 0 |  |\n"
            f"| env steps to make it | {force.label} |  | 600 k |  |\n") in md
    assert md.rstrip().endswith("the impedance baseline, the training of a learned agent; "
                                "0 = hand-tuned weights, ≥ a lower bound, — unknown.")
    # a sweep: one table of it after the metrics', the same for every variant
    variants = (("h=1", {"agent.horizon": 1}), ("h=5", {"agent.horizon": 5}))
    swept = _experiment_table("sweep", {"force": costs["force"]}, ("agent.horizon",), variants)
    assert ("**env steps to make it** (every variant)\n\n| metric | force | ppo:pretrained |\n|---|---|---|\n"
            f"| env steps to make it | {force.label} | — |\n") in swept.to_markdown()
    rows = swept.rows()
    assert [(r["variant"], r["sample_cost_env_steps"], r["sample_cost_lower_bound"]) for r in rows] == [
        ("h=1", force.env_steps, True), ("h=1", None, None), ("h=5", force.env_steps, True),
        ("h=5", None, None)]
    assert swept.to_csv().splitlines()[0].endswith(",n_failed,sample_cost_env_steps,sample_cost_lower_bound")
    data = json.loads(swept.to_json())
    assert data["sample_costs"]["force"]["lower_bound"] is True and data["sample_costs"]["ppo:pretrained"] is None


def test_experiment_tables_without_sample_costs_are_as_before():
    table = _experiment_table("controllers", None)
    assert "env steps" not in table.to_markdown().lower()
    assert "sample_cost_env_steps" not in table.rows()[0]
    assert "sample_costs" not in json.loads(table.to_json())
    from fbmpc_gym.evaluation.experiment_tables import build_table  # noqa: PLC0415

    with pytest.raises(TypeError, match="sample_costs must map controller names to SampleCost or None"):
        build_table(EXPERIMENTS["horizon"], EXPERIMENTS["horizon"].quick, {}, [], ".", sample_costs=["force"])
