"""The sample cost of each controller: the env steps spent to make it, one env step being 2 ms
of simulation (the env's ``CONTROL_DT``).

* A learned agent (``ppo:DIR``, ``sac:DIR``, ``td3:DIR``, ``ppo:pretrained``): the env steps
  its training simulated, the policy steps trained × the action repeat (the wrapper's
  ``decimation``), read from its run directory (:func:`training_sample_cost`).
* An MPC or the impedance baseline: the env steps that ``benchmarks/tune.py`` simulated in the
  rounds that chose its shipped weights, tuning trials and validations, trials × runs × steps
  per run (:data:`TUNING_SAMPLE_COSTS`, from docs/tuning.md).

The zero of the scale is the hand-tuned reference weights (docs/tuning.md, sections 1 and 11):
hand tuning counts no env steps, and neither does the single episode it took to check a
change by hand.

Exact or a lower bound: the v0 rounds (docs/tuning.md, sections 5-7) kept how many trials were
complete and how many pruned, but not how many runs each pruned trial ran. A pruned trial is
counted as :data:`PRUNED_TRIAL_RUNS` runs, the pruner's earliest stop, so those rounds (and
any total that holds one) are lower bounds. The v1 rounds (sections 15, 16 and 18) counted
every run of every trial, from its trial records (the scans from their runs): exact.
Section 17's validations recorded which runs failed but not when: a failed run counts at no
steps, so those rounds are lower bounds too.
"""

from __future__ import annotations

import dataclasses
import os
import types
from pathlib import Path
from typing import Any, Mapping

from fbmpc_gym import EPISODE_STEPS
from fbmpc_gym.envs.polishing_env import CONTROL_DT
from fbmpc_gym.validation import check_int

__all__ = [
    "PRUNED_TRIAL_RUNS",
    "TUNING_SAMPLE_COSTS",
    "SampleCost",
    "TuningRound",
    "check_sample_costs",
    "format_env_steps",
    "training_sample_cost",
]

PRUNED_TRIAL_RUNS = 2
"""Runs counted for a pruned trial whose runs were not recorded: the median pruner stops a
trial after its second run at the earliest."""


@dataclasses.dataclass(frozen=True)
class TuningRound:
    """One ``benchmarks/tune.py`` round of one controller: its tuning trials or a validation.

    Its env steps are counted from the trials (``complete_trials × runs_per_trial ×
    steps_per_run``, plus :data:`PRUNED_TRIAL_RUNS` runs per pruned trial), or, when every
    run was recorded, given as ``recorded_env_steps``.
    """

    name: str
    """What the round was, for humans: ``"v0 round 1"``, ``"v1 validation"``."""
    section: int
    """The section of docs/tuning.md that reports the round."""
    complete_trials: int
    """Trials that ran every run."""
    runs_per_trial: int
    """Runs (episodes) of a complete trial."""
    steps_per_run: int | None = None
    """Env steps of one run (5,000 = a 10 s episode); None when the runs differ in length and
    ``recorded_env_steps`` gives the sum."""
    pruned_trials: int = 0
    """Trials the pruner stopped early."""
    recorded_env_steps: int | None = None
    """Env steps of the round counted run by run, from its trial records or its runs' lengths
    (exact); None when they are counted from the trials."""
    recorded_runs: int | None = None
    """Runs of the round counted from its trial records, pruned trials' included; None when
    they are counted from the trials."""
    failed_runs: int = 0
    """Runs that ended early (a failure) in a round counted from the trials, whose lengths were
    not recorded: counted at no steps, so that the round's env steps are a lower bound."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty str, got {self.name!r}")
        check_int("section", self.section, 1)
        check_int("complete_trials", self.complete_trials, 0)
        check_int("runs_per_trial", self.runs_per_trial, 1)
        check_int("pruned_trials", self.pruned_trials, 0)
        for name in ("steps_per_run", "recorded_env_steps", "recorded_runs"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 0)
        if (self.steps_per_run is None) == (self.recorded_env_steps is None):
            raise ValueError(
                f"round {self.name!r}: give exactly one of steps_per_run (count the env steps "
                f"from the trials) and recorded_env_steps (the recorded sum), got "
                f"steps_per_run={self.steps_per_run!r}, recorded_env_steps={self.recorded_env_steps!r}")
        check_int("failed_runs", self.failed_runs, 0)
        if self.failed_runs and self.recorded_env_steps is not None:
            raise ValueError(f"round {self.name!r}: failed_runs is for a round counted from its "
                             f"trials; recorded_env_steps already holds the runs' lengths")
        if self.failed_runs > self.runs:
            raise ValueError(f"round {self.name!r}: failed_runs must lie in [0, {self.runs}] (the "
                             f"round's runs), got {self.failed_runs}")

    @property
    def trials(self) -> int:
        """Trials of the round, complete and pruned."""
        return self.complete_trials + self.pruned_trials

    @property
    def runs(self) -> int:
        """Runs simulated over all trials (a lower bound when pruned trials were not recorded)."""
        if self.recorded_runs is not None:
            return self.recorded_runs
        return self.complete_trials * self.runs_per_trial + self.pruned_trials * PRUNED_TRIAL_RUNS

    @property
    def env_steps(self) -> int:
        """Env steps simulated over all trials, 2 ms each."""
        if self.recorded_env_steps is not None:
            return self.recorded_env_steps
        assert self.steps_per_run is not None  # __post_init__: one of the two is set
        return (self.runs - self.failed_runs) * self.steps_per_run

    @property
    def exact(self) -> bool:
        """Whether :attr:`env_steps` is the count (False: a lower bound, pruned trials that
        were not recorded counted at their earliest stop, or failed runs at no steps)."""
        recorded = self.recorded_env_steps is not None or self.recorded_runs is not None
        return (recorded or self.pruned_trials == 0) and self.failed_runs == 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the fields and the derived trials, runs, env steps and exactness."""
        return {**dataclasses.asdict(self), "trials": self.trials, "runs": self.runs,
                "env_steps": self.env_steps, "exact": self.exact}


