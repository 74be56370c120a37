"""Checkpoints and resume: a run stopped after a checkpoint and resumed by the same call ends
with the evaluations, the monitor rows and the parameters of the run that was never stopped;
a directory of another run is refused before anything is written."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from fbmpc_gym.agents.rl import algo_class  # noqa: E402
from fbmpc_gym.agents.wrappers import WrapperConfig  # noqa: E402
from fbmpc_gym import ENV_ID  # noqa: E402
from fbmpc_gym.cli import main  # noqa: E402
from fbmpc_gym.training.callbacks import StudyEvalCallback  # noqa: E402
from fbmpc_gym.training.checkpoints import (  # noqa: E402
    CHECKPOINTS_DIR, LATEST_FILE, generator_from_state, generator_state, latest_checkpoint,
)
from fbmpc_gym.training.trainer import TrainConfig, run_state, train  # noqa: E402

# 50 env steps per policy step: 100-step episodes, so that a 256-step run ends episodes and
# stops in the middle of one
SHORT_EPISODES = WrapperConfig(decimation=50)

TINY_SAC = f"{ENV_ID}:\n" + """\
  n_timesteps: 200
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true}
  env_wrapper:
    - fbmpc_gym.agents.wrappers.rl_wrappers: {action: impedance_residual, decimation: 50}
  learning_starts: 40
  batch_size: 16
  buffer_size: 1000
  gamma: 0.98
  policy_kwargs: {net_arch: [16, 16]}
"""


class StopAt(BaseCallback):
    """Ctrl-C once ``at`` policy steps are reached."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


def evaluation():
    """Short evaluation episodes (0.8 s: the return is scored, the metrics need 3 s)."""
    return StudyEvalCallback(eval_freq=64, tilts=(0.0,), seeds=(0,), max_steps=400)


def rows(path, drop=("wall_time_s",)):
    with open(path, newline="") as handle:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(handle)]


def monitor_rows(path):
    """(return, length) of every episode (the wall time column t differs)."""
    lines = path.read_text().splitlines()[2:]
    return [tuple(line.split(",")[:2]) for line in lines]


def parameters(run, algo):
    model = algo_class(algo).load(run / "model.zip", device="cpu")
    return {k: v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}


def straight_and_resumed(tmp_path, algo, hyperparams, timesteps=128, stop_at=110, n_envs=1, freq=64):
    def config(name):
        return TrainConfig(algo=algo, timesteps=timesteps, seed=3, n_envs=n_envs,
                           out_dir=str(tmp_path / name), hyperparams_file=str(hyperparams),
                           wrapper=SHORT_EPISODES, progress_bar=False, checkpoint_freq=freq)

    straight = train(config("straight"), [evaluation()])
    assert straight.resumed_from is None
    with pytest.raises(KeyboardInterrupt):
        train(config("resumed"), [evaluation(), StopAt(stop_at)])
    stopped = latest_checkpoint(tmp_path / "resumed")
    assert stopped is not None and 0 < stopped.step < stop_at
    assert run_state(config("resumed"), [evaluation()]) == "resume"
    resumed = train(config("resumed"), [evaluation()])
    assert resumed.resumed_from == stopped.step and resumed.timesteps == straight.timesteps
    return tmp_path / "straight", tmp_path / "resumed", stopped.step


def assert_same_run(a, b, algo, n_envs=1):
    assert rows(a / "evaluations.csv") == rows(b / "evaluations.csv")
    assert len(rows(a / "evaluations.csv")) >= 3
    for k in range(n_envs):
        name = f"monitor_{k}.monitor.csv"
        assert monitor_rows(a / name) == monitor_rows(b / name) and len(monitor_rows(a / name)) >= 1
    pa, pb = parameters(a, algo), parameters(b, algo)
    assert set(pa) == set(pb)
    for key in pa:
        assert pa[key].tobytes() == pb[key].tobytes(), key
    assert (a / "vecnormalize.json").read_text() == (b / "vecnormalize.json").read_text()


def test_ppo_resumed_from_a_checkpoint_equals_the_uninterrupted_run(tmp_path, tiny_yaml):
    """PPO, 128 policy steps (100-step episodes) in 32-step rollouts, stopped at 110: after
    the checkpoint at 64, in the middle of the first episode, and after that episode's
    monitor row was written."""
    a, b, step = straight_and_resumed(tmp_path, "ppo", tiny_yaml)
    assert step == 64
    assert_same_run(a, b, "ppo")
    latest = json.loads((b / CHECKPOINTS_DIR / LATEST_FILE).read_text())
    assert latest == {"step": 128, "dir": "step_128"}  # the last one, at the end
    assert sorted(p.name for p in (b / CHECKPOINTS_DIR).iterdir()) == [LATEST_FILE, "step_128"]
    assert not list((b / CHECKPOINTS_DIR).rglob("*.pkl"))
    progress = (b / "progress.csv").read_text().splitlines()
    assert len(progress) == len((a / "progress.csv").read_text().splitlines())


@pytest.mark.slow
def test_sac_resumed_with_its_replay_buffer_equals_the_uninterrupted_run(tmp_path):
    hyperparams = tmp_path / "sac.yaml"
    hyperparams.write_text(TINY_SAC)
    a, b, step = straight_and_resumed(tmp_path, "sac", hyperparams)
    assert step == 64  # SAC's rollouts are one step: exactly at the multiple
    assert_same_run(a, b, "sac")


@pytest.mark.slow
def test_ppo_on_two_envs_resumes_with_the_same_curve(tmp_path, tiny_yaml):
    """LocalFirstVecEnv: env 0 replays its episode in this process, env 1 in its subprocess."""
    a, b, step = straight_and_resumed(tmp_path, "ppo", tiny_yaml, 256, 150, n_envs=2, freq=96)
    assert step == 128  # rollouts of 2 x 32 steps
    assert_same_run(a, b, "ppo", n_envs=2)


def test_generator_state_round_trips_with_its_spawn_counter():
    rng = np.random.default_rng(7)
    rng.uniform(size=3)
    rng.spawn(2)
    copy = generator_from_state(json.loads(json.dumps(generator_state(rng))))
    assert copy.uniform() == rng.uniform()
    assert copy.spawn(1)[0].uniform() == rng.spawn(1)[0].uniform()


def test_the_cli_refuses_another_run_in_out_before_writing_and_skips_a_finished_one(
        tmp_path, tiny_yaml, capsys):
    out = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--hyperparams", str(tiny_yaml), "--timesteps", "32",
            "--eval-freq", "100000", "--eval-tilts", "0", "--no-progress", "--out", str(out)]
    assert main(argv + ["--seed", "1"]) == 0
    files = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert (out / CHECKPOINTS_DIR / "step_32").is_dir()  # the one at the end
    capsys.readouterr()
    for change in (["--seed", "2"], ["--seed", "1", "--timesteps", "64"], ["--seed", "1", "--n-envs", "2"],
                   ["--seed", "1", "--eval-tilts", "0,2"]):
        assert main(argv + change) == 2, change
        err = capsys.readouterr().err
        assert f"--out: {out} holds another training run" in err and "the same command resumes it" in err
    assert main(argv + ["--seed", "1"]) == 0
    assert "trained to the end: nothing to do" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == files
    assert main(argv + ["--seed", "1", "--checkpoint-freq", "-1"]) == 2
    assert "--checkpoint-freq must be an int >= 0" in capsys.readouterr().err
