"""Tune every controller's parameters with Optuna on v1: one objective, one budget, one search.

Each controller (the three MPCs and the impedance baseline) gets the same seeded TPE sampler,
the same number of trials, the same median pruner and a search space of the same shape: its
cost weights (MPCs) or gains (impedance), its estimator (MPCs: σa, σq and, for τ̂ or λ̂, a
low-pass), the disturbance observer (MPCs: on or off, its cutoff, the jump detector on or off
with its gate, and the stick split on or off with its speed and mode), the circle-start
prefilter (MPCs: on or off, its duration) and the touch stage (every controller: contact from
the measured touch or by the schedule, and the threshold on the signal the controller
watches). The impedance law reads only q and dq and has no estimator, observer or prefilter,
so those dimensions do not exist for it. The stick split and the prefilter came in round 2
(:data:`ADDED_CHOICES`): a trial recorded before replays with both off.
Trial 0 of each controller is its shipped default, so the best trial is never worse than what
ships. Every trial is scored on the same fixed runs, so one set of parameters per controller
serves every experiment: none is tuned on its own.

**The runs** (:data:`TUNING_RUNS`), on ``fbmpc_gym/IiwaPolishing-v1``, paper preset, each
with the task of one of the paper's experiments (:data:`fbmpc_gym.evaluation.experiments.EXPERIMENTS`:
``slow-circle`` at 3 rad/s, ``fast-circle-tilt`` at 6 rad/s, ``force-tracking``'s square wave
held still), cut after 5.5-6 s (the reach, the landing, the contact and 2.5-3 s of circle or
square wave):

- PID on: the slow circle (−3°), the fast circle (−5°), the square wave (+1°), and two pushes
  on the arm above the F/T sensor, in the slow circle at +3° (``iiwa_link_7``, 25 N along
  (0, −1, −1)/√2 for 0.25 s) and in the fast circle at +1° (``iiwa_link_4``, 35 N along
  (−1, 0, −1)/√2 for 0.4 s), both from t = 4.2 s;
- PID off (the actuation draws, whose worst run counts twice, see below): the slow circle with
  a strong shoulder (a = 1.2 on A2, +5°) and with a strong elbow (a = 1.2 on A4, +1°), the slow
  circle at −5°, the fast circle at +3° and the square wave at −3°, each other run's gains
  drawn from its seed (a ∈ [0.8, 1.2], b ∈ [−2, 2] N·m per joint).

Seeds 400-409, one per run. **The split**: the tuning runs share no tilt, seed or push with
anything published: the study (tilts ±6, ±4, ±2, 0°, seeds 0-9), the experiments (tilts ±4
and 0°, seeds 0-2, the arm pushes of ``fast-circle-pushes``), ``benchmarks/touch_and_pushes.py``
(seeds 200-223, its push grid) and the held-out validation below (seeds 110-119 and, on
the UR3, 150-165);
``tests/test_tune.py`` asserts it from those modules' constants. :data:`VALIDATION_RUNS`
(``--validate``) are 10 full 10 s episodes of the same kinds at tilts ±5, ±3, ±1° with
seeds 110-119 and two more pushes. With :data:`ARM_VALIDATION_RUNS`, 16 of the paper's
circles on the UR3 (tilts ±4.5, ±3.5, ±2.5, ±1.5°, seeds 150-165, 12 without the PID), they
choose between trial 0 and the best trials.

**The objective** (``fbmpc_gym.evaluation.objective``, :data:`TUNING_WEIGHTS`): per run,

    share = E_λ [N] + E_P [mm] + chatter [N·m/step] + 0.5·E_τ [N·m]
            + 10·max(0, peak dq/dq_max − 1) + 0.1·max(0, 95 − converged [%])
            + 0.2·max(0, landing overshoot [N]) + 0.02·longest lift-off after first touch [ms]
            + 0.1·circle-start error [N] + 1·circle settle time [s] + 1·push error [N]
            + 0.5·E_λ over the contact phase [N]

(the circle-start terms are left out of the square-wave runs, whose first second is a force
step), and

    J = mean(shares) + 0.5·max(shares of the runs without the PID) + 50·failed / runs

A failed run (terminated, solver fallback, non-finite, or an exception building the agent)
has share 1000 in place of its metrics: it is recorded, never a crash. Trials are pruned after
their first runs by the median rule (the strong-shoulder run first, where an over-eager force
loop rings).

**Resuming.** Each controller's study lives in ``OUT/<controller>/study.db`` (SQLite, Optuna's
RDB storage); each finished trial is appended to ``OUT/<controller>/trials.jsonl`` (parameters,
objective, every run's metrics) and ``OUT/<controller>/trials.csv`` is rewritten, as the trial
ends. Re-running the same command continues: a trial cut off by a kill is marked failed and its
parameters are queued again, a journal line the kill cut short or left out is written again
from the study, and ``--trials`` counts the finished trials of the study. When a study ends,
``OUT/<controller>/summary.json`` holds its best trial (the constructor arguments that differ
from the shipped ones) and ``OUT/summary.json`` every controller's so far. The
sampler's seed on a resume is ``--seed`` plus the trials already in the study, so that its
random start-up trials do not repeat. A lock file stops two processes tuning one controller in
the same directory.

Usage (one process per controller runs them side by side)::

    .venv/bin/python benchmarks/tune.py --controllers force --trials 30 --out /work/runs/tune
    .venv/bin/python benchmarks/tune.py --validate /work/runs/tune --controllers force

``--validate`` scores each controller's trial 0 and its 3 best trials on the held-out runs
(both sets, :data:`HELD_OUT_RUNS`) and names the one with the lowest objective there, which is
what ships. ``--measure`` times one trial (trial 0's settings) per controller on the tuning
runs without a study. ``--scan FIELD=V1,V2`` scores the shipped settings with one field of the
weights or gains, the estimator or the touch stage set to each value on the held-out runs
(``--scan-runs tuning``: on the tuning runs, the check of a chosen value). Needs the ``tune`` extra (``pip
install -e .[tune]``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym import ENV_ID
from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains
from fbmpc_gym.agents.circle_start import CircleStartConfig
from fbmpc_gym.agents.estimation import STICK_MODES, EstimatorConfig
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.agents.touch import TouchConfig
from fbmpc_gym.envs.disturbances import Push
from fbmpc_gym.envs.polishing_env import MAX_TILT_DEG
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.experiments import EXPERIMENTS
from fbmpc_gym.evaluation.metrics import MetricsConfig
from fbmpc_gym.evaluation.objective import (
    TUNING_FAILED_RUN_COST, TUNING_WEIGHTS, TUNING_WORST_WEIGHT, objective_value, score_run,
)
from fbmpc_gym.evaluation.registry import resolve_controller
from fbmpc_gym.robots import REFERENCE_ROBOT, robot_choices
from fbmpc_gym.validation import check_choice, check_tilt

CONTROLLERS: dict[str, type] = {
    "classical": ClassicalMPC,
    "torque": TorqueFeedbackMPC,
    "force": ForceFeedbackMPC,
    "impedance": ImpedanceController,
}
"""The controllers this script tunes, by registry name."""
MPCS = ("classical", "torque", "force")
EXERCISES = ("slow-circle", "fast-circle-tilt", "force-tracking")
"""The experiments whose tasks the runs use (``EXPERIMENTS[name].task``)."""
HOLD_WEIGHTS = dataclasses.replace(TUNING_WEIGHTS, circle_start=0.0, settle=0.0)
"""The weights of the square-wave runs: no circle, and its first second is a force step."""
RUN_METRICS = ("force_mae_n", "position_mae_mm", "chatter_nm", "torque_mae_nm",
               "velocity_ratio_max", "converged_pct", "landing_overshoot_n", "liftoff_samples",
               "liftoff_max_ms", "circle_start_error_n", "circle_settle_s", "push_force_mae_n",
               "after_push_force_mae_n")
"""The metrics kept in each run's record."""


