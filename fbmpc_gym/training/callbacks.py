"""Periodic evaluation of RL training with the study metrics, and the learning curve.

:class:`StudyEvalCallback` is a stable-baselines3 callback: every ``eval_freq`` policy steps
(and once before training) it wraps the model being trained as an
:class:`~fbmpc_gym.agents.rl.SB3Policy` (the current VecNormalize statistics, deterministic
actions) and runs one full episode per tilt of a fixed set on the *raw* env with
:func:`~fbmpc_gym.evaluation.episodes.run_episode`, exactly as ``fbmpc study`` scores it. It
logs the episode return (the env's reward summed over the 5000 steps), E_P, E_λ, λ_max and
t_break to ``evaluations.csv`` and the SB3 logger (``eval/*``, TensorBoard if on), and keeps
the best model by mean return in ``best/``. Before training it also scores the
zero-residual policy (the plain impedance baseline, for ``impedance_residual``) once,
``baseline.json``, the reference the trained agent must beat.

:func:`plot_learning_curve` draws ``evaluations.csv`` (return, E_P, E_λ against timesteps,
the baseline as a dashed line) as a PNG.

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
from fbmpc_gym.validation import check_int, check_tilt

__all__ = [
    "EVAL_FIELDS",
    "evaluate_policy_on_tilts",
    "StudyEvalCallback",
    "plot_learning_curve",
]

EVAL_FIELDS: tuple[str, ...] = (
    "timesteps", "env_steps", "wall_time_s", "return_mean", "return_min", "position_mae_mm",
    "force_mae_n", "force_max_n", "break_pct", "n_failed",
)
"""Columns of ``evaluations.csv`` (metrics averaged over the tilts; λ_max and t_break the max)."""

_REWARD_TERMS = ("reward_position", "reward_force", "reward_ctrl")


def _episode_with_return(env: Any, policy: Policy, seed: int, tilt: float,
                         max_steps: int | None) -> tuple[EpisodeResult, float]:
    total = [0.0]

    def accumulate(_env: Any, _step: int, _obs: Any, info: Mapping[str, Any]) -> None:
        total[0] += sum(float(info.get(k, 0.0)) for k in _REWARD_TERMS)

    result = run_episode(env, policy, seed=seed, options={"tilt_deg": float(tilt)},
                         max_steps=max_steps, step_callback=accumulate)
    return result, total[0]


def evaluate_policy_on_tilts(env: Any, policy: Policy, tilts: Sequence[float], seed: int = 0,
                             max_steps: int | None = None) -> dict[str, Any]:
    """Score ``policy`` on the raw polishing ``env``: one episode per tilt (deg), reset seed
    ``seed``. The episode return is the env's reward summed over the episode (the reward
    terms of ``info`` add up to it).

    :return: ``return_mean``/``return_min`` (sum of rewards), ``position_mae_mm`` (E_P, mm),
        ``force_mae_n`` (E_λ, N) — means over the tilts that ran to the end —, ``force_max_n``
        (λ_max, N) and ``break_pct`` (t_break, %) — maxima —, ``n_failed``, and ``per_tilt``.
    """
    per_tilt = []
    for tilt in tilts:
        result, ret = _episode_with_return(env, policy, seed, tilt, max_steps)
        m = result.metrics
        per_tilt.append({
            "tilt_deg": float(tilt), "status": result.status, "reason": result.reason,
            "return": ret, **(m.as_dict() if m is not None else {}),
        })
    ok = [r for r in per_tilt if r["status"] == "ok" and "position_mae_mm" in r]

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in ok])) if ok else math.nan

    returns = [r["return"] for r in per_tilt]
    return {
        "return_mean": float(np.mean(returns)),
        "return_min": float(np.min(returns)),
        "position_mae_mm": mean("position_mae_mm"),
        "force_mae_n": mean("force_mae_n"),
        "force_max_n": float(max(r["force_max_n"] for r in ok)) if ok else math.nan,
        "break_pct": float(max(r["break_pct"] for r in ok)) if ok else math.nan,
        "n_failed": len(per_tilt) - len(ok),
        "per_tilt": per_tilt,
    }


def _base_callback() -> type:
    from stable_baselines3.common.callbacks import BaseCallback  # noqa: PLC0415

    return BaseCallback


class StudyEvalCallback(_base_callback()):  # type: ignore[misc]
    """Evaluate with the study metrics every ``eval_freq`` policy steps (module docstring).

    :param eval_freq: policy steps between evaluations (counted over all envs).
    :param tilts: table tilts of the evaluation episodes, deg (the fixed evaluation set).
    :param seed: reset seed of every evaluation episode (one actuation-bias draw).
    :param out_dir: where ``evaluations.csv``, ``baseline.json`` and ``best/`` go; None = the
        training run's directory (set by :func:`fbmpc_gym.training.train`).
    :param state_variant: the env's state variant; None = the training config's.
    :param env_kwargs: more arguments of the raw evaluation env; None = the training env's.
    :param max_steps: steps per evaluation episode (None = the full 10 s).
    :param save_best: keep the model with the best mean return in ``out_dir/best``.
    :param verbose: 1 prints a line per evaluation.
    """

    def __init__(self, eval_freq: int = 10_000, tilts: Sequence[float] = (-4.0, 0.0, 4.0),
                 seed: int = 0, out_dir: str | None = None, state_variant: str | None = None,
                 env_kwargs: Mapping[str, Any] | None = None, max_steps: int | None = None,
                 save_best: bool = True, verbose: int = 0) -> None:
        super().__init__(verbose)
        check_int("eval_freq", eval_freq, 1)
        if not tilts:
            raise ValueError("tilts must hold at least one tilt, deg")
        self.eval_freq = eval_freq
        self.tilts = tuple(check_tilt("tilts", t, MAX_TILT_DEG) for t in tilts)
        self.seed = int(seed)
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
        """What decides its ``evaluations.csv`` (a resumed run must have the same)."""
        return {"eval_freq": self.eval_freq, "tilts": list(self.tilts), "seed": self.seed,
                "state_variant": self.state_variant, "env_kwargs": self.env_kwargs,
                "max_steps": self.max_steps}

    def checkpoint_state(self) -> dict[str, Any]:
        """The evaluation log and what the next evaluation needs, as JSON (NaN as null)."""
        def plain(value: Any) -> Any:
            return None if isinstance(value, float) and math.isnan(value) else value

        return {"rows": [{k: plain(v) for k, v in r.items()} for r in self.rows],
                "best_return": None if self.best_return == -math.inf else self.best_return,
                "next": self._next, "elapsed_s": time.perf_counter() - self._start,
                "baseline": None if self.baseline is None else
                {k: v for k, v in self.baseline.items() if k != "per_tilt"}}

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
        self._resumed = True

    # -- SB3 hooks
    def _on_training_start(self) -> None:
        self._env = self._make_env()
        self._start = time.perf_counter() - getattr(self, "_elapsed_before", 0.0)
        self.directory.mkdir(parents=True, exist_ok=True)
        if self._resumed:
            self._write_rows()
            return
        self.baseline = evaluate_policy_on_tilts(self._env, self._zero_policy(), self.tilts,
                                                 self.seed, self.max_steps)
        (self.directory / "baseline.json").write_text(json.dumps(
            {"policy": "zero normalized action", "wrapper": self._wrapper().as_dict(),
             "tilts": list(self.tilts), "seed": self.seed, **self.baseline}, indent=2))
        self._evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._evaluate()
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
        scores = evaluate_policy_on_tilts(self._env, self._policy(), self.tilts, self.seed,
                                          self.max_steps)
        row = {"timesteps": int(self.num_timesteps),
               "env_steps": int(self.num_timesteps) * self._wrapper().decimation,
               "wall_time_s": round(wall, 1), **{k: scores[k] for k in EVAL_FIELDS[3:]}}
        self.rows.append(row)
        self._write_rows()
        for key in EVAL_FIELDS[3:]:
            self.logger.record(f"eval/{key}", row[key])
        if self.verbose:
            print(f"eval @ {row['timesteps']} steps: return {row['return_mean']:.1f}, "
                  f"E_P {row['position_mae_mm']:.2f} mm, E_λ {row['force_mae_n']:.2f} N, "
                  f"failed {row['n_failed']}")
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


def plot_learning_curve(evaluations_csv: str | Path, png_path: str | Path,
                        baseline_json: str | Path | None = None, title: str = "") -> Path:
    """Draw the evaluation metrics against training timesteps.

    :param evaluations_csv: the callback's ``evaluations.csv``.
    :param png_path: the figure to write (PNG).
    :param baseline_json: the callback's ``baseline.json`` (drawn dashed), or None.
    :param title: figure title.
    :return: the PNG path.
    """
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    with open(evaluations_csv, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"evaluations_csv: {evaluations_csv} has no rows")
    steps = np.array([float(r["timesteps"]) for r in rows])
    baseline = json.loads(Path(baseline_json).read_text()) if baseline_json else None
    panels = (("return_mean", "episode return (mean over tilts)"),
              ("position_mae_mm", "E_P, mm"), ("force_mae_n", "E_λ, N"))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), constrained_layout=True)
    for ax, (key, label) in zip(axes, panels):
        values = np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rows])
        ax.plot(steps, values, "o-", ms=3, label="trained policy")
        if baseline is not None and baseline.get(key) is not None:
            ax.axhline(float(baseline[key]), color="k", ls="--", lw=1, label="zero residual")
        ax.set_xlabel("training timesteps (policy steps)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
