"""The learning-curve grid: the declared grid, its figures from synthetic run directories
and a reference study, and the grid on a tiny budget (killed in a run and resumed, a flat run
stopped, another grid refused)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from matplotlib.image import imread

from fbmpc_gym.evaluation.store import RunKey
from fbmpc_gym.training.curves import (
    CURVE_METRICS, FlatRule, curve_figure, read_curve, save_curve_figures, seed_band,
)
from fbmpc_gym.training.grid import (
    ABLATION_GRID, CURVE_EVALUATION, CURVE_GRID, FIGURES_DIR, GRID_FILE, GridConfig, GridEntry, collect_curves,
    draw_grid_figures, ended_runs, reference_rows,
)
from fbmpc_gym.training.seeds import EvalSettings, seed_dir
from fakes import run_record as record


# --------------------------------------------------------------------------- figures
def write_curve(run_dir, values, wall_per_eval=100.0, freq=50_000):
    run_dir.mkdir(parents=True)
    with open(run_dir / "evaluations.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["timesteps", "env_steps", "wall_time_s",
                                                    "return_mean", *CURVE_METRICS, "n_failed"])
        writer.writeheader()
        for k, v in enumerate(values):
            writer.writerow({"timesteps": k * freq, "env_steps": 10 * k * freq,
                             "wall_time_s": k * wall_per_eval, "return_mean": -100 * v,
                             **{m: v * (1 + i) for i, m in enumerate(CURVE_METRICS)}, "n_failed": 0})


def synthetic_grid(tmp_path):
    """Two entries of a grid: ppo_force with three seeds (one shorter), sac_force with one,
    and a reference study of two controllers (one of them also on a tilt the grid does not
    evaluate on, which must be left out)."""
    entries = (GridEntry("ppo", "force", 200_000), GridEntry("sac", "force", 200_000, seeds=(0,)))
    config = GridConfig(out_dir=str(tmp_path / "grid"), entries=entries)
    for s, scale in zip((0, 1, 2), (1.0, 1.2, 0.8)):
        values = [scale * v for v in (8.0, 5.0, 4.0, 3.5, 3.4)]
        write_curve(seed_dir(tmp_path / "grid" / "ppo_force", s), values if s != 2 else values[:3])
    write_curve(seed_dir(tmp_path / "grid" / "sac_force", 0), [8.0, 4.0, 3.0], wall_per_eval=300.0)
    study = tmp_path / "study"
    (study / "runs").mkdir(parents=True)
    ev = CURVE_EVALUATION
    for controller, force in (("force", 1.5), ("impedance", 3.0)):
        for tilt in ev.tilts + (0.0,):
            for seed in ev.seeds:
                r = {**record(seed, tilt, force if tilt != 0.0 else 99.0, 2.0, 60.0),
                     "controller": controller}
                (study / "runs" / f"{RunKey.from_record(r).stem}.json").write_text(json.dumps(r))
    return config, study


def test_grid_figures_from_synthetic_run_directories(tmp_path):
    config, study = synthetic_grid(tmp_path)
    curves = collect_curves(config.out_dir, config.entries)
    assert [len(runs) for runs in curves.values()] == [3, 1]
    x, mean, low, high, n = seed_band(curves["ppo_force"], "force_mae_n", "env_steps")
    np.testing.assert_array_equal(n, [3, 3, 3, 2, 2])  # seed 2 stopped after 3 evaluations
    assert mean[0] == pytest.approx(2 * 8.0) and low[0] == pytest.approx(2 * 6.4)
    assert ended_runs(config.out_dir, config.entries) == {"ppo_force": [False] * 3, "sac_force": [False]}
    # seed 2 ended flat: it holds its last value (0.8 * 4.0) at the later steps
    (seed_dir(tmp_path / "grid" / "ppo_force", 2) / "run.json").write_text('{"status": "done"}')
    ended = ended_runs(config.out_dir, config.entries)
    assert ended == {"ppo_force": [False, False, True], "sac_force": [False]}
    _, held, held_low, _, held_n = seed_band(curves["ppo_force"], "force_mae_n", "env_steps",
                                             ended["ppo_force"])
    np.testing.assert_array_equal(held_n, [3, 3, 3, 3, 3])
    assert held[3] == pytest.approx(2 * (3.5 + 1.2 * 3.5 + 0.8 * 4.0) / 3)
    assert held_low[4] == pytest.approx(2 * 3.2) and held[:3] == pytest.approx(mean[:3])
    title = curve_figure(curves, "force_mae_n", ended=ended).axes[0].get_title()
    assert title.endswith("an ended seed holds its last value")
    # every seed ended at the same step: nothing is held, and the title says nothing of it
    same = {"ppo_force": [rows[:3] for rows in curves["ppo_force"]]}
    assert "holds" not in curve_figure(same, "force_mae_n", ended={"ppo_force": [True] * 3}).axes[0].get_title()
    refs = reference_rows(study, config.evaluation.tilts, config.evaluation.seeds)
    assert set(refs) == {"force", "impedance"}
    assert refs["force"]["force_mae_n"] == pytest.approx(1.5)  # the tilt-0 runs left out
    assert refs["force"]["objective"] == pytest.approx(3.5)
    with pytest.raises(ValueError, match="holds no run on tilts"):
        reference_rows(study, (1.0,), (7,))

    paths = draw_grid_figures(config, study)
    assert len(paths) == 2 * len(CURVE_METRICS)
    names = {p.name for p in paths}
    assert {"force_mae_n_vs_env_steps.png", "force_mae_n_vs_wall_time.png",
            "landing_overshoot_n_vs_env_steps.png", "liftoff_samples_vs_wall_time.png"} <= names
    image = imread(paths[0])
    assert image.shape[0] > 300 and image.shape[1] > 500 and image[..., :3].std() > 0.05
    # the figure's lines: one per entry, one per reference
    fig = curve_figure(curves, "force_mae_n", "env_steps",
                       {"force MPC": refs["force"], "impedance baseline": refs["impedance"]})
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["ppo_force (3 seeds)", "sac_force (1 seed)", "force MPC (1.5)",
                      "impedance baseline (3)"]
    hlines = [line for line in ax.get_lines() if len(set(line.get_ydata())) == 1]
    assert sorted(line.get_ydata()[0] for line in hlines) == [1.5, 3.0]
    assert ax.get_xlabel() == "env steps (2 ms each)"


def test_grid_figures_without_runs_or_reference(tmp_path):
    config = GridConfig(out_dir=str(tmp_path / "empty"))
    assert draw_grid_figures(config) == []  # nothing trained yet
    write_curve(seed_dir(tmp_path / "empty" / "ppo_force", 1), [5.0, 4.0])
    paths = draw_grid_figures(config, metrics=("objective",))  # no reference study: curves alone
    assert [p.name for p in paths] == ["objective_vs_env_steps.png", "objective_vs_wall_time.png"]
    assert paths[0].parent == tmp_path / "empty" / FIGURES_DIR
    assert len(save_curve_figures(collect_curves(config.out_dir, CURVE_GRID), tmp_path / "f",
                                  metrics=("objective",), x_axes=("timesteps",))) == 1


# --------------------------------------------------------------------------- the grid
@pytest.mark.parametrize("kwargs, error, match", [
    ({"entries": ()}, ValueError, "entries must be a non-empty tuple of GridEntry"),
    ({"entries": (GridEntry("ppo", "force", 10), GridEntry("ppo", "force", 20))}, ValueError,
     "must not repeat a name"),
    ({"checkpoint_freq": 0}, ValueError, "checkpoint_freq must be an int >= 1"),
    ({"workers": 0}, ValueError, "workers must be an int >= 1"),
    ({"evaluation": {"eval_freq": 10}}, TypeError, "evaluation must be an EvalSettings"),
    ({"preset": "fast"}, ValueError, "preset must be one of"),
])
def test_grid_config_errors_name_the_parameter(tmp_path, kwargs, error, match):
    with pytest.raises(error, match=match):
        GridConfig(out_dir=str(tmp_path), **kwargs)


@pytest.mark.parametrize("kwargs, match", [
    ({"algo": "dqn"}, "algo must be one of"),
    ({"state_variant": "velocity"}, "state_variant must be one of"),
    ({"timesteps": 0}, "timesteps must be an int >= 1"),
    ({"seeds": ()}, "seeds must be a non-empty tuple"),
    ({"seeds": (1, 1)}, "seeds must not repeat"),
    ({"label": "Metric-Reward"}, "label must be words of a-z and 0-9 joined by '_'"),
    ({"label": "_"}, "label must be words"),
    ({"label": "métrique"}, "label must be words"),
    ({"force_weight": -0.1}, "force_weight must be a finite number >= 0"),
    ({"action": "joint_targets"}, "action must be one of"),
])
def test_grid_entry_errors_name_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridEntry(**{"algo": "ppo", "state_variant": "force", "timesteps": 10, **kwargs})


def test_declared_grid_and_its_evaluation_episodes_are_outside_every_published_table():
    assert [(e.name, e.timesteps, e.seeds) for e in CURVE_GRID] == [
        ("ppo_classical", 1_000_000, (0, 1, 2)), ("ppo_torque", 1_000_000, (0, 1, 2)),
        ("ppo_force", 1_000_000, (0, 1, 2)), ("sac_force", 300_000, (0, 1, 2))]
    from fbmpc_gym.evaluation.studies import StudyConfig
    from fbmpc_gym.training.sweeps import SWEEP_RUNS

    study = StudyConfig(out_dir="x")
    ev = CURVE_EVALUATION
    assert not set(ev.tilts) & set(study.tilts) and not set(ev.seeds) & set(study.seeds)
    assert not set(ev.seeds) & (set(range(100, 120)) | {s for _, s in SWEEP_RUNS})
    assert ev.eval_freq == 50_000 and ev.stop_when_flat == FlatRule()
    configs = GridConfig(out_dir="g").train_configs()
    assert [(c.algo, c.state_variant, c.seed) for c in configs[:5]] == [
        ("ppo", "classical", 0), ("ppo", "torque", 0), ("ppo", "force", 0), ("sac", "force", 0),
        ("ppo", "classical", 1)]
    assert all(c.checkpoint_freq == 50_000 for c in configs) and len(configs) == 12


def test_ablation_grid_changes_only_the_reward_weight_or_the_base_law():
    from fbmpc_gym.agents.wrappers import WrapperConfig
    from fbmpc_gym.training.trainer import METRIC_FORCE_WEIGHT, load_hyperparams

    assert [e.name for e in ABLATION_GRID] == [
        "ppo_force_metric_reward", "ppo_classical_metric_reward", "ppo_force_force_feedback_base"]
    configs = {c.out_dir: c for c in GridConfig(out_dir="g", entries=ABLATION_GRID).train_configs()}
    assert len(configs) == 9
    shipped = WrapperConfig(**load_hyperparams("ppo")["wrapper"])
    for out_dir, c in configs.items():
        assert c.timesteps == 1_000_000 and c.checkpoint_freq == 50_000 and c.n_envs == 1
        if "metric_reward" in out_dir:
            assert c.force_weight == METRIC_FORCE_WEIGHT and c.wrapper is None
            assert c.env_kwargs() == {**plain_kwargs(c), "force_weight": METRIC_FORCE_WEIGHT}
        else:
            assert c.force_weight is None and c.state_variant == "force"
            assert c.wrapper == WrapperConfig(**{**shipped.as_dict(), "action": "impedance_force_feedback"})
    # the grid declared before the options existed keeps its identity
    keys = {k for e in GridConfig(out_dir="g").identity()["entries"] for k in e}
    assert keys == {"algo", "state_variant", "timesteps", "seeds", "hyperparams_file"}


def plain_kwargs(config):
    return {"state_variant": config.state_variant, "torque_pid": True, "preset": "paper"}


pytest.importorskip("stable_baselines3")

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from fbmpc_gym import ENV_ID  # noqa: E402
from fbmpc_gym.training import seeds as seeds_module  # noqa: E402
from fbmpc_gym.training.grid import run_grid  # noqa: E402

# PPO in 32-step rollouts, 100-step episodes (50 env steps per policy step)
TINY_GRID_PPO = f"{ENV_ID}:\n" + """\
  n_timesteps: 96
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper:
    - fbmpc_gym.agents.wrappers.rl_wrappers: {action: impedance_residual, decimation: 50}
  n_steps: 32
  batch_size: 16
  n_epochs: 1
  gamma: 0.98
  policy_kwargs: {net_arch: [16, 16]}
