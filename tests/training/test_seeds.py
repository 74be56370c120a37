"""``fbmpc train --seeds``: seed ranges (bad ones named), two seeds in parallel on the pool
(a failed seed recorded with its reason, a re-run that trains only it) and on a local Ray
runtime (loopback, shut down), one torch thread per task."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from fbmpc_gym.agents.rl import CONFIG_FILE
from fbmpc_gym.training.trainer import TrainConfig  # noqa: E402
from fbmpc_gym.cli import main  # noqa: E402
from fbmpc_gym.training.seeds import (  # noqa: E402
    RUN_FILE, SEEDS_FILE, seed_dir, train_seeds,
)

# The forms of --seeds (counts, lists, ranges): tests/test_option_lists.py.


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "4-0"], "fbmpc train: error: --seeds: the range '4-0' is empty"),
    (["--seeds", "0-1", "--seed", "3"], "--seed and --seeds exclude each other"),
    (["--backend", "ray"], "--backend ray and --address train seeds in parallel: give --seeds"),
    (["--seeds", "0-1", "--workers", "0"], "--workers must be an int >= 1, got 0"),
    (["--seeds", "0-1", "--address", "auto"], "address (--address) needs backend 'ray'"),
    (["--eval-max-steps", "1000"], "--eval-max-steps must be an int >= 1510, got 1000"),
])
def test_cli_train_seeds_errors_name_the_option_before_writing(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    assert main(["train", "--algo", "ppo", "--out", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    if "--address" not in argv:  # checked by train_seeds, after --out is made
        assert not out.exists()


def _policy_weights(run: Path) -> bytes:
    with zipfile.ZipFile(run / "model.zip") as archive:
        return archive.read("policy.pth")


def test_two_seeds_on_the_pool_record_a_failure_and_a_rerun_trains_only_it(tmp_path, tiny_yaml, capsys):
    out = tmp_path / "seeds"
    blocker = seed_dir(out, 1) / "vecnormalize.json"
    blocker.mkdir(parents=True)  # seed 1 cannot save its statistics: it fails after training
    argv = ["train", "--algo", "ppo", "--hyperparams", str(tiny_yaml), "--seeds", "0-1",
            "--workers", "2", "--eval-freq", "100000", "--eval-tilts", "0", "--eval-max-steps",
            "1600", "--no-progress", "--out", str(out)]
    assert main(argv) == 1
    printed = capsys.readouterr().out
    assert "new seeds: 2, skipped (already trained): 0, failed: 1" in printed
    first = json.loads((seed_dir(out, 0) / RUN_FILE).read_text())
    failed = json.loads((seed_dir(out, 1) / RUN_FILE).read_text())
    assert first["status"] == "done" and first["timesteps"] == 64 and first["torch_threads"] == 1
    assert first["last_eval"]["timesteps"] == 64 and first["last_eval"]["n_failed"] == 0
    assert failed["status"] == "failed" and "vecnormalize.json" in failed["reason"]
    assert failed["reason"].startswith(("IsADirectoryError", "OSError"))
    summary = json.loads((out / SEEDS_FILE).read_text())
    assert [r["status"] for r in summary["runs"]] == ["done", "failed"]

    blocker.rmdir()
    saved = (seed_dir(out, 0) / "model.zip").stat().st_mtime_ns
    assert main(argv) == 0
    assert "new seeds: 1, skipped (already trained): 1, failed: 0" in capsys.readouterr().out
    assert (seed_dir(out, 0) / "model.zip").stat().st_mtime_ns == saved  # not trained again
    second = json.loads((seed_dir(out, 1) / RUN_FILE).read_text())
    assert second["status"] == "done" and second["seed"] == 1
    assert _policy_weights(seed_dir(out, 0)) != _policy_weights(seed_dir(out, 1))


@pytest.mark.slow
def test_two_seeds_on_a_local_ray_runtime(tmp_path, tiny_yaml, monkeypatch):
    ray = pytest.importorskip("ray")
    # a cluster named by RAY_ADDRESS must not be joined: the runtime is a new, local one
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    config = TrainConfig(algo="ppo", hyperparams_file=str(tiny_yaml), progress_bar=False)
    outcome = train_seeds(config, (0, 1), tmp_path / "ray", evaluation=None, backend="ray",
                          workers=2)
    assert not ray.is_initialized()  # the runtime it started is shut down
    assert outcome.n_new == 2 and outcome.n_failed == 0
    assert outcome.backend_info["cpus"] == 2
    assert outcome.backend_info["tasks"]["lost"] == 0
    assert outcome.backend_info["tasks"]["per_node"] == {"127.0.0.1": 2}
    for run, seed in zip(outcome.runs, (0, 1)):
        assert run["status"] == "done" and run["seed"] == seed and run["torch_threads"] == 1
        assert (seed_dir(tmp_path / "ray", seed) / "model.zip").is_file()
    again = train_seeds(config, (0, 1), tmp_path / "ray", evaluation=None, backend="ray", workers=2)
    assert (again.n_new, again.n_skipped) == (0, 2) and "cpus" not in again.backend_info


@pytest.mark.slow
def test_ctrl_c_stops_every_seed_keeps_the_finished_one_and_a_rerun_resumes(tmp_path, tiny_yaml,
                                                                            capsys, ctrl_c):
    out = tmp_path / "seeds"
    argv = ["train", "--algo", "ppo", "--hyperparams", str(tiny_yaml), "--workers", "2",
            "--eval-freq", "100000", "--eval-tilts", "0", "--no-progress", "--out", str(out)]
    assert main([*argv, "--seeds", "0-0"]) == 0
    capsys.readouterr()
    finished = (seed_dir(out, 0) / "model.zip").stat().st_mtime_ns
    # seeds 1 and 2 train for far longer than the test waits; seed 3 waits for a worker
    started = [seed_dir(out, s) / CONFIG_FILE for s in (1, 2)]  # written as training starts
    code, stderr, left = ctrl_c([*argv, "--seeds", "0-3", "--timesteps", "10000000"],
                                ready=lambda: all(p.is_file() for p in started), cwd=tmp_path)
    assert code == 130, stderr[-2000:]
    assert left == []  # no worker goes on training after the Ctrl-C
    assert (seed_dir(out, 0) / "model.zip").stat().st_mtime_ns == finished
    for s in (1, 2, 3):  # no seed recorded as trained, or as failed, by the interrupted run
        assert not (seed_dir(out, s) / RUN_FILE).exists(), s
        assert not (seed_dir(out, s) / "model.zip").exists(), s
    assert main([*argv, "--seeds", "0-3"]) == 0
    assert "new seeds: 3, skipped (already trained): 1, failed: 0" in capsys.readouterr().out
    assert (seed_dir(out, 0) / "model.zip").stat().st_mtime_ns == finished
    runs = json.loads((out / SEEDS_FILE).read_text())["runs"]
    assert [(r["seed"], r["status"], r["timesteps"]) for r in runs] == [
        (0, "done", 64), (1, "done", 64), (2, "done", 64), (3, "done", 64)]


@pytest.mark.parametrize("kwargs, error, match", [
    ({"seeds": ()}, ValueError, "eval_seeds must be a non-empty tuple of ints >= 0"),
    ({"seeds": 3}, ValueError, "eval_seeds must be a non-empty tuple"),
    ({"seeds": (1, 1)}, ValueError, "eval_seeds must not repeat"),
    ({"seeds": (-1,)}, ValueError, "eval_seeds must be an int >= 0"),
    ({"max_steps": 0}, ValueError, "eval max_steps must be an int >= 1"),
    ({"stop_when_flat": 0.05}, TypeError, "stop_when_flat must be a FlatRule or None"),
])
def test_eval_settings_errors_name_the_parameter(kwargs, error, match):
    from fbmpc_gym.training.seeds import EvalSettings  # noqa: PLC0415

    with pytest.raises(error, match=match):
        EvalSettings(**kwargs)


def test_eval_seeds_reach_the_callback_and_one_seed_keeps_the_old_identity(tmp_path, capsys):
    from fbmpc_gym.training.curves import FlatRule  # noqa: PLC0415
    from fbmpc_gym.training.seeds import EvalSettings, evaluation_callbacks  # noqa: PLC0415

    [one] = evaluation_callbacks(EvalSettings(tilts=(5.0,), seeds=(300,)))
    assert one.run_identity() == {"eval_freq": 10_000, "tilts": [5.0], "seed": 300,
                                  "state_variant": None, "env_kwargs": None, "max_steps": None}
    [two] = evaluation_callbacks(EvalSettings(tilts=(5.0,), seeds=(300, 301),
                                              stop_when_flat=FlatRule()))
    identity = two.run_identity()
    assert identity["seeds"] == [300, 301] and "seed" not in identity
    assert identity["stop_when_flat"] == {"metric": "objective", "window": 3, "tolerance": 0.05}
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--algo", "ppo", "--eval-seed", "1", "--eval-seeds", "0-1", "--out", str(out)])
    assert exit_.value.code == 2
    assert "argument --eval-seeds: not allowed with argument --eval-seed" in capsys.readouterr().err
    assert main(["train", "--algo", "ppo", "--eval-seeds", "3-1", "--out", str(out)]) == 2
    assert "--eval-seeds: the range '3-1' is empty" in capsys.readouterr().err
    assert not out.exists()
