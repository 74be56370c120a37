"""Hyperparameter sweeps of the RL agents (``fbmpc sweep``): Optuna, its journal, the study
metrics as objective, the trials on a process pool or on Ray.

The search space is a ``search_space`` section of the algorithm's hyperparameter yaml (next to
``model``, ``wrapper`` ...), one entry per hyperparameter, its dotted path in the section as
key and one distribution as value::

    search_space:
      model.learning_rate: {log_uniform: [1.0e-4, 1.0e-3]}
      model.n_steps: {choice: [500, 1000, 2000]}
      model.gae_lambda: {uniform: [0.9, 0.99]}
      model.n_epochs: {int: [5, 20]}

(:data:`SEARCH_KINDS`; paths under ``model``, ``normalize`` or ``wrapper``). Trial 0 is the
yaml's own values (when they lie in the space), so the best trial is never worse than what
ships. Trial n trains with seed ``sampler_seed + n`` into ``OUT/trials/trial_<n>/`` (a
training run directory: score it with ``fbmpc study --controllers ppo:OUT/trials/trial_<n>``)
with its own ``hyperparams.yaml``, then is scored on :data:`SWEEP_RUNS`, tilts and seeds that the study
(tilts 0, ±2, ±4, ±6°, seeds 0-9) never uses, with the PID setting it was trained with.
Objective (lower is better): :func:`~fbmpc_gym.evaluation.objective.objective_value` of the
runs' :func:`~fbmpc_gym.evaluation.objective.score_run` with
:data:`~fbmpc_gym.evaluation.objective.RL_WEIGHTS`: mean(E_λ [N] + E_P [mm]) + 50 · failed
fraction, a failed run counting 20.

The driver asks Optuna (TPE, seeded, ``constant_liar`` for parallel trials) for as many
trials as there are workers, runs them as one batch (pool processes or Ray tasks, one CPU and
one torch thread each) and tells Optuna each result. The study lives in the journal file
``OUT/optuna.journal`` (Optuna's ``JournalStorage``, append-only, file-locked): a sweep
started again on the same ``OUT`` resumes; a trial that was running when the driver stopped is
marked failed as interrupted and not counted, and runs again first, with its own parameters
and seed, as a new trial (so trial 0's yaml values are scored even when its first run was
cut off); a trial whose training or scoring raised (or whose worker died ``max_retries + 1``
times) is failed with its reason and counted.

Results: ``OUT/sweep.md|csv|json`` (one row per trial: state, objective, E_λ, E_P, failed
runs, wall time, parameters; the best first in the markdown) and ``OUT/sweep.png``
(objective per trial, best so far).
"""

from __future__ import annotations

import concurrent.futures as futures
import copy
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from fbmpc_gym import ENV_ID
from fbmpc_gym.agents.rl import ALGOS
from fbmpc_gym.training.trainer import TrainConfig, check_hyperparameter_path, load_hyperparams
from fbmpc_gym.envs import PRESETS, STATE_VARIANTS
from fbmpc_gym.evaluation import backends
from fbmpc_gym.evaluation.objective import RL_WEIGHTS, objective_value, score_run
from fbmpc_gym.evaluation.store import write_json
from fbmpc_gym.evaluation.tables import rows_as_csv, write_table_files
from fbmpc_gym.training.seeds import BACKENDS
from fbmpc_gym.validation import check_choice, check_int

__all__ = [
    "SEARCH_KINDS",
    "SEARCH_SECTIONS",
    "SWEEP_RUNS",
    "JOURNAL_FILE",
    "TRIALS_DIR",
    "SearchDimension",
    "parse_search_space",
    "hyperparams_with",
    "SweepConfig",
    "SweepTable",
    "SweepOutcome",
    "run_sweep",
    "plot_sweep",
    "score_run_dir",
]

