"""The policy interface every agent shares: stable-baselines3's ``PolicyPredictor`` protocol.

:class:`BatchedPolicy` implements ``predict(observation, state, episode_start,
deterministic)`` once: it accepts a single Dict observation (values of shape (dim,)) or a
batch (values of shape (n_envs, dim)), as SB3's ``evaluate_policy`` passes (it always
vectorises the env), clears per-env memory where ``episode_start`` is True, and calls the
subclass's ``_act(obs, i)`` for each env.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

__all__ = ["BatchedPolicy", "single_env", "vector_env_size"]


class _RemoteEnvAttributes:
    """The attributes of a vector env's first sub-env, read through ``get_attr``."""

    def __init__(self, vector_env: Any) -> None:
        self._vector_env = vector_env

    @property
    def unwrapped(self) -> "_RemoteEnvAttributes":
        return self

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        values = self._vector_env.get_attr(name)
        return values[0]


def single_env(env: Any) -> Any:
    """The polishing env an agent reads its configuration from (robot, task, dt, limits).

    Accepts a Gymnasium env (wrapped or not), a Gymnasium vector env or a stable-baselines3
    ``VecEnv`` (sync ones through their first sub-env, async ones through ``get_attr``); every
    sub-env of a vector env must be the same task, which is what the agents assume.

    :param env: the env.
    :return: an object with the env's public attributes (``robot``, ``task``, ``dt``, ...).
    :raises TypeError: if ``env`` is none of these.
    """
    envs = getattr(env, "envs", None)
    if isinstance(envs, (list, tuple)) and envs:
        return envs[0].unwrapped
    if hasattr(env, "unwrapped") and hasattr(env.unwrapped, "robot"):
        return env.unwrapped
    if callable(getattr(env, "get_attr", None)):
        return _RemoteEnvAttributes(env)
    raise TypeError(
        "env must be a polishing env (gym.make('fbmpc_gym/IiwaPolishing-v0')), a Gymnasium "
        f"vector env or an SB3 VecEnv of them; got {type(getattr(env, 'unwrapped', env)).__name__} "
        "without a 'robot'"
    )


def vector_env_size(env: Any) -> int | None:
    """The number of sub-envs of a Gymnasium vector env or an SB3 ``VecEnv``; None for a
    single env (wrapped or not)."""
    if hasattr(env, "unwrapped") and hasattr(env.unwrapped, "robot"):
        return None
    size = getattr(env, "num_envs", None)
    return int(size) if isinstance(size, (int, np.integer)) and not isinstance(size, bool) else None


class BatchedPolicy:
    """Base of the agents: batching and ``episode_start`` handling for ``predict``.

    Subclasses set ``nq`` and implement ``_act(obs, i) -> (nq,)`` joint torques (N·m) and
    ``_forget(i)`` (drop env ``i``'s warm start or filter state); ``reset()`` forgets all.
    """

    nq: int
    observation_keys: tuple[str, ...] = ("q", "dq", "time")
    """The observation entries the agent reads (checked by :meth:`predict`)."""
    n_envs: int | None = None
    """The sub-envs of the vector env the agent was built on (:meth:`predict` then takes
    only batches of that size); None: built on a single env, any batch size."""

    def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        raise NotImplementedError

    def _forget(self, i: int | None) -> None:
        """Drop the memory of env ``i`` (all envs if None)."""

    def reset(self) -> None:
        """Forget everything remembered across steps (call at the start of an episode)."""
        self._forget(None)

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Joint torque command for one observation or a batch.

        :param observation: the env's Dict observation, one (values of shape (dim,)) or a
            batch (values of shape (n_envs, dim)).
        :param state: None (memory is internal; SB3's ``evaluate_policy`` passes back what
            ``predict`` returned, None); returned unchanged.
        :param episode_start: (n_envs,) booleans (or 0/1 integers); True clears that env's
            memory first.
        :param deterministic: unused: these agents are deterministic.
        :return: ``(action, state)``, action of shape (nq,) or (n_envs, nq), N·m.
        :raises ValueError: if the observation is not the env's Dict, lacks a key the agent
            reads, has the wrong joints, inconsistent batch sizes, another batch size than the
            vector env the agent was built on, or a non-finite ``time``, or ``episode_start``
            does not have one entry per env.
        :raises TypeError: if ``state`` is not None or ``episode_start`` is not booleans.
        """
        if state is not None:
            raise TypeError(
                f"state must be None: {type(self).__name__} keeps its memory per env inside "
                f"itself (use episode_start or reset()), got {type(state).__name__} {state!r:.60}")
        if not isinstance(observation, Mapping) or "q" not in observation:
            raise ValueError(
                "observation must be the env's Dict observation with keys 'q', 'dq', 'time', ...; "
                f"got {type(observation).__name__} (a flattened observation cannot be used: "
                "pass the Dict, e.g. unwrap FlattenObservation)"
            )
        missing = [k for k in self.observation_keys if k not in observation]
        if missing:
            raise ValueError(
                f"observation lacks the keys {missing} that {type(self).__name__} reads "
                f"(it reads {list(self.observation_keys)}): was the env made with the state "
                "variant this agent needs?"
            )
        batched = np.ndim(observation["q"]) == 2
        obs = {k: np.atleast_2d(np.asarray(v, dtype=float)) for k, v in observation.items()}
        n_envs, nq = obs["q"].shape
        if nq != self.nq:
            raise ValueError(f"observation['q'] must have {self.nq} joints, got {nq}")
        sizes = {k: obs[k].shape[0] for k in self.observation_keys}
        if any(size != n_envs for size in sizes.values()):
            raise ValueError(
                f"observation entries must share one batch size; got {sizes} (n_envs rows each)"
            )
        if self.n_envs is not None and not (batched and n_envs == self.n_envs):
            given = f"a batch of {n_envs}" if batched else "one unbatched observation"
            raise ValueError(
                f"observation must be a batch of the {self.n_envs} envs of the vector env "
                f"{type(self).__name__} was built on (values of shape ({self.n_envs}, dim)), "
                f"got {given}")
        if "time" in obs and not np.all(np.isfinite(obs["time"])):
            times = obs["time"].ravel().tolist()
            raise ValueError(f"observation['time'] must be a finite time, s, got "
                             f"{times if batched else times[0]}")
        if episode_start is not None:
            starts = np.atleast_1d(np.asarray(episode_start))
            if starts.dtype != bool and not np.issubdtype(starts.dtype, np.integer):
                raise TypeError(
                    f"episode_start must be booleans, one per env (np.array([True, False])), "
                    f"got {type(episode_start).__name__} {episode_start!r:.60}")
            if starts.shape != (n_envs,):
                raise ValueError(
                    f"episode_start must have one entry per env, shape ({n_envs},); got shape "
                    f"{starts.shape}"
                )
            for i in np.flatnonzero(starts.astype(bool)):
                self._forget(int(i))
        actions = np.empty((n_envs, self.nq))
        for i in range(n_envs):
            actions[i] = self._act(obs, i)
        return (actions if batched else actions[0]), state
