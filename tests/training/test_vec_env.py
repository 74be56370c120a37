"""``LocalFirstVecEnv``: the envs, seeds and transitions of SB3's ``SubprocVecEnv``, with env 0
in the learner's process."""

from __future__ import annotations

import functools

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import SubprocVecEnv  # noqa: E402

from fbmpc_gym.agents.wrappers import WrapperConfig  # noqa: E402
from fbmpc_gym.training.checkpoints import EpisodeLog  # noqa: E402
from fbmpc_gym.training.trainer import make_training_env  # noqa: E402
from fbmpc_gym.training.vec_env import LocalFirstVecEnv  # noqa: E402

# 100-step episodes (50 env steps per policy step), so that 120 steps cross a reset
ENV_FN = functools.partial(make_training_env, {"state_variant": "force"}, WrapperConfig(decimation=50))


def rollout(venv, steps=120):
    venv.seed(5)
    obs = [venv.reset()]
    rewards, dones, infos = [], [], []
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, venv.num_envs, *venv.action_space.shape))
    for action in actions:
        o, r, d, info = venv.step(action.astype(np.float32))
        obs.append(o)
        rewards.append(r)
        dones.append(d)
        infos.append([i.get("force_error") for i in info])
    return np.array(obs), np.array(rewards), np.array(dones), infos


def test_local_first_steps_like_subproc_vec_env():
    """Three envs, random actions over an episode end: the same observations, rewards, dones and
    infos as ``SubprocVecEnv`` bit for bit, env by env."""
    local_first = LocalFirstVecEnv([ENV_FN] * 3)
    subproc = SubprocVecEnv([ENV_FN] * 3, start_method="spawn")
    try:
        a, b = rollout(local_first), rollout(subproc)
        assert a[2].any()  # an episode ended and was reset inside the rollout
        for x, y in zip(a[:3], b[:3]):
            np.testing.assert_array_equal(x, y)
        assert a[3] == b[3]
        assert local_first.num_envs == 3 and local_first.observation_space == subproc.observation_space
        assert len(local_first.reset_infos) == 3
    finally:
        local_first.close()
        subproc.close()


def test_local_first_maps_indices_to_its_envs():
    venv = LocalFirstVecEnv([ENV_FN] * 3)
    try:
        venv.seed(1)
        venv.reset()
        assert venv.has_attr("episode_state") and venv.env_is_wrapped(EpisodeLog) == [True] * 3
        venv.set_attr("probe", 7, indices=[0, 2])
        assert venv.get_attr("probe", indices=[0, 2]) == [7, 7]
        assert venv.get_attr("probe", indices=[2]) == [7]
        assert venv.env_method("get_wrapper_attr", "probe", indices=[2]) == [7]
        assert len(venv.env_method("episode_state")) == 3
        states = venv.env_method("episode_state", indices=[1, 2])
        assert len(states) == 2
    finally:
        venv.close()


def test_local_first_needs_two_envs():
    with pytest.raises(ValueError, match="env_fns must hold at least 2 env builders, got 1"):
        LocalFirstVecEnv([ENV_FN])
