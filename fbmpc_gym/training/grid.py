"""The learning-curve grid: declared training runs to their plateau, resumable as a whole.

A grid is a tuple of :class:`GridEntry` (an algorithm on a state variant, a budget, seeds),
trained with one :class:`~fbmpc_gym.training.seeds.EvalSettings` into ``OUT/<entry>/seed_<s>/``:
each run directory is what ``fbmpc train --seed s`` writes (with ``--checkpoint-freq``, the
study-metric evaluations and the flat rule), so that :func:`run_grid` called again on the same
``OUT`` continues every run from its last checkpoint and skips those that ended, at their
budget or flat. :data:`CURVE_GRID` is the declared one:

=========  ===========================  =======  ==============================
algorithm  state variants               seeds    budget (policy steps)
=========  ===========================  =======  ==============================
PPO        classical, torque, force     0, 1, 2  1 000 000 (10 M env steps)
SAC        force                        0, 1, 2  300 000 (3 M env steps)
=========  ===========================  =======  ==============================

Every run is evaluated every 50 000 policy steps (:data:`CURVE_EVALUATION`) on tilts +5 and
−3° with reset seeds 300 and 301 (:data:`CURVE_EVAL_TILTS`, :data:`CURVE_EVAL_SEEDS`): no
tilt and no seed of the study (tilts 0, ±2, ±4, ±6°, seeds 0-9), and no seed of the tuning
(100-119) either, so no published table is scored on them; it stops at the first evaluation
at which it is flat (:class:`~fbmpc_gym.training.curves.FlatRule`), else at its budget.

The reference lines are a study of the MPCs and the impedance baseline on the same episodes
(:func:`run_reference_study`, ``OUT/reference``, resumable like any study, run after the
training runs), reduced like the evaluations (:func:`~fbmpc_gym.training.curves.score_records`). :func:`draw_grid_figures`
writes ``OUT/figures/<metric>_vs_{env_steps,wall_time}.png`` from the run directories.

Files in ``OUT``: ``grid.json`` (the declaration; another grid's ``OUT`` is refused),
``runs.json`` (every run's ``run.json``), ``reference/`` and ``figures/``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path
from typing import Any, Collection, Mapping, Sequence

from fbmpc_gym import ENV_ID
from fbmpc_gym.agents.rl import ALGOS, Algo
from fbmpc_gym.agents.wrappers import ACTION_PARAMETRIZATIONS, ActionParametrization, WrapperConfig
from fbmpc_gym.envs import PRESETS, STATE_VARIANTS
from fbmpc_gym.evaluation.store import write_json
from fbmpc_gym.training.curves import (
    CURVE_METRICS,
    FlatRule,
    read_curve,
    save_curve_figures,
    score_records,
)
from fbmpc_gym.training.seeds import RUN_FILE, EvalSettings, seed_dir
from fbmpc_gym.training.trainer import METRIC_FORCE_WEIGHT, TrainConfig
from fbmpc_gym.validation import check_choice, check_int, check_real

__all__ = [
    "CURVE_EVAL_TILTS",
    "CURVE_EVAL_SEEDS",
    "CURVE_EVALUATION",
    "CURVE_GRID",
    "ABLATION_GRID",
    "GRID_FILE",
    "REFERENCE_CONTROLLERS",
    "REFERENCE_DIR",
    "GridEntry",
    "GridConfig",
    "GridOutcome",
    "run_grid",
    "run_reference_study",
    "reference_rows",
    "collect_curves",
    "ended_runs",
    "draw_grid_figures",
]

CURVE_EVAL_TILTS: tuple[float, ...] = (5.0, -3.0)
"""Table tilts of the grid's evaluation episodes, deg (none of the study's)."""
CURVE_EVAL_SEEDS: tuple[int, ...] = (300, 301)
"""Reset seeds of the grid's evaluation episodes (none of the study's or the tuning's)."""
CURVE_EVALUATION = EvalSettings(eval_freq=50_000, tilts=CURVE_EVAL_TILTS, seeds=CURVE_EVAL_SEEDS,
                                stop_when_flat=FlatRule())