@dataclasses.dataclass(frozen=True)
class TuningRun:
    """One run every trial (or validation candidate) is scored on."""

    exercise: str
    """The experiment whose task the run uses, one of :data:`EXERCISES`."""
    tilt_deg: float
    """Table tilt, deg."""
    seed: int
    """Reset seed (the actuation draw and the noise)."""
    pid: bool
    """Whether the low-level torque PID is on."""
    gain: float | tuple[float, ...] | None = None
    """Actuation gain a: None (drawn from the seed), one number for every joint, or one per
    active joint (A1-A6)."""
    push: Push | None = None
    """A push on the arm, or None."""
    duration: float = 6.0
    """Episode length, s: after the metrics' start (3 s) and at most the task's 10 s."""
    robot: str = REFERENCE_ROBOT
    """The arm, a key of :data:`fbmpc_gym.robots.ROBOTS`."""

    def __post_init__(self) -> None:
        if self.exercise not in EXERCISES:
            raise ValueError(f"exercise must be one of {EXERCISES}, got {self.exercise!r}")
        object.__setattr__(self, "tilt_deg", check_tilt("tilt_deg", self.tilt_deg, MAX_TILT_DEG))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        t_start = MetricsConfig().t_start
        if not (isinstance(self.duration, (int, float)) and t_start < self.duration <= 10.0):
            raise ValueError(f"duration must lie in ({t_start:g}, 10] s, got {self.duration!r}")
        if self.push is not None and not isinstance(self.push, Push):
            raise TypeError(f"push must be a Push or None, got {self.push!r}")
        check_choice("robot", self.robot, robot_choices())

    @property
    def options(self) -> dict[str, Any]:
        """The ``env.reset`` options."""
        if self.gain is None:
            return {"tilt_deg": self.tilt_deg}
        return {"tilt_deg": self.tilt_deg, "bias_a": self.gain}

    @property
    def weights(self):
        """The objective's weights of this run."""
        return HOLD_WEIGHTS if self.exercise == "force-tracking" else TUNING_WEIGHTS

    def env_kwargs(self) -> dict[str, Any]:
        """The env's keyword arguments besides the state variant and the PID."""
        kwargs: dict[str, Any] = {"disturbances": () if self.push is None else (self.push,)}
        if self.robot != REFERENCE_ROBOT:
            kwargs["robot"] = self.robot
        task = dict(EXPERIMENTS[self.exercise].task)
        if task:
            kwargs["task"] = task
        return kwargs

    def describe(self) -> dict[str, Any]:
        """JSON-ready fields."""
        push = None if self.push is None else {
            "body": self.push.body, "start": self.push.start, "duration": self.push.duration,
            "force": list(self.push.force)}
        gain = list(self.gain) if isinstance(self.gain, tuple) else self.gain
        return {"exercise": self.exercise, "tilt_deg": self.tilt_deg, "seed": self.seed,
                "pid": self.pid, "gain": gain, "push": push, "duration": self.duration,
                "robot": self.robot}


def _push(body: str, start: float, duration: float, newtons: float,
          direction: Sequence[float]) -> Push:
    unit = np.asarray(direction, dtype=float)
    return Push(body, start, duration, tuple(float(v) for v in newtons * unit / np.linalg.norm(unit)))