@dataclasses.dataclass(frozen=True)
class SampleCost:
    """The env steps (2 ms each) spent to make one controller, and how sure the number is."""

    env_steps: int
    """Env steps simulated to train or tune it; 0 for hand-tuned weights."""
    lower_bound: bool = False
    """Whether :attr:`env_steps` is a lower bound rather than the count."""
    source: str = ""
    """Where the number comes from, one line for humans."""
    rounds: tuple[TuningRound, ...] = ()
    """The tuning rounds it sums (empty for a trained agent or hand-tuned weights)."""

    def __post_init__(self) -> None:
        check_int("env_steps", self.env_steps, 0)
        if not isinstance(self.lower_bound, bool):
            raise TypeError(f"lower_bound must be a bool, got {self.lower_bound!r}")
        if not isinstance(self.source, str):
            raise TypeError(f"source must be a str, got {self.source!r}")
        if not isinstance(self.rounds, tuple) or not all(isinstance(r, TuningRound) for r in self.rounds):
            raise TypeError(f"rounds must be a tuple of TuningRound, got {self.rounds!r}")
        if self.rounds:
            total = sum(r.env_steps for r in self.rounds)
            inexact = not all(r.exact for r in self.rounds)
            if (self.env_steps, self.lower_bound) != (total, inexact):
                raise ValueError(
                    f"env_steps and lower_bound must be the rounds' sum {total} and "
                    f"{inexact}, got {self.env_steps} and {self.lower_bound}: use "
                    "SampleCost.of_rounds")

    @classmethod
    def of_rounds(cls, rounds: tuple[TuningRound, ...], source: str = "") -> "SampleCost":
        """The cost of tuning rounds: their env steps summed, a lower bound if one of them is."""
        return cls(sum(r.env_steps for r in rounds), not all(r.exact for r in rounds), source,
                   tuple(rounds))

    @property
    def label(self) -> str:
        """The table cell: ``3.2 M``, ``≥ 2.4 M`` (:func:`format_env_steps`)."""
        return format_env_steps(self.env_steps, self.lower_bound)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: env steps, lower bound, source and each round's :meth:`TuningRound.as_dict`."""
        return {"env_steps": self.env_steps, "lower_bound": self.lower_bound,
                "source": self.source, "rounds": [r.as_dict() for r in self.rounds]}


