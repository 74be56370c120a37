"""The paper's hardware experiments (Section VII) and its discussion (Section VIII) in
simulation: named experiments as plain data, run through the study machinery.

An :class:`Experiment` is data: a task (fields of
:class:`~fbmpc_gym.envs.task.PolishingTask`), a plant (env keyword arguments: plant
parameters, ``contact_stiffness``, ``disturbances`` as push dicts), controllers, a grid (PID
settings, tilts, seeds and the *variants*: a parameter sweep over agent, plant or task
options), the metrics its table shows, the paper's hardware values and a reduced ``quick``
grid. :data:`EXPERIMENTS` holds the eight of the paper; :func:`load_experiment` reads a user's
from a YAML or JSON file of the same fields.

:func:`run_experiment` expands the grid into one study (:func:`~fbmpc_gym.evaluation.studies.run_study`):
each (controller, variant) becomes a configured controller ``"<controller>@<variant>"``
(:meth:`~fbmpc_gym.evaluation.registry.ControllerSpec.configured`), so the runs are parallel,
resumable, shown on a progress bar and saved (failed ones with their reason) like any study's.
Then :mod:`fbmpc_gym.evaluation.experiment_tables` computes the experiment's metrics from the
saved series and writes its table and figures.

Variant parameters are named ``"agent.<name>"`` (a keyword argument of the controller, e.g.
the MPC's ``horizon`` and ``node_dt`` in s, the force-feedback MPC's model
``contact_stiffness`` in N/m), ``"plant.<name>"`` (an env keyword argument, e.g. the plant's
``contact_stiffness`` or ``torque_ripple_amplitude``) or ``"task.<name>"`` (a task field).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import itertools
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from fbmpc_gym import ENV_ID
from fbmpc_gym.envs.polishing_env import CONTROL_DT, MAX_TILT_DEG, PolishingEnv
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.evaluation import experiment_tables
from fbmpc_gym.evaluation.experiment_tables import EXPERIMENT_METRICS
from fbmpc_gym.evaluation.registry import (
    MPC_CONTROLLERS, ControllerSpec, check_compile_cache, resolve_controller,
)
from fbmpc_gym.evaluation.episodes import EpisodeResult
from fbmpc_gym.evaluation.store import RunKey, write_json
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fbmpc_gym.validation import check_tilt

__all__ = [
    "Variant",
    "Grid",
    "Experiment",
    "EXPERIMENTS",
    "ExperimentOutcome",
    "check_variants",
    "experiment_from_dict",
    "load_experiment",
    "missing_features",
    "require_features",
    "resolve_experiment",
    "run_experiment",
    "sweep",
]

LAYOUTS: tuple[str, ...] = ("controllers", "circles", "pushes", "sweep", "heatmap", "effects")
"""Table layouts (:mod:`~fbmpc_gym.evaluation.experiment_tables`): per controller over the
evaluated window; per circle (the paper's Table V); in and out of the pushes; against a
swept parameter; a two-parameter heat map; degradation per variant against the first."""
_PARAMETER_GROUPS = ("agent", "plant", "task")


def _params(value: Any, name: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"{name} must be a mapping of option names to values, got {value!r}")
    return dict(value)


def _short(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One point of an experiment's sweep: options on top of the experiment's own."""

    label: str = ""
    """Name in tables and controller names (``"force@<label>"``); "" = the nominal setup."""
    agent: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Keyword arguments of the controllers (e.g. ``horizon``, ``node_dt`` s)."""
    plant: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Env keyword arguments (plant parameters, ``contact_stiffness`` N/m, ...)."""
    task: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Task fields (e.g. ``circle_angular_speed`` rad/s)."""

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or any(c in self.label for c in "@/\\"):
            raise ValueError(f"variant label must be a str without '@', '/' or '\\', got {self.label!r}")
        for group in _PARAMETER_GROUPS:
            object.__setattr__(self, group, _params(getattr(self, group), f"variant {group}"))

    def value(self, axis: str) -> Any:
        """The value of ``axis`` (``"agent.horizon"``), None if the variant does not set it."""
        group, _, name = axis.partition(".")
        return getattr(self, group, {}).get(name)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"label": self.label, **{g: dict(getattr(self, g)) for g in _PARAMETER_GROUPS}}


def _split_axis(axis: str) -> tuple[str, str]:
    group, dot, name = axis.partition(".")
    if not dot or group not in _PARAMETER_GROUPS or not name:
        raise ValueError(
            f"sweep axis must be 'agent.<option>', 'plant.<option>' or 'task.<field>', got {axis!r}"
        )
    return group, name


def sweep(axes: Mapping[str, Sequence[Any]]) -> tuple[Variant, ...]:
    """The variants of the Cartesian product of ``axes`` (``{"agent.horizon": [1, 5]}``),
    labelled ``"horizon=1,node_dt=0.003"`` (option names without their group).

    :raises ValueError: on a malformed axis name or an empty list of values.
    """
    names = list(axes)
    for axis in names:
        _split_axis(axis)
        if isinstance(axes[axis], (str, bytes)) or not len(axes[axis]):
            raise ValueError(f"sweep axis {axis!r} must list at least one value, got {axes[axis]!r}")
    variants = []
    for values in itertools.product(*(axes[a] for a in names)):
        groups: dict[str, dict[str, Any]] = {g: {} for g in _PARAMETER_GROUPS}
        for axis, value in zip(names, values):
            group, name = _split_axis(axis)
            groups[group][name] = value
        label = ",".join(f"{_split_axis(a)[1]}={_short(v)}" for a, v in zip(names, values))
        variants.append(Variant(label, **groups))
    return tuple(variants)


@dataclasses.dataclass(frozen=True)
class Grid:
    """The runs of an experiment: controllers × variants × PID settings × tilts × seeds."""

    pid: tuple[bool, ...] = (True,)
    """Low-level torque PID settings (the hardware ran with the KUKA's torque control: on)."""
    tilts: tuple[float, ...] = (0.0,)
    """Table tilts, deg, unknown to the controllers, each within ±``MAX_TILT_DEG``."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Reset seeds (one actuation-bias draw each), ints >= 0."""
    variants: tuple[Variant, ...] = (Variant(),)
    """The sweep; one nominal variant when the experiment sweeps nothing."""
    controllers: tuple[str, ...] | None = None
    """Controllers of this grid; None = the experiment's."""
    circles: float | None = None
    """Episode length as circles after ``circle_start`` (duration = circle_start + circles ·
    2π/ω, s); None = the task's duration."""
    max_steps: int | None = None
    """Cut every episode after this many 2 ms steps (a quick grid on the env's default
    task); None = the whole task."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "pid", tuple(bool(p) for p in self.pid))
        object.__setattr__(self, "tilts", tuple(check_tilt("tilts", float(t), MAX_TILT_DEG) for t in self.tilts))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        variants = tuple(v if isinstance(v, Variant) else Variant(**v) for v in self.variants)
        if not variants:
            raise ValueError("variants must hold at least one variant (Variant() = nominal)")
        labels = [v.label for v in variants]
        if len(set(labels)) != len(labels):
            raise ValueError(f"variant labels must not repeat, got {labels}")
        object.__setattr__(self, "variants", variants)
        if self.controllers is not None:
            object.__setattr__(self, "controllers", tuple(self.controllers))
        if self.circles is not None and not (isinstance(self.circles, (int, float)) and self.circles > 0):
            raise ValueError(f"circles must be a number > 0 or None, got {self.circles!r}")
        if self.max_steps is not None and not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be an int >= 1 or None, got {self.max_steps!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        out = dataclasses.asdict(self)
        out["variants"] = [v.to_dict() for v in self.variants]
        return out


def _grid(value: Any, name: str) -> Grid:
    if isinstance(value, Grid):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a mapping of grid fields, got {value!r}")
    fields = {f.name for f in dataclasses.fields(Grid)} | {"sweep"}
    unknown = sorted(set(value) - fields)
    if unknown:
        raise ValueError(f"{name}: unknown fields {unknown}; allowed: {sorted(fields)}")
    data = dict(value)
    variants: list[Variant] = [v if isinstance(v, Variant) else Variant(**v) for v in data.pop("variants", ())]
    if "sweep" in data:
        variants += list(sweep(data.pop("sweep")))
    if variants:
        data["variants"] = tuple(variants)
    for key in ("pid", "tilts", "seeds", "controllers"):
        if key in data and data[key] is not None:
            if isinstance(data[key], (str, bytes)) or not isinstance(data[key], Iterable):
                raise ValueError(f"{name}.{key} must be a list, got {data[key]!r}")
            data[key] = tuple(data[key])
    return Grid(**data)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One experiment as data (units: s, m, N, rad/s, deg)."""

    name: str
    """Name on the command line (``fbmpc experiment NAME``) and of the output directory."""
    paper_ref: str
    """Where the paper reports it (e.g. ``"Exp. 2, Table V, Fig. 6"``)."""
    description: str = ""
    """What is run, one or two sentences."""
    task: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Fields of :class:`PolishingTask` (default: the simulation study's task)."""
    plant: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Env keyword arguments of every run; ``disturbances`` is a list of push dicts (``body``,
    ``start`` s, ``duration`` s, ``force`` N world, ``torque`` N·m)."""
    controllers: tuple[str, ...] = MPC_CONTROLLERS
    """Registry names of the controllers (default the MPC formulations)."""
    grid: Grid = Grid()
    """The full grid."""
    metrics: tuple[str, ...] = ("force_mae_n", "position_mae_mm")
    """Metrics of the table: :data:`~fbmpc_gym.evaluation.experiment_tables.EXPERIMENT_METRICS` keys."""
    layout: str = "controllers"
    """Table layout, one of :data:`LAYOUTS`."""
    hardware_values: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    """The paper's hardware results: controller -> metric -> [mean, std or None]."""
    hardware_note: str = ""
    """Where the hardware values come from, or why a column is empty."""
    quick: Grid | None = None
    """The reduced grid of ``--quick`` (under a minute); None = no quick run."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or any(c in self.name for c in "/\\ "):
            raise ValueError(f"name must be a non-empty str without spaces or slashes, got {self.name!r}")
        for group in ("task", "plant"):
            object.__setattr__(self, group, _params(getattr(self, group), group))
        if isinstance(self.controllers, str) or not self.controllers:
            raise ValueError(f"controllers must be a non-empty list of names, got {self.controllers!r}")
        object.__setattr__(self, "controllers", tuple(self.controllers))
        object.__setattr__(self, "grid", _grid(self.grid, "grid"))
        if self.quick is not None:
            object.__setattr__(self, "quick", _grid(self.quick, "quick"))
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        object.__setattr__(self, "metrics", tuple(self.metrics))
        unknown = [m for m in self.metrics if m not in EXPERIMENT_METRICS]
        if not self.metrics or unknown:
            raise ValueError(f"metrics must be names of {sorted(EXPERIMENT_METRICS)}, got unknown {unknown}")
        hardware: dict[str, dict[str, tuple[float, float | None]]] = {}
        for controller, values in _params(self.hardware_values, "hardware_values").items():
            hardware[controller] = {}
            for metric, value in _params(values, f"hardware_values[{controller!r}]").items():
                pair = tuple(value) if isinstance(value, (list, tuple)) else (value, None)
                if len(pair) != 2 or not isinstance(pair[0], (int, float)):
                    raise ValueError(f"hardware_values[{controller!r}][{metric!r}] must be a number "
                                     f"or [mean, std], got {value!r}")
                hardware[controller][metric] = (float(pair[0]), None if pair[1] is None else float(pair[1]))
        object.__setattr__(self, "hardware_values", hardware)
        if self.layout == "heatmap" and len(self.axes(self.grid)) != 2:
            raise ValueError(f"the heatmap layout needs a sweep over two axes, got {self.axes(self.grid)}")

    def grid_for(self, quick: bool) -> Grid:
        """The quick or the full grid.

        :raises ValueError: if ``quick`` and the experiment has no quick grid.
        """
        if not quick:
            return self.grid
        if self.quick is None:
            raise ValueError(f"--quick: experiment {self.name!r} defines no quick grid")
        return self.quick

    def controllers_of(self, grid: Grid) -> tuple[str, ...]:
        """The controllers ``grid`` runs."""
        return grid.controllers or self.controllers

    @staticmethod
    def axes(grid: Grid) -> list[str]:
        """The parameters the variants of ``grid`` set (``"agent.horizon"``), in order."""
        axes: dict[str, None] = {}
        for v in grid.variants:
            for group in _PARAMETER_GROUPS:
                for name in getattr(v, group):
                    axes[f"{group}.{name}"] = None
        return list(axes)

    def task_fields(self, variant: Variant, grid: Grid) -> dict[str, Any]:
        """The task fields of one variant's runs (experiment, variant, then the grid's length)."""
        fields = {**self.task, **variant.task}
        if grid.circles is not None:
            base = dataclasses.replace(_default_task(), **{k: v for k, v in fields.items()
                                                           if k in ("circle_start", "circle_angular_speed")})
            fields["duration"] = base.circle_start + grid.circles * 2.0 * math.pi / base.circle_angular_speed
        return fields

    def env_kwargs(self, variant: Variant, grid: Grid) -> dict[str, Any]:
        """The env keyword arguments of one variant's runs: the plant, the task (only when set,
        so that an experiment on the default task runs on any env) and, for a task longer or
        shorter than the default, ``max_episode_steps``."""
        kwargs = {**self.plant, **variant.plant}
        if "disturbances" in kwargs:
            kwargs["disturbances"] = _pushes(kwargs["disturbances"])
        task = self.task_fields(variant, grid)
        if task:
            kwargs["task"] = dict(task)
            duration = float(task.get("duration", _default_task().duration))
            kwargs["max_episode_steps"] = int(math.ceil(duration / CONTROL_DT - 1e-9))
        return kwargs

    def push_windows(self, variant: Variant) -> list[tuple[float, float]]:
        """The [start, end) times (s) of the pushes of one variant's runs."""
        pushes = {**self.plant, **variant.plant}.get("disturbances") or ()
        windows = []
        for p in pushes:
            get = p.get if isinstance(p, Mapping) else functools.partial(getattr, p)
            windows.append((float(get("start")), float(get("start")) + float(get("duration"))))
        return windows

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (what :func:`experiment_from_dict` reads back)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["grid"] = self.grid.to_dict()
        out["quick"] = None if self.quick is None else self.quick.to_dict()
        out["controllers"] = list(self.controllers)
        out["metrics"] = list(self.metrics)
        out["hardware_values"] = {c: {m: list(v) for m, v in d.items()} for c, d in self.hardware_values.items()}
        return json.loads(json.dumps(out))


@functools.lru_cache(maxsize=1)
def _default_task() -> PolishingTask:
    return PolishingTask()


def _pushes(value: Any) -> tuple[Any, ...]:
    """Push dicts (or Push objects) as the env's ``Push`` objects."""
    try:
        from fbmpc_gym.envs.disturbances import Push  # noqa: PLC0415 - the env side may lack it
    except ImportError as exc:
        raise ValueError(f"plant.disturbances needs fbmpc_gym.envs.disturbances.Push, which this "
                         f"install lacks ({exc})") from None
    if isinstance(value, Mapping) or isinstance(value, (str, bytes)):
        raise ValueError(f"plant.disturbances must be a list of pushes, got {value!r}")
    return tuple(p if isinstance(p, Push) else Push(**{k: tuple(v) if isinstance(v, list) else v
                                                       for k, v in p.items()}) for p in value)


def missing_features(experiment: Experiment, quick: bool = False) -> list[str]:
    """What ``experiment`` (its quick or full grid) needs from the env that this install
    lacks (empty: it can run):
    task fields :class:`PolishingTask` does not have, the env's ``task=`` argument, plant
    parameters the env does not take, and the disturbances module."""
    from fbmpc_gym.envs.plant_config import plant_parameters  # noqa: PLC0415

    task_names = {f.name for f in dataclasses.fields(PolishingTask)}
    env_names = set(inspect.signature(PolishingEnv.__init__).parameters) - {"self", "plant_parameters"}
    env_names |= {p.name for p in plant_parameters()}
    missing: list[str] = []
    grid = experiment.grid_for(quick)
    variants = grid.variants
    tasks = {k for v in variants for k in v.task} | set(experiment.task)
    if (tasks or grid.circles) and "task" not in env_names:
        missing.append("the env's task= argument")
    missing += [f"PolishingTask.{k}" for k in sorted(tasks - task_names)]
    plants = {k for v in variants for k in v.plant} | set(experiment.plant)
    for name in sorted(plants):
        if name not in env_names:
            missing.append(f"the env's {name}= argument")
    if "disturbances" in plants:
        try:
            import fbmpc_gym.envs.disturbances  # noqa: F401, PLC0415
        except ImportError:
            missing.append("fbmpc_gym.envs.disturbances")
    return missing


def require_features(experiment: Experiment, quick: bool = False) -> None:
    """Check that this install can run ``experiment`` (see :func:`missing_features`).

    :raises ValueError: naming what is missing.
    """
    missing = missing_features(experiment, quick)
    if missing:
        raise ValueError(f"experiment {experiment.name!r} needs {', '.join(missing)}, which this "
                         "install of fbmpc_gym lacks")


# --------------------------------------------------------------------------- loading
def experiment_from_dict(data: Mapping[str, Any]) -> Experiment:
    """An :class:`Experiment` from plain data (a parsed YAML/JSON file): the fields of
    :class:`Experiment`; ``grid`` and ``quick`` take the fields of :class:`Grid` plus
    ``sweep`` (a mapping of axis -> values, expanded by :func:`sweep`).

    :raises ValueError: naming an unknown or malformed field.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"an experiment must be a mapping of its fields, got {type(data).__name__}")
    fields = {f.name for f in dataclasses.fields(Experiment)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ValueError(f"experiment: unknown fields {unknown}; allowed: {sorted(fields)}")
    missing = [k for k in ("name", "paper_ref") if k not in data]
    if missing:
        raise ValueError(f"experiment: missing required fields {missing}")
    try:
        return Experiment(**dict(data))
    except TypeError as exc:
        raise ValueError(f"experiment {data.get('name')!r}: {exc}") from None


def load_experiment(path: str | os.PathLike) -> Experiment:
    """Read an experiment from a ``.yaml``/``.yml`` (needs pyyaml) or ``.json`` file.

    :raises ValueError: if the file cannot be parsed or holds a malformed experiment.
    :raises OSError: if it cannot be read.
    """
    path = Path(path)
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml  # noqa: PLC0415
        except ImportError:
            raise ImportError("reading a YAML experiment needs pyyaml (pip install 'fbmpc-gym[rl]'), "
                              "or write it as .json") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML ({exc})") from None
    elif path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
    else:
        raise ValueError(f"{path}: an experiment file must end in .yaml, .yml or .json")
    return experiment_from_dict(data)


def resolve_experiment(name_or_path: str) -> Experiment:
    """A built-in experiment by name, or a user's from a file path.

    :raises ValueError: naming the built-in experiments if ``name_or_path`` is neither.
    """
    if name_or_path in EXPERIMENTS:
        return EXPERIMENTS[name_or_path]
    if Path(name_or_path).suffix.lower() in (".yaml", ".yml", ".json"):
        if not Path(name_or_path).is_file():
            raise ValueError(f"NAME: no experiment file {name_or_path!r}")
        return load_experiment(name_or_path)
    raise ValueError(f"NAME: unknown experiment {name_or_path!r}; built in: {', '.join(EXPERIMENTS)} "
                     "(or a .yaml/.json file)")


# --------------------------------------------------------------------------- running
def controller_name(controller: str, variant: Variant) -> str:
    """The study's name of a (controller, variant) pair: ``"force@horizon=1"`` or ``"force"``."""
    return f"{controller}@{variant.label}" if variant.label else controller


def study_specs(experiment: Experiment, grid: Grid) -> dict[str, tuple[ControllerSpec, str, Variant]]:
    """The configured controllers of ``grid``: study name -> (spec, controller, variant).

    :raises ValueError: if a controller is unknown or a variant's agent option does not apply.
    """
    out = {}
    for variant in grid.variants:
        for controller in experiment.controllers_of(grid):
            name = controller_name(controller, variant)
            spec = resolve_controller(controller).configured(
                name, env_kwargs=experiment.env_kwargs(variant, grid), agent_kwargs=variant.agent)
            out[name] = (spec, controller, variant)
    return out


def check_variants(experiment: Experiment, grid: Grid) -> None:
    """Build, and close, the env of every variant of ``grid`` once, so that a bad plant or task
    value (``plant.contact_stiffness: -5``, ``"abc"``, ``task.circle_radius: .nan``) is one
    error before any run, not a study of failed runs.

    :raises ValueError: naming the experiment, the variant and the env's message.
    """
    import gymnasium as gym  # noqa: PLC0415

    from fbmpc_gym import ENV_ID  # noqa: PLC0415

    for variant in grid.variants:
        try:
            gym.make(ENV_ID, **experiment.env_kwargs(variant, grid)).close()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"experiment {experiment.name!r}, variant "
                             f"{variant.label or '(nominal)'!r}: {exc}") from None


