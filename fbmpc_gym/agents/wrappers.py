"""Gymnasium wrappers that turn the polishing env into an RL problem, and the same maps as
plain objects so that a trained policy can run on the raw env (:mod:`fbmpc_gym.agents.rl`).

The wrappers compose with Gymnasium's (``FlattenObservation``, ``TimeLimit``, SB3's
``Monitor``) and are applied in this order by :func:`wrap_env`::

    raw env (500 Hz, action = desired torque τd, N·m)
      → ParametrizedAction   normalized action a ∈ [−1, 1]^m mapped to τd at every 2 ms step
      → ActionRepeat         policy period = ``decimation`` env steps (action held), rewards summed
      → EpisodeRewardTerms   running sums of info["reward_*"] (for Monitor(info_keywords=...))
      → FlattenObservation   (``observation="flat"``) or the Dict kept (MultiInputPolicy)

Action parametrizations (:class:`ActionMap`)
--------------------------------------------
======================  ===  ==================================================================
name                    m    τd from the normalized action a
======================  ===  ==================================================================
``torque``              nq   ``g(q̂) + torque_scale · τmax ⊙ a``: a scaled residual over gravity
                             compensation (N·m); the policy is the whole controller
``impedance_residual``  3    the :class:`~fbmpc_gym.agents.baselines.ImpedanceController` with
                             its position target offset by ``Δp = position_scale · (a0, a1, 0)``
                             (m, world x-y) and its force feed-forward by
                             ``Δλ = force_scale · a2`` (N); a = 0 is the plain impedance
                             law with the task's step reach and schedule and
                             :data:`RESIDUAL_BASE_GAINS` (what the agents were trained on)
``impedance_force_``    3    the same residual over a base law with closed-loop force
``feedback``                 feedback: from the contact phase on its normal force is
                             ``λ̄ + Δλ + force_feedback_gain · (λ̄ − λ̂_z)`` (N), with λ̂_z the
                             measured contact force's z component; the ``force`` state variant
                             only (the others do not measure λ̂)
======================  ===  ==================================================================

**Default: ``impedance_residual``** (the returns that chose it: ``docs/tuning.md``, "The
learned baselines' action parametrization"). ``torque`` must first learn to reach and push on
the table from scratch, and its episodes that end early at a joint limit collect *less*
negative reward than a full episode (every reward term is ≤ 0), so early termination is a
local optimum it falls into. The residual starts from a policy that already keeps contact and
only has to learn corrections.

The 500 Hz impedance loop stays inside the env step, so the residual policy only needs the
slow corrections (friction lag, force bias) at 50 Hz, and a = 0 is already a safe policy.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation

from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains

__all__ = [
    "ACTION_PARAMETRIZATIONS",
    "OBSERVATION_MODES",
    "REWARD_TERMS",
    "EPISODE_REWARD_KEYS",
    "WrapperConfig",
    "ActionMap",
    "ParametrizedAction",
    "ActionRepeat",
    "EpisodeRewardTerms",
    "wrap_env",
    "rl_wrappers",
    "RESIDUAL_BASE_GAINS",
]

RESIDUAL_BASE_GAINS = ImpedanceGains(
    stiffness_xy=6000.0, stiffness_z_free=2000.0, damping_xy=60.0, damping_z=20.0,
    rotational_stiffness=30.0, rotational_damping=0.5, posture_stiffness=10.0, joint_damping=0.0)
"""The impedance gains the residual parametrizations add their action to by default (SI
units, :class:`~fbmpc_gym.agents.baselines.ImpedanceGains`): the baseline's hand-tuned gains
(``docs/tuning.md`` §11), which the shipped residual agents in ``fbmpc_gym/pretrained`` were
trained on. The impedance baseline itself has the v1 tuning's since; its gains here would
change every command those agents send."""

ActionParametrization = Literal["torque", "impedance_residual", "impedance_force_feedback"]
ObservationMode = Literal["flat", "dict"]
ACTION_PARAMETRIZATIONS: tuple[str, ...] = ("torque", "impedance_residual", "impedance_force_feedback")
"""Legal values of :attr:`WrapperConfig.action`."""
OBSERVATION_MODES: tuple[str, ...] = ("flat", "dict")
"""Legal values of :attr:`WrapperConfig.observation`."""
REWARD_TERMS: tuple[str, ...] = ("reward_position", "reward_force", "reward_ctrl")
"""The env's reward terms in ``info`` (they add up to the reward)."""
EPISODE_REWARD_KEYS: tuple[str, ...] = tuple(f"episode_{k}" for k in REWARD_TERMS)
"""Keys of :class:`EpisodeRewardTerms`: the terms summed since reset (pass them to
``Monitor(info_keywords=...)``)."""