"""The grid's evaluation: every 50 000 policy steps, 4 episodes, stop when flat."""
REFERENCE_CONTROLLERS: tuple[str, ...] = ("classical", "torque", "force", "impedance")
"""The controllers of the reference lines: the three MPCs and the impedance baseline."""
GRID_FILE = "grid.json"
"""In the grid's directory: its declaration."""
RUNS_FILE = "runs.json"
"""In the grid's directory: every run's ``run.json``, in grid order."""
REFERENCE_DIR = "reference"
"""In the grid's directory: the study of :data:`REFERENCE_CONTROLLERS`."""
FIGURES_DIR = "figures"
"""In the grid's directory: the curves' figures."""
_LABEL = re.compile(r"[a-z0-9]+(_[a-z0-9]+)*")


@dataclasses.dataclass(frozen=True)
class GridEntry:
    """One algorithm on one state variant, over seeds, to a budget."""

    algo: Algo
    """SB3 algorithm: "sac", "td3" or "ppo"."""
    state_variant: str
    """The env's state variant, one of ``fbmpc_gym.envs.STATE_VARIANTS``."""
    timesteps: int
    """Budget, policy steps (each 10 env steps of 2 ms with the shipped wrappers)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds (model and env), ints >= 0."""
    hyperparams_file: str | None = None
    """A yaml of hyperparameters (``fbmpc train --hyperparams``); None = the package's."""
    label: str = ""
    """Suffix of :attr:`name` that tells a variant of the entry apart (words of a-z and 0-9
    joined by ``_``)."""
    force_weight: float | None = None
    """The training env's ``force_weight``, 1/N (``fbmpc train --force-weight``); None = the
    env's default."""
    action: ActionParametrization | None = None
    """The wrapper's action parametrization, the rest of the wrapper from the hyperparameter
    file; None = the file's."""

    def __post_init__(self) -> None:
        check_choice("algo", self.algo, ALGOS)
        if not isinstance(self.label, str) or not (self.label == "" or _LABEL.fullmatch(self.label)):
            raise ValueError(f"label must be words of a-z and 0-9 joined by '_' (or empty), "
                             f"got {self.label!r}")
        if self.force_weight is not None:
            check_real("force_weight", self.force_weight, 0.0)
        if self.action is not None:
            check_choice("action", self.action, ACTION_PARAMETRIZATIONS)
        check_choice("state_variant", self.state_variant, STATE_VARIANTS)
        check_int("timesteps", self.timesteps, 1)
        if isinstance(self.seeds, int) or not self.seeds:
            raise ValueError(f"seeds must be a non-empty tuple of ints >= 0, got {self.seeds!r}")
        for seed in self.seeds:
            check_int("seeds", seed, 0)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must not repeat, got {self.seeds!r}")

    @property
    def name(self) -> str:
        """The entry's directory in the grid and its label in the figures,
        ``<algo>_<variant>[_<label>]``."""
        return f"{self.algo}_{self.state_variant}" + (f"_{self.label}" if self.label else "")

    def wrapper(self, env_id: str) -> WrapperConfig | None:
        """The wrapper of the entry's runs: the hyperparameter file's with :attr:`action`;
        None (the file's as it is) without one."""
        if self.action is None:
            return None
        from fbmpc_gym.training.trainer import resolve_settings  # noqa: PLC0415

        _, wrapper, _ = resolve_settings(TrainConfig(algo=self.algo, env_id=env_id,
                                                     hyperparams_file=self.hyperparams_file))
        return dataclasses.replace(wrapper, action=self.action)


_ENTRY_OPTIONS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(GridEntry)
                                  if f.name in ("label", "force_weight", "action")}
"""Fields of :class:`GridEntry` left out of a grid's identity at their default, so that a grid
declared before they existed keeps its ``grid.json``."""


CURVE_GRID: tuple[GridEntry, ...] = (
    GridEntry("ppo", "classical", 1_000_000),
    GridEntry("ppo", "torque", 1_000_000),
    GridEntry("ppo", "force", 1_000_000),
    GridEntry("sac", "force", 300_000),
)
"""The declared grid (module docstring)."""