@dataclasses.dataclass(frozen=True)
class ExperimentOutcome:
    """What :func:`run_experiment` did and wrote."""

    experiment: Experiment
    """The experiment run."""
    quick: bool
    """Whether the quick grid ran."""
    out_dir: str
    """Its directory."""
    study: Any
    """The :class:`~fbmpc_gym.evaluation.studies.StudyOutcome` of its runs."""
    table: Any
    """The :class:`~fbmpc_gym.evaluation.experiment_tables.ExperimentTable`."""
    files: tuple[str, ...]
    """The experiment's files (table, figures), paths."""
    wall_time_s: float
    """Wall time of the call, s."""


def run_experiment(experiment: Experiment, out_dir: str | os.PathLike, *, quick: bool = False,
                   workers: int = 1, progress: bool = True, retry_failed: bool = False,
                   backend: str = "pool", address: str | None = None,
                   max_retries: int = 2, env_id: str = ENV_ID) -> ExperimentOutcome:
    """Run (or resume) ``experiment`` in ``out_dir``, then write its table and figures.

    Files: the study's (``runs/``, ``runs.csv``, ``table.*`` in the simulation study's
    layout, ``figures/``), ``experiment_definition.json`` (the definition, checked on resume),
    ``experiment.md|csv|json`` (the experiment's table, ours beside the hardware values) and
    ``figures/experiment_*.png``.

    :param quick: run the reduced grid.
    :param workers: processes (1 = in this process), or the local Ray runtime's CPUs.
    :param backend: ``"pool"`` or ``"ray"``; ``address``, ``max_retries`` and ``env_id``
        (the env the runs use, default the latest version's) as in
        :class:`~fbmpc_gym.evaluation.studies.StudyConfig`.
    :raises ValueError: if the env lacks what the experiment needs (naming it), a controller
        or option is unknown, a variant's plant or task value is refused by the env
        (:func:`check_variants`), or ``out_dir`` holds another definition of the experiment.
    """
    import time  # noqa: PLC0415

    start = time.perf_counter()
    require_features(experiment, quick)
    grid = experiment.grid_for(quick)
    check_variants(experiment, grid)
    specs = study_specs(experiment, grid)
    check_compile_cache(spec for spec, _, _ in specs.values())
    out = Path(out_dir)
    # checked before anything is written in out_dir
    config = StudyConfig(
        out_dir=str(out), controllers=tuple(specs), pid=grid.pid, tilts=grid.tilts, seeds=grid.seeds,
        workers=workers, max_steps=grid.max_steps, retry_failed=retry_failed,
        backend=backend, address=address, max_retries=max_retries, env_id=env_id,
    )
    definition = {"experiment": experiment.to_dict(), "quick": quick}
    saved = out / "experiment_definition.json"
    if saved.exists():
        previous = json.loads(saved.read_text())
        if previous != json.loads(json.dumps(definition)):
            raise ValueError(f"--out {str(out)!r} holds runs of another definition of experiment "
                             f"{previous.get('experiment', {}).get('name')!r} (or of its other grid): "
                             "use another --out")
    write_json(saved, definition)
    title = (f"fbmpc experiment {experiment.name}{' --quick' if quick else ''} "
             f"({experiment.paper_ref}, {env_id})")
    study = run_study(config, specs={n: s for n, (s, _, _) in specs.items()}, progress=progress,
                      title=title)
    runs = {name: (controller, variant) for name, (_, controller, variant) in specs.items()}
    # a variant keeps its controller's sample cost (ControllerSpec.configured)
    costs = {controller: spec.sample_cost for spec, controller, _ in specs.values()}
    table = experiment_tables.build_table(experiment, grid, runs, study.records, out, title=title,
                                          sample_costs=costs)
    traces = []
    if experiment.layout in ("controllers", "circles", "pushes"):
        for name, (controller, variant) in runs.items():
            ok = sorted((r for r in study.records if r["controller"] == name and r.get("status") == "ok"),
                        key=lambda r: (not r["pid"], abs(float(r["tilt_deg"])), int(r["seed"])))
            path = RunKey.from_record(ok[0]).record_path(out) if ok else None
            if path is not None and path.with_suffix(".npz").exists():
                traces.append((name, EpisodeResult.load(path)))
    files = experiment_tables.write_outputs(table, out, traces,
                                            experiment.push_windows(grid.variants[0]))
    return ExperimentOutcome(experiment, quick, str(out), study, table, tuple(files),
                             time.perf_counter() - start)