def format_env_steps(env_steps: int | None, lower_bound: bool = False) -> str:
    """A count of env steps for a table: ``0``, ``950``, ``600 k``, ``3.2 M``, ``12 M``;
    ``≥ 3.1 M`` for a lower bound, rounded down so that the bound still holds (a count is
    rounded to the nearest); ``—`` for None (unknown).

    :raises TypeError: if ``env_steps`` is not an int or None, or ``lower_bound`` not a bool.
    :raises ValueError: if ``env_steps`` is negative.
    """
    if not isinstance(lower_bound, bool):
        raise TypeError(f"lower_bound must be a bool, got {lower_bound!r}")
    if env_steps is None:
        return "—"
    check_int("env_steps", env_steps, 0)

    def scaled(unit: int) -> int:
        return env_steps // unit if lower_bound else (env_steps + unit // 2) // unit

    prefix = "≥ " if lower_bound else ""
    if env_steps < 1_000:
        return f"{prefix}{env_steps}"
    if scaled(1_000) < 1_000:
        return f"{prefix}{scaled(1_000)} k"
    tenths = scaled(100_000)
    if tenths < 100:
        return f"{prefix}{tenths // 10}.{tenths % 10} M"
    return f"{prefix}{scaled(1_000_000)} M"


def check_sample_costs(name: str, value: Any) -> dict[str, SampleCost | None] | None:
    """``value`` as a dict of controller names to :class:`SampleCost` (None: unknown), or None.

    :raises TypeError: naming ``name`` for anything else.
    """
    if value is None:
        return None
    if not isinstance(value, Mapping) or not all(
            isinstance(k, str) and (v is None or isinstance(v, SampleCost)) for k, v in value.items()):
        raise TypeError(f"{name} must map controller names to SampleCost or None, got {value!r:.200}")
    return dict(value)


# --------------------------------------------------------------------------- the tuning rounds
_V0_TUNING_RUNS_ROUND_1 = 4  # section 5: +5°, −3° with the PID, +3°, −1° without
_V0_TUNING_RUNS_ROUND_2 = 6  # section 6: two gain-corner runs without the PID added
_V0_TUNING_RUNS_ROUND_3 = 8  # section 7: two one-strong-joint runs added
_STEPS_10_S = EPISODE_STEPS  # a full 10 s episode: 5,000 steps
_V0_STEPS_7_S = round(7.0 / CONTROL_DT)  # section 7: episodes cut after 7 s, 3,500 steps
_V1_TUNING_RUNS = 10  # section 15: TUNING_RUNS of benchmarks/tune.py
_VALIDATION_RUNS = 10  # sections 7, 15 and 16: VALIDATION_RUNS, 10 s episodes
_VALIDATION_TRIALS = 4  # --validate: trial 0 and the three best trials
_HELD_OUT_RUNS_8_UR3 = 18  # section 17: the 10 iiwa validation runs and 8 on the UR3, 10 s each
_HELD_OUT_RUNS = 26  # section 17: HELD_OUT_RUNS, the 10 iiwa runs and 16 on the UR3


def _v0_rounds(round_1: tuple[int, int], round_2: tuple[int, int],
               round_3: tuple[int, int]) -> tuple[TuningRound, ...]:
    """The v0 rounds of one MPC from its (complete, pruned) trials per round (docs/tuning.md,
    sections 5-7); round 2 ran no validation."""
    return (
        TuningRound("v0 round 1", 5, round_1[0], _V0_TUNING_RUNS_ROUND_1, _STEPS_10_S, round_1[1]),
        TuningRound("v0 round 2", 6, round_2[0], _V0_TUNING_RUNS_ROUND_2, _STEPS_10_S, round_2[1]),
        TuningRound("v0 round 3", 7, round_3[0], _V0_TUNING_RUNS_ROUND_3, _V0_STEPS_7_S, round_3[1]),
        # section 6: round 1's validation, 8 more runs (seeds 110-117)
        TuningRound("v0 round 1 validation", 6, _VALIDATION_TRIALS, 8, _STEPS_10_S),
        # section 7: 10 full episodes, seeds 110-119
        TuningRound("v0 round 3 validation", 7, _VALIDATION_TRIALS, _VALIDATION_RUNS, _STEPS_10_S),
    )


