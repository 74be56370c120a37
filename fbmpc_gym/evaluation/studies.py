"""The study runner: the paper's simulation study (Section VI-C) as one call.

A study is the grid robots × controllers × PID settings × tilts × seeds (one robot, the iiwa,
by default). Run (robot, controller, pid, tilt, seed) resets its env with ``reset(seed=seed,
options={"tilt_deg": tilt})``, so every controller sees the same actuation-bias draw for a
given seed. A robot other than the iiwa reaches the env as its ``robot=`` argument. Each run is saved as it
finishes (the run store, :mod:`fbmpc_gym.evaluation.store`); a study started again on the same
directory skips the saved runs. A failed run is saved with its reason and left out of the
aggregate; nothing a run does can abort the study.

Controllers come from the registry (:mod:`fbmpc_gym.evaluation.registry`); tests and scripts
may also pass :class:`ControllerSpec` objects directly (``specs=`` of :func:`run_study`).

Parallelism (``backend``): ``"pool"`` with ``workers > 1`` sends runs to a process pool
(spawned processes), with ``workers == 1`` runs execute in the calling process; ``"ray"``
makes each run a Ray task, on a local Ray runtime with ``workers`` CPUs or on the cluster at
``address`` (:mod:`fbmpc_gym.evaluation.backends`). Every process builds one env and one
policy per (controller, PID setting) and reuses them for all its runs. All backends write the
same store and give bit-identical run records (wall times aside).

The registry's and the store's names are imported from their own modules; reading one of them
from here still works, with a DeprecationWarning.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time as _time
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from fbmpc_gym import ENV_ID, option_lists
from fbmpc_gym.envs import CONTACT_MODELS, PRESETS
from fbmpc_gym.envs.polishing_env import MAX_TILT_DEG
from fbmpc_gym.agents import codegen
from fbmpc_gym._compile import default_cache_dir
from fbmpc_gym.evaluation import backends, plots, registry, store
from fbmpc_gym.evaluation.episodes import json_safe, run_episode
from fbmpc_gym.evaluation.metrics import (BEHAVIOUR_METRIC_NAMES, EVENT_METRIC_NAMES, METRIC_NAMES,
                                          MetricsConfig)
from fbmpc_gym.evaluation.registry import (
    MPC_CONTROLLERS,
    ControllerSpec,
    check_compile_cache,
    make_study_env,
    resolve_controller,
)
from fbmpc_gym.evaluation.store import (
    DEFAULT_ROBOT,
    RECORD_KEYS,
    RUNS_DIR,
    RunKey,
    record_env_id,
    record_robot,
    load_records,
    write_json,
)
from fbmpc_gym.evaluation.tables import (
    NO_METRICS_REASON, StudyTable, aggregate, has_metrics, sort_records, write_table_files,
)
from fbmpc_gym.robots import robot_choices
from fbmpc_gym.validation import check_choice, check_int, check_tilt

__all__ = ["StudyConfig", "StudyOutcome", "check_same_study", "run_study",
           "write_study_outputs"]


def __getattr__(name: str) -> Any:
    """A name of the registry or the store read from here, as before they were split off:
    the defining module's object, with a DeprecationWarning."""
    for module in (registry, store):
        if name in module.__all__:
            warnings.warn(f"fbmpc_gym.evaluation.studies.{name} is deprecated: import it from "
                          f"{module.__name__}", DeprecationWarning, stacklevel=2)
            return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --------------------------------------------------------------------------- config