# --------------------------------------------------------------------------- the paper's eight
_MPCS = MPC_CONTROLLERS
_ALL = (*_MPCS, "impedance")
# The quick grids cut the env's default task after its first circle (3 rad/s: 2.09 s after
# t = 3 s), so they need no task support from the env.
_ONE_SLOW_CIRCLE_STEPS = int(math.ceil((_default_task().circle_start + 2.0 * math.pi
                                        / _default_task().circle_angular_speed) / CONTROL_DT)) + 1
# Arm pushes of Exp. 3.3: on the elbow link, above the F/T sensor, so the sensor does not
# read them as contact force; 0.5 s each, sideways and along the circle's axis.
_ARM_PUSHES = (
    {"body": "iiwa_link_4", "start": 4.5, "duration": 0.5, "force": [0.0, 40.0, 0.0]},
    {"body": "iiwa_link_4", "start": 7.0, "duration": 0.5, "force": [0.0, -40.0, 0.0]},
    {"body": "iiwa_link_4", "start": 9.5, "duration": 0.5, "force": [40.0, 0.0, 0.0]},
)
# The paper's hardware results (KUKA iiwa, Section VII): MAE over one circle, mean ± std over
# 10 circles, classical / torque-feedback / force-feedback.
_TABLE_V = {"classical": {"force_mae_n": (9.31, 0.79), "position_mae_mm": (6.48, 0.21)},
            "torque": {"force_mae_n": (4.28, 0.63), "position_mae_mm": (3.23, 0.12)},
            "force": {"force_mae_n": (1.70, 0.15), "position_mae_mm": (3.10, 0.11)}}