_STRONG_SHOULDER = (1.0, 1.2, 1.0, 1.0, 1.0, 1.0)
_STRONG_ELBOW = (1.0, 1.0, 1.0, 1.2, 1.0, 1.0)
TUNING_RUNS: tuple[TuningRun, ...] = (
    TuningRun("slow-circle", 5.0, 400, False, _STRONG_SHOULDER),
    TuningRun("slow-circle", -3.0, 401, True),
    TuningRun("fast-circle-tilt", -5.0, 402, True, duration=5.5),
    TuningRun("force-tracking", 1.0, 403, True),
    TuningRun("slow-circle", 3.0, 404, True, push=_push("iiwa_link_7", 4.2, 0.25, 25.0, (0, -1, -1)),
              duration=5.5),
    TuningRun("fast-circle-tilt", 1.0, 405, True,
              push=_push("iiwa_link_4", 4.2, 0.4, 35.0, (-1, 0, -1)), duration=5.7),
    TuningRun("slow-circle", -5.0, 406, False),
    TuningRun("fast-circle-tilt", 3.0, 407, False, duration=5.5),
    TuningRun("force-tracking", -3.0, 408, False),
    TuningRun("slow-circle", 1.0, 409, False, _STRONG_ELBOW),
)
"""The runs every trial is scored on (module docstring), the strong-shoulder run first so that
the pruner stops a ringing trial early."""
VALIDATION_RUNS: tuple[TuningRun, ...] = (
    TuningRun("slow-circle", 5.0, 110, True, duration=10.0),
    TuningRun("slow-circle", -5.0, 111, False, duration=10.0),
    TuningRun("fast-circle-tilt", 3.0, 112, True, duration=10.0),
    TuningRun("fast-circle-tilt", -3.0, 113, False, duration=10.0),
    TuningRun("force-tracking", 1.0, 114, True, duration=10.0),
    TuningRun("force-tracking", -1.0, 115, False, duration=10.0),
    TuningRun("slow-circle", -5.0, 116, True,
              push=_push("iiwa_link_7", 4.3, 0.35, 30.0, (1, 0, -1)), duration=10.0),
    TuningRun("fast-circle-tilt", 5.0, 117, True,
              push=_push("iiwa_link_4", 4.3, 0.45, 35.0, (0, -1, 1)), duration=10.0),
    TuningRun("slow-circle", 1.0, 118, False, _STRONG_SHOULDER, duration=10.0),
    TuningRun("fast-circle-tilt", 3.0, 119, False, _STRONG_ELBOW, duration=10.0),
)
"""The iiwa's half of :data:`HELD_OUT_RUNS`, which choose between the default and the best
trials (``--validate``): full 10 s episodes of the same kinds, held out from the tuning."""
ARM_VALIDATION_RUNS: tuple[TuningRun, ...] = tuple(
    TuningRun("slow-circle", tilt, seed, pid, duration=10.0, robot="ur3")
    for tilt, seed, pid in ((4.5, 150, True), (-4.5, 151, False), (2.5, 152, False),
                            (-2.5, 153, True), (3.5, 154, False), (-3.5, 155, True),
                            (1.5, 156, True), (-1.5, 157, False),
                            # more actuation draws without the PID, where the UR3's runs fail
                            (4.5, 158, False), (-4.5, 159, False), (3.5, 160, False),
                            (-3.5, 161, False), (2.5, 162, False), (-2.5, 163, False),
                            (1.5, 164, False), (-1.5, 165, False)))
"""The validation's runs on another arm: the UR3 (the arm whose held-out seeds fail most),
the paper's circle, 12 of its 16 runs without the PID (12 actuation draws), at tilts and seeds
no table uses; a choice that holds on the iiwa alone must not ship."""
HELD_OUT_RUNS: tuple[TuningRun, ...] = VALIDATION_RUNS + ARM_VALIDATION_RUNS
"""What ``--validate`` and ``--scan`` score on."""

# The search ranges, (low, high), log-uniform; the same for every controller where the
# parameter exists.
MPC_WEIGHT_RANGES: dict[str, tuple[float, float]] = {
    "translation_circle": (3e3, 1e5), "rotation": (1e2, 3e3), "torque": (1e-5, 1e-2),
    "velocity": (1e-3, 1.0)}
FORCE_RANGES = {"classical": (10.0, 1e4), "torque": (10.0, 1e4), "force": (0.1, 10.0)}
"""c₆ of λ − λ̄: the soft-contact MPC weighs its state's λ (N), the rigid ones the contact force."""
EXTRA_RANGES = {"torque": (1e-9, 1e-4), "force": (1e-5, 1e-2)}
"""c_w (torque-feedback) and c_λ (force-feedback)."""
IMPEDANCE_RANGES: dict[str, tuple[float, float]] = {
    "stiffness_xy": (2e3, 1.5e4), "stiffness_z_free": (5e2, 8e3), "damping_xy": (15.0, 150.0),
    "damping_z": (5.0, 80.0), "rotational_stiffness": (10.0, 100.0),
    "rotational_damping": (0.1, 3.0), "posture_stiffness": (2.0, 50.0)}
ESTIMATOR_RANGES = {"acceleration_std": (5.0, 500.0), "position_noise_std": (3e-4, 3e-3),
                    "extra_cutoff_hz": (20.0, 1000.0)}
OBSERVER_RANGES = {"disturbance_cutoff_hz": (0.2, 5.0), "disturbance_jump_gate": (0.08, 0.3),
                   "disturbance_stick_speed": (3e-3, 3e-2)}
CIRCLE_START_RANGE = (0.1, 0.4)
"""T of the circle-start prefilter (``CircleStartConfig("smooth", T)``), s."""
CIRCLE_START_SCAN = "circle_start_duration"
"""The search's parameter for T, also the ``--scan`` field of the MPCs' prefilter: none is the
step (off), a number T the shipped prefilter with profile "smooth" and duration T, s."""
ADDED_CHOICES = {"stick_split": False, "circle_start": False}
"""Choices the search gained after trials were recorded (round 2, docs/tuning.md §16), with
the value that replays a recorded trial as it ran."""
TOUCH_THRESHOLD_RANGES = {"force": (0.5, 4.0), "torque": (2.0, 8.0)}
"""The touch threshold on λ̂ (N) or on the torque signature (N); the release follows it at the
default's ratio."""


def touch_signal(controller: str) -> str:
    """What the controller's touch stage watches: ``"force"`` (λ̂) or ``"torque"`` (the torque
    signature)."""
    if controller == "impedance":
        return "force" if resolve_controller("impedance").state_variant == "force" else "torque"
    return CONTROLLERS[controller].touch_signal