ABLATION_GRID: tuple[GridEntry, ...] = (
    GridEntry("ppo", "force", 1_000_000, label="metric_reward", force_weight=METRIC_FORCE_WEIGHT),
    GridEntry("ppo", "classical", 1_000_000, label="metric_reward", force_weight=METRIC_FORCE_WEIGHT),
    GridEntry("ppo", "force", 1_000_000, label="force_feedback_base", action="impedance_force_feedback"),
)
"""The two suspects of "PPO ignores λ̂", beside :data:`CURVE_GRID`'s PPO runs: (a) a reward
that values 1 N of force error like 1 mm (:data:`~fbmpc_gym.training.trainer.METRIC_FORCE_WEIGHT`),
on the force and classical variants; (b) the residual over a base law that feeds λ̂ back into
the normal force (the force variant only: the classical one does not observe λ̂)."""


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """A grid of training runs and how to run it."""

    out_dir: str
    """The grid's directory (created); the same directory resumes the grid."""
    entries: tuple[GridEntry, ...] = CURVE_GRID
    """The runs, entry by entry (names must not repeat)."""
    evaluation: EvalSettings = CURVE_EVALUATION
    """The evaluation (and stop rule) of every run."""
    checkpoint_freq: int = 50_000
    """Policy steps between checkpoints (>= 1)."""
    n_envs: int = 1
    """Parallel envs of each run (> 1: a ``LocalFirstVecEnv``)."""
    workers: int = 1
    """Runs at a time (processes; 1 = in this process)."""
    torque_pid: bool = True
    """The env's low-level torque PID (training, evaluation and references)."""
    preset: str = "paper"
    """The env's perturbation preset, a key of ``fbmpc_gym.envs.PRESETS``."""
    env_id: str = ENV_ID
    """Gymnasium id of the env."""

    def __post_init__(self) -> None:
        if not self.entries or not all(isinstance(e, GridEntry) for e in self.entries):
            raise ValueError(f"entries must be a non-empty tuple of GridEntry, got {self.entries!r}")
        names = [e.name for e in self.entries]
        if len(set(names)) != len(names):
            raise ValueError(f"entries must not repeat a name (algorithm, state variant and label), "
                             f"got {names}")
        if not isinstance(self.evaluation, EvalSettings):
            raise TypeError(f"evaluation must be an EvalSettings, got {type(self.evaluation).__name__}")
        check_int("checkpoint_freq", self.checkpoint_freq, 1)
        check_int("n_envs", self.n_envs, 1)
        check_int("workers", self.workers, 1)
        if not isinstance(self.torque_pid, bool):
            raise TypeError(f"torque_pid must be a bool, got {self.torque_pid!r}")
        check_choice("preset", self.preset, PRESETS)

    def identity(self) -> dict[str, Any]:
        """What makes the grid (``grid.json``): all but ``out_dir`` and ``workers``."""
        data = dataclasses.asdict(self)
        for key in ("out_dir", "workers"):
            data.pop(key)
        for entry in data["entries"]:
            for key, default in _ENTRY_OPTIONS.items():
                if entry[key] == default:
                    entry.pop(key)
        return json.loads(json.dumps(data))

    def select(self, names: Collection[str]) -> tuple[GridEntry, ...]:
        """The entries named ``names`` (:attr:`GridEntry.name`), in the grid's order.

        :raises TypeError: if ``names`` is a string.
        :raises ValueError: if it is empty or names an entry the grid does not have.
        """
        if isinstance(names, str):
            raise TypeError(f"entries must be a collection of entry names, got the string {names!r}")
        known = [e.name for e in self.entries]
        if not names:
            raise ValueError(f"entries must name at least one entry of the grid ({known}), or be None")
        unknown = sorted(set(names) - set(known))
        if unknown:
            raise ValueError(f"entries: {unknown} are not entries of the grid ({known})")
        return tuple(e for e in self.entries if e.name in names)

    def run_dir(self, entry: GridEntry, seed: int) -> Path:
        """The run directory of ``entry`` and ``seed``."""
        return seed_dir(Path(self.out_dir) / entry.name, seed)

    def train_configs(self) -> list[TrainConfig]:
        """Every run's :class:`TrainConfig`, seed by seed (seed 0 of every entry first, so that
        every curve has a seed early)."""
        depth = max(len(e.seeds) for e in self.entries)
        return [
            TrainConfig(algo=e.algo, state_variant=e.state_variant, timesteps=e.timesteps,
                        seed=e.seeds[k], n_envs=self.n_envs, out_dir=str(self.run_dir(e, e.seeds[k])),
                        torque_pid=self.torque_pid, preset=self.preset, progress_bar=False,
                        checkpoint_freq=self.checkpoint_freq, env_id=self.env_id,
                        hyperparams_file=e.hyperparams_file, force_weight=e.force_weight,
                        wrapper=e.wrapper(self.env_id))
            for k in range(depth) for e in self.entries if k < len(e.seeds)
        ]


