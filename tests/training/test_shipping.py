"""Shipping a grid's plateau agents: the seed chosen on the grid's own evaluations, the
files copied, the agent of an earlier env version kept under its version, and the README's
numbers read from the run."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("yaml")

from fbmpc_gym.training.curves import read_curve  # noqa: E402
from fbmpc_gym.training.grid import CURVE_EVALUATION, GridConfig, GridEntry  # noqa: E402
from fbmpc_gym.training.seeds import seed_dir  # noqa: E402
from fbmpc_gym.training.shipping import (  # noqa: E402
    SHIPPED_FILES, choose_seed, failure_modes, ship_agent, ship_grid,
)
from test_grid import write_curve  # noqa: E402

ENTRY = GridEntry("ppo", "force", 200_000)


def config_yaml(env_id):
    ev = CURVE_EVALUATION
    return (f"algo: ppo\nenv_id: {env_id}\nenv_kwargs:\n  state_variant: force\n  torque_pid: true\n"
            "wrapper:\n  action: impedance_residual\n  decimation: 10\n"
            f"evaluation:\n- eval_freq: {ev.eval_freq}\n  tilts: [5.0, -3.0]\n  seeds: [300, 301]\n")


def fake_run(directory, values, ended=True, env_id="fbmpc_gym/IiwaPolishing-v1"):
    write_curve(directory, values)
    (directory / "config.yaml").write_text(config_yaml(env_id))
    (directory / "model.zip").write_bytes(b"model of " + str(directory).encode())
    (directory / "vecnormalize.json").write_text("{}")
    rows = read_curve(directory)
    run = {"status": "done" if ended else "running", "timesteps": rows[-1]["timesteps"],
           "env_steps": rows[-1]["env_steps"], "wall_time_s": 1234.5, "stopped": "flat",
           "baseline": {"objective": 7.5, "force_mae_n": 3.0, "liftoff_samples": 319.0}}
    (directory / "run.json").write_text(json.dumps(run))


@pytest.fixture
def grid(tmp_path):
    config = GridConfig(out_dir=str(tmp_path / "grid"), entries=(ENTRY,))
    for seed, scale, ended in ((0, 1.0, True), (1, 0.8, True), (2, 0.5, False)):
        fake_run(seed_dir(tmp_path / "grid" / ENTRY.name, seed),
                 [scale * v for v in (8.0, 5.0, 4.0)], ended)
    return config


def test_the_lowest_j_of_the_ended_seeds_is_chosen_and_a_running_seed_stops_the_choice(grid):
    with pytest.raises(ValueError, match=r"ppo_force: seeds \[2\] of \[0, 1, 2\] have not ended"):
        choose_seed(grid, ENTRY)
    choice = choose_seed(grid, ENTRY, require_all=False)
    # seed 2 scores lowest but is still running: seed 1 (J 3.2 against 4.0)
    assert choice.seed == 1 and sorted(choice.last_evaluations) == [0, 1]
    assert choice.last_evaluations[1]["objective"] == pytest.approx(0.8 * 4.0)


def test_shipping_copies_the_run_and_moves_the_earlier_version_aside(grid, tmp_path):
    root = tmp_path / "pretrained"
    fake_run(root / "ppo_force", [9.0, 6.0], env_id="fbmpc_gym/IiwaPolishing-v0")
    old_model = (root / "ppo_force" / "model.zip").read_bytes()
    choice = choose_seed(grid, ENTRY, require_all=False)
    dest = ship_agent(choice, root, command="learning_curves.py run --out OUT")
    assert dest == root / "ppo_force"
    assert (dest / "model.zip").read_bytes() == (choice.run_dir / "model.zip").read_bytes()
    assert (root / "v0" / "ppo_force" / "model.zip").read_bytes() == old_model
    assert {p.name for p in dest.iterdir()} == {f for f in SHIPPED_FILES
                                                 if (choice.run_dir / f).exists()} | {"README.md"}
    readme = (dest / "README.md").read_text()
    assert "Seed 1 of the grid entry `ppo_force` (2 of its seeds 0, 1, 2 ended)" in readme and "| **1** |" in readme
    assert "tilts 5, -3°, reset seeds 300, 301" in readme and "1,234 s" in readme
    assert "learning_curves.py run --out OUT" in readme
    # a second shipping on the same env version replaces the agent and keeps the archive
    ship_agent(choice, root)
    assert (root / "v0" / "ppo_force" / "model.zip").read_bytes() == old_model
    assert sorted(p.name for p in root.iterdir()) == ["ppo_force", "v0"]  # no partial left


def listing(path):
    return sorted((str(p.relative_to(path)), p.stat().st_size) for p in path.rglob("*"))


def test_refusals_write_nothing(grid, tmp_path):
    root = tmp_path / "pretrained"
    root.mkdir()
    grid_before = listing(tmp_path / "grid")
    choice = choose_seed(grid, ENTRY, require_all=False)
    with pytest.raises(ValueError, match="inside or around the grid"):
        ship_agent(choice, tmp_path / "grid")  # OUT/ppo_force is the entry's seeds
    with pytest.raises(ValueError, match="inside or around the grid"):
        ship_agent(choice, choice.run_dir)
    assert listing(tmp_path / "grid") == grid_before
    # a second entry with every seed ended: ship_grid still stops on the first one's seed 2
    other = GridEntry("ppo", "classical", 200_000)
    for seed in other.seeds:
        fake_run(seed_dir(tmp_path / "grid" / other.name, seed), [6.0, 5.0])
    two = GridConfig(out_dir=grid.out_dir, entries=(other, ENTRY))
    with pytest.raises(ValueError, match=r"ppo_force: seeds \[2\]"):
        ship_grid(two, root)
    with pytest.raises(ValueError, match="entries must name at least one entry"):
        ship_grid(two, root, entries=[])
    # the archive's place taken: refused before the first entry is copied
    fake_run(root / "ppo_force", [9.0], env_id="fbmpc_gym/IiwaPolishing-v0")
    fake_run(root / "v0" / "ppo_force", [9.0], env_id="fbmpc_gym/IiwaPolishing-v0")
    root_before = listing(root)
    with pytest.raises(ValueError, match="has nowhere to go"):
        ship_grid(two, root, require_all=False)
    assert listing(root) == root_before
    (choice.run_dir / "vecnormalize.json").unlink()
    with pytest.raises(ValueError, match=r"lacks \['vecnormalize.json'\]"):
        ship_agent(choice, tmp_path / "elsewhere")
    assert not (tmp_path / "elsewhere").exists()


def test_a_seed_without_a_finite_j_is_not_chosen(tmp_path):
    config = GridConfig(out_dir=str(tmp_path / "grid"), entries=(GridEntry("ppo", "force", 10, seeds=(0,)),))
    fake_run(seed_dir(tmp_path / "grid" / "ppo_force", 0), [float("nan")])
    with pytest.raises(ValueError, match="no ended seed has a finite J"):
        choose_seed(config, config.entries[0])


def test_failure_modes_name_the_event_metrics_with_their_numbers():
    row = {"n_failed": 0, "liftoff_samples": 308.25, "landing_overshoot_n": 6.5,
           "circle_start_error_n": 9.79, "break_pct": 0.0}
    modes = failure_modes(row, {"liftoff_samples": 319.25})
    assert len(modes) == 3
    assert "308.2 samples of 2 ms per episode on average (the zero residual: 319.2 samples)" in modes[0]
    assert "6.50 N" in modes[1] and "9.79 N, above 8 N" in modes[2]
    assert failure_modes({"n_failed": 0, "liftoff_samples": 0.0, "landing_overshoot_n": 1.0,
                          "circle_start_error_n": 4.0, "break_pct": 0.0}) == [
        "None of the event metrics' limits is crossed on the evaluation episodes."]
    # an older run's missing columns are "not measured", never "not crossed"
    assert failure_modes({"n_failed": 0, "liftoff_samples": float("nan")})[0].startswith(
        "**Not measured:** liftoff_samples, landing_overshoot_n, circle_start_error_n, break_pct")
