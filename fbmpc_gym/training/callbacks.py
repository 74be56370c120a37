"""Periodic evaluation of RL training with the study metrics, and the learning curve.

:class:`StudyEvalCallback` is a stable-baselines3 callback: every ``eval_freq`` policy steps
(and once before training) it wraps the model being trained as an
:class:`~fbmpc_gym.agents.rl.SB3Policy` (the current VecNormalize statistics, deterministic
actions) and runs one full episode per tilt and reset seed of a fixed set on the *raw* env
with :func:`~fbmpc_gym.evaluation.episodes.run_episode`, exactly as ``fbmpc study`` scores
it. It logs the episode return (the env's reward summed over the 5000 steps) and the columns
of :func:`fbmpc_gym.training.curves.score_records` (the sweep's objective J, E_P, E_λ,
λ_max, t_break, chatter and the event metrics) to ``evaluations.csv`` and the SB3 logger
(``eval/*``, TensorBoard if on), and keeps the best model by mean return in ``best/``.
Before training it also scores the zero-residual policy (the plain impedance baseline, for
``impedance_residual``) once, ``baseline.json``, the reference the trained agent must beat.
With a :class:`~fbmpc_gym.training.curves.FlatRule` it stops training once the curve is flat.

:func:`plot_learning_curve` (from :mod:`fbmpc_gym.training.curves`) draws ``evaluations.csv``
as a PNG.

It lives here, not in ``fbmpc_gym.agents``, because agents never import the evaluation layer.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fbmpc_gym import ENV_ID
from fbmpc_gym.envs.polishing_env import MAX_TILT_DEG
from fbmpc_gym.evaluation.episodes import EpisodeResult, Policy, run_episode
from fbmpc_gym.training.curves import FlatRule, plot_learning_curve, score_records
from fbmpc_gym.validation import check_int, check_tilt

__all__ = [
    "EVAL_FIELDS",
    "evaluate_policy_on_tilts",
    "evaluate_policy_on_grid",
    "StudyEvalCallback",
    "plot_learning_curve",
]

EVAL_FIELDS: tuple[str, ...] = (
    "timesteps", "env_steps", "wall_time_s", "return_mean", "return_min", "objective",
    "position_mae_mm", "force_mae_n", "force_max_n", "break_pct", "chatter_nm",
    "landing_overshoot_n", "liftoff_samples", "circle_start_error_n", "n_failed",
)
"""Columns of ``evaluations.csv``: policy steps, env steps, training wall time (s), the
return's mean and minimum over the episodes, and the columns of
:func:`~fbmpc_gym.training.curves.score_records`."""

_REWARD_TERMS = ("reward_position", "reward_force", "reward_ctrl")


def _episode_with_return(env: Any, policy: Policy, seed: int, tilt: float,
                         max_steps: int | None) -> tuple[EpisodeResult, float]:
    total = [0.0]

    def accumulate(_env: Any, _step: int, _obs: Any, info: Mapping[str, Any]) -> None:
        total[0] += sum(float(info.get(k, 0.0)) for k in _REWARD_TERMS)

    result = run_episode(env, policy, seed=seed, options={"tilt_deg": float(tilt)},
                         max_steps=max_steps, step_callback=accumulate)
    return result, total[0]


def evaluate_policy_on_grid(env: Any, policy: Policy, tilts: Sequence[float],
                            seeds: Sequence[int] = (0,), max_steps: int | None = None,
                            ) -> dict[str, Any]:
    """Score ``policy`` on the raw polishing ``env``: one episode per tilt (deg) and reset
    seed, tilt by tilt. The episode return is the env's reward summed over the episode (the
    reward terms of ``info`` add up to it).

    :return: ``return_mean``/``return_min`` (sum of rewards over an episode), the columns of
        :func:`~fbmpc_gym.training.curves.score_records` (``objective``, ``position_mae_mm``
        (E_P, mm), ``force_mae_n`` (E_λ, N), ... and ``n_failed``), and ``per_run`` (one
        entry per episode: tilt, seed, status, reason, return and metrics).
    """
    pid = bool(env.unwrapped.torque_control_config.torque_pid)
    per_run, records = [], []
    for tilt in tilts:
        for seed in seeds:
            result, ret = _episode_with_return(env, policy, int(seed), tilt, max_steps)
            metrics = result.metrics.as_dict() if result.metrics is not None else None
            records.append({"controller": "policy", "pid": pid, "tilt_deg": float(tilt),
                            "seed": int(seed), "status": result.status, "reason": result.reason,
                            "metrics": metrics})
            per_run.append({"tilt_deg": float(tilt), "seed": int(seed), "status": result.status,
                            "reason": result.reason, "return": ret, **(metrics or {})})
    returns = [r["return"] for r in per_run]
    return {"return_mean": float(np.mean(returns)), "return_min": float(np.min(returns)),
            **score_records(records), "per_run": per_run}


def evaluate_policy_on_tilts(env: Any, policy: Policy, tilts: Sequence[float], seed: int = 0,
                             max_steps: int | None = None) -> dict[str, Any]:
    """:func:`evaluate_policy_on_grid` with the one reset seed ``seed``."""
    return evaluate_policy_on_grid(env, policy, tilts, (seed,), max_steps)


def _base_callback() -> type:
    from stable_baselines3.common.callbacks import BaseCallback  # noqa: PLC0415

    return BaseCallback


class StudyEvalCallback(_base_callback()):  # type: ignore[misc]
    """Evaluate with the study metrics every ``eval_freq`` policy steps (module docstring).

    :param eval_freq: policy steps between evaluations (counted over all envs).
    :param tilts: table tilts of the evaluation episodes, deg (the fixed evaluation set).
    :param seeds: reset seeds of the evaluation episodes (one actuation-bias draw each; one
        episode per tilt and seed), ints >= 0, or one int.
    :param out_dir: where ``evaluations.csv``, ``baseline.json`` and ``best/`` go; None = the
        training run's directory (set by :func:`fbmpc_gym.training.train`).
    :param state_variant: the env's state variant; None = the training config's.
    :param env_kwargs: more arguments of the raw evaluation env; None = the training env's.
    :param max_steps: steps per evaluation episode (None = the full 10 s).
    :param save_best: keep the model with the best mean return in ``out_dir/best``.
    :param stop_when_flat: stop training at the first evaluation at which the curve is flat
        by this rule (:class:`~fbmpc_gym.training.curves.FlatRule`); None = train to the budget.
    :param verbose: 1 prints a line per evaluation.
    """

    def __init__(self, eval_freq: int = 10_000, tilts: Sequence[float] = (-4.0, 0.0, 4.0),
                 seeds: int | Sequence[int] = (0,), out_dir: str | None = None,
                 state_variant: str | None = None, env_kwargs: Mapping[str, Any] | None = None,
                 max_steps: int | None = None, save_best: bool = True,
                 stop_when_flat: FlatRule | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        check_int("eval_freq", eval_freq, 1)
        if not tilts:
            raise ValueError("tilts must hold at least one tilt, deg")
        seeds = (seeds,) if isinstance(seeds, (int, np.integer)) else tuple(seeds)
        if not seeds:
            raise ValueError("seeds must hold at least one reset seed (an int >= 0)")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must not repeat, got {seeds!r}")
        if stop_when_flat is not None and not isinstance(stop_when_flat, FlatRule):
            raise TypeError(f"stop_when_flat must be a FlatRule or None, got "
                            f"{type(stop_when_flat).__name__}")
        self.eval_freq = eval_freq
        self.tilts = tuple(check_tilt("tilts", t, MAX_TILT_DEG) for t in tilts)
        self.seeds = tuple(check_int("seeds", s, 0) for s in seeds)
        self.stop_when_flat = stop_when_flat
        self.flat_at: int | None = None
        self.out_dir = out_dir
        self.state_variant = state_variant
        self.env_kwargs = dict(env_kwargs) if env_kwargs is not None else None
        self.max_steps = max_steps
        self.save_best = save_best
        self.train_info: dict[str, Any] = {}
        self.rows: list[dict[str, Any]] = []
        self.best_return = -math.inf
        self.baseline: dict[str, Any] | None = None
        self._next = 0
        self._env: Any = None
        self._start = 0.0
        self._resumed = False

    # -- helpers
    def _make_env(self) -> Any:
        import gymnasium as gym  # noqa: PLC0415

        config = self.train_info.get("config")
        kwargs = dict(config.env_kwargs()) if config is not None else {}
        kwargs.pop("tilt_deg", None)
        if self.env_kwargs is not None:
            kwargs.update(self.env_kwargs)
        if self.state_variant is not None:
            kwargs["state_variant"] = self.state_variant
        return gym.make(config.env_id if config is not None else ENV_ID, **kwargs)

    def _policy(self) -> Policy:
        from fbmpc_gym.agents.rl import SB3Policy  # noqa: PLC0415

        return SB3Policy(self.model, self.model.get_vec_normalize_env(), self._wrapper(), self._env)

    def _wrapper(self) -> Any:
        from fbmpc_gym.agents.wrappers import WrapperConfig  # noqa: PLC0415

        return self.train_info.get("wrapper") or WrapperConfig()

    def _zero_policy(self) -> Policy:
        """The policy of the all-zero normalized action (the impedance baseline for
        ``impedance_residual``, gravity compensation for ``torque``)."""
        from fbmpc_gym.agents.wrappers import ActionMap  # noqa: PLC0415
        from fbmpc_gym.agents.policy import BatchedPolicy  # noqa: PLC0415

        action_map = ActionMap(self._env, self._wrapper())

        class ZeroResidual(BatchedPolicy):
            nq = action_map.nq

            def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
                return action_map.torque({k: v[i] for k, v in obs.items()}, np.zeros(action_map.dim))

        return ZeroResidual()

    @property
    def directory(self) -> Path:
        """The output directory."""
        return Path(self.out_dir or self.train_info.get("out_dir") or ".")

    # -- resume (fbmpc_gym.training.checkpoints)
    def run_identity(self) -> dict[str, Any]:
        """What decides its ``evaluations.csv`` (a resumed run must have the same). One seed
        is written ``seed`` and the flat rule only when set, as before they existed, so that
        the runs written then still resume."""
        identity: dict[str, Any] = {"eval_freq": self.eval_freq, "tilts": list(self.tilts)}
        if len(self.seeds) == 1:
            identity["seed"] = self.seeds[0]
        else:
            identity["seeds"] = list(self.seeds)
        identity.update({"state_variant": self.state_variant, "env_kwargs": self.env_kwargs,
                         "max_steps": self.max_steps})
        if self.stop_when_flat is not None:
            identity["stop_when_flat"] = self.stop_when_flat.as_dict()
        return identity

    def checkpoint_state(self) -> dict[str, Any]:
        """The evaluation log and what the next evaluation needs, as JSON (NaN as null)."""
        def plain(value: Any) -> Any:
            return None if isinstance(value, float) and math.isnan(value) else value

        return {"rows": [{k: plain(v) for k, v in r.items()} for r in self.rows],
                "best_return": None if self.best_return == -math.inf else self.best_return,
                "next": self._next, "elapsed_s": time.perf_counter() - self._start,
                "baseline": None if self.baseline is None else
                {k: v for k, v in self.baseline.items() if k != "per_run"}}

    def restore_checkpoint(self, state: Mapping[str, Any]) -> None:
        """Continue from :meth:`checkpoint_state`: no baseline or first evaluation at the
        start of training, the log kept."""
        def number(value: Any) -> Any:
            return math.nan if value is None else value

        self.rows = [{k: number(v) for k, v in r.items()} for r in state["rows"]]
        self.best_return = -math.inf if state["best_return"] is None else float(state["best_return"])
        self._next = int(state["next"])
        self._elapsed_before = float(state["elapsed_s"])
        self.baseline = state["baseline"]
        if self.stop_when_flat is not None:
            self.flat_at = self.stop_when_flat.flat_at(self.rows)
        self._resumed = True

    # -- SB3 hooks
    def _on_training_start(self) -> None:
        self._env = self._make_env()
        self._start = time.perf_counter() - getattr(self, "_elapsed_before", 0.0)
        self.directory.mkdir(parents=True, exist_ok=True)
        if self._resumed:
            self._write_rows()
            return
        self.baseline = evaluate_policy_on_grid(self._env, self._zero_policy(), self.tilts,
                                                self.seeds, self.max_steps)
        (self.directory / "baseline.json").write_text(json.dumps(
            {"policy": "zero normalized action", "wrapper": self._wrapper().as_dict(),
             "tilts": list(self.tilts), "seeds": list(self.seeds), **self.baseline}, indent=2))
        self._evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._evaluate()
            if self.stop_when_flat is not None:
                self.flat_at = self.stop_when_flat.flat_at(self.rows)
                if self.flat_at is not None:
                    if self.verbose:
                        print(f"flat at {self.flat_at} policy steps ({self.stop_when_flat.metric}"
                              f" within {100 * self.stop_when_flat.tolerance:g} % over the last "
                              f"{self.stop_when_flat.window} evaluations): training stops")
                    return False
        return True

    def _on_training_end(self) -> None:
        if not self.rows or self.rows[-1]["timesteps"] != self.num_timesteps:
            self._evaluate()
        if self._env is not None:
            self._env.close()
            self._env = None

    def _evaluate(self) -> None:
        self._next = self.num_timesteps + self.eval_freq
        wall = time.perf_counter() - self._start
        scores = evaluate_policy_on_grid(self._env, self._policy(), self.tilts, self.seeds,
                                         self.max_steps)
        took = time.perf_counter() - self._start - wall
        row = {"timesteps": int(self.num_timesteps),
               "env_steps": int(self.num_timesteps) * self._wrapper().decimation,
               "wall_time_s": round(wall, 1), **{k: scores[k] for k in EVAL_FIELDS[3:]}}
        self.rows.append(row)
        self._write_rows()
        for key in EVAL_FIELDS[3:]:
            self.logger.record(f"eval/{key}", row[key])
        if self.verbose:
            print(f"eval @ {row['timesteps']} steps ({wall:.0f} s): return "
                  f"{row['return_mean']:.1f}, J {row['objective']:.3f}, E_P "
                  f"{row['position_mae_mm']:.2f} mm, E_λ {row['force_mae_n']:.2f} N, failed "
                  f"{row['n_failed']} of {len(self.tilts) * len(self.seeds)}; took {took:.1f} s",
                  flush=True)
        if self.save_best and row["n_failed"] == 0 and row["return_mean"] > self.best_return:
            self.best_return = row["return_mean"]
            self._save_best(row)

    def _write_rows(self) -> None:
        path = self.directory / "evaluations.csv"
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(EVAL_FIELDS))
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, path)

    def _save_best(self, row: Mapping[str, Any]) -> None:
        from fbmpc_gym.agents.rl import CONFIG_FILE, MODEL_FILE, STATS_FILE, ObservationNormalizer

        best = self.directory / "best"
        best.mkdir(parents=True, exist_ok=True)
        self.model.save(best / MODEL_FILE)
        vecnormalize = self.model.get_vec_normalize_env()
        if vecnormalize is not None:
            ObservationNormalizer.from_vecnormalize(vecnormalize).save(best / STATS_FILE)
        source = self.directory / CONFIG_FILE
        if source.exists():
            shutil.copyfile(source, best / CONFIG_FILE)
        (best / "best_eval.json").write_text(json.dumps(dict(row), indent=2))