@dataclasses.dataclass(frozen=True)
class GridOutcome:
    """What :func:`run_grid` did."""

    runs: tuple[dict[str, Any], ...]
    """Every run's ``run.json`` that exists, in :meth:`GridConfig.train_configs` order."""
    n_new: int
    """Runs trained (or resumed, or failed) by this call."""
    n_skipped: int
    """Runs found ended (budget or flat) and skipped."""
    n_failed: int
    """Runs whose status is failed."""
    wall_time_s: float
    """Wall time of this call, s."""
    figures: tuple[str, ...]
    """The figures written (none with ``figures=False``)."""


def _check_grid_file(config: GridConfig) -> None:
    path = Path(config.out_dir) / GRID_FILE
    if not path.is_file():
        return
    try:
        theirs = json.loads(path.read_text())
    except ValueError:
        raise ValueError(f"out_dir: {path} is not a grid's declaration; give another directory") from None
    mine = config.identity()
    differ = [k for k in mine if theirs.get(k) != mine[k]]
    if differ:
        raise ValueError(f"out_dir: {config.out_dir} holds another grid (its {', '.join(differ)} "
                         "differ); the same declaration resumes it, give another directory for this one")


def run_reference_study(config: GridConfig, workers: int | None = None, progress: bool = False) -> Path:
    """Run (or resume: its saved runs are kept) the study of :data:`REFERENCE_CONTROLLERS` on
    the evaluation's tilts and seeds, with the grid's PID setting, preset and env, in
    ``OUT/reference``.

    :param workers: processes; None = the grid's ``workers``.
    :return: the study's directory.
    """
    from fbmpc_gym.evaluation.studies import StudyConfig, run_study  # noqa: PLC0415

    out = Path(config.out_dir) / REFERENCE_DIR
    run_study(StudyConfig(out_dir=str(out), controllers=REFERENCE_CONTROLLERS,
                          pid=(config.torque_pid,), tilts=config.evaluation.tilts,
                          seeds=config.evaluation.seeds, preset=config.preset,
                          workers=workers or config.workers, env_id=config.env_id),
              progress=progress, title="reference lines of the learning curves")
    return out


def reference_rows(study_dir: str | Path, tilts: Sequence[float], seeds: Sequence[int],
                   pid: bool = True) -> dict[str, dict[str, Any]]:
    """Each controller's :func:`~fbmpc_gym.training.curves.score_records` over the runs of a
    study directory on the given tilts (deg) and seeds with the PID setting ``pid``.

    :return: controller -> its row; controllers without such runs are left out.
    :raises ValueError: if the directory holds no run on those tilts and seeds.
    """
    from fbmpc_gym.evaluation.store import load_records  # noqa: PLC0415

    wanted = {(float(t), int(s)) for t in tilts for s in seeds}
    records = [r for r in load_records(study_dir)
               if (float(r["tilt_deg"]), int(r["seed"])) in wanted and bool(r["pid"]) == pid]
    if not records:
        raise ValueError(f"reference: {study_dir} holds no run on tilts {list(tilts)} deg and seeds "
                         f"{list(seeds)} with the PID {'on' if pid else 'off'}")
    controllers = list(dict.fromkeys(str(r["controller"]) for r in records))
    return {c: score_records([r for r in records if r["controller"] == c]) for c in controllers}


