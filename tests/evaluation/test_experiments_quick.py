"""`fbmpc experiment NAME --quick` for every experiment, and a user's experiment file.

An experiment whose env features are not in this install (the task options, pushes and
hardware effects of the env side) is skipped with the missing features as the reason; they
run as soon as the env provides them.
"""

from __future__ import annotations

import json
import re
import time

import pytest

from fbmpc_gym.cli import main
from fbmpc_gym.evaluation.experiments import EXPERIMENTS, missing_features, run_experiment

# the slower quick runs; force-tracking and fast-circle-pushes stay in the default suite
SLOW = {"slow-circle-tilt", "fast-circle-tilt", "hardware-effects"}


def _skip_without_env_features(name: str) -> None:
    missing = missing_features(EXPERIMENTS[name], quick=True)
    if missing:
        pytest.skip(f"{name} needs env features not in this install: {', '.join(missing)}")


def _force_tracking(table):
    row = next(line for line in table.to_markdown().splitlines() if line.startswith("| E_λ"))
    assert [c.strip() for c in row.split("|")[3:8:2]] == ["2.76", "2.70", "2.16"]


def _pushes(table):
    for g in table.groups:  # both windows measured for every run (the fast circle bounces,
        assert g.stats["force_mae_n@in"]["n"] == g.stats["force_mae_n@out"]["n"] == g.n_ok
        assert 0.0 < g.stats["force_mae_n@in"]["mean"] < 50.0  # so no stability claim here)


def _horizon(table):
    short = table.group("force", "horizon=1,node_dt=0.003")
    nominal = table.group("force", "horizon=5,node_dt=0.003")
    assert nominal.stats["stable_pct"]["mean"] == 100.0 and nominal.n_failed == 0
    if short.n_ok:
        # the table reports both solve times; which is faster is the benchmarks' to measure
        # (a timed assertion failed once in make test at 0.28 against 0.21 ms, and passed again)
        for group in (short, nominal):
            assert 0.0 < group.stats["solve_time_ms"]["mean"] < 50.0
    else:  # the paper's claim: N = 1 destabilises the force-feedback MPC
        assert short.stats["stable_pct"]["mean"] == 0.0 and short.failures


def _stiffness(table):
    cells = {g.variant: g.stats["force_mae_n"]["mean"] for g in table.groups}
    assert len(cells) == 4
    # A contact model 33x softer than the plant (K = 300 against 1e4 N/m) is the one cell the
    # force-feedback MPC's 2 Hz disturbance observer makes worse: E_λ 6.2 N without it, 9.0 /
    # 11.2 / 26.6 N at 0.5 / 1 / 2 Hz (these 4 s runs, seed 0); bounded, not hidden
    assert 0.0 < cells.pop("contact_stiffness=300,contact_stiffness=10000") < 40.0  # agent, plant
    assert all(0.0 < c < 20.0 for c in cells.values()), cells


CHECKS = {"force-tracking": _force_tracking, "fast-circle-pushes": _pushes, "horizon": _horizon,
          "stiffness": _stiffness}
"""Checks of one experiment's quick table, beside the common ones."""


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in EXPERIMENTS])
def test_quick_run_of_every_experiment(name, tmp_path):
    _skip_without_env_features(name)
    experiment = EXPERIMENTS[name]
    start = time.perf_counter()
    outcome = run_experiment(experiment, tmp_path / name, quick=True, progress=False)
    wall = time.perf_counter() - start
    grid = experiment.quick
    n_runs = (len(experiment.controllers_of(grid)) * len(grid.variants) * len(grid.pid)
              * len(grid.tilts) * len(grid.seeds))
    assert len(outcome.study.records) == n_runs
    for r in outcome.study.records:  # every run saved: ok, or failed with its reason
        assert r["status"] == "ok" or r["reason"]
    table = outcome.table
    assert len(table.groups) == len(experiment.controllers_of(grid)) * len(grid.variants) * len(grid.pid)
    text = (tmp_path / name / "experiment.md").read_text()
    assert experiment.paper_ref in text
    # every controller of the paper's experiments is tuned: a lower bound or a count, never "—"
    cost_row = next(line for line in text.splitlines() if line.startswith("| env steps to make it |"))
    assert "—" not in cost_row and cost_row.count(" M ") == len(experiment.controllers_of(grid)), cost_row
    for f in outcome.files:
        assert (tmp_path / name).joinpath(f).exists()
    assert any(f.endswith(".png") for f in outcome.files)
    if experiment.layout in ("controllers", "circles", "pushes"):
        assert "(hardware)" in text
        fast = experiment.task.get("circle_angular_speed", 3.0) > 3.0
        for g in table.groups:  # the MPCs finish the nominal quick runs
            assert g.n_failed == 0
            suffix = "@out" if experiment.layout == "pushes" else ""
            # On the 6 rad/s circle every controller's contact bounces at 12-21 Hz on the
            # default tip (E_λ 14-28 N, the impedance baseline too: its ball leaves the table
            # above about 0.3 m/s, docs/contact.md): bound the tracking, not the force.
            metric, bound = ("position_mae_mm", 20.0) if fast else ("force_mae_n", 20.0)
            assert 0.0 < g.stats[metric + suffix]["mean"] < bound, (g.controller, g.stats)
    CHECKS.get(name, lambda t: None)(table)
    print(f"{name} --quick: {n_runs} runs, {wall:.1f} s")