"""
# one evaluation episode of 3.02 s: the metrics' window (t >= 3 s) holds 10 samples
TINY_EVALUATION = EvalSettings(eval_freq=32, tilts=(5.0,), seeds=(300,), max_steps=1510)


class KillAt(BaseCallback):
    """The process is killed once ``at`` policy steps are reached."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def _on_step(self):
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


def tiny_grid(tmp_path, name, **kwargs):
    hyperparams = tmp_path / "ppo.yaml"
    hyperparams.write_text(TINY_GRID_PPO)
    entry = GridEntry("ppo", "force", 96, seeds=(0,), hyperparams_file=str(hyperparams))
    return GridConfig(out_dir=str(tmp_path / name), entries=(entry,),
                      **{"evaluation": TINY_EVALUATION, "checkpoint_freq": 32, **kwargs})


def without_wall_time(run_dir):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in read_curve(run_dir)]


def kill_and_resume(tmp_path, monkeypatch, name, kill_at=50):
    """Run the tiny grid into ``name``, killed at ``kill_at`` policy steps, then the same
    call again; return its run directory."""
    config = tiny_grid(tmp_path, name)
    plain = seeds_module.evaluation_callbacks
    monkeypatch.setattr(seeds_module, "evaluation_callbacks",
                        lambda evaluation, verbose=0: plain(evaluation, verbose) + [KillAt(kill_at)])
    with pytest.raises(KeyboardInterrupt):
        run_grid(config, reference=False, figures=False, verbose=0)
    monkeypatch.setattr(seeds_module, "evaluation_callbacks", plain)
    run = config.run_dir(config.entries[0], 0)
    assert [r["timesteps"] for r in read_curve(run)] == [0, 32]
    assert not (run / "run.json").exists()
    outcome = run_grid(config, reference=False, figures=False, verbose=0)  # the same call again
    assert (outcome.n_new, outcome.n_skipped, outcome.n_failed) == (1, 0, 0)
    return config, run


