"""What a learned residual on the force variant does with λ̂, measured.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/rl_force_use.py RUN_DIR [RUN_DIR ...]
[--delta 5] [--out FILE.json]``
(run directories of ``fbmpc train --state-variant force``, e.g. the learning-curve grid's
``OUT/ppo_force/seed_0``).

Two measurements per run, on the learning-curve grid's evaluation episodes (tilts +5 and −3°,
reset seeds 300 and 301, PID on: no published table uses them):

1. **Closed loop, blinded.** The episodes as the policy was trained, and again with the
   model's λ̂ input replaced by what perfect tracking would show: ``normal_blinded`` replaces
   λ̂_z by λ̄(t) (the task's normal-force reference; 0 before the contact phase) and keeps the
   tangential λ̂_x, λ̂_y (the friction the tool feels); ``blinded`` replaces all three by
   (0, 0, λ̄(t)). The base law and the env are unchanged: only what the network sees differs.
   If E_λ does not change, the policy does not use λ̂ as force feedback.
2. **Open loop, gain.** Along each unblinded episode, from the circle's start on (t ≥ 3 s), at
   every policy step: the network's normal-force command ``force_scale · a_z`` (N) with λ̂_z
   moved by ±``--delta`` N, its central difference per N of λ̂_z. A force-feedback law that
   pushes harder when λ̂ is low has a negative gain (the ``impedance_force_feedback`` base law:
   −``force_feedback_gain`` = −0.5); 0 means no force feedback.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.rl import load_policy, read_run_config
from fbmpc_gym.training.callbacks import evaluate_policy_on_grid
from fbmpc_gym.training.grid import CURVE_EVAL_SEEDS, CURVE_EVAL_TILTS

_REPORTED = ("objective", "force_mae_n", "position_mae_mm", "landing_overshoot_n",
             "liftoff_samples", "circle_start_error_n", "n_failed")


def _blind(policy: Any, task: Any, tangential: bool) -> None:
    """Make ``policy``'s network see λ̄(t) in place of λ̂_z, and 0 in place of λ̂_x, λ̂_y if
    ``tangential`` (measurement 1)."""
    model_input = policy._model_input

    def blinded(obs_i: dict[str, np.ndarray]) -> Any:
        t = float(np.asarray(obs_i["time"]).reshape(-1)[0])
        force = np.array(obs_i["force"], dtype=float)
        force[2] = task.force_reference(t) if task.in_contact_phase(t) else 0.0
        if tangential:
            force[:2] = 0.0
        return model_input({**obs_i, "force": force})

    policy._model_input = blinded


def force_gains(policy: Any, env: Any, tilt: float, seed: int, delta: float) -> np.ndarray:
    """Measurement 2 on one episode: d(force_scale · a_z)/dλ̂_z per policy step from 3 s on."""
    gains: list[float] = []
    scale = policy.wrapper.force_scale
    obs, _ = env.reset(seed=seed, options={"tilt_deg": tilt})
    if hasattr(policy, "reset"):
        policy.reset()
    done, step = False, 0
    while not done:
        if step % policy.wrapper.decimation == 0 and float(obs["time"][0]) >= env.unwrapped.task.circle_start:
            a = []
            for sign in (1.0, -1.0):
                moved = {**obs, "force": obs["force"] + np.array([0.0, 0.0, sign * delta])}
                out, _ = policy.model.predict(policy._model_input(moved), deterministic=True)
                a.append(float(np.asarray(out).reshape(-1)[2]))
            gains.append(scale * (a[0] - a[1]) / (2.0 * delta))
        action, _ = policy.predict({k: np.asarray(v)[None] for k, v in obs.items()},
                                   episode_start=np.array([step == 0]))
        obs, _, terminated, truncated, _ = env.step(np.asarray(action).reshape(-1))
        done, step = terminated or truncated, step + 1
    return np.asarray(gains)


def measure(run_dir: str, delta: float) -> dict[str, Any]:
    config = read_run_config(run_dir)
    if config["env_kwargs"].get("state_variant") != "force":
        raise SystemExit(f"{run_dir}: not a run on the force state variant")
    env = gym.make(config["env_id"], **config["env_kwargs"])
    row: dict[str, Any] = {"run": str(run_dir)}
    for name in ("as_trained", "normal_blinded", "blinded"):
        policy = load_policy(run_dir, env)
        if name != "as_trained":
            _blind(policy, env.unwrapped.task, tangential=name == "blinded")
        scores = evaluate_policy_on_grid(env, policy, CURVE_EVAL_TILTS, CURVE_EVAL_SEEDS)
        row[name] = {k: scores[k] for k in _REPORTED}
    policy = load_policy(run_dir, env)
    gains = np.concatenate([force_gains(policy, env, t, s, delta)
                            for t in CURVE_EVAL_TILTS for s in CURVE_EVAL_SEEDS])
    if not gains.size:
        raise SystemExit(f"{run_dir}: no policy step after the circle's start; no gain to measure")
    row["force_gain_per_n"] = {"median": float(np.median(gains)), "p10": float(np.percentile(gains, 10)),
                               "p90": float(np.percentile(gains, 90)), "steps": int(gains.size)}
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories on the force state variant")
    parser.add_argument("--delta", type=float, default=5.0, help="λ̂_z moved by ± this, N")
    parser.add_argument("--out", default=None, help="write the rows as JSON")
    args = parser.parse_args()
    if not (np.isfinite(args.delta) and args.delta > 0.0):
        parser.error(f"--delta must be a finite number > 0 N, got {args.delta}")
    rows = []
    for run in args.runs:
        row = measure(run, args.delta)
        rows.append(row)
        g = row["force_gain_per_n"]
        print(run)
        for name in ("as_trained", "normal_blinded", "blinded"):
            r = row[name]
            print(f"  {name:>14}: E_λ {r['force_mae_n']:.2f} N, E_P {r['position_mae_mm']:.2f} mm, "
                  f"J {r['objective']:.3f}, landing {r['landing_overshoot_n']:.2f} N, circle start "
                  f"{r['circle_start_error_n']:.2f} N, failed {r['n_failed']}")
        print(f"  d(force command)/dλ̂_z from 3 s: median {g['median']:+.3f} (p10 {g['p10']:+.3f}, "
              f"p90 {g['p90']:+.3f}) over {g['steps']} policy steps", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