BACKENDS: tuple[str, ...] = ("pool", "ray")
"""The values of :attr:`StudyConfig.backend`."""


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A study: the grid of runs and how to run them."""

    out_dir: str
    """Directory of the study's files (created); resuming reuses its saved runs."""
    controllers: tuple[str, ...] = MPC_CONTROLLERS
    """Controller names (registry keys, or keys of the ``specs`` passed to :func:`run_study`);
    default the MPC formulations."""
    robots: tuple[str, ...] = (DEFAULT_ROBOT,)
    """Robots (keys of :data:`fbmpc_gym.robots.ROBOTS`); default the iiwa alone."""
    pid: tuple[bool, ...] = (False, True)
    """Low-level torque PID settings to run: (False,), (True,) or (False, True)."""
    tilts: tuple[float, ...] = (6.0, 4.0, 2.0, 0.0, -2.0, -4.0, -6.0)
    """Table tilts, deg, each within ±``MAX_TILT_DEG`` (the paper: ±6°)."""
    seeds: tuple[int, ...] = tuple(range(10))
    """Seeds passed to ``env.reset`` (one bias draw each), ints >= 0."""
    preset: str = "paper"
    """Env preset, a key of ``fbmpc_gym.envs.PRESETS``: "paper" (the paper's stated model) or
    "reference" (the authors' code)."""
    contact: str | None = None
    """The env's contact model, one of ``fbmpc_gym.envs.CONTACT_MODELS``; None = the env's
    default (``"viscoelastic"``)."""
    workers: int = 1
    """Processes running episodes; 1 runs them in the calling process."""
    max_steps: int | None = None
    """Steps per episode (2 ms each); None = the full 10 s episode. For tests."""
    smoothing_window: int = 1
    """Causal moving-average length of the metrics, samples (1 = none; see metrics)."""
    env_id: str = ENV_ID
    """Gymnasium id of the env (default the latest version's; ``fbmpc_gym.ENV_ID_V0`` runs
    v0). Part of the fingerprint: a study directory holds the runs of one env id."""
    run_figures: bool = False
    """Also save the three figures of every run (``DIR/figures/runs``); off by default:
    drawing them adds to the time of every run."""
    retry_failed: bool = False
    """Run again the runs saved as failed (ok runs are always skipped)."""
    backend: str = "pool"
    """Where runs execute, one of :data:`BACKENDS`: ``"pool"`` (this machine's processes) or
    ``"ray"`` (Ray tasks; needs the ``distributed`` extra)."""
    address: str | None = None
    """Ray only: None starts a local Ray runtime with ``workers`` CPUs (loopback only);
    ``"auto"`` or ``"HOST:PORT"`` joins the cluster of a ``ray start --head`` and uses all its
    CPUs. The study directory must then be on storage every node mounts at the same path."""
    max_retries: int = 2
    """Ray only: times a run is started again after its worker process died (killed, out of
    memory); then it is saved as failed with the reason. Exceptions are never retried."""

    def __post_init__(self) -> None:
        if not self.controllers or not all(isinstance(c, str) and c for c in self.controllers):
            raise ValueError(f"controllers must be a non-empty tuple of names, got {self.controllers!r}")
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError(f"controllers must not repeat, got {self.controllers!r}")
        if isinstance(self.robots, str) or not self.robots:
            raise ValueError(f"robots must be a non-empty tuple of robot names, got {self.robots!r}")
        for robot in self.robots:
            check_choice("robots", robot, robot_choices())
        if len(set(self.robots)) != len(self.robots):
            raise ValueError(f"robots must not repeat, got {self.robots!r}")
        if not self.pid or not set(self.pid) <= {True, False} or len(set(self.pid)) != len(self.pid):
            raise ValueError(
                f"pid must be (False,), (True,) or (False, True) (--pid off|on|both), got {self.pid!r}"
            )
        if not self.tilts:
            raise ValueError("tilts must hold at least one tilt, deg")
        for tilt in self.tilts:
            check_tilt("tilts", tilt, MAX_TILT_DEG)
        if len(set(self.tilts)) != len(self.tilts):
            raise ValueError(f"tilts must not repeat, got {self.tilts!r}")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed (an int >= 0)")
        for seed in self.seeds:
            check_int("seeds", seed, 0)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must not repeat, got {self.seeds!r}")
        check_choice("preset", self.preset, PRESETS)
        check_choice("contact", self.contact, (None, *CONTACT_MODELS))
        check_int("workers", self.workers, 1)
        check_choice("backend", self.backend, BACKENDS)
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address (--address) needs backend 'ray' (--backend ray), got backend "
                             f"{self.backend!r}")
        check_int("max_retries", self.max_retries, 0)
        if self.max_steps is not None:
            check_int("max_steps", self.max_steps, 1)
        MetricsConfig(smoothing_window=self.smoothing_window)  # validates it

    @property
    def n_runs(self) -> int:
        """Number of runs of the grid."""
        return (len(self.robots) * len(self.controllers) * len(self.pid) * len(self.tilts)
                * len(self.seeds))

    def fingerprint(self) -> dict[str, Any]:
        """What a saved run must share with this study to be reused on resume (``contact``
        only when set, so that runs saved before the option existed still match)."""
        fingerprint: dict[str, Any] = {
            "preset": self.preset,
            "max_steps": self.max_steps,
            "smoothing_window": self.smoothing_window,
            "env_id": self.env_id,
        }
        if self.contact is not None:
            fingerprint["contact"] = self.contact
        return fingerprint

    def keys(self) -> list["RunKey"]:
        """The runs of the grid, ordered by robot, controller, PID setting, tilt and seed."""
        return [
            RunKey(c, p, float(t), s, r) for r in self.robots
            for c in self.controllers for p in self.pid for t in self.tilts for s in self.seeds
        ]

    @staticmethod
    def parse_robots(text: str, option: str = "--robots") -> tuple[str, ...]:
        """``"panda,ur5"`` -> ("panda", "ur5"), each a registered robot
        (:func:`fbmpc_gym.option_lists.parse_names`).

        :raises ValueError: for an empty list or item, a repeat or an unknown name (listing
            the robots).
        """
        return option_lists.parse_names(option, text, robot_choices())

    @staticmethod
    def parse_pid(text: str) -> tuple[bool, ...]:
        """``"on"`` -> (True,), ``"off"`` -> (False,), ``"both"`` -> (False, True).

        :raises ValueError: for anything else.
        """
        choices = {"on": (True,), "off": (False,), "both": (False, True)}
        if text not in choices:
            raise ValueError(f"--pid must be one of on, off, both, got {text!r}")
        return choices[text]

    @staticmethod
    def parse_tilts(text: str, option: str = "--tilts") -> tuple[float, ...]:
        """``"6,4,-2"`` -> (6.0, 4.0, -2.0), deg, each within ±``MAX_TILT_DEG``
        (:func:`fbmpc_gym.option_lists.parse_numbers`).

        :raises ValueError: for an empty list or item, a non-number, a repeat or an angle out
            of range.
        """
        return option_lists.parse_numbers(
            option, text, lambda name, value: check_tilt(name, value, MAX_TILT_DEG))

    @staticmethod
    def parse_seeds(text: str, option: str = "--seeds") -> tuple[int, ...]:
        """``"10"`` -> seeds 0..9; ``"0,3,7"``; ``"0-4,9"``; ``"3-3"`` -> (3,)
        (:func:`fbmpc_gym.option_lists.parse_seeds`).

        :raises ValueError: for an empty list or item, a count < 1, a negative or non-integer
            seed, an empty range or a repeat.
        """
        return option_lists.parse_seeds(option, text)