SEARCH_KINDS: tuple[str, ...] = ("log_uniform", "uniform", "int", "choice")
"""Distributions of a search-space entry: ``{log_uniform: [low, high]}`` (low > 0),
``{uniform: [low, high]}``, ``{int: [low, high]}`` (inclusive) or ``{choice: [v1, v2, ...]}``."""
SEARCH_SECTIONS: tuple[str, ...] = ("model", "normalize", "wrapper")
"""The yaml sections a search-space path may point into."""
SWEEP_RUNS: tuple[tuple[float, int], ...] = ((5.0, 100), (-3.0, 101), (3.0, 102), (-1.0, 103))
"""(tilt deg, reset seed) of the runs every trial is scored on: no tilt and no seed of the
study's grid."""
JOURNAL_FILE = "optuna.journal"
"""The Optuna journal (the sweep's state) in the output directory."""
TRIALS_DIR = "trials"
"""Directory of the trials' run directories ``trial_<n>``."""
TRIAL_FILE = "trial.json"
"""Per trial directory: the trial's outcome (objective and metrics, or the failure)."""
STUDY_NAME = "fbmpc-sweep"
_INTERRUPTED = "interrupted: the sweep stopped before the trial ended"
_RERUN_OF = "rerun_of"
"""User attribute of a trial that runs an interrupted one again: that trial's number."""


# --------------------------------------------------------------------------- search space
@dataclasses.dataclass(frozen=True)
class SearchDimension:
    """One hyperparameter of the search space."""

    path: str
    """Dotted path in the yaml section, e.g. ``model.learning_rate``."""
    kind: str
    """One of :data:`SEARCH_KINDS`."""
    low: float | None = None
    """Lower bound (ranges), in the hyperparameter's unit."""
    high: float | None = None
    """Upper bound (ranges), inclusive."""
    values: tuple[Any, ...] | None = None
    """The choices (``choice``)."""

    def suggest(self, trial: Any) -> Any:
        """The trial's value (an Optuna ``Trial``)."""
        if self.kind == "choice":
            return trial.suggest_categorical(self.path, list(self.values or ()))
        if self.kind == "int":
            return trial.suggest_int(self.path, int(self.low), int(self.high))
        return trial.suggest_float(self.path, float(self.low), float(self.high),
                                   log=self.kind == "log_uniform")

    def contains(self, value: Any) -> bool:
        """Whether ``value`` lies in the dimension (for trial 0's defaults)."""
        if self.kind == "choice":
            return value in (self.values or ())
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind == "int" and int(value) != value:
            return False
        return float(self.low) <= float(value) <= float(self.high)


def parse_search_space(raw: Any, source: str = "search_space") -> tuple[SearchDimension, ...]:
    """The dimensions of a yaml ``search_space`` section (module docstring).

    :param source: where it came from, for the messages.
    :raises ValueError: naming the entry for an unknown section or kind, a malformed or empty
        range, ``low <= 0`` of a log-uniform range, or empty choices.
    """
    if not isinstance(raw, Mapping) or not raw:
        raise ValueError(f"{source}: search_space must map hyperparameter paths like "
                         f"model.learning_rate to a distribution, got {raw!r}")
    dims = []
    for path, spec in raw.items():
        where = f"{source}: search_space[{path!r}]"
        head, sep, rest = str(path).partition(".")
        if not sep or not rest or head not in SEARCH_SECTIONS:
            raise ValueError(f"{where}: the path must be SECTION.KEY with SECTION one of "
                             f"{SEARCH_SECTIONS}")
        if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in SEARCH_KINDS:
            raise ValueError(f"{where} must be one distribution {{KIND: ...}} with KIND one of "
                             f"{SEARCH_KINDS}, got {spec!r}")
        kind, args = next(iter(spec.items()))
        if kind == "choice":
            if not isinstance(args, (list, tuple)) or not args:
                raise ValueError(f"{where}: choice needs a non-empty list of values, got {args!r}")
            dims.append(SearchDimension(str(path), kind, values=tuple(args)))
            continue
        numbers = isinstance(args, (list, tuple)) and len(args) == 2 and all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in args)
        if not numbers or not args[0] < args[1]:
            raise ValueError(f"{where}: {kind} needs [low, high] with low < high, got {args!r}")
        if kind == "int" and not all(float(a).is_integer() for a in args):
            raise ValueError(f"{where}: int needs integer bounds, got {args!r}")
        if kind == "log_uniform" and args[0] <= 0:
            raise ValueError(f"{where}: log_uniform needs low > 0, got {args!r}")
        dims.append(SearchDimension(str(path), kind, float(args[0]), float(args[1])))
    return tuple(dims)