def _v1_rounds(complete: int, pruned: int, runs: int, env_steps: int, round_number: int = 1,
               ) -> tuple[TuningRound, ...]:
    """One v1 round of one controller (docs/tuning.md, "Sample cost of the tuning": round 1 in
    section 15, round 2 in section 16): its tuning counted from its trial records, and its
    validation (10 full episodes)."""
    section = 14 + round_number
    name = "v1" if round_number == 1 else f"v1 round {round_number}"
    return (
        TuningRound(f"{name} tuning", section, complete, _V1_TUNING_RUNS, pruned_trials=pruned,
                    recorded_env_steps=env_steps, recorded_runs=runs),
        TuningRound(f"{name} validation", section, _VALIDATION_TRIALS, _VALIDATION_RUNS, _STEPS_10_S),
    )


_V1_TUNING_TRIAL_STEPS = 29_100  # one trial of TUNING_RUNS: 58.2 s of episodes
_PREFILTER_VALUES = 5  # --scan circle_start_duration=none,0.1,0.2,0.3,0.4


def _prefilter_scan(section: int = 16, runs: int = _VALIDATION_RUNS) -> tuple[TuningRound, ...]:
    """The circle-start prefilter's scan on an MPC's shipped settings (docs/tuning.md): five
    values on the validation runs (section 16: the iiwa's 10; section 17: the held-out runs of
    both arms, first 18, then 26), then the step and the best value on the tuning runs."""
    suffix = "" if section == 16 else f" on two arms, {runs} runs"
    return (
        TuningRound(f"v1 prefilter scan{suffix}", section, _PREFILTER_VALUES, runs, _STEPS_10_S),
        TuningRound(f"v1 prefilter check{suffix}", section, 2, _V1_TUNING_RUNS,
                    recorded_env_steps=2 * _V1_TUNING_TRIAL_STEPS, recorded_runs=2 * _V1_TUNING_RUNS),
    )


_ARM_VALIDATION_FAILED_RUNS = {"classical": (15, 28), "torque": (5, 15), "force": (0, 0),
                               "impedance": (0, 7)}
"""Failed runs over the 4 candidates of each of section 17's validations (18 and 26 runs)."""


def _arm_validation(controller: str) -> tuple[TuningRound, ...]:
    """Round 2's candidates validated again on the held-out runs of both arms (section 17),
    with 8 and then 16 UR3 runs: both spent their steps. The runs that failed (a UR3 run of a
    candidate, section 17's table) count at no steps."""
    failed = _ARM_VALIDATION_FAILED_RUNS[controller]
    return tuple(
        TuningRound(f"v1 round 2 validation on two arms, {runs} runs", 17, _VALIDATION_TRIALS,
                    runs, _STEPS_10_S, failed_runs=n)
        for runs, n in zip((_HELD_OUT_RUNS_8_UR3, _HELD_OUT_RUNS), failed))


_ARM_SCANS = (_prefilter_scan(17, _HELD_OUT_RUNS_8_UR3) + _prefilter_scan(17, _HELD_OUT_RUNS))

_ORIENTATION_SCAN = (
    # section 18: --scan rotational_stiffness=33.8,60,100,170,300 on the 26 held-out runs, its
    # runs' lengths recorded (a failed run ends early), then the shipped value and 170 on the
    # tuning runs
    TuningRound("v1 orientation-stiffness scan on two arms, 26 runs", 18, 5, _HELD_OUT_RUNS,
                recorded_env_steps=631_717, recorded_runs=5 * _HELD_OUT_RUNS),
    TuningRound("v1 orientation-stiffness check", 18, 2, _V1_TUNING_RUNS,
                recorded_env_steps=2 * _V1_TUNING_TRIAL_STEPS, recorded_runs=2 * _V1_TUNING_RUNS),
)


_TUNED = ("benchmarks/tune.py rounds that chose the shipped weights (docs/tuning.md, "
          "sections {})")
