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

__all__ = ["BatchedPolicy"]


class BatchedPolicy:
    """Base of the agents: batching and ``episode_start`` handling for ``predict``.

    Subclasses set ``nq`` and implement ``_act(obs, i) -> (nq,)`` joint torques (N·m) and
    ``_forget(i)`` (drop env ``i``'s warm start or filter state); ``reset()`` forgets all.
    """

    nq: int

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
        :param state: unused (memory is internal); returned unchanged.
        :param episode_start: (n_envs,) booleans; True clears that env's memory first.
        :param deterministic: unused: these agents are deterministic.
        :return: ``(action, state)``, action of shape (nq,) or (n_envs, nq), N·m.
        :raises ValueError: if the observation is not the env's Dict or has the wrong joints.
        """
        if not isinstance(observation, Mapping) or "q" not in observation:
            raise ValueError(
                "observation must be the env's Dict observation with keys 'q', 'dq', 'time', ...; "
                f"got {type(observation).__name__} (a flattened observation cannot be used: "
                "pass the Dict, e.g. unwrap FlattenObservation)"
            )
        batched = np.ndim(observation["q"]) == 2
        obs = {k: np.atleast_2d(np.asarray(v, dtype=float)) for k, v in observation.items()}
        n_envs, nq = obs["q"].shape
        if nq != self.nq:
            raise ValueError(f"observation['q'] must have {self.nq} joints, got {nq}")
        if episode_start is not None:
            for i in np.flatnonzero(np.atleast_1d(np.asarray(episode_start, dtype=bool))):
                self._forget(int(i))
        actions = np.empty((n_envs, self.nq))
        for i in range(n_envs):
            actions[i] = self._act(obs, i)
        return (actions if batched else actions[0]), state
