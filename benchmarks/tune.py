"""Tune each MPC's cost weights and estimator with Optuna, away from the published study's runs.

Every controller gets the same budget and the same search: ``--trials`` trials of a TPE
sampler (seeded), each scored on the same fixed tuning runs, which share no tilt and no seed
with the study of the README (that one uses tilts ±6, ±4, ±2, 0° and seeds 0-9):

    tilts +5, −3 (PID on) and +3, −1 (PID off), seeds 100-103; without the PID at the
    corners of the actuation-gain range (every joint at a = 1.2 at −5°, at a = 0.8 at +1°);
    and without the PID with one strong joint, a = 1.2 on the shoulder A2 (at +5°) or the elbow
    A4 (at −3°), the others at 1: the joints that carry the normal force, where one strong
    actuator alone made an over-eager force loop ring at 13 Hz while the uniform corners did not.
    Episodes are ``--duration`` long (default 7 s: reach, approach, contact and 4 s of circle).

The first trial of each controller is its current default, so the best trial is never worse
than what ships. The objective, from the study's per-run metrics (lower is better):

    J = mean(E_λ [N]) + mean(E_P [mm]) + mean(chatter [N·m/step]) + 0.5·mean(E_τ [N·m])
        + 10·max(0, peak dq/dq_max − 1) + 0.1·max(0, 95 − converged [%])
        + 50 · (failed runs / runs)

A failed run (terminated, solver fallback, non-finite) counts as the failure penalty plus 20 in
place of its metrics (``fbmpc_gym.evaluation.objective``, ``MPC_WEIGHTS``). Unpromising trials
are pruned after their first runs (median rule).

Usage::

    .venv/bin/python benchmarks/tune.py --controllers classical,torque,force --trials 30 \\
        --out results/tune

(one process per controller, ``--controllers force`` and so on, runs them side by side)

A second step guards against a best trial that only suits the 4 tuning runs' bias draws:

    .venv/bin/python benchmarks/tune.py --validate results/tune

scores each controller's trial 0 (the previous defaults) and its 3 best trials on 10 more runs
(tilts ±5, ±3, ±1°, seeds 110-119, PID on and off alternately, two with one strong joint) and names the one with the
lowest objective there, which is what ships.

It prints each controller's best trial as the dataclasses to paste into
``fbmpc_gym/agents/mpc.py`` and writes ``OUT/<controller>/trials.csv`` (every trial's
parameters, metrics and objective) and ``OUT/summary.json``. Needs the ``tune`` extra
(``pip install -e .[tune]``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.estimation import EstimatorConfig
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, MPCAgent, TorqueFeedbackMPC
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.objective import objective_value, score_run

AGENTS: dict[str, type[MPCAgent]] = {
    "classical": ClassicalMPC,
    "torque": TorqueFeedbackMPC,
    "force": ForceFeedbackMPC,
}
_STRONG_SHOULDER = (1.0, 1.2, 1.0, 1.0, 1.0, 1.0)
_STRONG_ELBOW = (1.0, 1.0, 1.0, 1.2, 1.0, 1.0)
TUNING_RUNS: tuple[tuple[float, int, bool, float | tuple[float, ...] | None], ...] = (
    (5.0, 106, False, _STRONG_SHOULDER),
    (5.0, 100, True, None),
    (-3.0, 107, False, _STRONG_ELBOW),
    (-3.0, 101, True, None),
    (3.0, 102, False, None),
    (-1.0, 103, False, None),
    (-5.0, 104, False, 1.2),
    (1.0, 105, False, 0.8),
)
"""(tilt deg, seed, PID, actuation gain a) of the runs every trial is scored on, disjoint from
the study's, the strong-joint runs first so that the pruner stops a ringing trial early.
The gain is None (drawn from the seed, U[0.8, 1.2] per joint), one number for
every joint (a corner of that range), or one number per active joint (A1-A6)."""
VALIDATION_RUNS: tuple[tuple[float, int, bool, float | tuple[float, ...] | None], ...] = tuple(
    (tilt, 110 + k, k % 2 == 0, None)
    for k, tilt in enumerate((5.0, -5.0, 3.0, -3.0, 1.0, -1.0, -5.0, 5.0))
) + ((1.0, 118, False, _STRONG_SHOULDER), (3.0, 119, False, _STRONG_ELBOW))
"""Runs that choose between the default and the best trials (``--validate``): more bias draws
and the strong-joint cases at other tilts, still disjoint from the study's tilts and seeds;
full 10 s episodes."""


def search_space(trial: Any, formulation: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The trial's weights (MPCWeights fields) and estimator settings (EstimatorConfig fields)."""
    weights = {
        "translation_circle": trial.suggest_float("translation_circle", 3e3, 1e5, log=True),
        "rotation": trial.suggest_float("rotation", 1e2, 3e3, log=True),
        "torque": trial.suggest_float("torque", 1e-5, 1e-2, log=True),
        "velocity": trial.suggest_float("velocity", 1e-3, 1.0, log=True),
    }
    if formulation == "force":
        weights["force"] = trial.suggest_float("force", 0.1, 10.0, log=True)
        weights["extra"] = trial.suggest_float("extra", 1e-5, 1e-2, log=True)
    else:
        weights["force"] = trial.suggest_float("force", 10.0, 1e4, log=True)
        weights["force_terminal"] = weights["force"]
    if formulation == "torque":
        weights["extra"] = trial.suggest_float("extra", 1e-9, 1e-4, log=True)
    estimator = {
        "acceleration_std": trial.suggest_float("acceleration_std", 5.0, 500.0, log=True),
        "position_noise_std": trial.suggest_float("position_noise_std", 3e-4, 3e-3, log=True),
    }
    if formulation in ("torque", "force"):
        if trial.suggest_categorical("filter_extra", [True, False]):
            estimator["extra_cutoff_hz"] = trial.suggest_float("extra_cutoff_hz", 20.0, 1000.0,
                                                               log=True)
        else:
            estimator["extra_cutoff_hz"] = None
    if trial.suggest_categorical("observe_disturbance", [True, False]):
        estimator["disturbance_cutoff_hz"] = trial.suggest_float("disturbance_cutoff_hz", 0.2,
                                                                 5.0, log=True)
    else:
        estimator["disturbance_cutoff_hz"] = None
    return weights, estimator


