"""A ``SubprocVecEnv`` whose first env steps in the learner's process.

SB3's ``SubprocVecEnv`` puts every env in its own process, and the learner waits, idle, on the
pipes while they step. With two envs on two cores that makes three processes, and every policy
step wakes two of them through two pipes. :class:`LocalFirstVecEnv` steps env 0 in the
learner's process while envs 1…n-1 step in their subprocesses, so the learner's core does an
env's work instead of waiting. Env 0 answers the same commands as a subprocess worker, with the
same code path, so the envs' seeds, observations, rewards and infos are those of
``SubprocVecEnv(env_fns)`` bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv
from stable_baselines3.common.vec_env.patch_gym import _patch_env

__all__ = ["LocalFirstVecEnv"]


class _InProcessRemote:
    """Env 0's end of the "pipe": the protocol of SB3's subprocess worker, run in this process.

    ``send`` only stores the command; ``recv`` carries it out. ``SubprocVecEnv.step_wait``
    receives from env 0 first, so env 0 steps while the subprocesses step theirs. "close",
    which SB3 sends without receiving, is carried out at once. After env 0 raised, every
    command but "close" raises again (as a dead worker's pipe does in SB3).
    """

    def __init__(self, env_fn: Callable[[], gym.Env]) -> None:
        self.env = _patch_env(env_fn())
        self.reset_info: dict[str, Any] | None = {}
        self.error: BaseException | None = None
        self._pending: tuple[str, Any] | None = None

    def send(self, message: tuple[str, Any]) -> None:
        if message[0] == "close":
            self._pending = None
            self.env.close()
            return
        if self.error is not None:
            raise RuntimeError(f"env 0 raised {self.error!r} earlier; close this VecEnv")
        self._pending = message

    def recv(self) -> Any:
        if self._pending is None:
            raise RuntimeError("recv without a command sent")
        (cmd, data), self._pending = self._pending, None
        try:
            return self._carry_out(cmd, data)
        except BaseException as error:
            self.error = error
            raise

    def _carry_out(self, cmd: str, data: Any) -> Any:
        env = self.env
        if cmd == "step":
            observation, reward, terminated, truncated, info = env.step(data)
            done = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if done:
                info["terminal_observation"] = observation
                observation, self.reset_info = env.reset()
            return observation, reward, done, info, self.reset_info
        if cmd == "reset":
            options = {"options": data[1]} if data[1] else {}
            observation, self.reset_info = env.reset(seed=data[0], **options)
            return observation, self.reset_info
        if cmd == "render":
            return env.render()
        if cmd == "get_spaces":
            return env.observation_space, env.action_space
        if cmd == "env_method":
            return env.get_wrapper_attr(data[0])(*data[1], **data[2])
        if cmd == "get_attr":
            return env.get_wrapper_attr(data)
        if cmd == "has_attr":
            try:
                env.get_wrapper_attr(data)
            except AttributeError:
                return False
            return True
        if cmd == "set_attr":
            return setattr(env, data[0], data[1])
        if cmd == "is_wrapped":
            return is_wrapped(env, data)
        raise NotImplementedError(f"`{cmd}` is not implemented in the worker")

    def close(self) -> None:
        """The pipe's ``close``: nothing to release (the env closed on the "close" command)."""


class LocalFirstVecEnv(SubprocVecEnv):
    """``len(env_fns)`` ≥ 2 envs: ``env_fns[0]`` in this process, the others each in a subprocess
    of ``start_method``. Env ``k`` is seeded ``seed + k``, as in SB3.

    Unlike ``SubprocVecEnv``, ``get_attr`` and ``env_method`` on env 0 return its live objects,
    not copies through a pipe.

    :param env_fns: callables that build the envs; all but the first are pickled to their
        subprocess.
    :param start_method: the ``multiprocessing`` start method of the subprocesses.
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], start_method: str | None = "spawn"):
        if len(env_fns) < 2:
            raise ValueError(f"env_fns must hold at least 2 env builders, got {len(env_fns)}")
        super().__init__(list(env_fns[1:]), start_method=start_method)
        try:
            local = _InProcessRemote(env_fns[0])
        except BaseException:
            super().close()  # the subprocesses must not outlive a failed build
            raise
        self.remotes = (local, *self.remotes)
        VecEnv.__init__(self, len(env_fns), self.observation_space, self.action_space)

    def step_wait(self) -> Any:
        try:
            return super().step_wait()
        except BaseException:
            if self.remotes[0].error is not None:
                # env 0 (received first) raised: take the others' replies, so that the pipes
                # stay in step and close() does not wait for them again
                for remote in self.remotes[1:]:
                    remote.recv()
                self.waiting = False
            raise
