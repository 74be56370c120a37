"""Evaluation harness: metrics, episodes, studies, tables, figures and video.

Modules: ``episodes`` (one rollout), ``metrics``, ``registry`` (controller names -> how to
build them), ``studies`` (the runner: grid, process pool or Ray, outputs), ``backends`` (running the
runs as Ray tasks), ``store`` (the saved run
records of a study directory), ``tables``, ``plots``, ``video`` and ``objective`` (the tuning
objective). Training the learned baselines is :mod:`fbmpc_gym.training`, the floor above.

The paper's simulation study (Section VI-C, Tables II-IV) as a library::

    from fbmpc_gym.evaluation import StudyConfig, run_study, run_episode

``run_episode(env, policy, seed=..., options=...)`` scores any object with SB3's
``predict(obs, state, episode_start, deterministic)``; ``run_study`` runs the grid
controllers × PID × tilts × seeds (resumable, in a process pool) and writes the tables and
figures. The ``fbmpc`` command line wraps both (:mod:`fbmpc_gym.cli`).
"""

from fbmpc_gym.evaluation.episodes import EpisodeResult, EpisodeSeries, Policy, run_episode
from fbmpc_gym.evaluation.metrics import (
    BEHAVIOUR_METRIC_NAMES,
    METRIC_LABELS,
    METRIC_NAMES,
    METRIC_UNITS,
    EpisodeMetrics,
    MetricsConfig,
    causal_moving_average,
    compute_metrics,
)
from fbmpc_gym.evaluation.paper_values import PAPER_DELTAS, PAPER_TABLES, paper_value
from fbmpc_gym.evaluation.registry import (
    ControllerSpec,
    make_study_env,
    register_controller,
    register_controller_prefix,
    resolve_controller,
)
from fbmpc_gym.evaluation.store import RunKey, load_records
from fbmpc_gym.evaluation.studies import StudyConfig, StudyOutcome, run_study
from fbmpc_gym.evaluation.tables import StudyTable, aggregate

__all__ = [
    "BEHAVIOUR_METRIC_NAMES",
    "METRIC_LABELS",
    "METRIC_NAMES",
    "METRIC_UNITS",
    "PAPER_DELTAS",
    "PAPER_TABLES",
    "ControllerSpec",
    "EpisodeMetrics",
    "EpisodeResult",
    "EpisodeSeries",
    "MetricsConfig",
    "Policy",
    "RunKey",
    "StudyConfig",
    "StudyOutcome",
    "StudyTable",
    "aggregate",
    "causal_moving_average",
    "compute_metrics",
    "load_records",
    "make_study_env",
    "paper_value",
    "register_controller",
    "register_controller_prefix",
    "resolve_controller",
    "run_episode",
    "run_study",
]