def test_grid_killed_in_a_run_resumes_it_and_skips_it_once_ended(tmp_path, monkeypatch):
    config, run = kill_and_resume(tmp_path, monkeypatch, "killed")
    summary = json.loads((run / "run.json").read_text())
    assert summary["resumed_from"] == 32 and summary["timesteps"] == 96
    assert summary["stopped"] == "budget" and summary["flat_at"] is None
    assert [r["timesteps"] for r in read_curve(run)] == [0, 32, 64, 96]
    saved = (run / "model.zip").stat().st_mtime_ns
    outcome = run_grid(config, reference=False, figures=False, verbose=0)  # ended: nothing to do
    assert (outcome.n_new, outcome.n_skipped, outcome.figures) == (0, 1, ())
    assert (run / "model.zip").stat().st_mtime_ns == saved
    assert json.loads((tmp_path / "killed" / "runs.json").read_text())["runs"][0]["status"] == "done"
    other = tiny_grid(tmp_path, "killed", checkpoint_freq=64)
    with pytest.raises(ValueError, match="holds another grid \\(its checkpoint_freq differ"):
        run_grid(other, reference=False, figures=False, verbose=0)


@pytest.mark.slow
def test_grid_resumed_run_has_the_uninterrupted_curve_and_parameters(tmp_path, monkeypatch):
    from stable_baselines3 import PPO

    straight = tiny_grid(tmp_path, "straight")
    outcome = run_grid(straight, reference=False, verbose=0)
    run = straight.run_dir(straight.entries[0], 0)
    assert len(outcome.figures) == 2 * len(CURVE_METRICS)
    _, resumed = kill_and_resume(tmp_path, monkeypatch, "killed")
    assert without_wall_time(resumed) == without_wall_time(run)
    a, b = (PPO.load(d / "model.zip", device="cpu").policy.state_dict() for d in (run, resumed))
    assert all(a[k].numpy().tobytes() == b[k].numpy().tobytes() for k in a)