@dataclasses.dataclass(frozen=True)
class Settings:
    """One point of the search: a controller's constructor arguments."""

    controller: str
    """Registry name."""
    weights: Any
    """The MPC's weights or the impedance baseline's :class:`ImpedanceGains`."""
    estimator: EstimatorConfig | None
    """The MPC's estimator (None: the impedance baseline)."""
    touch: TouchConfig
    """The touch stage."""
    circle_reference: CircleStartConfig | None = None
    """The MPC's circle-start prefilter (None: the impedance baseline, which has none)."""

    def build(self, env: Any) -> Any:
        """The controller for ``env``."""
        cls = CONTROLLERS[self.controller]
        if self.controller == "impedance":
            return cls(env, gains=self.weights, touch=self.touch)
        return cls(env, weights=self.weights, estimator=self.estimator, touch=self.touch,
                   circle_reference=self.circle_reference)

    @classmethod
    def shipped(cls, controller: str) -> "Settings":
        """The controller's shipped defaults."""
        agent = CONTROLLERS[controller]
        if controller == "impedance":
            return cls(controller, agent.default_gains, None, agent.default_touch)
        return cls(controller, agent.weights_class(), agent.default_estimator, agent.default_touch,
                   agent.default_circle_reference)

    def changes(self) -> str:
        """The fields that differ from the shipped defaults, as constructor arguments."""
        base = Settings.shipped(self.controller)
        parts = []
        for name in ("weights", "estimator", "touch", "circle_reference"):
            mine, theirs = getattr(self, name), getattr(base, name)
            if mine is None:
                continue
            fields = [f"{f.name}={getattr(mine, f.name)!r}" for f in dataclasses.fields(mine)
                      if getattr(mine, f.name) != getattr(theirs, f.name)]
            parts.append(f"{type(mine).__name__}({', '.join(fields)})")
        return f"{self.controller}: " + "; ".join(parts)


def suggest(trial: Any, controller: str) -> Settings:
    """The trial's point of the search space (module docstring).

    :param trial: an Optuna trial (or any object with ``suggest_float(name, low, high,
        log=...)`` and ``suggest_categorical(name, choices)``).
    :param controller: one of :data:`CONTROLLERS`.
    """
    f, c = trial.suggest_float, trial.suggest_categorical
    if controller == "impedance":
        gains = ImpedanceGains(**{k: f(k, *r, log=True) for k, r in IMPEDANCE_RANGES.items()})
        weights, estimator = gains, None
    else:
        cls = CONTROLLERS[controller]
        values = {k: f(k, *r, log=True) for k, r in MPC_WEIGHT_RANGES.items()}
        values["force"] = f("force", *FORCE_RANGES[controller], log=True)
        if controller != "force":
            values["force_terminal"] = values["force"]
        if controller in EXTRA_RANGES:
            values["extra"] = f("extra", *EXTRA_RANGES[controller], log=True)
        weights = dataclasses.replace(cls.weights_class(), **values)
        fields: dict[str, Any] = {k: f(k, *ESTIMATOR_RANGES[k], log=True)
                                  for k in ("acceleration_std", "position_noise_std")}
        fields["extra_cutoff_hz"] = None
        if controller in ("torque", "force") and c("filter_extra", [True, False]):
            fields["extra_cutoff_hz"] = f("extra_cutoff_hz", *ESTIMATOR_RANGES["extra_cutoff_hz"],
                                          log=True)
        fields["disturbance_cutoff_hz"] = fields["disturbance_jump_gate"] = None
        if c("observe_disturbance", [True, False]):
            fields["disturbance_cutoff_hz"] = f(
                "disturbance_cutoff_hz", *OBSERVER_RANGES["disturbance_cutoff_hz"], log=True)
            if c("jump_detector", [True, False]):
                fields["disturbance_jump_gate"] = f(
                    "disturbance_jump_gate", *OBSERVER_RANGES["disturbance_jump_gate"], log=True)
            fields["disturbance_stick_speed"], fields["disturbance_stick_mode"] = None, "hold"
            if c("stick_split", [False, True]):
                fields["disturbance_stick_speed"] = f(
                    "disturbance_stick_speed", *OBSERVER_RANGES["disturbance_stick_speed"], log=True)
                fields["disturbance_stick_mode"] = c("stick_mode", list(STICK_MODES))
        estimator = dataclasses.replace(cls.default_estimator, **fields)
        circle = CircleStartConfig()
        if c("circle_start", [False, True]):
            circle = CircleStartConfig("smooth", f(CIRCLE_START_SCAN, *CIRCLE_START_RANGE, log=True))
    touch = TouchConfig(source="schedule")
    if c("touch_source", ["touch", "schedule"]) == "touch":
        kind = "force" if touch_signal(controller) == "force" else "signature"
        default = Settings.shipped(controller).touch
        threshold = f("touch_threshold_n", *TOUCH_THRESHOLD_RANGES[touch_signal(controller)],
                      log=True)
        release = getattr(default, f"{kind}_release_n") * (
            threshold / getattr(default, f"{kind}_threshold_n"))
        touch = dataclasses.replace(default, **{f"{kind}_threshold_n": threshold,
                                                f"{kind}_release_n": release})
    if controller == "impedance":
        return Settings(controller, weights, estimator, touch)
    return Settings(controller, weights, estimator, touch, circle)