_TABLE_VI = {"classical": {"force_mae_n": (9.49, 1.59), "position_mae_mm": (7.04, 0.43)},
             "torque": {"force_mae_n": (9.67, 0.61), "position_mae_mm": (3.37, 0.28)},
             "force": {"force_mae_n": (2.12, 0.37), "position_mae_mm": (3.34, 0.11)}}
_TABLE_VII = {"classical": {"force_mae_n": (9.00, 1.61), "position_mae_mm": (10.85, 0.12)},
              "torque": {"force_mae_n": (11.40, 1.45), "position_mae_mm": (5.41, 0.12)},
              "force": {"force_mae_n": (1.84, 0.32), "position_mae_mm": (5.29, 0.03)}}
_TABLE_NOTE = ("hardware: the paper's Table {} (MAE over one circle, mean ± std over 10 circles, "
               "one KUKA iiwa run per controller)")
_HORIZON_T = 0.015
_HORIZON_DTS = (0.003, 0.005, 0.010, 0.015)


def _horizon_nodes(node_dt: float) -> int:
    """N with N·Δt closest to the 15 ms horizon (Python rounds 1.5 to 2: 20 ms at 10 ms)."""
    return max(1, round(_HORIZON_T / node_dt))


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment(
        name="force-tracking", paper_ref="Exp. 1, Fig. 4",
        description="Hold still in contact (no circle) and track a square-wave force reference "
                    "(50 ± 10 N, 2 s period) from t = 3 s to 10 s.",
        task={"hold_still": True, "force_profile": "square", "force_amplitude": 10.0, "force_period": 2.0},
        controllers=_ALL, metrics=("force_mae_n", "force_max_n", "position_mae_mm"),
        hardware_values={"classical": {"force_mae_n": 2.76}, "torque": {"force_mae_n": 2.70},
                         "force": {"force_mae_n": 2.16}},
        hardware_note="hardware: the paper's Exp. 1 force MAE (one run per controller, no std)",
        quick=Grid(seeds=(0,), controllers=_MPCS, max_steps=_ONE_SLOW_CIRCLE_STEPS),
    ),
    Experiment(
        name="slow-circle", paper_ref="Exp. 2, Table V, Fig. 6",
        description="Circles at 3 rad/s on the untilted table; force and position MAE over one "
                    "circle, mean ± std over the 10 circles of each run.",
        controllers=(*_ALL, "ppo:pretrained"), layout="circles",
        grid=Grid(seeds=(0, 1, 2), circles=10), metrics=("force_mae_n", "position_mae_mm"),
        hardware_values=_TABLE_V, hardware_note=_TABLE_NOTE.format("V"),
        quick=Grid(seeds=(0,), controllers=_MPCS, max_steps=_ONE_SLOW_CIRCLE_STEPS),
    ),
    Experiment(
        name="slow-circle-tilt", paper_ref="Exp. 3.1, Table VI, Fig. 7",
        description="Circles at 3 rad/s on a table tilted by ±4° that the controllers do not "
                    "know; per-circle MAE as in Table V.",
        controllers=_ALL, layout="circles",
        grid=Grid(tilts=(4.0, -4.0), seeds=(0, 1, 2), circles=10),
        metrics=("force_mae_n", "position_mae_mm"), hardware_values=_TABLE_VI, hardware_note=_TABLE_NOTE.format("VI"),
        quick=Grid(tilts=(4.0,), seeds=(0,), controllers=_MPCS, max_steps=_ONE_SLOW_CIRCLE_STEPS),
    ),
    Experiment(
        name="fast-circle-tilt", paper_ref="Exp. 3.2, Table VII, Fig. 8",
        description="Circles at 6 rad/s on a table tilted by ±4° unknown to the controllers.",
        task={"circle_angular_speed": 6.0}, controllers=_ALL, layout="circles",
        grid=Grid(tilts=(4.0, -4.0), seeds=(0, 1, 2), circles=10),
        metrics=("force_mae_n", "position_mae_mm"), hardware_values=_TABLE_VII, hardware_note=_TABLE_NOTE.format("VII"),
        quick=Grid(tilts=(4.0,), seeds=(0,), controllers=_MPCS, circles=1),
    ),
    Experiment(
        name="fast-circle-pushes", paper_ref="Exp. 3.3, Fig. 9",
        description="Circles at 6 rad/s on the untilted table while the elbow (iiwa_link_4, "
                    "above the F/T sensor) is pushed with 40 N for 0.5 s at t = 4.5, 7 and 9.5 s.",
        task={"circle_angular_speed": 6.0}, plant={"disturbances": list(_ARM_PUSHES)},
        controllers=_ALL, layout="pushes", grid=Grid(seeds=(0, 1, 2)),
        metrics=("force_mae_n", "position_mae_mm", "force_max_n"),
        hardware_note="the paper shows Exp. 3.3 as traces only (Fig. 9): no hardware numbers",
        quick=Grid(seeds=(0,), controllers=_MPCS, max_steps=2750),
    ),
    Experiment(
        name="horizon", paper_ref="Sec. VIII-A2",
        description="Horizon N ∈ {1, 2, 5, 10, 20} at Δt = 3 ms, and Δt ∈ {3, 5, 10, 15} ms at "
                    "N·Δt ≈ 15 ms (N = 5, 3, 2, 1), for each MPC on the simulation study's task.",
        controllers=_MPCS, layout="sweep",
        grid=Grid(seeds=(0, 1, 2), variants=(
            *sweep({"agent.horizon": [1, 2, 5, 10, 20], "agent.node_dt": [0.003]}),
            *(Variant(f"horizon={_horizon_nodes(dt)},node_dt={dt:g}",
                      agent={"horizon": _horizon_nodes(dt), "node_dt": dt}) for dt in _HORIZON_DTS[1:]),
        )),
        metrics=("force_mae_n", "position_mae_mm", "solve_time_ms", "stable_pct"),
        hardware_note="the paper reports no numbers, only that N = 1 destabilises the force-feedback MPC",
        quick=Grid(seeds=(0,), controllers=("force",), max_steps=2000,
                   variants=sweep({"agent.horizon": [1, 5], "agent.node_dt": [0.003]})),
    ),
    Experiment(
        name="stiffness", paper_ref="Sec. V, VII-A3",
        description="The force-feedback MPC's model K ∈ {1e2, 3e2, 1e3, 3e3, 1e4} N/m against "
                    "the plant's K ∈ {3e3, 1e4, 1.4e4} N/m (the stiffest the viscoelastic tip simulates: 1.46e4 on v1, 1.59e4 on v0), on the simulation study's task.",
        controllers=("force",), layout="heatmap",
        grid=Grid(seeds=(0, 1), variants=sweep({
            "agent.contact_stiffness": [1e2, 3e2, 1e3, 3e3, 1e4],
            "plant.contact_stiffness": [3e3, 1e4, 1.4e4]})),
        metrics=("force_mae_n", "position_mae_mm", "stable_pct"),
        hardware_note="the paper reports no numbers, only that under-estimating K is safe",
        quick=Grid(seeds=(0,), max_steps=2000, variants=sweep({
            "agent.contact_stiffness": [3e2, 1e3], "plant.contact_stiffness": [3e3, 1e4]})),
    ),
    Experiment(
        name="hardware-effects", paper_ref="Sec. VIII-C",
        description="Each hardware effect alone, then all together, on the simulation study's "
                    "task: gear torque ripple (2 N·m), a joint-torque sensor 10 % high with a "
                    "1 N·m bias, a 30 Hz Butterworth on the F/T sensor, and a stiffness ×10 "
                    "beyond 6 mm of penetration.",
        controllers=_ALL, layout="effects",
        grid=Grid(seeds=(0, 1, 2), variants=(
            Variant("none"),
            Variant("ripple", plant={"torque_ripple_amplitude": 2.0}),
            Variant("torque-sensor", plant={"torque_sensor_scale": 1.1, "torque_sensor_bias": 1.0}),
            Variant("ft-filter", plant={"force_filter_cutoff_hz": 30.0}),
            Variant("stiffness-jump", plant={"contact_stiffness_jump_depth": 0.006,
                                             "contact_stiffness_jump_factor": 10.0}),
            Variant("all", plant={"torque_ripple_amplitude": 2.0, "torque_sensor_scale": 1.1,
                                  "torque_sensor_bias": 1.0, "force_filter_cutoff_hz": 30.0,
                                  "contact_stiffness_jump_depth": 0.006,
                                  "contact_stiffness_jump_factor": 10.0}),
        )),
        metrics=("force_mae_n", "position_mae_mm", "force_max_n"),
        hardware_note="the paper reports no numbers: it names these effects as the causes of the "
                      "hardware-simulation gap",
        quick=Grid(seeds=(0,), controllers=("torque", "force"), max_steps=2000, variants=(
            Variant("none"), Variant("ripple", plant={"torque_ripple_amplitude": 2.0}))),
    ),
)}
"""The paper's experiments, by name."""