STUDY_FILE = "study.json"
"""The study's configuration and title in its directory (``fbmpc table`` reads the title)."""


def _plant_of(fingerprint: Any) -> dict[str, Any] | None:
    """A fingerprint (:meth:`StudyConfig.fingerprint`) with the contact model filled in (no
    ``contact`` = the env's default, ``"viscoelastic"``), None if it is not one."""
    if not isinstance(fingerprint, Mapping):
        return None
    return {**dict(fingerprint), "contact": fingerprint.get("contact") or CONTACT_MODELS[0]}


def check_same_study(out_dir: str | os.PathLike, config: StudyConfig,
                     records: Sequence[Mapping[str, Any]] | None = None) -> None:
    """Refuse a study whose directory holds runs (or a ``study.json``) of another one.

    One study directory holds one plant (contact model), preset, episode length, smoothing
    and env id: every saved run, whether its key is in ``config``'s grid or not, and the
    saved ``study.json`` must have ``config``'s :meth:`~StudyConfig.fingerprint`.

    :param records: the directory's run records (default: read them).
    :raises ValueError: naming the directory, a run (or ``study.json``) and both fingerprints.
    """
    out = Path(out_dir)
    ours = config.fingerprint()
    expected = _plant_of(ours)
    for record in (load_records(out) if records is None else records):
        theirs = record.get("study")
        if _plant_of(theirs) != expected:
            saved_env = (theirs or {}).get("env_id")
            hint = (f"; it ran on {saved_env}: pass --env-id {saved_env} (env_id) to resume it"
                    if saved_env is not None and saved_env != config.env_id else "")
            raise ValueError(
                f"out_dir {str(out)!r} holds run {RunKey.from_record(record).stem} of another study "
                f"({theirs}, this one {ours}): one study directory holds one contact model, "
                f"preset, env, episode length and smoothing; use another --out{hint}")
    try:
        saved = json.loads((out / STUDY_FILE).read_text())
    except (OSError, ValueError):
        return  # none yet (or unreadable: the runs decide)
    if not isinstance(saved, dict):
        return
    try:
        theirs = StudyConfig(**{f.name: saved[f.name] for f in dataclasses.fields(StudyConfig)
                                if f.name in saved and f.name in _FINGERPRINT_FIELDS
                                } | {"out_dir": str(out)}).fingerprint()
    except (TypeError, ValueError):
        return
    if _plant_of(theirs) != expected:
        raise ValueError(
            f"out_dir {str(out)!r} holds {STUDY_FILE} of another study ({theirs}, this one "
            f"{ours}): one study directory holds one contact model, preset, env, episode length "
            "and smoothing; use another --out")


