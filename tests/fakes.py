"""Tiny analytic env and cheap policies for testing the evaluation harness.

:class:`FakePolishingEnv` has the polishing env's observation keys, action space and
ground-truth ``info`` keys, with closed-form signals (so tests know the metrics exactly) and no
physics. The policies work on the fake env and on the real one:

* :class:`ZeroTorquePolicy`: always 0 N·m.
* :class:`FailingPolicy`: raises after a number of steps, or returns NaN: a deliberately
  failing policy.

:func:`run_record` builds a study's run record with chosen metrics.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from fbmpc_gym import EPISODE_STEPS
from fbmpc_gym.envs.polishing_env import CONTROL_DT
from fbmpc_gym.envs.task import PolishingTask

__all__ = ["FakePolishingEnv", "ZeroTorquePolicy", "JointPDPolicy", "FailingPolicy"]


class FakePolishingEnv(gym.Env):
    """An analytic stand-in for the polishing env (no physics), for harness tests.

    Per step (dt = 2 ms), with λ̄(t) and p̄(t) from a :class:`PolishingTask`:

    * applied torque ``τ̂ = action + b`` (b = ``options["bias_b"]``, else drawn from
      ``np_random`` uniformly in [-2, 2] N·m per joint);
    * normal force ``λ = max(0, λ̄(t) + force_offset + τ̂[0])`` N, force (0, 0, λ) in world;
    * tool position ``p̄(t) + (position_offset, 0, 0)`` m, tangential error
      ``(position_offset, 0)`` m;
    * terminates at step ``terminate_at_step`` (if set) with reason ``"fake_termination"``.

    :param nq: number of joints.
    :param force_offset: constant normal-force error, N.
    :param position_offset: constant tangential error along the first tangent axis, m.
    :param terminate_at_step: step index at which the env terminates, or None.
    :param max_steps: truncation length, steps (5000 = 10 s).
    :param state_variant: "classical", "torque" or "force" (adds the "tau"/"force" key).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        nq: int = 6,
        force_offset: float = 0.0,
        position_offset: float = 0.0,
        terminate_at_step: int | None = None,
        max_steps: int = EPISODE_STEPS,
        state_variant: str = "classical",
        render_mode: str | None = None,
        **_: Any,
    ) -> None:
        self.nq = nq
        self.dt = CONTROL_DT
        self.task = PolishingTask()
        self.force_offset = float(force_offset)
        self.position_offset = float(position_offset)
        self.terminate_at_step = terminate_at_step
        self.max_steps = max_steps
        self.state_variant = state_variant
        self.render_mode = render_mode
        self.torque_limits = np.full(nq, 100.0)
        self.action_space = gym.spaces.Box(-100.0, 100.0, (nq,), np.float64)
        keys = {"q": nq, "dq": nq, "time": 1, "p_ref": 3, "force_ref": 1, "phase": 1}
        if state_variant == "torque":
            keys["tau"] = nq
        elif state_variant == "force":
            keys["force"] = 1
        self.observation_space = gym.spaces.Dict(
            {k: gym.spaces.Box(-np.inf, np.inf, (n,), np.float64) for k, n in keys.items()}
        )
        self._step = 0
        self._bias = np.zeros(nq)
        self._tau = np.zeros(nq)
        self._force = 0.0
        self.tilt_deg = 0.0

    def _obs(self) -> dict[str, np.ndarray]:
        t = self._step * self.dt
        obs = {
            "q": np.zeros(self.nq),
            "dq": np.zeros(self.nq),
            "time": np.array([t]),
            "p_ref": self.task.position_reference(t),
            "force_ref": np.array([self.task.force_reference(t)]),
            "phase": np.array([float(self.task.phase(t))]),
        }
        if self.state_variant == "torque":
            obs["tau"] = self._tau.copy()
        elif self.state_variant == "force":
            obs["force"] = np.array([self._force])
        return obs

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        """Reset time to 0; ``options`` may hold ``bias_b`` (N·m) and ``tilt_deg`` (deg)."""
        super().reset(seed=seed)
        options = dict(options or {})
        self._step = 0
        self._bias = np.asarray(
            options.get("bias_b", self.np_random.uniform(-2.0, 2.0, self.nq)), float
        ) * np.ones(self.nq)
        self.tilt_deg = float(options.get("tilt_deg", 0.0))
        self._tau = np.zeros(self.nq)
        self._force = 0.0
        return self._obs(), {}

    def step(self, action: np.ndarray):
        """Advance 2 ms; see the class docstring for the signals."""
        self._step += 1
        t = self._step * self.dt
        self._tau = np.asarray(action, float) + self._bias
        ref = self.task.force_reference(t)
        self._force = max(0.0, ref + self.force_offset + float(self._tau[0]))
        p_ref = self.task.position_reference(t)
        terminated = self.terminate_at_step is not None and self._step >= self.terminate_at_step
        info = {
            "contact_force": np.array([0.0, 0.0, self._force]),
            "contact_force_normal": self._force,
            "tool_position": p_ref + np.array([self.position_offset, 0.0, 0.0]),
            "tangential_position_error": np.array([self.position_offset, 0.0]),
            "force_error": self._force - ref,
            "in_contact": self._force > 0.0,
            "applied_torque": self._tau.copy(),
            "desired_torque": np.asarray(action, float).copy(),
            "phase": int(self.task.phase(t)),
            "time": t,
            "termination_reason": "fake_termination" if terminated else None,
        }
        truncated = self._step >= self.max_steps
        return self._obs(), 0.0, bool(terminated), bool(truncated and not terminated), info

    def render(self) -> np.ndarray | None:
        """A flat grey 96 x 128 RGB frame whose brightness follows the normal force."""
        if self.render_mode != "rgb_array":
            return None
        level = int(min(255, 4 * self._force))
        return np.full((96, 128, 3), level, dtype=np.uint8)