def default_parameters(controller: str) -> dict[str, Any]:
    """The shipped defaults in the search space's names (trial 0 of each controller)."""
    shipped = Settings.shipped(controller)
    w, e, t = shipped.weights, shipped.estimator, shipped.touch
    if controller == "impedance":
        params: dict[str, Any] = {k: getattr(w, k) for k in IMPEDANCE_RANGES}
    else:
        params = {k: getattr(w, k) for k in (*MPC_WEIGHT_RANGES, "force")}
        if controller in EXTRA_RANGES:
            params["extra"] = w.extra
        params["acceleration_std"] = e.acceleration_std
        params["position_noise_std"] = e.position_noise_std
        if controller in ("torque", "force"):
            params["filter_extra"] = e.extra_cutoff_hz is not None
            if e.extra_cutoff_hz is not None:
                params["extra_cutoff_hz"] = e.extra_cutoff_hz
        params["observe_disturbance"] = e.disturbance_cutoff_hz is not None
        if e.disturbance_cutoff_hz is not None:
            params["disturbance_cutoff_hz"] = e.disturbance_cutoff_hz
            params["jump_detector"] = e.disturbance_jump_gate is not None
            if e.disturbance_jump_gate is not None:
                params["disturbance_jump_gate"] = e.disturbance_jump_gate
            params["stick_split"] = e.disturbance_stick_speed is not None
            if e.disturbance_stick_speed is not None:
                params["disturbance_stick_speed"] = e.disturbance_stick_speed
                params["stick_mode"] = e.disturbance_stick_mode
        circle = shipped.circle_reference
        params["circle_start"] = circle.profile == "smooth"
        if circle.profile == "smooth":
            params[CIRCLE_START_SCAN] = circle.duration
    params["touch_source"] = t.source
    if t.source == "touch":
        kind = "force" if touch_signal(controller) == "force" else "signature"
        params["touch_threshold_n"] = getattr(t, f"{kind}_threshold_n")
    return params


class FixedTrial:
    """Replays recorded parameters through :func:`suggest` (what a finished trial built)."""

    def __init__(self, params: Mapping[str, Any]) -> None:
        self.params = dict(params)

    def suggest_float(self, name: str, low: float, high: float, log: bool = False) -> float:
        return float(self.params[name])

    def suggest_categorical(self, name: str, choices: Sequence[Any]) -> Any:
        if name not in self.params and name in ADDED_CHOICES:  # recorded before the choice
            return ADDED_CHOICES[name]
        return self.params[name]


def settings_of(controller: str, params: Mapping[str, Any]) -> Settings:
    """The settings of recorded parameters (trial 0's are :meth:`Settings.shipped`)."""
    return suggest(FixedTrial(params), controller)


class Runner:
    """Scores settings of one controller on a list of runs, building each run's env once."""

    def __init__(self, controller: str, runs: Sequence[TuningRun], env_id: str = ENV_ID) -> None:
        if controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {list(CONTROLLERS)}, got {controller!r}")
        if not runs:
            raise ValueError("runs must hold at least one TuningRun")
        self.controller = controller
        self.runs = tuple(runs)
        self.env_id = env_id
        self._envs: dict[int, Any] = {}

    def env(self, k: int) -> Any:
        """Run ``k``'s env (made on first use)."""
        if k not in self._envs:
            run = self.runs[k]
            variant = resolve_controller(self.controller).state_variant
            self._envs[k] = gym.make(self.env_id, state_variant=variant, torque_pid=run.pid,
                                     **run.env_kwargs())
        return self._envs[k]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def run(self, settings: Settings, k: int) -> tuple[float, dict[str, Any]]:
        """Run ``k``'s share of the objective and its record; an exception building the
        controller or running it is a failed run with the reason."""
        run = self.runs[k]
        start = time.perf_counter()
        env = self.env(k)
        steps = 0  # env steps simulated, for the sample cost (an exception building: none)
        try:
            agent = settings.build(env)
            result = run_episode(env, agent, seed=run.seed, options=run.options,
                                 max_steps=int(round(run.duration / env.unwrapped.dt)))
            steps = result.series.n_steps
            value, scored = score_run(result, run.weights, TUNING_FAILED_RUN_COST)
        except Exception as exc:  # noqa: BLE001  (a trial's failure is recorded, not raised)
            value = TUNING_FAILED_RUN_COST
            scored = {"status": "failed",
                      "reason": f"{type(exc).__name__}: {exc}".splitlines()[0][:300]}
        if not math.isfinite(value):
            value, scored = TUNING_FAILED_RUN_COST, {"status": "failed",
                                                     "reason": f"non-finite share {value!r}"}
        record = {**run.describe(), "share": value, "status": scored["status"],
                  "reason": scored.get("reason"), "env_steps": steps,
                  "wall_s": round(time.perf_counter() - start, 2)}
        record.update({m: scored.get(m) for m in RUN_METRICS})
        return value, _json_ready(record)

    def score(self, settings: Settings, report: Callable[[float, int], None] | None = None,
              records: list[dict[str, Any]] | None = None) -> tuple[float, list[dict]]:
        """The objective of ``settings`` on the runs and each run's record.

        :param report: called as ``report(objective of the runs so far, run index)`` after
            each run; it may raise to stop (a pruned trial).
        :param records: a list the runs' records are appended to as they finish (what a
            stopped trial keeps); None: a new one.
        """
        shares: list[float] = []
        worst: list[float] = []
        records = [] if records is None else records
        for k, run in enumerate(self.runs):
            value, record = self.run(settings, k)
            shares.append(value)
            if not run.pid:
                worst.append(value)
            records.append(record)
            if report is not None:
                report(self.objective(shares, worst, records), k)
        return self.objective(shares, worst, records), records

    @staticmethod
    def objective(shares: Sequence[float], worst: Sequence[float],
                  records: Sequence[Mapping[str, Any]]) -> float:
        failures = sum(r["status"] != "ok" for r in records)
        return objective_value(shares, failures, worst, TUNING_WORST_WEIGHT)


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _summary_of(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Means of the main metrics over the completed runs, and the worst run's share."""
    ok = [r for r in records if r["status"] == "ok"]

    def mean(key: str) -> float | None:
        values = [r[key] for r in ok if r.get(key) is not None]
        return float(np.mean(values)) if values else None

    out = {f"mean_{k}": mean(k) for k in ("force_mae_n", "position_mae_mm", "chatter_nm",
                                           "landing_overshoot_n", "liftoff_max_ms",
                                           "circle_start_error_n")}
    out["runs"], out["failed"] = len(records), len(records) - len(ok)
    out["env_steps"] = sum(r.get("env_steps", 0) for r in records)
    out["worst_share"] = max((r["share"] for r in records), default=None)
    return out


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    import fcntl

    handle = open(directory / ".lock", "w")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"another process is tuning in {directory} (its .lock is held); "
                               "wait for it or stop it first") from None
        handle.write(str(os.getpid()))
        handle.flush()
        yield
    finally:
        handle.close()