_FINGERPRINT_FIELDS = ("preset", "contact", "max_steps", "smoothing_window", "env_id")


_DIGESTS = (("model_digest", "another model"), ("settings_digest", "other default settings"))
"""The record fields that say what made a run's controller, and what a mismatch means."""


def check_same_controllers(out_dir: str | os.PathLike, specs: Mapping[str, ControllerSpec],
                           records: Sequence[Mapping[str, Any]]) -> None:
    """Refuse saved runs of a controller made with another model (a learned agent) or other
    default settings (an MPC or the impedance baseline after a new tuning) than its name gives
    now.

    A record keeps the :attr:`~fbmpc_gym.evaluation.registry.ControllerSpec.model_digest` and
    :attr:`~fbmpc_gym.evaluation.registry.ControllerSpec.settings_digest` of its controller;
    records from before they were kept are taken as they are, with a warning per controller.

    :raises ValueError: naming the directory, the controller, a run and both digests.
    """
    undigested: dict[tuple[str, str], int] = {}
    for record in records:
        spec = specs.get(record.get("controller"))
        if spec is None:
            continue
        for field, what in _DIGESTS:
            ours, saved = getattr(spec, field), record.get(field)
            if ours is not None and saved is None:
                undigested[(spec.name, field)] = undigested.get((spec.name, field), 0) + 1
            if ours is None or saved is None or saved == ours:
                continue
            raise ValueError(
                f"out_dir {str(out_dir)!r} holds run {RunKey.from_record(record).stem} of "
                f"{spec.name} made with {what} ({field} {saved[:12]}…, now {ours[:12]}…): its "
                "saved runs would be reused; use another --out")
    for (name, field), count in undigested.items():
        warnings.warn(f"out_dir {str(out_dir)!r}: {count} saved run(s) of {name} carry no {field} "
                      "(saved before it was recorded) and are reused as they are; if its "
                      "defaults or model changed since, use another --out", stacklevel=2)


def _digests(spec: ControllerSpec) -> dict[str, str]:
    return {field: getattr(spec, field) for field, _ in _DIGESTS if getattr(spec, field) is not None}


# --------------------------------------------------------------------------- execution
EnvFactory = Callable[[ControllerSpec, bool, StudyConfig], Any]