def _get(section: Mapping[str, Any], path: str) -> Any:
    node: Any = section
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def hyperparams_with(section: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of a yaml section with each dotted path of ``params`` set (created if
    missing) and without its ``search_space``."""
    out = copy.deepcopy({k: v for k, v in section.items() if k != "search_space"})
    for path, value in params.items():
        node = out
        parts = path.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep: what is trained, the budget, and where the trials run."""

    out_dir: str
    """Directory of the journal, the trials and the results (resumable)."""
    algo: str = "ppo"
    """SB3 algorithm, one of ``ALGOS``."""
    state_variant: str = "force"
    """The env's state variant."""
    trials: int = 20
    """Trials to end (complete or failed; interrupted ones are run again), >= 1."""
    timesteps: int | None = None
    """Policy steps per trial; None = the yaml's ``n_timesteps``."""
    hyperparams_file: str | None = None
    """The yaml with the ``search_space``; None = the package's ``<algo>.yaml``."""
    torque_pid: bool = True
    """The env's low-level torque PID, in training and scoring."""
    preset: str = "paper"
    """The env's preset."""
    sampler_seed: int = 0
    """Seed of the TPE sampler (>= 0)."""
    score_max_steps: int | None = None
    """Steps of each scoring episode (2 ms each; None = the full 10 s; metrics need >= 1500)."""
    backend: str = "pool"
    """"pool" or "ray"."""
    workers: int = 1
    """Trials at a time: processes of the pool, or CPUs of a local Ray runtime (>= 1)."""
    address: str | None = None
    """Ray only: None (a local runtime), "auto" or "HOST:PORT"."""
    max_retries: int = 2
    """Ray only: restarts of a trial whose worker process died."""

    def __post_init__(self) -> None:
        check_choice("algo", self.algo, ALGOS)
        check_choice("state_variant", self.state_variant, STATE_VARIANTS)
        check_choice("preset", self.preset, PRESETS)
        check_int("trials", self.trials, 1)
        if self.timesteps is not None:
            check_int("timesteps", self.timesteps, 1)
        check_int("sampler_seed", self.sampler_seed, 0)
        if self.score_max_steps is not None:
            check_int("score_max_steps", self.score_max_steps, 1500)
        check_choice("backend", self.backend, BACKENDS)
        check_int("workers", self.workers, 1)
        check_int("max_retries", self.max_retries, 0)
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address (--address) needs backend 'ray' (--backend ray), got backend "
                             f"{self.backend!r}")

    def section(self, option: str = "hyperparams") -> dict[str, Any]:
        """The yaml section (with its ``search_space``); ``option`` names the file in the
        messages."""
        return load_hyperparams(self.algo, self.hyperparams_file, option=option)

    def space(self) -> tuple[SearchDimension, ...]:
        """The search space of the yaml.

        :raises ValueError: if the yaml has none, or it is malformed.
        """
        source = self.hyperparams_file or f"fbmpc_gym/training/hyperparams/{self.algo}.yaml"
        section = self.section()
        if "search_space" not in section:
            raise ValueError(f"hyperparams: {source} has no search_space in its {ENV_ID!r} section")
        dims = parse_search_space(section["search_space"], source)
        for dim in dims:  # a key training does not know: before the first trial, not in each
            check_hyperparameter_path(self.algo, dim.path, f"{source}: search_space[{dim.path!r}]",
                                      policy=section.get("policy"))
        return dims