class ZeroTorquePolicy:
    """A policy that always commands 0 N·m on every joint."""

    def __init__(self, env: Any = None, nq: int | None = None) -> None:
        self.nq = int(np.prod(env.action_space.shape)) if env is not None else int(nq or 6)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Zero joint torques, shape (nq,), N·m."""
        return np.zeros(self.nq), state


class FailingPolicy:
    """A deliberately failing policy: zero torque, then raises (or NaN) at ``fail_at_step``.

    :param env: the env (for the action size) or None.
    :param fail_at_step: the step at which it fails (0 = the first call).
    :param mode: ``"raise"`` (RuntimeError) or ``"nan"`` (a NaN action).
    """

    def __init__(self, env: Any = None, fail_at_step: int = 10, mode: str = "raise") -> None:
        if mode not in ("raise", "nan"):
            raise ValueError(f"mode must be 'raise' or 'nan', got {mode!r}")
        self.nq = int(np.prod(env.action_space.shape)) if env is not None else 6
        self.fail_at_step = int(fail_at_step)
        self.mode = mode
        self._step = 0

    def reset(self) -> None:
        """Restart the step count."""
        self._step = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Zero torques (N·m) until ``fail_at_step``, then fail."""
        step, self._step = self._step, self._step + 1
        if step >= self.fail_at_step:
            if self.mode == "raise":
                raise RuntimeError(f"deliberate failure at step {step}")
            return np.full(self.nq, math.nan), state
        return np.zeros(self.nq), state


def run_record(seed, tilt, force, position, force_max, status="ok", **more):
    """A study's run record of controller ``c`` with the PID on: the given E_λ (N), E_P (mm),
    λ_max (N) and ``more`` metrics, the other paper metrics 0; ``status="failed"`` has none."""
    from fbmpc_gym.evaluation.metrics import METRIC_NAMES  # noqa: PLC0415

    metrics = None
    if status == "ok":
        metrics = dict.fromkeys(METRIC_NAMES, 0.0)
        metrics.update(force_mae_n=force, position_mae_mm=position, force_max_n=force_max,
                       n_samples=3500, **more)
    return {"controller": "c", "pid": True, "tilt_deg": tilt, "seed": seed, "status": status,
            "reason": None if status == "ok" else "terminated", "metrics": metrics}