def _default_env_factory(spec: ControllerSpec, pid: bool, config: StudyConfig) -> Any:
    return make_study_env(spec, pid, config.preset, config.env_id, contact=config.contact)


def _spec_for(resolved: Mapping[str, ControllerSpec], key: RunKey) -> ControllerSpec:
    """The controller of run ``key``, with the env argument ``robot=`` unless it is the iiwa
    (so that the iiwa's studies build the same env as before)."""
    spec = resolved[key.controller]
    if key.robot == DEFAULT_ROBOT:
        return spec
    return dataclasses.replace(spec, env_kwargs=(*spec.env_kwargs, ("robot", key.robot)))


# Per process: (spec, pid, preset, env_id, env_factory) -> (env, policy) or the exception.
_CACHE: dict[tuple, tuple[Any, Any] | BaseException] = {}


def _clear_cache() -> None:
    for entry in _CACHE.values():
        if isinstance(entry, tuple):
            try:
                entry[0].close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
    _CACHE.clear()


def _env_and_policy(spec: ControllerSpec, pid: bool, config: StudyConfig,
                    env_factory: EnvFactory) -> tuple[Any, Any]:
    key = (spec.name, spec.state_variant, repr(spec.env_kwargs), spec.factory, pid,
           config.preset, config.contact, config.env_id, env_factory)
    if key not in _CACHE:
        try:
            env = env_factory(spec, pid, config)
            try:
                policy = spec.build(env)
            except BaseException:
                env.close()
                raise
            _CACHE[key] = (env, policy)
        except Exception as exc:  # noqa: BLE001 - recorded for every run of this controller
            _CACHE[key] = exc
    entry = _CACHE[key]
    if isinstance(entry, BaseException):
        raise entry
    return entry


def _failed_record(key: RunKey, config: StudyConfig, reason: str,
                   spec: ControllerSpec) -> dict[str, Any]:
    return json_safe({**_digests(spec),
        **key.as_dict(), "status": "failed", "reason": reason, "seed": key.seed,
        "options": {"tilt_deg": key.tilt_deg}, "n_steps": 0, "final_time_s": 0.0,
        "wall_time_s": 0.0, "cpu_time_s": None, "involuntary_context_switches": None,
        "metrics": None, "policy_failure_count": None, "solver": None,
        "env_id": config.env_id, "study": config.fingerprint(),
    })


def _execute(key: RunKey, spec: ControllerSpec, config: StudyConfig,
             env_factory: EnvFactory) -> dict[str, Any]:
    """Run and save one run; returns its record. Never raises for the run's failures."""
    extra = {**key.as_dict(), "env_id": config.env_id, "study": config.fingerprint(), **_digests(spec)}
    try:
        env, policy = _env_and_policy(spec, key.pid, config, env_factory)
    except Exception as exc:  # noqa: BLE001
        record = _failed_record(key, config, f"controller construction failed: {type(exc).__name__}: {exc}",
                                spec)
        write_json(key.record_path(config.out_dir), record)
        return record
    try:
        result = run_episode(
            env, policy, seed=key.seed, options={"tilt_deg": key.tilt_deg},
            max_steps=config.max_steps,
            metrics_config=MetricsConfig(smoothing_window=config.smoothing_window),
        )
        path = result.save(Path(config.out_dir) / RUNS_DIR, key.stem, extra=extra)
        if config.run_figures:
            plots.save_run_figures(result, Path(config.out_dir) / "figures" / "runs", key.stem, key.label())
        return json.loads(path.read_text())
    except Exception as exc:  # noqa: BLE001 - a harness error must not abort the study
        record = _failed_record(key, config, f"harness error: {type(exc).__name__}: {exc}", spec)
        write_json(key.record_path(config.out_dir), record)
        return record


def _postfix(record: Mapping[str, Any]) -> str:
    key = RunKey.from_record(record)
    m = record.get("metrics")
    if record.get("status") == "ok" and m:
        return (f"{key.label()}: E_P {m['position_mae_mm']:.2f} mm, E_λ {m['force_mae_n']:.2f} N, "
                f"λmax {m['force_max_n']:.0f} N, t_break {m['break_pct']:.1f} %")
    return f"{key.label()}: FAILED {str(record.get('reason'))[:60]}"