# --------------------------------------------------------------------------- a trial
def _trial_task(train_config: TrainConfig, score_max_steps: int | None) -> dict[str, Any]:
    """Train one trial and score it on :data:`SWEEP_RUNS` (in a worker); writes its
    :data:`TRIAL_FILE`. Exceptions become the trial's failure, never raised."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    start = time.perf_counter()
    out = Path(train_config.out_dir)
    try:
        summary = _train_and_score(train_config, score_max_steps)
    except Exception as exc:  # noqa: BLE001 - the trial fails, the sweep goes on
        summary = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
    summary["wall_time_s"] = round(time.perf_counter() - start, 1)
    write_json(out / TRIAL_FILE, summary)
    return summary


def _train_and_score(train_config: TrainConfig, score_max_steps: int | None) -> dict[str, Any]:
    from fbmpc_gym.training.trainer import train  # noqa: PLC0415

    trained = train(train_config)
    kwargs = dict(train_config.env_kwargs())
    kwargs.pop("tilt_deg", None)
    return {**score_run_dir(trained.out_dir, kwargs, score_max_steps),
            "train_wall_time_s": round(trained.wall_time_s, 1)}


def score_run_dir(run_dir: str | os.PathLike, env_kwargs: Mapping[str, Any] | None = None,
                  max_steps: int | None = None) -> dict[str, Any]:
    """Score a training run directory on :data:`SWEEP_RUNS` with the sweep's objective.

    :param env_kwargs: arguments of ``gym.make`` (state variant, PID, preset); None = the
        run's own (its ``config.yaml``), without its training tilt.
    :param max_steps: steps per episode (None = the full 10 s).
    :return: ``status`` "done", ``objective``, ``force_mae_n`` (N) and ``position_mae_mm``
        (mm) averaged over the ok runs, ``failed_runs``, ``runs`` (one row per run).
    """
    import gymnasium as gym  # noqa: PLC0415

    from fbmpc_gym.agents.rl import load_policy, read_run_config  # noqa: PLC0415
    from fbmpc_gym.evaluation.episodes import run_episode  # noqa: PLC0415

    if env_kwargs is None:
        env_kwargs = {k: v for k, v in read_run_config(run_dir)["env_kwargs"].items() if k != "tilt_deg"}
    env = gym.make(ENV_ID, **dict(env_kwargs))
    try:
        policy = load_policy(run_dir, env)
        shares, rows, failures = [], [], 0
        for tilt, seed in SWEEP_RUNS:
            result = run_episode(env, policy, seed=seed, options={"tilt_deg": tilt},
                                 max_steps=max_steps)
            value, row = score_run(result, RL_WEIGHTS)
            shares.append(value)
            failures += row["status"] != "ok"
            rows.append({"tilt_deg": tilt, "seed": seed, **row})
    finally:
        env.close()
    ok = [r for r in rows if r["status"] == "ok"]

    def mean(key: str) -> float | None:
        return sum(r[key] for r in ok) / len(ok) if ok else None

    return {"status": "done", "objective": objective_value(shares, failures),
            "force_mae_n": mean("force_mae_n"), "position_mae_mm": mean("position_mae_mm"),
            "failed_runs": failures, "runs": rows}


# --------------------------------------------------------------------------- the table
_COLUMNS = ("trial", "state", "objective", "force_mae_n", "position_mae_mm", "failed_runs",
            "wall_time_s")


@dataclasses.dataclass(frozen=True)
class SweepTable:
    """One row per trial (``trial``, ``state``, ``objective``, ``force_mae_n`` [N],
    ``position_mae_mm`` [mm], ``failed_runs``, ``wall_time_s`` [s], ``reason``, then the
    parameters by path), in trial order."""

    rows: tuple[dict[str, Any], ...]
    """The rows."""
    title: str = ""
    """Heading of the markdown."""

    def best(self) -> dict[str, Any] | None:
        """The complete trial with the lowest objective, None if none completed."""
        done = [r for r in self.rows if r["state"] == "COMPLETE"]
        return min(done, key=lambda r: r["objective"]) if done else None

    def to_markdown(self) -> str:
        """The trials as a markdown table, the best first, then by trial number."""
        params = sorted({k for r in self.rows for k in r if k not in (*_COLUMNS, "reason", "out_dir")})
        best = self.best()
        ordered = ([best] if best else []) + [r for r in self.rows if r is not best]
        head = ["trial", "state", "J", "E_λ (N)", "E_P (mm)", "failed runs", "wall (s)", *params]
        lines = [f"## {self.title}", ""] if self.title else []
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

        def fmt(v: Any) -> str:
            if v is None:
                return "—"
            return f"{v:.4g}" if isinstance(v, float) else str(v)

        for r in ordered:
            state = r["state"] + (" (best)" if r is best else "")
            if r.get("reason"):
                state += f": {str(r['reason'])[:80]}"
            cells = [str(r["trial"]), state, *(fmt(r.get(k)) for k in _COLUMNS[2:]),
                     *(fmt(r.get(k)) for k in params)]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", f"J = mean over runs (E_λ [N] + E_P [mm]) + 50 · failed fraction, on tilts "
                      f"{', '.join(f'{t:+g}' for t, _ in SWEEP_RUNS)}° and seeds "
                      f"{', '.join(str(s) for _, s in SWEEP_RUNS)}; lower is better."]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """The rows as CSV (every column of every row)."""
        fields = list(dict.fromkeys(k for r in self.rows for k in (*_COLUMNS, "reason", *r)))
        return rows_as_csv([{k: r.get(k) for k in fields} for r in self.rows], "trial")

    def to_json(self) -> str:
        """The rows and the best trial as JSON."""
        return json.dumps({"title": self.title, "best": self.best(), "rows": list(self.rows)},
                          indent=1, default=str)


@dataclasses.dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_sweep` did and produced."""

    table: SweepTable
    """Every trial of the journal."""
    n_new: int
    """Trials run by this call."""
    wall_time_s: float
    """Wall time of this call, s."""
    files: tuple[str, ...]
    """The table and plot files."""
    backend_info: Mapping[str, Any]
    """``backend`` and, for Ray, ``cpus``."""

    @property
    def best_dir(self) -> str | None:
        """The run directory of the best trial."""
        best = self.table.best()
        return None if best is None else best["out_dir"]