RERUN_OF = "rerun_of"
"""User attribute of a trial that runs a killed one again: that trial's number."""
SHIPPED = "shipped"
"""User attribute of the trial of the shipped settings (trial 0, or its re-run)."""


def storage_url(directory: Path) -> str:
    """The Optuna storage of one controller's study (SQLite in ``directory``)."""
    return f"sqlite:///{(directory / 'study.db').resolve()}"


def _finished(study: Any) -> list[Any]:
    """The trials that count towards ``--trials``: complete, pruned or failed, except those a
    kill cut off (each is run again under a new number)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    interrupted = {t.user_attrs[RERUN_OF] for t in trials if RERUN_OF in t.user_attrs}
    return [t for t in trials if t.number not in interrupted
            and t.state in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)]


def _requeue_interrupted(study: Any) -> int:
    """Fail the trials a kill left running and queue their parameters again (their own
    trial's attributes kept, :data:`RERUN_OF` naming them), except a re-run that was cut off
    too, which stays failed (a crash in those parameters would otherwise repeat on every
    resume); return how many were queued."""
    import optuna
    from optuna.trial import TrialState

    stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    requeued = 0
    for t in stale:
        if RERUN_OF in t.user_attrs:  # the process died in these parameters twice: a failure
            optuna.Trial(study, t._trial_id).set_user_attr(
                "error", f"the process ended twice during these parameters (trials "
                         f"{t.user_attrs[RERUN_OF]} and {t.number})")
            study.tell(t.number, state=TrialState.FAIL)
            continue
        study.tell(t.number, state=TrialState.FAIL)
        attrs = {k: v for k, v in t.user_attrs.items() if k == SHIPPED}
        study.enqueue_trial(dict(t.params), user_attrs={**attrs, RERUN_OF: t.number})
        requeued += 1
    return requeued


def _shipped(trials: Sequence[Any]) -> Any | None:
    return next((t for t in trials if t.user_attrs.get(SHIPPED)), None)


def _record_of(trial: Any) -> dict[str, Any]:
    return _json_ready({
        "trial": trial.number, "state": trial.state.name.lower(), "objective": trial.value,
        "partial_objective": (trial.intermediate_values[max(trial.intermediate_values)]
                              if trial.intermediate_values else None),
        "params": trial.params, "wall_s": trial.user_attrs.get("wall_s"),
        **{k: v for k, v in trial.user_attrs.get("summary", {}).items()},
        "fail_reason": trial.user_attrs.get("error"),
        "runs": trial.user_attrs.get("runs", []),
    })


def _append(journal: Path, record: Mapping[str, Any]) -> None:
    with open(journal, "a") as handle:
        handle.write(json.dumps(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def sync_journal(study: Any, journal: Path) -> int:
    """Append the finished trials ``journal`` lacks (a kill between the study's commit and the
    journal's line, or in the middle of that line, which is dropped); return how many."""
    seen = set()
    if journal.exists():
        text = journal.read_text()
        if text and not text.endswith("\n"):  # a line cut off by a kill
            text = text[: text.rfind("\n") + 1]
            journal.write_text(text)
        for line in text.splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                seen.add(json.loads(line)["trial"])
    missing = [t for t in _finished(study) if t.number not in seen]
    for trial in missing:
        _append(journal, _record_of(trial))
    return len(missing)


def write_csv(study: Any, path: Path) -> None:
    """Every finished trial of ``study`` as one row (its parameters, summary and objective)."""
    rows = []
    for trial in _finished(study):
        record = _record_of(trial)
        record.pop("runs")
        params = record.pop("params")
        rows.append({**record, **{f"param_{k}": v for k, v in params.items()}})
    fields = sorted({k for row in rows for k in row}, key=lambda k: (k.startswith("param_"), k))
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in fields})
    tmp.replace(path)