@dataclasses.dataclass(frozen=True)
class StudyOutcome:
    """What :func:`run_study` did and produced."""

    table: StudyTable
    """The aggregate (Tables II-IV)."""
    records: tuple[dict[str, Any], ...]
    """The run records of the grid (saved earlier or now), in grid order."""
    n_new: int
    """Runs executed by this call."""
    n_skipped: int
    """Runs found saved and skipped."""
    n_failed: int
    """Runs of the grid left out of the aggregate, as the tables count them: status failed,
    or ok without metrics (:attr:`n_without_metrics` of them)."""
    wall_time_s: float
    """Wall-clock time of this call, s."""
    files: tuple[str, ...]
    """Files written at the end (tables, figures), paths."""
    backend_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """How the runs were executed: ``backend``; for Ray also ``cpus``, ``nodes`` (per node:
    ``address``, ``seconds`` of its warm-up, ``value`` with the ``compilations`` it ran) and
    ``tasks`` (``tasks``, ``lost``, ``wall_time_s`` of the runs)."""
    n_without_metrics: int = 0
    """Runs with status ok but no metrics (the episode ended before the circle phase, e.g. a
    short ``max_steps``), counted in :attr:`n_failed`."""


def run_study(
    config: StudyConfig,
    *,
    specs: Mapping[str, ControllerSpec] | None = None,
    env_factory: EnvFactory | None = None,
    progress: bool = True,
    title: str = "",
) -> StudyOutcome:
    """Run (or resume) a study, then write its tables and figures.

    Files in ``config.out_dir``: ``study.json`` (config), ``runs/<stem>.json|npz`` (one run
    each), ``runs.csv`` (one row per run), ``table.md|csv|json`` (Tables II-IV, with each
    controller's :attr:`~fbmpc_gym.evaluation.registry.ControllerSpec.sample_cost`),
    ``figures/*.png`` (bars by controller and PID, metrics against tilt, traces), and
    ``figures/runs/<stem>.png`` per run if ``config.run_figures``.

    :param config: the grid and how to run it.
    :param specs: controllers by name, taking precedence over the registry (e.g. a test's
        failing policy). Factories must be picklable when ``config.workers > 1``.
    :param env_factory: ``env_factory(spec, pid, config) -> env``; default
        :func:`make_study_env`. Must be picklable when ``config.workers > 1``.
    :param progress: show a tqdm progress bar on stderr (runs done, ETA, latest metrics).
    :param title: heading of the markdown table.
    :return: what was run and produced.
    :raises ValueError: if a controller is unknown, or ``out_dir`` holds runs of a study with
        another preset, episode length, smoothing or env id.
    """
    start = _time.perf_counter()
    specs = dict(specs or {})
    resolved = {name: specs[name] if name in specs else resolve_controller(name) for name in config.controllers}
    for name, spec in resolved.items():
        if spec.name != name:
            resolved[name] = dataclasses.replace(spec, name=name)
    env_factory = env_factory or _default_env_factory
    out = Path(config.out_dir)
    saved_records = load_records(out)
    # Checked before anything is written: a refused study leaves the directory as it was.
    check_same_study(out, config, saved_records)
    check_same_controllers(out, resolved, saved_records)
    check_compile_cache(resolved.values())
    (out / RUNS_DIR).mkdir(parents=True, exist_ok=True)
    write_json(out / STUDY_FILE, {**dataclasses.asdict(config), "title": title})

    saved = {RunKey.from_record(r).stem: r for r in saved_records}
    keys = config.keys()
    done: dict[str, dict[str, Any]] = {}
    pending: list[RunKey] = []
    for key in keys:
        record = saved.get(key.stem)
        if record is None or (config.retry_failed and record.get("status") != "ok"):
            pending.append(key)
            continue
        done[key.stem] = record
    n_skipped = len(done)

    bar = None
    if progress:
        from tqdm.auto import tqdm  # noqa: PLC0415

        bar = tqdm(total=len(keys), initial=n_skipped, unit="run", desc="study",
                   file=sys.stderr, dynamic_ncols=True, smoothing=0.1)

    def finished(record: dict[str, Any]) -> None:
        done[RunKey.from_record(record).stem] = record
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(_postfix(record), refresh=True)

    backend_info: dict[str, Any] = {"backend": config.backend}
    try:
        if pending and config.backend == "ray":
            backend_info.update(_run_ray(pending, resolved, config, env_factory, finished))
        elif pending and config.workers == 1:
            try:
                for key in pending:
                    finished(_execute(key, _spec_for(resolved, key), config, env_factory))
            finally:
                _clear_cache()
        elif pending:
            _run_pool(pending, resolved, config, env_factory, finished)
    finally:
        if bar is not None:
            bar.close()

    records = tuple(done[k.stem] for k in keys if k.stem in done)
    table = aggregate(sort_records(records, config.controllers, config.robots), title=title,
                      sample_costs={name: spec.sample_cost for name, spec in resolved.items()})
    wall = _time.perf_counter() - start
    n_failed = sum(1 for r in records if not has_metrics(r))
    n_without_metrics = sum(1 for r in records if r.get("status") == "ok" and not has_metrics(r))
    files = write_study_outputs(out, table, records, config.controllers, config.robots)
    write_json(out / "last_invocation.json", {
        "new_runs": len(pending), "skipped_runs": n_skipped, "failed_runs": n_failed,
        "without_metrics_runs": n_without_metrics,
        "wall_time_s": wall, "workers": config.workers, **backend_info,
    })
    return StudyOutcome(table, records, len(pending), n_skipped, n_failed, wall, tuple(files),
                        backend_info, n_without_metrics)