def default_parameters(formulation: str) -> dict[str, Any]:
    """The shipped defaults in the search space's names (trial 0 of each controller)."""
    cls = AGENTS[formulation]
    w, e = cls.weights_class(), cls.default_estimator
    params: dict[str, Any] = {
        "translation_circle": w.translation_circle, "rotation": w.rotation, "torque": w.torque,
        "velocity": w.velocity, "force": w.force,
        "acceleration_std": e.acceleration_std, "position_noise_std": e.position_noise_std,
    }
    if formulation in ("torque", "force"):
        params["extra"] = w.extra
        params["filter_extra"] = e.extra_cutoff_hz is not None
        if e.extra_cutoff_hz is not None:
            params["extra_cutoff_hz"] = e.extra_cutoff_hz
    params["observe_disturbance"] = e.disturbance_cutoff_hz is not None
    if e.disturbance_cutoff_hz is not None:
        params["disturbance_cutoff_hz"] = e.disturbance_cutoff_hz
    return params


def make_objective(formulation: str, envs: dict[bool, Any], history: list[dict[str, Any]],
                   max_steps: int):
    """The Optuna objective of one controller; appends each trial's row to ``history``."""
    import optuna

    cls = AGENTS[formulation]

    def objective(trial: optuna.Trial) -> float:
        weight_values, estimator_values = search_space(trial, formulation)
        weights = dataclasses.replace(cls.weights_class(), **weight_values)
        estimator = EstimatorConfig(**estimator_values)
        agents = {pid: cls(envs[pid], weights=weights, estimator=estimator) for pid in envs}
        shares, failures, runs = [], 0, []
        start = time.perf_counter()
        for k, (tilt, seed, pid, gain) in enumerate(TUNING_RUNS):
            options = {"tilt_deg": tilt} if gain is None else {"tilt_deg": tilt, "bias_a": gain}
            result = run_episode(envs[pid], agents[pid], seed=seed, options=options,
                                 max_steps=max_steps)
            value, row = score_run(result)
            failures += row["status"] != "ok"
            runs.append({"tilt_deg": tilt, "seed": seed, "pid": pid, **row})
            shares.append(value)
            partial = objective_value(shares, failures)
            trial.report(partial, k)
            if trial.should_prune():
                history.append(_history_row(trial, runs, partial, "pruned", start))
                raise optuna.TrialPruned()
        value = objective_value(shares, failures)
        history.append(_history_row(trial, runs, value, "complete", start))
        return value

    return objective