TUNING_SAMPLE_COSTS: Mapping[str, SampleCost] = types.MappingProxyType({
    # (complete, pruned) trials: section 5, 6 and 7's tables; v1: sections 15-18. Round 2, the
    # validations and the prefilter's scans count for every MPC: they spent their steps whether
    # they kept the settings or changed them.
    "classical": SampleCost.of_rounds(
        _v0_rounds((20, 20), (25, 5), (25, 5)) + _v1_rounds(9, 31, 161, 472_900)
        + _v1_rounds(13, 27, 194, 568_300, round_number=2) + _prefilter_scan()
        + _arm_validation("classical") + _ARM_SCANS, _TUNED.format("5-7 and 15-17")),
    "torque": SampleCost.of_rounds(
        _v0_rounds((31, 9), (20, 10), (24, 6)) + _v1_rounds(31, 9, 330, 961_850)
        + _v1_rounds(28, 12, 309, 901_050, round_number=2) + _prefilter_scan()
        + _arm_validation("torque") + _ARM_SCANS, _TUNED.format("5-7 and 15-17")),
    "force": SampleCost.of_rounds(
        _v0_rounds((18, 22), (16, 14), (15, 15)) + _v1_rounds(22, 18, 256, 748_200)
        + _v1_rounds(32, 8, 336, 979_200, round_number=2) + _prefilter_scan()
        + _arm_validation("force") + _ARM_SCANS, _TUNED.format("5-7 and 15-17")),
    # hand-tuned on v0 (section 11); on v1 its gains come from the tuning with the minimum-jerk
    # reach (section 15, "The impedance baseline's reach"), which round 2, section 17's
    # validations and section 18's scan kept; the step reach's round chose nothing
    "impedance": SampleCost.of_rounds(
        _v1_rounds(24, 16, 278, 811_400) + _v1_rounds(35, 5, 360, 1_048_500, round_number=2)
        + _arm_validation("impedance") + _ORIENTATION_SCAN, _TUNED.format("11 and 15-18")),
})
"""Registry name -> the env steps ``benchmarks/tune.py`` spent to choose its shipped weights.
The rule: a round counts if its choice stands, whether it changed the settings or kept them
(round 2 and the prefilter scan for every MPC, the orientation-stiffness scan for the impedance
baseline); a validation or scan run again on more runs
counts both times (section 17). A round whose choice was thrown away and
searched again from the start is not counted: the first start of the v1 tuning (restarted
with another objective) and the impedance baseline's round with the step reach (its choice
not shipped, the round repeated with the minimum-jerk reach; docs/tuning.md, section 15)."""


# --------------------------------------------------------------------------- trained agents
def training_sample_cost(run_dir: str | os.PathLike) -> SampleCost | None:
    """The env steps a trained agent's run simulated: the policy steps trained × the action
    repeat (``wrapper.decimation`` of its ``config.yaml``).

    The policy steps are the model's ``num_timesteps`` (in ``model.zip``, every env of a
    vectorized run counted), else the ``trained_timesteps`` that ``config.yaml`` records at
    the end of training (both exact), else its ``timesteps`` budget: a lower bound, since
    training stops at the first rollout at or past it. The evaluations during training are not
    counted: they choose nothing (the model saved is the last one).

    :param run_dir: the run directory (or its ``model.zip``).
    :return: the cost; None if neither file gives a step count (unknown).
    :raises ValueError: naming the file and the field if the steps or the decimation are not
        ints (steps >= 0, decimation >= 1).
    """
    from fbmpc_gym.agents.rl import CONFIG_FILE, MODEL_FILE, model_data, read_run_config  # noqa: PLC0415
    from fbmpc_gym.agents.wrappers import WrapperConfig  # noqa: PLC0415

    run = Path(run_dir)
    run = run.parent if run.suffix == ".zip" else run
    config = read_run_config(run)
    wrapper = config.get("wrapper") or {}
    decimation = wrapper.get("decimation", WrapperConfig.decimation) if isinstance(wrapper, Mapping) else None
    if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
        raise ValueError(f"run_dir: {run / CONFIG_FILE} has wrapper.decimation {decimation!r}, "
                         "not an int >= 1 (env steps per policy step)")
    counts = [(run / MODEL_FILE, "num_timesteps", model_data(run / MODEL_FILE).get("num_timesteps")),
              (run / CONFIG_FILE, "trained_timesteps", config.get("trained_timesteps")),
              (run / CONFIG_FILE, "timesteps", config.get("timesteps"))]
    found = next(((path, field, steps) for path, field, steps in counts if steps is not None), None)
    if found is None:
        return None
    path, field, steps = found
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"run_dir: {path}: {field} must be an int >= 0 (policy steps), got {steps!r}")
    budget = field == "timesteps"  # SB3 trains at least the budget it is given
    return SampleCost(steps * decimation, budget,
                      f"training: {steps:,} policy steps ({field}{', the budget' if budget else ''}) "
                      f"× decimation {decimation}")
