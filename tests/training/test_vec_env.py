"""``LocalFirstVecEnv``: the envs, seeds and transitions of SB3's ``SubprocVecEnv``, with env 0
in the learner's process."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import SubprocVecEnv  # noqa: E402

from fbmpc_gym.agents.wrappers import WrapperConfig  # noqa: E402
from fbmpc_gym.training.checkpoints import EpisodeLog  # noqa: E402
from fbmpc_gym.training.trainer import make_training_env  # noqa: E402
from fbmpc_gym.training.vec_env import LocalFirstVecEnv  # noqa: E402

# 1.6 s episodes of 16 policy steps (50 env steps each), so that 24 steps cross a reset
ENV_FN = functools.partial(make_training_env, {"state_variant": "force", "max_episode_steps": 800},
                           WrapperConfig(decimation=50))


def rollout(venv, steps=24):
    venv.seed(5)
    obs = [venv.reset()]
    rewards, dones, infos = [], [], []
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, venv.num_envs, *venv.action_space.shape))
    for action in actions:
        o, r, d, info = venv.step(action.astype(np.float32))
        obs.append(o)
        rewards.append(r)
        dones.append(d)
        infos.append(info)
    return np.array(obs), np.array(rewards), np.array(dones), infos


def assert_same_infos(a, b):
    assert len(a) == len(b)
    for step_a, step_b in zip(a, b):
        for info_a, info_b in zip(step_a, step_b, strict=True):
            assert info_a.keys() == info_b.keys()
            for key in info_a:
                if key == "episode":  # Monitor's summary: its "t" is the wall time
                    assert {**info_a[key], "t": 0} == {**info_b[key], "t": 0}
                    continue
                np.testing.assert_array_equal(np.asarray(info_a[key]), np.asarray(info_b[key]), err_msg=key)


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
        assert_same_infos(a[3], b[3])
        ended = [i for step in a[3] for i in step if "terminal_observation" in i]
        assert ended and all("TimeLimit.truncated" in i for i in ended)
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
        venv.step(np.zeros((3, *venv.action_space.shape), dtype=np.float32))
        closed = []
        local_env = venv.remotes[0].env
        local_env.close = lambda: closed.append(True)  # after a normal run, close() closes env 0
    finally:
        venv.close()
    assert closed == [True] and all(not p.is_alive() for p in venv.processes)


def test_local_first_needs_two_envs():
    with pytest.raises(ValueError, match="env_fns must hold at least 2 env builders, got 1"):
        LocalFirstVecEnv([ENV_FN])


class Counter(gym.Env):
    """A tiny env that counts its steps, raises at step ``fail_at`` and records its close."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def __init__(self, fail_at=None):
        self.fail_at, self.count, self.closed = fail_at, 0, False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.count = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.count += 1
        if self.count == self.fail_at:
            raise FloatingPointError("the plant diverged")
        return np.full(1, self.count, dtype=np.float32), 0.0, False, False, {}

    def close(self):
        self.closed = True


def test_local_first_closes_env_0_and_keeps_its_pipes_in_step_after_env_0_raises():
    venv = LocalFirstVecEnv([functools.partial(Counter, fail_at=3), Counter, Counter])
    venv.reset()
    action = np.zeros((3, 1), dtype=np.float32)
    for _ in range(2):
        venv.step(action)
    with pytest.raises(FloatingPointError, match="the plant diverged"):
        venv.step(action)
    # the subprocess envs' replies of the failed step were taken: they stand at 3 steps
    assert venv.env_method("get_wrapper_attr", "count", indices=[1, 2]) == [3, 3]
    with pytest.raises(RuntimeError, match="env 0 raised FloatingPointError"):
        venv.step(action)
    local_env = venv.remotes[0].env
    venv.close()
    assert venv.closed and local_env.unwrapped.closed
    assert all(not p.is_alive() for p in venv.processes)


def test_a_failed_build_of_env_0_stops_the_subprocesses():
    def broken():
        raise OSError("no model file")

    import multiprocessing

    before = set(multiprocessing.active_children())
    with pytest.raises(OSError, match="no model file"):
        LocalFirstVecEnv([broken, Counter])
    assert set(multiprocessing.active_children()) <= before