def plot_sweep(table: SweepTable, png_path: str | os.PathLike, title: str = "") -> Path:
    """Draw each trial's objective against its number and the best so far (failed trials as
    crosses at the top).

    :return: the PNG path.
    """
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    done = [r for r in table.rows if r["state"] == "COMPLETE"]
    failed = [r for r in table.rows if r["state"] != "COMPLETE"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    if done:
        ax.plot([r["trial"] for r in done], [r["objective"] for r in done], "o", ms=5,
                label="trial objective")
        best, xs, ys = math.inf, [], []
        for r in sorted(done, key=lambda r: r["trial"]):
            best = min(best, r["objective"])
            xs.append(r["trial"])
            ys.append(best)
        ax.step(xs, ys, where="post", color="k", lw=1.5, label="best so far")
    if failed:
        top = max((r["objective"] for r in done), default=1.0)
        ax.plot([r["trial"] for r in failed], [top] * len(failed), "x", color="C3", ms=7,
                label="failed / interrupted")
    from matplotlib.ticker import MaxNLocator  # noqa: PLC0415

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("J = E_λ [N] + E_P [mm] + failure penalty")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


# --------------------------------------------------------------------------- the sweep
def _import_optuna() -> Any:
    try:
        import optuna  # noqa: PLC0415 - optional dependency
    except ImportError as exc:
        raise ImportError(f"fbmpc sweep needs optuna: pip install 'fbmpc-gym[tune]' ({exc})") from None
    return optuna


def _open_study(optuna: Any, path: Path, seed: int) -> Any:
    from optuna.storages.journal import JournalFileBackend, JournalStorage  # noqa: PLC0415

    storage = JournalStorage(JournalFileBackend(str(path)))
    sampler = optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    return optuna.create_study(storage=storage, study_name=STUDY_NAME, direction="minimize",
                               sampler=sampler, load_if_exists=True)


def _row(trial: Any, out: Path) -> dict[str, Any]:
    attrs = dict(trial.user_attrs)
    state = trial.state.name
    return {
        "trial": trial.number, "state": state,
        "objective": float(trial.value) if state == "COMPLETE" else None,
        "force_mae_n": attrs.get("force_mae_n"), "position_mae_mm": attrs.get("position_mae_mm"),
        "failed_runs": attrs.get("failed_runs"), "wall_time_s": attrs.get("wall_time_s"),
        "reason": attrs.get("reason", _INTERRUPTED if state == "FAIL" else None),
        "out_dir": str(out / TRIALS_DIR / f"trial_{trial.number}"),
        **trial.params,
    }


def run_sweep(config: SweepConfig, *, progress: bool = True, title: str = "") -> SweepOutcome:
    """Run (or resume) a sweep until ``config.trials`` trials have ended (module docstring).

    :raises ValueError: for a yaml without a (valid) search space, before anything runs.
    :raises ImportError: without optuna (or ray for ``backend="ray"``).
    """
    optuna = _import_optuna()
    import yaml  # noqa: PLC0415 - with the rl extra, which training needs anyway
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    start = time.perf_counter()
    section = config.section()
    space = config.space()
    out = Path(config.out_dir).resolve()
    (out / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    study = _open_study(optuna, out / JOURNAL_FILE, config.sampler_seed)
    # A trial still running was cut off with the last driver: failed without a reason (not
    # counted), and run again with its own parameters and seed (trial 0, the yaml's values,
    # included), before any new sample.
    paths = {d.path for d in space}
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
        if set(trial.params) == paths:
            study.enqueue_trial(dict(trial.params), user_attrs={
                _RERUN_OF: int(trial.user_attrs.get(_RERUN_OF, trial.number))})
    defaults = {d.path: _get(section, d.path) for d in space}
    if not study.trials and all(d.contains(defaults[d.path]) for d in space):
        study.enqueue_trial(defaults)

    def ended() -> int:
        return sum(1 for t in study.get_trials(deepcopy=False)
                   if t.state.name == "COMPLETE"
                   or (t.state.name == "FAIL" and "reason" in t.user_attrs))

    base = TrainConfig(algo=config.algo, state_variant=config.state_variant,
                       timesteps=config.timesteps, torque_pid=config.torque_pid,
                       preset=config.preset, progress_bar=False, n_threads=1)
    bar = None
    remaining = config.trials - ended()
    if progress and remaining > 0:
        from tqdm.auto import tqdm  # noqa: PLC0415

        bar = tqdm(total=config.trials, initial=config.trials - remaining, unit="trial",
                   desc="sweep", file=sys.stderr, dynamic_ncols=True)
    n_new = 0
    backend_info: dict[str, Any] = {"backend": config.backend}

    def run_batches(run_batch: Callable[[list[tuple[Any, TrainConfig]]], None]) -> None:
        nonlocal n_new
        while (left := config.trials - ended()) > 0:
            batch = []
            for _ in range(min(slots, left)):
                trial = study.ask()
                params = {d.path: d.suggest(trial) for d in space}
                directory = out / TRIALS_DIR / f"trial_{trial.number}"
                directory.mkdir(parents=True, exist_ok=True)
                hp_file = directory / "hyperparams.yaml"
                hp_file.write_text(yaml.safe_dump({ENV_ID: hyperparams_with(section, params)},
                                                   sort_keys=False))
                first = int(trial.user_attrs.get(_RERUN_OF, trial.number))  # a re-run: its seed
                batch.append((trial, dataclasses.replace(base, seed=config.sampler_seed + first,
                                                         out_dir=str(directory),
                                                         hyperparams_file=str(hp_file))))
            run_batch(batch)
            n_new += len(batch)

    def tell(trial: Any, summary: Mapping[str, Any]) -> None:
        value = summary.get("objective")
        if summary.get("status") == "done" and not (value is not None and math.isfinite(value)):
            summary = {**summary, "status": "failed", "reason": f"the objective is not finite: {value}"}
        for key in ("force_mae_n", "position_mae_mm", "failed_runs", "wall_time_s", "reason"):
            if summary.get(key) is not None:
                trial.set_user_attr(key, summary[key])
        if summary.get("status") == "done":
            study.tell(trial, float(summary["objective"]))
        else:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        if bar is not None:
            bar.update(1)
            text = (f"trial {trial.number}: J {summary['objective']:.3f}" if summary.get("status") == "done"
                    else f"trial {trial.number}: FAILED {str(summary.get('reason'))[:50]}")
            bar.set_postfix_str(text, refresh=True)

    def lost(trial: Any, directory: str, reason: str) -> None:
        summary = {"status": "failed", "reason": reason}
        write_json(Path(directory) / TRIAL_FILE, summary)
        tell(trial, summary)

    slots = config.workers
    try:
        if remaining <= 0:
            pass
        elif config.backend == "ray":
            with backends.RaySession(config.address, num_cpus=config.workers) as session:
                session.check_store(out / TRIALS_DIR)
                slots = max(1, session.cpus())
                backend_info["cpus"] = slots

                def ray_batch(batch: list[tuple[Any, TrainConfig]]) -> None:
                    session.map_unordered(
                        _trial_task, batch, lambda item: (item[1], config.score_max_steps),
                        lambda item, summary: tell(item[0], summary),
                        lambda item, reason: lost(item[0], item[1].out_dir, reason),
                        max_retries=config.max_retries)

                run_batches(ray_batch)
        elif config.workers == 1:
            run_batches(lambda batch: [tell(t, _trial_task(c, config.score_max_steps)) for t, c in batch])
        else:
            context = multiprocessing.get_context("spawn")

            def pool_batch(batch: list[tuple[Any, TrainConfig]]) -> None:
                # a pool per batch: a worker that dies breaks its pool, not the next batch
                with futures.ProcessPoolExecutor(max_workers=len(batch), mp_context=context) as pool:
                    submitted = {pool.submit(_trial_task, c, config.score_max_steps): (t, c)
                                 for t, c in batch}
                    try:
                        for future in futures.as_completed(submitted):
                            t, c = submitted[future]
                            try:
                                tell(t, future.result())
                            except Exception as exc:  # noqa: BLE001 - a dead worker, a pickling error
                                lost(t, c.out_dir, f"worker error: {type(exc).__name__}: {exc}")
                    except BaseException:  # Ctrl-C: the trials not told stay RUNNING (resume)
                        backends.stop_pool(pool)
                        raise

            run_batches(pool_batch)
    finally:
        if bar is not None:
            bar.close()
    ran = study.get_trials(deepcopy=False, states=tuple(
        state for state in optuna.trial.TrialState if state != optuna.trial.TrialState.WAITING))
    table = SweepTable(tuple(_row(t, out) for t in ran), title=title)
    files = write_table_files(out, "sweep", table)
    files.append(str(plot_sweep(table, out / "sweep.png", title=title)))
    return SweepOutcome(table, n_new, time.perf_counter() - start, tuple(files), backend_info)