def _worker_init() -> None:
    # The rendering backend was chosen by `import fbmpc_gym` in the parent (inherited).
    # One BLAS thread per worker: the pool already uses the cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _run_pool(pending: list[RunKey], resolved: Mapping[str, ControllerSpec], config: StudyConfig,
              env_factory: EnvFactory, finished: Callable[[dict[str, Any]], None]) -> None:
    # Build each controller once here first, so that workers find its compiled code in the
    # disk cache instead of compiling it concurrently. Failures are left to the workers.
    for key in {(k.robot, k.controller): k for k in pending}.values():
        try:
            _env_and_policy(_spec_for(resolved, key), key.pid, config, env_factory)
        except Exception:  # noqa: BLE001
            pass
    _clear_cache()

    def lost(key: RunKey, reason: str) -> None:
        record = _failed_record(key, config, reason, _spec_for(resolved, key))
        write_json(key.record_path(config.out_dir), record)
        finished(record)

    backends.map_on_pool(
        _execute, pending, lambda key: (key, _spec_for(resolved, key), config, env_factory),
        lambda key, record: finished(record), lost, workers=config.workers,
        initializer=_worker_init, max_retries=1,
    )


WARM_UP_LOCK = ".fbmpc-warm-up.lock"
"""File in the compile cache directory that warm-ups hold while they build (so nodes that
share the cache directory, e.g. two nodes on one machine, build one after the other)."""


def _warm_up(builds: list[tuple[ControllerSpec, bool]], config: StudyConfig,
             env_factory: EnvFactory) -> dict[str, Any]:
    """Build every (controller, PID setting) once, under :data:`WARM_UP_LOCK`, so that the
    runs of this node load the compiled libraries from the disk cache instead of compiling
    them concurrently. Failures are left to the runs (which record them)."""
    errors = []
    with backends.exclusive_lock(default_cache_dir() / WARM_UP_LOCK):
        before = codegen.compilation_count()
        for spec, pid in builds:
            try:
                _env_and_policy(spec, pid, config, env_factory)
            except Exception as exc:  # noqa: BLE001
                errors.append(f"{spec.name} pid-{'on' if pid else 'off'}: {type(exc).__name__}: {exc}")
        compilations = codegen.compilation_count() - before
    _clear_cache()
    return {"compilations": compilations, "errors": errors}