_USER_EXPERIMENT = """\
name: my-plant-stiffness
paper_ref: "user example"
description: the classical MPC on a softer and a stiffer table
controllers: [classical]
layout: sweep
metrics: [force_mae_n, position_mae_mm, solve_time_ms]
grid:
  seeds: [0, 1, 2]
  sweep:
    plant.contact_stiffness: [5000.0, 10000.0]
quick:
  seeds: [0]
  max_steps: 1700
  sweep:
    plant.contact_stiffness: [5000.0, 10000.0]
"""


def test_user_yaml_experiment_runs_with_quick_and_resumes(tmp_path, capsys):
    pytest.importorskip("yaml")
    path = tmp_path / "mine.yaml"
    path.write_text(_USER_EXPERIMENT)
    out = tmp_path / "out"
    args = ["experiment", str(path), "--quick", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "contact_stiffness=5000" in printed and "contact_stiffness=10000" in printed
    assert re.search(r"new runs: 2, skipped \(already saved\): 0, failed: 0", printed)
    table = json.loads((out / "experiment.json").read_text())
    means = {g["variant"]: g["stats"]["force_mae_n"]["mean"] for g in table["groups"]}
    assert len(means) == 2 and all(0.0 < m < 20.0 for m in means.values())
    assert means["contact_stiffness=5000"] != means["contact_stiffness=10000"]  # the plant changed
    # the plant's variants share the classical MPC's weights, so its cost
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS  # noqa: PLC0415
    classical = TUNING_SAMPLE_COSTS["classical"]
    assert table["sample_costs"]["classical"]["env_steps"] == classical.env_steps
    assert f"| env steps to make it | {classical.label} |" in (out / "experiment.md").read_text()
    assert main(args) == 0  # resumed: nothing runs again
    assert "new runs: 0, skipped (already saved): 2" in capsys.readouterr().out
    path.write_text(_USER_EXPERIMENT.replace("5000.0, 10000.0]\n", "3000.0]\n"))
    assert main(args) == 2  # another definition in the same --out
    assert "holds runs of another definition" in capsys.readouterr().err


def test_cli_list_and_errors(capsys, tmp_path):
    assert main(["experiment", "--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listed] == list(EXPERIMENTS)
    assert main(["experiment"]) == 2
    assert "NAME: give an experiment" in capsys.readouterr().err
    assert main(["experiment", "horizon", "--workers", "0", "--out", str(tmp_path / "h")]) == 2
    assert "--workers" in capsys.readouterr().err
    assert not (tmp_path / "h").exists()


def test_the_v1_tip_stops_the_fast_circles_bounce():
    """The force-feedback MPC on 0.7 s of the 6 rad/s circle from t = 3.3 s (seed 0, 4°
    tilt): v0's tip hops (E_λ 26.1 N, 1.1 % out of contact, measured) and v1's tracks: the
    bounce is the tip's, not the controller's."""
    import gymnasium as gym

    import fbmpc_gym
    from fbmpc_gym.evaluation import MetricsConfig, run_episode
    from fbmpc_gym.evaluation.registry import resolve_controller

    spec = resolve_controller("force")
    errors = {}
    for env_id in (fbmpc_gym.ENV_ID_V0, fbmpc_gym.ENV_ID):
        env = gym.make(env_id, state_variant="force", task={"circle_angular_speed": 6.0})
        result = run_episode(env, spec.build(env), seed=0, options={"tilt_deg": 4.0}, max_steps=2000,
                             metrics_config=MetricsConfig(t_start=3.3))
        env.close()
        assert result.status == "ok", result.reason
        errors[env_id] = result.metrics.force_mae_n
    assert errors[fbmpc_gym.ENV_ID_V0] > 10.0 and errors[fbmpc_gym.ENV_ID] < 5.0, errors