def _history_row(trial: Any, runs: list[dict[str, Any]], value: float, state: str,
                 start: float) -> dict[str, Any]:
    ok = [r for r in runs if r["status"] == "ok"]

    def mean(key: str) -> float | None:
        values = [r[key] for r in ok if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    return {
        "trial": trial.number, "state": state, "objective": value, "runs": len(runs),
        "failed": len(runs) - len(ok), "wall_s": round(time.perf_counter() - start, 1),
        **{f"mean_{k}": mean(k) for k in ("force_mae_n", "position_mae_mm", "chatter_nm",
                                           "torque_mae_nm", "velocity_ratio_max",
                                           "converged_pct")},
        **{f"param_{k}": v for k, v in trial.params.items()},
    }


def tune(formulation: str, trials: int, seed: int, out: Path, duration: float) -> dict[str, Any]:
    """Run one controller's study (episodes ``duration`` s long); write its trial history;
    return its best trial."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    envs = {pid: gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=formulation,
                          torque_pid=pid) for pid in (True, False)}
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(10, trials))
    pruner = optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=1)
    study = optuna.create_study(direction="minimize", sampler=sampler, pruner=pruner,
                                study_name=f"fbmpc-{formulation}")
    study.enqueue_trial(default_parameters(formulation))
    history: list[dict[str, Any]] = []
    start = time.perf_counter()
    max_steps = round(duration / envs[True].unwrapped.dt)
    study.optimize(make_objective(formulation, envs, history, max_steps), n_trials=trials)
    directory = out / formulation
    directory.mkdir(parents=True, exist_ok=True)
    fields = sorted({k for row in history for k in row}, key=lambda k: (k.startswith("param_"), k))
    with open(directory / "trials.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for row in history:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in fields})
    best = study.best_trial
    default = next(r for r in history if r["trial"] == 0)
    for env in envs.values():
        env.close()
    return {
        "controller": formulation, "trials": trials, "wall_s": round(time.perf_counter() - start),
        "best_trial": best.number, "best_objective": best.value, "best_params": best.params,
        "default_objective": default["objective"] if default["state"] == "complete" else None,
        "best_row": next(r for r in history if r["trial"] == best.number),
    }


def _params_from_row(row: dict[str, str]) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for key, text in row.items():
        if key.startswith("param_") and text != "":
            name = key[len("param_"):]
            params[name] = text == "True" if text in ("True", "False") else float(text)
    return params


def _agent_settings(formulation: str, params: dict[str, Any]) -> tuple[Any, EstimatorConfig]:
    """Weights and estimator of a trial's parameters (what :func:`search_space` builds)."""

    class Fixed:
        def __init__(self, values: dict[str, Any]) -> None:
            self.params = values

        def suggest_float(self, name: str, *_: Any, **__: Any) -> float:
            return self.params[name]

        def suggest_categorical(self, name: str, _: Any) -> Any:
            return self.params[name]

    weights, estimator = search_space(Fixed(params), formulation)
    cls = AGENTS[formulation]
    return dataclasses.replace(cls.weights_class(), **weights), EstimatorConfig(**estimator)


def score_validation(cls: type[MPCAgent], envs: dict[bool, Any], weights: Any,
                     estimator: EstimatorConfig) -> tuple[float, list[float], int, list[dict]]:
    """Score one setting on :data:`VALIDATION_RUNS`: the objective, each run's share, the
    failed-run count and each run's metrics row."""
    agents = {pid: cls(envs[pid], weights=weights, estimator=estimator) for pid in envs}
    values, failures, rows = [], 0, []
    for tilt, seed, pid, gain in VALIDATION_RUNS:
        options = {"tilt_deg": tilt} if gain is None else {"tilt_deg": tilt, "bias_a": gain}
        result = run_episode(envs[pid], agents[pid], seed=seed, options=options)
        value, scored = score_run(result)
        failures += scored["status"] != "ok"
        values.append(value)
        rows.append({"tilt_deg": tilt, "seed": seed, "pid": pid, **scored})
    return objective_value(values, failures), values, failures, rows


def scan(field: str, values: list[float | None], controllers: list[str], out: Path) -> None:
    """Score each controller's shipped settings with one :class:`MPCWeights` or
    :class:`EstimatorConfig` ``field`` set to each of ``values`` on :data:`VALIDATION_RUNS`;
    print and write ``OUT/scan_<field>.csv``."""
    rows = []
    for formulation in controllers:
        cls = AGENTS[formulation]
        envs = {pid: gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=formulation,
                              torque_pid=pid) for pid in (True, False)}
        for value in values:
            weights, estimator = cls.weights_class(), cls.default_estimator
            if field in _field_names(type(weights)):
                weights = dataclasses.replace(weights, **{field: value})
            else:
                estimator = dataclasses.replace(estimator, **{field: value})
            objective, shares, failures, runs = score_validation(cls, envs, weights, estimator)
            ok = [r for r in runs if r["status"] == "ok"]

            def mean(key: str, pid: bool) -> float:
                return float(np.mean([r[key] for r in ok if r["pid"] == pid and r.get(key) is not None]))

            row = {
                "controller": formulation, field: value, "objective": objective,
                "failed": failures, "worst_run": max(shares),
                "force_mae_n_pid": mean("force_mae_n", True),
                "force_mae_n_no_pid": mean("force_mae_n", False),
                "position_mae_mm_pid": mean("position_mae_mm", True),
                "chatter_nm": float(np.mean([r["chatter_nm"] for r in ok])),
                "velocity_ratio_max": max(r["velocity_ratio_max"] for r in ok),
            }
            rows.append(row)
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                            for k, v in row.items()), flush=True)
        for env in envs.values():
            env.close()
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"scan_{field}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def validate(out: Path, controllers: list[str], candidates: int = 3) -> None:
    """Score trial 0 and the best trials of each controller on :data:`VALIDATION_RUNS`."""
    for formulation in controllers:
        rows = list(csv.DictReader(open(out / formulation / "trials.csv")))
        complete = sorted((r for r in rows if r["state"] == "complete"),
                          key=lambda r: float(r["objective"]))
        chosen = [r for r in rows if r["trial"] == "0"] + [
            r for r in complete if r["trial"] != "0"][:candidates]
        cls = AGENTS[formulation]
        envs = {pid: gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=formulation,
                              torque_pid=pid) for pid in (True, False)}
        results = []
        for row in chosen:
            weights, estimator = _agent_settings(formulation, _params_from_row(row))
            objective, values, failures, _ = score_validation(cls, envs, weights, estimator)
            results.append((objective, row["trial"], float(row["objective"]), max(values)))
            print(f"{formulation}: trial {row['trial']}: tuning J {float(row['objective']):.3f}, "
                  f"validation J {objective:.3f} (worst run {max(values):.2f}, failed {failures})",
                  flush=True)
        best = min(results)
        print(f"{formulation}: ships trial {best[1]} (validation J {best[0]:.3f})")
        with open(out / formulation / "validation.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["trial", "tuning_objective", "validation_objective", "worst_run"])
            for objective, trial, tuning, worst in results:
                writer.writerow([trial, tuning, objective, worst])
        for env in envs.values():
            env.close()


def as_code(formulation: str, params: dict[str, Any]) -> str:
    """The best parameters as the dataclasses to put in ``fbmpc_gym/agents/mpc.py``."""
    weight_names = ("translation_circle", "rotation", "torque", "velocity", "force", "extra")
    weights = ", ".join(f"{k}={params[k]:.3g}" for k in weight_names if k in params)
    estimator = [f"acceleration_std={params['acceleration_std']:.3g}",
                 f"position_noise_std={params['position_noise_std']:.3g}"]
    if "filter_extra" in params:
        cutoff = params.get("extra_cutoff_hz") if params["filter_extra"] else None
        estimator.append(f"extra_cutoff_hz={'None' if cutoff is None else f'{cutoff:.3g}'}")
    if "observe_disturbance" in params:
        cutoff = params.get("disturbance_cutoff_hz") if params["observe_disturbance"] else None
        estimator.append(f"disturbance_cutoff_hz={'None' if cutoff is None else f'{cutoff:.3g}'}")
    return (f"{formulation}: weights ({weights})\n"
            f"{' ' * len(formulation)}  EstimatorConfig({', '.join(estimator)})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="classical,torque,force",
                        help="comma-separated MPCs to tune (default %(default)s)")
    parser.add_argument("--trials", type=int, default=30, help="trials per controller (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed")
    parser.add_argument("--out", default="results/tune", help="output directory")
    parser.add_argument("--duration", type=float, default=7.0,
                        help="tuning episode length, s, in [3.5, 10] (default %(default)s)")
    parser.add_argument("--validate", metavar="DIR", default=None,
                        help="score trial 0 and the 3 best trials of an earlier run in DIR on "
                             "the validation runs instead of tuning")
    parser.add_argument("--scan", metavar="FIELD=V1,V2,...", default=None,
                        help="score the shipped settings with one MPCWeights or EstimatorConfig "
                             "field set to each value (a number, or none) on the validation runs "
                             "instead of tuning")
    args = parser.parse_args(argv)
    try:
        import optuna  # noqa: F401
    except ImportError:
        parser.error("benchmarks/tune.py needs Optuna: pip install -e '.[tune]'")
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in controllers if c not in AGENTS]
    if unknown:
        parser.error(f"--controllers: unknown {unknown}; choose from {list(AGENTS)}")
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if not 3.5 <= args.duration <= 10.0:
        parser.error(f"--duration must lie in [3.5, 10] s, got {args.duration}")
    if args.validate is not None:
        validate(Path(args.validate), controllers)
        return 0
    if args.scan is not None:
        field, _, text = args.scan.partition("=")
        names = _field_names(AGENTS[controllers[0]].weights_class) | _field_names(EstimatorConfig)
        names.discard("kind")
        if field not in names:
            parser.error(f"--scan: unknown field {field!r}; choose from {sorted(names)}")
        try:
            values = [None if v.strip() == "none" else float(v) for v in text.split(",")
                      if v.strip()]
        except ValueError:
            parser.error(f"--scan: values must be numbers or none, got {text!r}")
        if not values:
            parser.error("--scan needs FIELD=V1,V2,...")
        scan(field, values, controllers, Path(args.out))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = []
    for formulation in controllers:
        result = tune(formulation, args.trials, args.seed, out, args.duration)
        summary.append(result)
        row = result["best_row"]
        print(f"{formulation}: best trial {result['best_trial']} of {args.trials}, J "
              f"{result['best_objective']:.3f} (default {result['default_objective']}), "
              f"E_λ {row['mean_force_mae_n']}, E_P {row['mean_position_mae_mm']}, chatter "
              f"{row['mean_chatter_nm']}, {result['wall_s']} s", flush=True)
        print(as_code(formulation, result["best_params"]), flush=True)
    path = out / "summary.json"
    previous = json.loads(path.read_text()) if path.exists() else []
    done = {r["controller"] for r in summary}
    merged = [r for r in previous if r["controller"] not in done] + summary
    path.write_text(json.dumps(merged, indent=2, default=lambda v: None if (
        isinstance(v, float) and not math.isfinite(v)) else str(v)))
    print(f"wrote {out}/<controller>/trials.csv and {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