def _saved_ok(key: RunKey, config: StudyConfig) -> dict[str, Any] | None:
    """The run's saved record if it is complete and ok for this study, else None (a worker
    can die after saving its run and before its result reaches the driver)."""
    try:
        record = json.loads(key.record_path(config.out_dir).read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(record, dict) and record.get("status") == "ok"
    return record if ok and record.get("study") == config.fingerprint() else None


def _run_ray(pending: list[RunKey], resolved: Mapping[str, ControllerSpec], config: StudyConfig,
             env_factory: EnvFactory, finished: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """Run ``pending`` as Ray tasks: check the store from every node, warm every node up,
    then one task per run; a run whose worker died ``max_retries + 1`` times is saved failed."""
    # Workers may start in another directory: they get the absolute path.
    config = dataclasses.replace(config, out_dir=str(Path(config.out_dir).resolve()))
    builds = list(dict.fromkeys((_spec_for(resolved, k), k.pid) for k in pending))

    def lost(key: RunKey, reason: str) -> None:
        record = _saved_ok(key, config)
        if record is None:
            record = _failed_record(key, config, reason, _spec_for(resolved, key))
            write_json(key.record_path(config.out_dir), record)
        finished(record)

    with backends.RaySession(config.address, num_cpus=config.workers) as session:
        session.check_store(Path(config.out_dir) / RUNS_DIR)
        nodes = session.on_each_node(_warm_up, builds, config, env_factory)
        tasks = session.map_unordered(
            _execute, pending, lambda key: (key, _spec_for(resolved, key), config, env_factory),
            lambda key, record: finished(record), lost, max_retries=config.max_retries,
        )
        return {"cpus": session.cpus(), "nodes": backends.summarise_nodes(nodes), "tasks": tasks}


def _csv_value(value: Any) -> Any:
    """A metric as a runs.csv cell: the per-push values joined by ";" (an empty entry for a
    push whose window the episode did not reach), anything else as it is."""
    if isinstance(value, (list, tuple)):
        return ";".join("" if v is None else f"{v:.6g}" for v in value)
    return value


def write_study_outputs(out_dir: str | os.PathLike, table: StudyTable,
                        records: Sequence[Mapping[str, Any]], controllers: Sequence[str],
                        robots: Sequence[str] = (DEFAULT_ROBOT,)) -> list[str]:
    """Write ``table.md|csv|json``, ``runs.csv`` and the study figures; return their paths."""
    out = Path(out_dir)
    files = write_table_files(out, "table", table)
    runs_csv = out / "runs.csv"
    with open(runs_csv, "w", newline="") as handle:
        metric_names = (*METRIC_NAMES, *BEHAVIOUR_METRIC_NAMES, *EVENT_METRIC_NAMES)
        fields = [*RECORD_KEYS, "env_id", "status", "reason", *metric_names,
                  "n_steps", "wall_time_s", "cpu_time_s", "involuntary_context_switches",
                  "policy_failure_count"]
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for r in sort_records(records, controllers, robots):
            row = {k: r.get(k) for k in fields}
            if r.get("status") == "ok" and not has_metrics(r):
                row["reason"] = NO_METRICS_REASON
            row["robot"] = record_robot(r)
            row["env_id"] = record_env_id(r)
            row.update({k: _csv_value((r.get("metrics") or {}).get(k)) for k in metric_names})
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    files.append(str(runs_csv))
    robots_seen = list(dict.fromkeys(record_robot(r) for r in records))
    if robots_seen and robots_seen != [DEFAULT_ROBOT]:
        # the figures group by controller: one "robot/controller" each across robots
        ordered = [r for r in robots if r in robots_seen] + [
            r for r in robots_seen if r not in robots]
        records = [{**r, "controller": f"{record_robot(r)}/{r['controller']}",
                    "stem": RunKey.from_record(r).stem} for r in records]
        controllers = [f"{robot}/{c}" for robot in ordered for c in controllers]
    files += [str(p) for p in plots.save_study_figures(out, records, controllers)]
    return files