def tune(controller: str, trials: int, seed: int, out: Path,
         runs: Sequence[TuningRun] = TUNING_RUNS, env_id: str = ENV_ID,
         log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or continue) one controller's study until ``trials`` trials have finished.

    :param controller: one of :data:`CONTROLLERS`.
    :param trials: the finished trials to reach, >= 1.
    :param seed: the sampler's seed (plus the trials already in the study on a resume).
    :param out: the output directory (``out/<controller>/``: ``study.db``, ``trials.jsonl``,
        ``trials.csv``).
    :param runs: the runs each trial is scored on (:data:`TUNING_RUNS`; shorter ones for tests).
    :return: the best trial's number, objective, parameters and summary, and trial 0's objective.
    """
    import optuna

    if not isinstance(trials, int) or trials < 1:
        raise ValueError(f"trials must be an int >= 1, got {trials!r}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    directory = out / controller
    directory.mkdir(parents=True, exist_ok=True)
    with _locked(directory):
        name, storage = f"fbmpc-{controller}", storage_url(directory)
        study = optuna.create_study(direction="minimize", storage=storage, load_if_exists=True,
                                    study_name=name)
        if not study.get_trials(deepcopy=False):
            study.enqueue_trial(default_parameters(controller), user_attrs={SHIPPED: True})
        requeued = _requeue_interrupted(study)
        existing = len(study.get_trials(deepcopy=False))
        study = optuna.load_study(
            study_name=name, storage=storage,
            sampler=optuna.samplers.TPESampler(seed=seed + existing,
                                               n_startup_trials=min(10, trials)),
            pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=1))
        done = len(_finished(study))
        log(f"{controller}: {done} of {trials} trials finished"
            + (f", {requeued} interrupted trial(s) queued again" if requeued else ""))
        runner = Runner(controller, runs, env_id)
        journal = directory / "trials.jsonl"
        sync_journal(study, journal)

        def objective(trial: optuna.Trial) -> float:
            start = time.perf_counter()
            records: list[dict[str, Any]] = []

            def report(partial: float, k: int) -> None:
                trial.report(partial, k)
                if trial.should_prune():
                    _annotate(trial, records, start)
                    raise optuna.TrialPruned()

            try:
                value, _ = runner.score(suggest(trial, controller), report, records)
            except optuna.TrialPruned:
                raise
            except Exception as exc:  # the trial fails with its reason; the study goes on
                _annotate(trial, records, start)
                trial.set_user_attr("error", "".join(
                    traceback.format_exception_only(type(exc), exc)).strip()[:1000])
                raise
            _annotate(trial, records, start)
            return value

        def on_finish(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
            record = _record_of(trial)
            _append(journal, record)
            write_csv(study, directory / "trials.csv")
            log(f"{controller}: trial {trial.number} {record['state']}, J "
                f"{'-' if trial.value is None else format(trial.value, '.3f')}, "
                f"{record.get('wall_s')} s")

        try:
            remaining = trials - done
            if remaining > 0:
                study.optimize(objective, n_trials=remaining, catch=(Exception,),
                               callbacks=[on_finish])
        finally:
            runner.close()
        write_csv(study, directory / "trials.csv")
        return best_of(study, controller)


def _annotate(trial: Any, records: Sequence[Mapping[str, Any]], start: float) -> None:
    trial.set_user_attr("runs", list(records))
    trial.set_user_attr("summary", _summary_of(records))
    trial.set_user_attr("wall_s", round(time.perf_counter() - start, 1))


def best_of(study: Any, controller: str) -> dict[str, Any]:
    """The study's best complete trial and trial 0 (None where there is none)."""
    from optuna.trial import TrialState

    complete = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    finished = _finished(study)
    first = _shipped(finished)
    out: dict[str, Any] = {"controller": controller, "finished": len(finished),
                           "shipped_trial": None if first is None else first.number,
                           "complete": len(complete),
                           "pruned": sum(t.state == TrialState.PRUNED for t in finished),
                           "default_objective": None if first is None else first.value}
    if complete:
        best = min(complete, key=lambda t: t.value)
        out.update(best_trial=best.number, best_objective=best.value, best_params=best.params,
                   best_summary=best.user_attrs.get("summary"),
                   best_settings=settings_of(controller, best.params).changes())
    return _json_ready(out)


def load_study(out: Path, controller: str) -> Any:
    """The stored study of ``controller`` in ``out``.

    :raises FileNotFoundError: if there is none.
    """
    import optuna

    directory = out / controller
    if not (directory / "study.db").exists():
        raise FileNotFoundError(f"no study of {controller!r} in {directory} (run the tuning first)")
    return optuna.load_study(study_name=f"fbmpc-{controller}", storage=storage_url(directory))


def validate(out: Path, controllers: Sequence[str], candidates: int = 3,
             log: Callable[[str], None] = print) -> None:
    """Score trial 0 and the best ``candidates`` complete trials of each controller on
    :data:`HELD_OUT_RUNS`; write ``OUT/<controller>/validation.csv``, and each candidate's
    runs (their metrics and env steps) to ``OUT/<controller>/validation.jsonl``."""
    from optuna.trial import TrialState

    for controller in controllers:
        study = load_study(out, controller)
        trials = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
        shipped = _shipped(trials)
        ranked = sorted((t for t in trials if t is not shipped), key=lambda t: t.value)
        chosen = ([] if shipped is None else [shipped]) + ranked[:candidates]
        runner = Runner(controller, HELD_OUT_RUNS)
        results = []
        journal = out / controller / "validation.jsonl"
        journal.unlink(missing_ok=True)  # this validation's runs, as the CSV holds its results
        try:
            for trial in chosen:
                value, records = runner.score(settings_of(controller, trial.params))
                summary = _summary_of(records)
                worst, failed = summary["worst_share"], summary["failed"]
                results.append((value, trial.number, trial.value, worst, failed))
                _append(journal, {"trial": trial.number, "validation_objective": value,
                                  "runs": records})
                log(f"{controller}: trial {trial.number}: tuning J {trial.value:.3f}, validation "
                    f"J {value:.3f} (worst run {worst:.2f}, failed {failed})")
        finally:
            runner.close()
        if not results:
            log(f"{controller}: no complete trial to validate")
            continue
        best = min(results)
        log(f"{controller}: ships trial {best[1]} (validation J {best[0]:.3f})")
        with open(out / controller / "validation.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["trial", "tuning_objective", "validation_objective", "worst_run",
                             "failed"])
            for value, number, tuning, worst, failed in results:
                writer.writerow([number, tuning, value, worst, failed])


def measure(controllers: Sequence[str], runs: Sequence[TuningRun] = TUNING_RUNS,
            log: Callable[[str], None] = print) -> dict[str, float]:
    """Wall time of one unpruned trial (the shipped settings) per controller, s."""
    times = {}
    for controller in controllers:
        runner = Runner(controller, runs)
        try:
            start = time.perf_counter()
            value, records = runner.score(Settings.shipped(controller))
            times[controller] = time.perf_counter() - start
        finally:
            runner.close()
        log(f"{controller}: one trial {times[controller]:.1f} s wall, J {value:.3f}, "
            f"failed runs {sum(r['status'] != 'ok' for r in records)}; per run (s): "
            + ", ".join(f"{r['wall_s']:.1f}" for r in records))
    return times