@dataclasses.dataclass(frozen=True)
class WrapperConfig:
    """How the polishing env is wrapped for RL (also stored with a trained model)."""

    action: ActionParametrization = "impedance_residual"
    """Action parametrization: "torque", "impedance_residual" or "impedance_force_feedback"
    (module docstring)."""
    decimation: int = 10
    """Env steps (2 ms each) per policy step, the action held: 10 = 50 Hz, 5 = 100 Hz, 1 =
    the env's 500 Hz."""
    observation: ObservationMode = "flat"
    """"flat" (``FlattenObservation``, for ``MlpPolicy``) or "dict" (``MultiInputPolicy``)."""
    torque_scale: float = 0.05
    """``torque``: residual torque at |a| = 1, as a fraction of τmax (0.05 = 16 N·m on A1)."""
    position_scale: float = 0.01
    """``impedance_residual``: position-target offset at |a| = 1, m (per axis x, y)."""
    force_scale: float = 10.0
    """``impedance_residual``: force feed-forward offset at |a| = 1, N."""
    force_feedback_gain: float = 0.5
    """``impedance_force_feedback``: commanded normal force per N of measured force error
    λ̄ − λ̂_z (dimensionless, > 0)."""

    def __post_init__(self) -> None:
        if self.action not in ACTION_PARAMETRIZATIONS:
            raise ValueError(
                f"action must be one of {ACTION_PARAMETRIZATIONS}, got {self.action!r}"
            )
        if self.observation not in OBSERVATION_MODES:
            raise ValueError(
                f"observation must be one of {OBSERVATION_MODES}, got {self.observation!r}"
            )
        if isinstance(self.decimation, bool) or not isinstance(self.decimation, int) or self.decimation < 1:
            raise ValueError(
                f"decimation must be an int >= 1 (env steps per policy step; 10 = 50 Hz), "
                f"got {self.decimation!r}"
            )
        for name in ("torque_scale", "position_scale", "force_scale", "force_feedback_gain"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                np.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.torque_scale > 1:
            raise ValueError(f"torque_scale must be <= 1 (a fraction of τmax), got {self.torque_scale}")

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (for yaml); ``force_feedback_gain`` only for
        ``impedance_force_feedback``, so that the runs written before it existed keep their
        configuration."""
        fields = dataclasses.asdict(self)
        if self.action != "impedance_force_feedback":
            fields.pop("force_feedback_gain")
        return fields


class ActionMap:
    """The map normalized action a ∈ [−1, 1]^m → desired torque τd (N·m) of one
    parametrization; used by :class:`ParametrizedAction` and by loaded RL policies.

    :param env: a polishing env (robot, task and τmax are read from ``env.unwrapped``).
    :param config: the wrapper configuration (parametrization and scales).
    :param gains: gains of the base impedance law (``impedance_residual``); default
        :data:`RESIDUAL_BASE_GAINS`.
    """

    def __init__(self, env: Any, config: WrapperConfig, gains: ImpedanceGains | None = None) -> None:
        self.config = config
        # the step reach: the residual policies were trained on it, and torque() is called
        # directly, which follows no path
        self.impedance = ImpedanceController(
            env, gains=RESIDUAL_BASE_GAINS if gains is None else gains, reach="step")
        self.nq = self.impedance.nq
        self.torque_limits = np.asarray(self.impedance.torque_limits, dtype=float)
        self.dim = self.nq if config.action == "torque" else 3
        """Dimension m of the normalized action."""
        self.force_feedback = config.action == "impedance_force_feedback"
        if self.force_feedback and "force" not in getattr(env.observation_space, "spaces", {}):
            raise ValueError(
                "action 'impedance_force_feedback' feeds the measured contact force back and "
                "needs the env's force observation: make the env with state_variant='force'"
            )

    @property
    def action_space(self) -> spaces.Box:
        """``Box(-1, 1, (m,), float32)``."""
        return spaces.Box(-1.0, 1.0, (self.dim,), np.float32)

    def torque(self, obs: Mapping[str, np.ndarray], action: np.ndarray) -> np.ndarray:
        """τd, N·m, shape (nq,), for one raw Dict observation and a normalized action (m,).

        :raises ValueError: if the action has the wrong size or is not finite.
        """
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (self.dim,):
            raise ValueError(
                f"action must have {self.dim} components for the {self.config.action!r} "
                f"parametrization, got shape {np.shape(action)}"
            )
        q = np.asarray(obs["q"], dtype=float).reshape(-1)
        dq = np.asarray(obs["dq"], dtype=float).reshape(-1)
        if self.config.action == "torque":
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action must be finite, got {a}")
            a = np.clip(a, -1.0, 1.0)
            tau = self.impedance.gravity(q) + self.config.torque_scale * self.torque_limits * a
            return np.clip(tau, -self.torque_limits, self.torque_limits)
        # the 3 components as Python floats: the same doubles as np.clip and the products
        # (one rounding each), without the small-array ufunc calls
        a0, a1, a2 = a.tolist()
        if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"action must be finite, got {a}")
        a0, a1, a2 = min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0), min(max(a2, -1.0), 1.0)
        scale = self.config.position_scale
        t = float(np.asarray(obs["time"]).reshape(-1)[0])
        force_offset = self.config.force_scale * a2
        if self.force_feedback:  # acts from the contact phase on, as the feed-forward
            measured = float(np.asarray(obs["force"]).reshape(-1)[2])
            force_offset += self.config.force_feedback_gain * (
                float(self.impedance.task.force_reference(t)) - measured)
        return self.impedance.torque(q, dq, t, position_offset=(a0 * scale, a1 * scale, 0.0),
                                     force_offset=force_offset)


class ParametrizedAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Normalized action in [−1, 1]^m, mapped to the env's desired torque by an
    :class:`ActionMap` at every env step (2 ms) from the latest raw observation.

    The observation, reward and info are the env's, unchanged.

    :param env: the raw polishing env (its action is τd, N·m).
    :param config: the wrapper configuration.
    :param gains: impedance gains for ``impedance_residual``; default
        :data:`RESIDUAL_BASE_GAINS`.
    """

    def __init__(self, env: gym.Env, config: WrapperConfig = WrapperConfig(),
                 gains: ImpedanceGains | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, config=config, gains=gains)
        gym.Wrapper.__init__(self, env)
        self.action_map = ActionMap(env, config, gains)
        self.action_space = self.action_map.action_space
        self._obs: Mapping[str, np.ndarray] | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: np.ndarray):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(
            self.action_map.torque(self._obs, action)
        )
        self._obs = obs
        return obs, reward, terminated, truncated, info


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Control decimation: each ``step`` holds the action for ``repeat`` env steps (stopping
    early when the episode ends) and returns the last observation and info, the summed reward
    and the reward terms ``info["reward_*"]`` summed over the held steps.

    :param env: the env to decimate.
    :param repeat: env steps per policy step (an int >= 1).
    """

    def __init__(self, env: gym.Env, repeat: int) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"repeat must be an int >= 1, got {repeat!r}")
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat)
        gym.Wrapper.__init__(self, env)
        self.repeat = repeat

    def step(self, action: np.ndarray):
        total = 0.0
        terms = dict.fromkeys(REWARD_TERMS, 0.0)
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            for key in REWARD_TERMS:
                terms[key] += float(info.get(key, 0.0))
            if terminated or truncated:
                break
        info = dict(info)
        info.update(terms)
        return obs, total, bool(terminated), bool(truncated), info


class EpisodeRewardTerms(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds ``info["episode_reward_*"]``: each reward term summed since reset, so that SB3's
    ``Monitor(info_keywords=EPISODE_REWARD_KEYS)`` logs the episode's decomposition of the
    return (Monitor reads ``info`` at the last step only)."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self._sums = dict.fromkeys(REWARD_TERMS, 0.0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._sums = dict.fromkeys(REWARD_TERMS, 0.0)
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info.update({f"episode_{k}": 0.0 for k in REWARD_TERMS})
        return obs, info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        for key in REWARD_TERMS:
            self._sums[key] += float(info.get(key, 0.0))
            info[f"episode_{key}"] = self._sums[key]
        return obs, reward, terminated, truncated, info


def wrap_env(env: gym.Env, config: WrapperConfig = WrapperConfig(),
             gains: ImpedanceGains | None = None) -> gym.Env:
    """The polishing env wrapped for RL (module docstring): parametrized normalized action,
    decimation, episode reward terms, and a flattened observation if ``config.observation ==
    "flat"``.

    :param env: a raw polishing env, e.g. ``gym.make("fbmpc_gym/IiwaPolishing-v0", ...)``.
    :param config: the wrapper configuration.
    :param gains: impedance gains for ``impedance_residual``; default
        :data:`RESIDUAL_BASE_GAINS`.
    :return: the wrapped env; its ``observation_space`` is a float64 Box ("flat") or the
        env's Dict, its ``action_space`` ``Box(-1, 1, (m,), float32)``.
    """
    if not isinstance(config, WrapperConfig):
        raise TypeError(f"config must be a WrapperConfig, got {type(config).__name__}")
    wrapped: gym.Env = ParametrizedAction(env, config, gains)
    if config.decimation > 1:
        wrapped = ActionRepeat(wrapped, config.decimation)
    wrapped = EpisodeRewardTerms(wrapped)
    if config.observation == "flat":
        wrapped = FlattenObservation(wrapped)
    return wrapped


def rl_wrappers(env: gym.Env, **fields: Any) -> gym.Env:
    """:func:`wrap_env` with the :class:`WrapperConfig` fields as keyword arguments: the
    ``env_wrapper`` of the hyperparameter files, which rl-baselines3-zoo imports and calls as
    ``rl_wrappers(env, **kwargs)``::

        env_wrapper:
          - fbmpc_gym.agents.wrappers.rl_wrappers: {action: impedance_residual, decimation: 10}

    :raises ValueError: for an unknown or bad field, naming it.
    """
    known = {f.name for f in dataclasses.fields(WrapperConfig)}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"rl_wrappers has no arguments {sorted(unknown)}; allowed: {sorted(known)}")
    return wrap_env(env, WrapperConfig(**fields))