def test_grid_trains_only_the_named_entries_and_refuses_an_unknown_one(tmp_path):
    import dataclasses

    config = tiny_grid(tmp_path, "some")
    force = dataclasses.replace(config.entries[0], timesteps=32)  # one rollout, two evaluations
    classical = dataclasses.replace(force, state_variant="classical")
    config = dataclasses.replace(config, entries=(force, classical))
    with pytest.raises(ValueError, match=r"entries: \['ppo_torque'\] are not entries"):
        run_grid(config, entries=["ppo_torque"], reference=False, figures=False, verbose=0)
    with pytest.raises(ValueError, match=r"entries must name at least one entry"):
        run_grid(config, entries=[], reference=False, figures=False, verbose=0)
    with pytest.raises(TypeError, match=r"entries must be a collection of entry names"):
        run_grid(config, entries=force.name, reference=False, figures=False, verbose=0)
    assert not (tmp_path / "some").exists()
    outcome = run_grid(config, entries=[force.name], reference=False, figures=False, verbose=0)
    assert (outcome.n_new, outcome.n_skipped, outcome.n_failed) == (1, 0, 0)
    assert (config.run_dir(force, 0) / "run.json").exists()
    assert not config.run_dir(classical, 0).exists()
    assert [r["seed"] for r in outcome.runs] == [0]  # the grid's runs that exist


def test_grid_stops_a_flat_run_and_a_rerun_keeps_it_stopped(tmp_path):
    import dataclasses

    flat = dataclasses.replace(TINY_EVALUATION, stop_when_flat=FlatRule(window=2, tolerance=1e6))
    config = tiny_grid(tmp_path, "flat", evaluation=flat)
    run_grid(config, reference=False, figures=False, verbose=0)
    run = config.run_dir(config.entries[0], 0)
    assert [r["timesteps"] for r in read_curve(run)] == [0, 32, 64]  # flat at its 2nd after 0
    summary = json.loads((run / "run.json").read_text())
    assert summary["stopped"] == "flat" and summary["flat_at"] == 64 and summary["timesteps"] == 64
    outcome = run_grid(config, reference=False, figures=False, verbose=0)
    assert (outcome.n_new, outcome.n_skipped) == (0, 1)
    assert json.loads((tmp_path / "flat" / GRID_FILE).read_text())["evaluation"]["stop_when_flat"] == {
        "metric": "objective", "window": 2, "tolerance": 1e6}
