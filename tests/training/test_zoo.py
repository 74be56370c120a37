"""The shipped hyperparameter files in the rl-baselines3-zoo layout: rl_zoo3 2.9.2 reads them
as they are and builds the model ``fbmpc train`` builds (hyperparameters, policy, its initial
parameters, normalization and wrapper chain), and trains on them."""

from __future__ import annotations

import argparse
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")
rl_zoo3 = pytest.importorskip("rl_zoo3")

import fbmpc_gym  # noqa: E402, F401
from fbmpc_gym import ENV_ID  # noqa: E402
from fbmpc_gym.agents.rl import ALGOS, algo_class, pretrained_dir, read_run_config  # noqa: E402
from fbmpc_gym.training.trainer import (  # noqa: E402
    TrainConfig, _model_kwargs, build_model, load_hyperparams,
)

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "fbmpc_gym" / "training" / "hyperparams"
# Wrappers that only log or record (the zoo puts Monitor under the RL wrappers, we above them)
# and gymnasium's own, which both chains have
_LOGGING = {"Monitor", "EpisodeLog", "PatchedTimeLimit", "TimeLimit", "OrderEnforcing", "PassiveEnvChecker"}


def zoo_model(algo, tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager

    manager = ExperimentManager(argparse.Namespace(), algo, ENV_ID, str(tmp_path / "zoo"),
                                config=str(SHIPPED / f"{algo}.yaml"), seed=0, device="cpu",
                                eval_freq=-1, verbose=0)
    model, _ = manager.setup_experiment()
    return model


def wrapper_chain(env):
    chain = []
    while hasattr(env, "env"):
        if type(env).__name__ not in _LOGGING:
            config = getattr(env, "action_map", None)
            chain.append((type(env).__name__, None if config is None else config.config,
                          getattr(env, "repeat", None)))
        env = env.env
    return chain


def comparable(value):
    """Schedules as their values over the progress, noise as its parameters."""
    if hasattr(value, "_mu") and hasattr(value, "_sigma"):
        return (type(value).__name__, value._mu.tolist(), value._sigma.tolist())
    if callable(value) and not isinstance(value, type):
        return tuple(float(value(p)) for p in (1.0, 0.7, 0.2, 0.0))
    return value


@pytest.mark.parametrize("algo", ALGOS)
def test_rl_zoo3_and_fbmpc_train_build_the_same_model_from_the_shipped_file(algo, tmp_path):
    ours = build_model(TrainConfig(algo=algo, seed=0, out_dir=str(tmp_path / "ours")))
    theirs = zoo_model(algo, tmp_path)
    try:
        assert type(ours) is type(theirs) and ours.policy_class is theirs.policy_class
        names = set(inspect.signature(algo_class(algo).__init__).parameters) - {
            "self", "policy", "env", "tensorboard_log", "verbose", "seed", "device",
            "_init_setup_model", "learning_rate", "clip_range", "clip_range_vf"}
        compared = [name for name in sorted(names) if hasattr(ours, name) or hasattr(theirs, name)]
        assert len(compared) >= 8
        for name in compared:
            assert comparable(getattr(ours, name)) == comparable(getattr(theirs, name)), name
        for schedule in ("lr_schedule", "clip_range", "clip_range_vf"):
            if hasattr(ours, schedule):
                assert comparable(getattr(ours, schedule)) == comparable(getattr(theirs, schedule)), schedule
        assert ours.policy_kwargs == theirs.policy_kwargs
        assert str(ours.policy) == str(theirs.policy)  # the layers and their activations
        # the same seed draws the same initial parameters: the same networks, built alike
        mine, zoo = ours.policy.state_dict(), theirs.policy.state_dict()
        assert list(mine) == list(zoo)
        for key in mine:
            assert np.array_equal(mine[key].numpy(), zoo[key].numpy()), key
        ours_norm, zoo_norm = ours.get_vec_normalize_env(), theirs.get_vec_normalize_env()
        for name in ("norm_obs", "norm_reward", "gamma", "clip_obs", "clip_reward", "epsilon"):
            assert getattr(ours_norm, name) == getattr(zoo_norm, name), name
        assert ours.observation_space == theirs.observation_space
        assert ours.action_space == theirs.action_space
        chain = wrapper_chain(ours.get_env().envs[0])
        assert [c[0] for c in chain] == ["FlattenObservation", "EpisodeRewardTerms", "ActionRepeat",
                                         "ParametrizedAction"]
        assert chain == wrapper_chain(theirs.get_env().envs[0])
    finally:
        ours.get_env().close()
        theirs.get_env().close()


@pytest.mark.slow  # a fresh interpreter imports torch and trains: the model test above stays
def test_rl_zoo3_trains_on_the_shipped_ppo_file(tmp_path):
    """``python -m rl_zoo3.train`` on the file as it is; -n and two -params only keep it short
    (100-step rollouts, a few hundred steps)."""
    done = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", ENV_ID, "--gym-packages",
         "fbmpc_gym", "-conf", str(SHIPPED / "ppo.yaml"), "-n", "200", "--eval-freq", "-1",
         "-f", str(tmp_path / "logs"), "--device", "cpu", "--seed", "0",
         "-params", "n_steps:100", "batch_size:50"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    saved = list((tmp_path / "logs" / "ppo").glob("*/*.zip"))
    assert saved, done.stdout[-2000:]
    model = algo_class("ppo").load(saved[0], device="cpu")
    assert model.num_timesteps == 200 and model.observation_space.shape == (21,)


def test_the_old_layout_still_reads_and_the_shipped_ppo_file_is_the_pretrained_agents_one(tmp_path):
    """The v0 tables' pretrained agents were trained from the layout before the zoo one (their
    config.yaml records it); the shipped file, converted, gives the same model arguments, and
    the plateau agents were trained from it."""
    config = read_run_config(pretrained_dir("v0/ppo_force"))
    legacy = {ENV_ID: {k: config[k] for k in ("policy", "normalize", "wrapper", "model")}}
    import yaml

    path = tmp_path / "legacy.yaml"
    path.write_text(yaml.safe_dump(legacy))
    old = load_hyperparams("ppo", path)
    new = load_hyperparams("ppo")
    assert old["wrapper"] == {k: v for k, v in config["wrapper"].items()}
    assert {k: v for k, v in old["wrapper"].items() if k != "torque_scale"} == new["wrapper"]
    assert old["normalize"] == new["normalize"] and old["policy"] == new["policy"]
    a, b = _model_kwargs("ppo", old["model"], 3), _model_kwargs("ppo", new["model"], 3)
    policy_a, policy_b = a.pop("policy_kwargs"), b.pop("policy_kwargs")
    assert policy_a.pop("activation_fn").__name__ == "Tanh"  # PPO's default, left out now
    assert policy_a == policy_b == {"log_std_init": -1.0, "net_arch": [64, 64]}
    assert a == b
    assert set(new["search_space"]) >= {"model.learning_rate", "model.policy_kwargs.log_std_init"}
    plateau = read_run_config(pretrained_dir("ppo_force"))
    assert plateau["hyperparams_file"] == "fbmpc_gym/training/hyperparams/ppo.yaml"
    assert _model_kwargs("ppo", plateau["model"], 3) == _model_kwargs("ppo", new["model"], 3)


@pytest.mark.parametrize("section, message", [
    ("  learning_rat: 0.001\n", r"unknown keys \['learning_rat'\]: neither keyword arguments of PPO"),
    ("  search_space: {model.n_steps: {choice: [1, 2]}}\n", "search_space goes in the file's top-level"),
    ("  frame_stack: 4\n", r"\['frame_stack'\] of the zoo layout are not supported"),
    ("  policy_kwargs: \"dict(activation_fn=__import__('os').system)\"\n", "must be literals, dict"),
])
def test_zoo_sections_are_checked(tmp_path, section, message):
    path = tmp_path / "h.yaml"
    text = (SHIPPED / "ppo.yaml").read_text().replace(
        "  policy_kwargs:        # activation: PPO's default, nn.Tanh\n    log_std_init: -1.0\n"
        "    net_arch: [64, 64]\n", "")
    path.write_text(text.replace("  n_steps: 1000\n", "  n_steps: 1000\n" + section))
    with pytest.raises(ValueError, match=message):
        load_hyperparams("ppo", path)


def test_zoo_strings_and_schedules_are_read_without_eval(tmp_path):
    path = tmp_path / "h.yaml"
    text = (SHIPPED / "ppo.yaml").read_text()
    text = text.replace("  learning_rate: 0.0003\n", "  learning_rate: lin_0.0003\n")
    text = text.replace("  policy_kwargs:        # activation: PPO's default, nn.Tanh\n"
                        "    log_std_init: -1.0\n    net_arch: [64, 64]\n",
                        "  policy_kwargs: \"dict(log_std_init=-1.0, net_arch=[64, 64], activation_fn=nn.ReLU)\"\n")
    path.write_text(text)
    hp = load_hyperparams("ppo", path)
    kwargs = _model_kwargs("ppo", hp["model"], 3)
    assert kwargs["learning_rate"](1.0) == 0.0003 and kwargs["learning_rate"](0.5) == 0.00015
    assert kwargs["policy_kwargs"]["activation_fn"].__name__ == "ReLU"
    assert kwargs["policy_kwargs"]["net_arch"] == [64, 64]