def _grid_runs(out_dir: str | Path, entries: Sequence[GridEntry],
               ) -> dict[str, list[tuple[Path, list[dict[str, Any]]]]]:
    runs: dict[str, list[tuple[Path, list[dict[str, Any]]]]] = {}
    for entry in entries:
        found = [(d, read_curve(d)) for d in (seed_dir(Path(out_dir) / entry.name, s)
                                              for s in entry.seeds)]
        found = [(d, rows) for d, rows in found if rows]
        if found:
            runs[entry.name] = found
    return runs


def collect_curves(out_dir: str | Path, entries: Sequence[GridEntry] = CURVE_GRID,
                   ) -> dict[str, list[list[dict[str, Any]]]]:
    """The evaluation rows of every run of the grid in ``out_dir`` that has any.

    :return: entry name -> one list of rows per seed with an ``evaluations.csv``.
    """
    return _rows_per_seed(_grid_runs(out_dir, entries))


def _ended(directory: Path) -> bool:
    try:
        return json.loads((directory / RUN_FILE).read_text()).get("status") == "done"
    except (OSError, ValueError):
        return False


_Found = Mapping[str, Sequence[tuple[Path, list[dict[str, Any]]]]]
"""One read of the run directories (:func:`_grid_runs`)."""


def _rows_per_seed(found: _Found) -> dict[str, list[list[dict[str, Any]]]]:
    return {name: [rows for _, rows in runs] for name, runs in found.items()}


def _ended_per_seed(found: _Found) -> dict[str, list[bool]]:
    """Per seed of :func:`_rows_per_seed` (the same order), whether its run ended."""
    return {name: [_ended(d) for d, _ in runs] for name, runs in found.items()}


def ended_runs(out_dir: str | Path, entries: Sequence[GridEntry] = CURVE_GRID,
               ) -> dict[str, list[bool]]:
    """Per run of :func:`collect_curves` (the same order), whether it ended: its ``run.json``
    says done (at its budget or flat)."""
    return _ended_per_seed(_grid_runs(out_dir, entries))


def draw_grid_figures(config: GridConfig, reference_dir: str | Path | None = None,
                      metrics: Sequence[str] = CURVE_METRICS) -> list[Path]:
    """The curves of every metric against env steps and wall time, from the grid's run
    directories, with the reference lines, in ``OUT/figures``.

    :param reference_dir: a study directory with runs on the evaluation's tilts and seeds; None
        = ``OUT/reference`` if it has such runs (else no reference lines).
    :param metrics: the columns drawn (:data:`~fbmpc_gym.training.curves.CURVE_METRICS`).
    :return: the figures written ([] while no run has an evaluation).
    """
    out = Path(config.out_dir)
    # one read of the run directories: a seed training meanwhile cannot misalign the flags
    found = _grid_runs(out, config.entries)
    curves, ended = _rows_per_seed(found), _ended_per_seed(found)
    if not curves:
        return []
    references: dict[str, dict[str, Any]] = {}
    source = Path(reference_dir) if reference_dir is not None else out / REFERENCE_DIR
    ev = config.evaluation
    if reference_dir is not None or source.is_dir():
        try:
            references = reference_rows(source, ev.tilts, ev.seeds, config.torque_pid)
        except ValueError:
            if reference_dir is not None:
                raise
    labels = {"impedance": "impedance baseline"}
    references = {labels.get(name, f"{name} MPC"): row for name, row in references.items()}
    return save_curve_figures(curves, out / FIGURES_DIR, references, metrics, ended=ended)


def _runs_summary(config: GridConfig) -> list[dict[str, Any]]:
    runs = []
    for c in config.train_configs():
        path = Path(c.out_dir) / RUN_FILE
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return runs