def _settings_field(settings: Settings, field: str, value: Any) -> Settings:
    if field == CIRCLE_START_SCAN and settings.circle_reference is not None:
        circle = (CircleStartConfig() if value is None else
                  dataclasses.replace(settings.circle_reference, profile="smooth", duration=value))
        return dataclasses.replace(settings, circle_reference=circle)
    for part in ("weights", "estimator", "touch"):
        obj = getattr(settings, part)
        if obj is not None and field in {f.name for f in dataclasses.fields(obj)}:
            return dataclasses.replace(settings, **{part: dataclasses.replace(obj, **{field: value})})
    raise ValueError(f"unknown field {field!r} for {settings.controller}")


def scan_fields(controller: str) -> set[str]:
    """The fields ``--scan`` can set for ``controller``."""
    settings = Settings.shipped(controller)
    names = set()
    for part in (settings.weights, settings.estimator, settings.touch):
        if part is not None:
            names |= {f.name for f in dataclasses.fields(part)}
    if settings.circle_reference is not None:
        names.add(CIRCLE_START_SCAN)
    return names - {"kind", "source"}


SCAN_RUNS = {"held-out": HELD_OUT_RUNS, "tuning": TUNING_RUNS}
"""The run sets ``--scan`` scores on (``--scan-runs``): the held-out runs choose a value, the
tuning runs check it against the step."""


def scan(field: str, values: Sequence[float | None], controllers: Sequence[str], out: Path,
         log: Callable[[str], None] = print, runs: str = "held-out") -> None:
    """Score each controller's shipped settings with ``field`` set to each of ``values`` on
    the runs ``SCAN_RUNS[runs]``; write ``OUT/scan_<field>.csv`` (``scan_<field>_tuning.csv``
    on the tuning runs) and each value's runs, with their env steps, to the ``.jsonl`` beside
    it."""
    if runs not in SCAN_RUNS:
        raise ValueError(f"runs must be one of {list(SCAN_RUNS)}, got {runs!r}")
    rows = []
    suffix = "" if runs == "held-out" else f"_{runs}"
    out.mkdir(parents=True, exist_ok=True)
    journal = out / f"scan_{field}{suffix}.jsonl"
    journal.unlink(missing_ok=True)  # this scan's runs, as the CSV holds its rows
    for controller in controllers:
        runner = Runner(controller, SCAN_RUNS[runs])
        try:
            for value in values:
                settings = _settings_field(Settings.shipped(controller), field, value)
                objective, records = runner.score(settings)
                row = {"controller": controller, field: value, "objective": objective,
                       **_summary_of(records)}
                rows.append(row)
                _append(journal, {**row, "runs": records})
                log(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                              for k, v in row.items()))
        finally:
            runner.close()
    with open(out / f"scan_{field}{suffix}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _controllers(parser: argparse.ArgumentParser, text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown or not names:
        parser.error(f"--controllers: unknown {unknown or text!r}; choose from {list(CONTROLLERS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default=",".join(CONTROLLERS),
                        help="comma-separated controllers (default %(default)s)")
    parser.add_argument("--trials", type=int, default=30,
                        help="finished trials per controller, >= 1 (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed, >= 0")
    parser.add_argument("--out", default="results/tune", help="output directory")
    parser.add_argument("--validate", metavar="DIR", default=None,
                        help="score trial 0 and the 3 best trials of the study in DIR on the "
                             "held-out runs instead of tuning")
    parser.add_argument("--measure", action="store_true",
                        help="time one trial (the shipped settings) per controller instead of "
                             "tuning")
    parser.add_argument("--scan", metavar="FIELD=V1,V2,...", default=None,
                        help="score the shipped settings with one weights, gains, estimator or "
                             "touch field (or an MPC's circle_start_duration, none = the step) "
                             "set to each value (a number, or none) on the held-out runs "
                             "instead of tuning")
    parser.add_argument("--scan-runs", choices=list(SCAN_RUNS), default=None,
                        help="the runs --scan scores on (default held-out; tuning: the check "
                             "of a chosen value)")
    args = parser.parse_args(argv)
    try:
        import optuna  # noqa: F401
    except ImportError:
        parser.error("benchmarks/tune.py needs Optuna: pip install -e '.[tune]'")
    controllers = _controllers(parser, args.controllers)
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")

    def log(text: str) -> None:
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}", flush=True)

    if args.scan_runs is not None and args.scan is None:
        parser.error("--scan-runs needs --scan")
    if args.measure:
        measure(controllers, log=log)
        return 0
    if args.validate is not None:
        try:
            validate(Path(args.validate), controllers, log=log)
        except FileNotFoundError as exc:
            parser.error(f"--validate: {exc}")
        return 0
    if args.scan is not None:
        field, _, text = args.scan.partition("=")
        names = set.intersection(*(scan_fields(c) for c in controllers))
        if field not in names:
            parser.error(f"--scan: unknown field {field!r}; choose from {sorted(names)}")
        try:
            values = [None if v.strip() == "none" else float(v) for v in text.split(",")
                      if v.strip()]
        except ValueError:
            parser.error(f"--scan: values must be numbers or none, got {text!r}")
        if not values:
            parser.error("--scan needs FIELD=V1,V2,...")
        scan(field, values, controllers, Path(args.out), log=log, runs=args.scan_runs or "held-out")
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for controller in controllers:
        try:
            result = tune(controller, args.trials, args.seed, out, log=log)
        except RuntimeError as exc:  # the lock is held by another process
            parser.error(str(exc))
        _write_atomic(out / controller / "summary.json", json.dumps(result, indent=2))
        log(f"{controller}: {result['finished']} trials ({result['complete']} complete, "
            f"{result['pruned']} pruned); J trial 0 {result['default_objective']}, best "
            f"{result.get('best_objective')} (trial {result.get('best_trial')})")
        if "best_settings" in result:
            log(result["best_settings"])
    # every controller's summary so far, whichever process wrote it
    merged = [json.loads((out / c / "summary.json").read_text()) for c in CONTROLLERS
              if (out / c / "summary.json").exists()]
    _write_atomic(out / "summary.json", json.dumps(merged, indent=2))
    log(f"wrote {out}/<controller>/trials.csv and {out / 'summary.json'}")
    return 0


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