def run_grid(config: GridConfig, *, entries: Collection[str] | None = None, reference: bool = True,
             figures: bool = True, verbose: int = 1) -> GridOutcome:
    """Train (or resume) every run of the grid, then draw its figures (module docstring).

    Runs that ended (``run.json`` done and ``model.zip``) are skipped; the others continue
    from their last checkpoint, or start. Every run directory is checked against its run
    before any run trains (:func:`~fbmpc_gym.training.trainer.run_state`).

    :param config: the grid.
    :param entries: train only the runs of these entries (:attr:`GridEntry.name`), e.g. to
        give them a process of their own, and leave the reference study to the call of the
        whole grid; ``None`` trains every run. The grid's identity is the whole grid's either
        way.
    :param reference: after the runs, run (or resume) the reference study
        (:func:`run_reference_study`; 16 episodes, against hours of training: the runs go
        first).
    :param figures: draw the figures (:func:`draw_grid_figures`) after each run that ends.
    :param verbose: 1 prints a line per run and per evaluation.
    :return: what was done.
    :raises ValueError: if ``out_dir`` holds another grid, or a run directory another run,
        or ``entries`` is empty or names an entry the grid does not have
        (:meth:`GridConfig.select`), before anything is written.
    :raises TypeError: if ``entries`` is a string.
    """
    from fbmpc_gym.evaluation import backends  # noqa: PLC0415
    from fbmpc_gym.training.seeds import (  # noqa: PLC0415
        evaluation_callbacks,
        finished_run,
        one_thread,
        train_task,
    )
    from fbmpc_gym.training.trainer import check_training_requirements, run_state  # noqa: PLC0415

    check_training_requirements()
    start = time.perf_counter()
    _check_grid_file(config)
    configs = config.train_configs()
    if entries is not None:
        chosen = {str(config.run_dir(e, s)) for e in config.select(entries) for s in e.seeds}
        configs = [c for c in configs if c.out_dir in chosen]
    pending = [c for c in configs if finished_run(Path(c.out_dir)) is None]
    for c in pending:
        run_state(c, evaluation_callbacks(config.evaluation))
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / GRID_FILE, config.identity())

    drawn: list[Path] = []

    def finished(c: TrainConfig, summary: Mapping[str, Any]) -> None:
        write_json(out / RUNS_FILE, {"runs": _runs_summary(config)})
        if figures:
            drawn[:] = draw_grid_figures(config)
        if verbose:
            where = f"{Path(c.out_dir).parent.name} seed {c.seed}"
            if summary.get("status") == "done":
                print(f"{where}: {summary['timesteps']} policy steps in {summary['wall_time_s']} s, "
                      f"stopped: {summary.get('stopped')}", flush=True)
            else:
                print(f"{where}: FAILED: {summary.get('reason')}", flush=True)

    if verbose:
        print(f"{len(configs) - len(pending)} of {len(configs)} runs ended; training "
              f"{len(pending)} on {config.workers} worker(s)", flush=True)
    if config.workers == 1 or len(pending) <= 1:
        for c in pending:
            if verbose:
                print(f"{Path(c.out_dir).parent.name} seed {c.seed}: {c.out_dir}", flush=True)
            finished(c, train_task(c, config.evaluation, verbose))
    else:
        def lost(c: TrainConfig, reason: str) -> None:
            summary = {"status": "failed", "seed": c.seed, "out_dir": c.out_dir, "reason": reason}
            write_json(Path(c.out_dir) / RUN_FILE, summary)
            finished(c, summary)

        backends.map_on_pool(train_task, pending, lambda c: (c, config.evaluation, verbose),
                             finished, lost, workers=config.workers, initializer=one_thread,
                             max_retries=1)
    runs = _runs_summary(config)
    write_json(out / RUNS_FILE, {"runs": runs})
    if reference and entries is None:  # one process for the study: not each of the entries
        if verbose:
            print(f"reference study of {', '.join(REFERENCE_CONTROLLERS)} in {out / REFERENCE_DIR}",
                  flush=True)
        run_reference_study(config)
    if figures and (reference or not pending):
        drawn[:] = draw_grid_figures(config)
    return GridOutcome(tuple(runs), len(pending), len(configs) - len(pending),
                       sum(1 for r in runs if r.get("status") != "done"),
                       time.perf_counter() - start, tuple(str(p) for p in drawn))
