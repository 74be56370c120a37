"""Training runs with the study metrics, one or one per seed in parallel (``fbmpc train``).

:func:`run_training` is one run as ``fbmpc train`` makes it: :func:`fbmpc_gym.training.train`
with the periodic study-metric evaluation (:class:`~fbmpc_gym.training.callbacks.
StudyEvalCallback`), the best checkpoint's final ``config.yaml`` and the learning curve.

:func:`train_seeds` (``fbmpc train --seeds 0-4``) trains one such run per seed into
``OUT/seed_<s>/``, in parallel on this machine's processes (``backend="pool"``) or as one Ray
task per seed (``backend="ray"``, the study's :class:`~fbmpc_gym.evaluation.backends.
RaySession`: a local runtime on loopback, or a cluster at ``address``). Each task runs with one
torch thread. Every seed ends with ``OUT/seed_<s>/run.json``:

* ``status: done``: the run's summary (wall time, last evaluation, torch threads); a
  re-run skips it (resume);
* ``status: failed`` and ``reason``: the exception, or the worker's death after
  ``max_retries`` restarts (Ray). A re-run trains it again.

``OUT/seeds.json`` lists every seed's ``run.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from fbmpc_gym import option_lists
from fbmpc_gym.agents.rl import CONFIG_FILE, MODEL_FILE
from fbmpc_gym.training.trainer import TrainConfig
from fbmpc_gym.envs.polishing_env import CONTROL_DT, MAX_TILT_DEG
from fbmpc_gym.evaluation import backends
from fbmpc_gym.evaluation.metrics import MetricsConfig
from fbmpc_gym.evaluation.store import write_json
from fbmpc_gym.training.curves import FlatRule, read_curve
from fbmpc_gym.validation import check_choice, check_int, check_tilt

__all__ = [
    "BACKENDS",
    "EVAL_MIN_STEPS",
    "RUN_FILE",
    "SEEDS_FILE",
    "EvalSettings",
    "SeedsOutcome",
    "parse_seed_range",
    "seed_dir",
    "evaluation_callbacks",
    "finished_run",
    "one_thread",
    "run_training",
    "train_task",
    "train_seeds",
]

BACKENDS: tuple[str, ...] = ("pool", "ray")
"""Where the runs of :func:`train_seeds` (and of a sweep) execute."""
RUN_FILE = "run.json"
"""Per seed directory: the run's outcome (``status`` done or failed, with its ``reason``)."""
SEEDS_FILE = "seeds.json"
"""In the output directory: every seed's :data:`RUN_FILE`, in seed order."""
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def parse_seed_range(text: str, option: str = "--seeds") -> tuple[int, ...]:
    """Seeds from ``"5"`` (a count: 0..4), ``"0-4"`` (inclusive), ``"3-3"``, ``"0,2,5"`` or
    ``"0-2,7"``: :func:`fbmpc_gym.option_lists.parse_seeds`, the parser of every seed option.

    :raises ValueError: naming ``option`` for an empty list or item, a non-integer, a negative
        seed, an empty range (end before start) or a repeated seed.
    """
    return option_lists.parse_seeds(option, text)


EVAL_MIN_STEPS = round(MetricsConfig().t_start / CONTROL_DT) + 10
"""The shortest evaluation episode, steps: ten samples in the metrics' window (t >= 3 s)."""


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The periodic study-metric evaluation of a training run."""

    eval_freq: int = 10_000
    """Policy steps between evaluations (>= 1)."""
    tilts: tuple[float, ...] = (-4.0, 0.0, 4.0)
    """Table tilts of the evaluation episodes, deg."""
    seeds: tuple[int, ...] = (0,)
    """Reset seeds of the evaluation episodes (ints >= 0): one episode per tilt and seed."""
    stop_when_flat: FlatRule | None = None
    """Stop a run once its curve is flat by this rule; None = train to the budget."""
    max_steps: int | None = None
    """Steps of each evaluation episode (2 ms each; at least :data:`EVAL_MIN_STEPS`, for the
    metrics); None = the full 10 s."""

    def __post_init__(self) -> None:
        check_int("eval_freq", self.eval_freq, 1)
        if isinstance(self.seeds, int) or not self.seeds:
            raise ValueError(f"eval_seeds must be a non-empty tuple of ints >= 0, got {self.seeds!r}")
        for seed in self.seeds:
            check_int("eval_seeds", seed, 0)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"eval_seeds must not repeat, got {self.seeds!r}")
        if not self.tilts:
            raise ValueError("eval_tilts must hold at least one tilt, deg")
        for tilt in self.tilts:
            check_tilt("eval_tilts", tilt, MAX_TILT_DEG)
        if self.max_steps is not None:
            check_int("eval max_steps", self.max_steps, EVAL_MIN_STEPS)
        if self.stop_when_flat is not None and not isinstance(self.stop_when_flat, FlatRule):
            raise TypeError(f"stop_when_flat must be a FlatRule or None, got "
                            f"{type(self.stop_when_flat).__name__}")


def seed_dir(out_dir: str | os.PathLike, seed: int) -> Path:
    """The run directory of ``seed`` in the output directory of :func:`train_seeds`."""
    return Path(out_dir) / f"seed_{seed}"


def evaluation_callbacks(evaluation: EvalSettings | None, verbose: int = 0) -> list[Any]:
    """The callbacks of a run with the periodic study-metric evaluation (none for None)."""
    if evaluation is None:
        return []
    from fbmpc_gym.training.callbacks import StudyEvalCallback  # noqa: PLC0415

    return [StudyEvalCallback(eval_freq=evaluation.eval_freq, tilts=evaluation.tilts,
                              seeds=evaluation.seeds, stop_when_flat=evaluation.stop_when_flat,
                              max_steps=evaluation.max_steps, verbose=verbose)]


def run_training(config: TrainConfig, evaluation: EvalSettings | None = EvalSettings(),
                 verbose: int = 1) -> dict[str, Any]:
    """Train one run with the study-metric evaluation (what ``fbmpc train`` does); with
    ``config.checkpoint_freq`` it resumes the same run from its last checkpoint, and leaves
    one trained to the end as it is (:func:`fbmpc_gym.training.trainer.run_state`).

    :param config: the run (``config.out_dir`` is its directory).
    :param evaluation: the periodic evaluation; None = none (no ``evaluations.csv``,
        ``best/`` or learning curve).
    :param verbose: 1 prints a line per evaluation.
    :return: the run's summary: ``status`` "done", ``seed``, ``out_dir``, ``timesteps``,
        ``env_steps``, ``wall_time_s`` (s), ``torch_threads`` (torch's threads at the end),
        ``resumed_from`` (policy steps of the checkpoint resumed from, or None),
        ``last_eval`` and ``baseline`` (the evaluation's rows, or None), ``best_return``,
        ``learning_curve`` (PNG path or None), ``stopped`` ("flat": at ``flat_at`` policy
        steps by ``evaluation.stop_when_flat``, or "budget").
    :raises ValueError: if ``config.out_dir`` holds another run.
    """
    import torch  # noqa: PLC0415 - an optional dependency, checked by train()

    from fbmpc_gym.training.trainer import train  # noqa: PLC0415

    callbacks = evaluation_callbacks(evaluation, verbose)
    result = train(config, callbacks=callbacks)
    out = Path(result.out_dir)
    trained = result.resumed_from != result.timesteps  # else: found trained to the end
    if trained and (out / "best").is_dir():  # the best checkpoint gets the final config
        shutil.copyfile(out / CONFIG_FILE, out / "best" / CONFIG_FILE)
    png, rows, baseline = None, [], None
    if evaluation is not None:
        from fbmpc_gym.training.curves import plot_learning_curve  # noqa: PLC0415

        rows = read_curve(out)
        try:
            baseline = {k: v for k, v in json.loads((out / "baseline.json").read_text()).items()
                        if k not in ("per_tilt", "per_run", "policy", "wrapper", "tilts", "seed",
                                     "seeds")}
        except (OSError, ValueError):
            baseline = None
        png = str(out / "learning_curve.png")
        if trained or not Path(png).is_file():
            plot_learning_curve(
                out, png, baseline,
                title=f"{config.algo.upper()} {config.state_variant}, seed {config.seed}")
    flat = evaluation.stop_when_flat if evaluation is not None else None
    flat_at = flat.flat_at(rows) if flat is not None else None
    ok = [r["return_mean"] for r in rows if r.get("n_failed") == 0]
    return {
        "status": "done", "seed": config.seed, "out_dir": str(out),
        "state_variant": config.state_variant, "timesteps": result.timesteps,
        "env_steps": result.env_steps, "wall_time_s": round(result.wall_time_s, 1),
        "torch_threads": int(torch.get_num_threads()), "resumed_from": result.resumed_from,
        "last_eval": rows[-1] if rows else None,
        "baseline": baseline,
        "best_return": max(ok) if ok else (None if evaluation is None else -math.inf),
        "learning_curve": png,
        "stopped": "flat" if flat_at is not None else "budget", "flat_at": flat_at,
    }


def train_task(config: TrainConfig, evaluation: EvalSettings | None,
                verbose: int = 0) -> dict[str, Any]:
    """One seed in a worker: train and write its :data:`RUN_FILE`; an exception is recorded
    as the seed's failure, never raised. ``verbose`` 1 prints a line per evaluation."""
    for var in _THREAD_VARS:  # before torch is imported in this worker
        os.environ.setdefault(var, "1")
    start = time.perf_counter()
    try:
        summary = run_training(config, evaluation, verbose=verbose)
    except Exception as exc:  # noqa: BLE001 - the seed fails, the others go on
        summary = {"status": "failed", "seed": config.seed, "out_dir": config.out_dir,
                   "reason": f"{type(exc).__name__}: {exc}",
                   "wall_time_s": round(time.perf_counter() - start, 1)}
    write_json(Path(config.out_dir) / RUN_FILE, summary)
    return summary


def one_thread() -> None:
    """One BLAS and OpenMP thread in this process (a worker's initializer)."""
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def _read_run(directory: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((directory / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def finished_run(directory: Path) -> dict[str, Any] | None:
    """The run's :data:`RUN_FILE` if it ended (status done, its model saved: at its budget,
    or flat), else None."""
    run = _read_run(directory)
    if run is not None and run.get("status") == "done" and (directory / MODEL_FILE).is_file():
        return run
    return None


@dataclasses.dataclass(frozen=True)
class SeedsOutcome:
    """What :func:`train_seeds` did."""

    runs: tuple[dict[str, Any], ...]
    """Every seed's :data:`RUN_FILE` contents, in seed order."""
    n_new: int
    """Seeds trained (or failed) by this call."""
    n_skipped: int
    """Seeds found finished and skipped."""
    n_failed: int
    """Seeds whose status is failed."""
    wall_time_s: float
    """Wall time of this call, s."""
    backend_info: Mapping[str, Any]
    """``backend``; for Ray also ``cpus`` and ``tasks`` (tasks, lost, per_node)."""


def train_seeds(
    config: TrainConfig,
    seeds: Sequence[int],
    out_dir: str | os.PathLike,
    *,
    evaluation: EvalSettings | None = EvalSettings(),
    backend: str = "pool",
    workers: int = 1,
    address: str | None = None,
    max_retries: int = 2,
    progress: bool = True,
) -> SeedsOutcome:
    """Train ``config`` once per seed into ``out_dir/seed_<s>/`` (module docstring).

    :param config: the run; its ``seed`` and ``out_dir`` are replaced per seed.
    :param seeds: distinct seeds, ints >= 0.
    :param evaluation: the periodic evaluation of each run (None = none).
    :param backend: "pool" (``workers`` processes; 1 = in this process) or "ray".
    :param workers: processes of the pool, or CPUs of a local Ray runtime (>= 1).
    :param address: Ray only: None (a local runtime), "auto" or "HOST:PORT" of a cluster,
        whose nodes must all see ``out_dir`` at the same path.
    :param max_retries: Ray only: restarts of a seed whose worker process died (>= 0).
    :param progress: a progress bar of the seeds on stderr.
    :raises ValueError: for a bad argument, naming it, before anything is trained.
    """
    check_choice("backend", backend, BACKENDS)
    check_int("workers", workers, 1)
    check_int("max_retries", max_retries, 0)
    if address is not None and backend != "ray":
        raise ValueError(f"address (--address) needs backend 'ray' (--backend ray), got backend {backend!r}")
    if not seeds:
        raise ValueError("seeds must hold at least one seed (an int >= 0)")
    for seed in seeds:
        check_int("seeds", seed, 0)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must not repeat, got {tuple(seeds)!r}")
    start = time.perf_counter()
    out = Path(out_dir).resolve()  # Ray workers may start in another directory
    out.mkdir(parents=True, exist_ok=True)
    parallel = backend == "ray" or (workers > 1 and len(seeds) > 1)
    configs = {
        s: dataclasses.replace(config, seed=s, out_dir=str(seed_dir(out, s)), n_threads=1,
                               progress_bar=config.progress_bar and not parallel)
        for s in seeds
    }
    done: dict[int, dict[str, Any]] = {}
    for s in seeds:
        finished = finished_run(seed_dir(out, s))
        if finished is not None:
            done[s] = finished
    n_skipped = len(done)
    pending = [configs[s] for s in seeds if s not in done]
    from fbmpc_gym.training.trainer import run_state  # noqa: PLC0415

    for c in pending:  # a seed directory of another run: refused before any seed trains
        run_state(c, evaluation_callbacks(evaluation))

    bar = None
    if progress and pending:
        from tqdm.auto import tqdm  # noqa: PLC0415

        bar = tqdm(total=len(seeds), initial=n_skipped, unit="seed", desc="train",
                   file=sys.stderr, dynamic_ncols=True)

    def record(summary: dict[str, Any]) -> None:
        done[int(summary["seed"])] = summary
        if bar is not None:
            bar.update(1)
            text = (f"seed {summary['seed']}: {summary['wall_time_s']} s" if summary["status"] == "done"
                    else f"seed {summary['seed']}: FAILED {str(summary.get('reason'))[:60]}")
            bar.set_postfix_str(text, refresh=True)

    backend_info: dict[str, Any] = {"backend": backend}
    try:
        if not pending:
            pass
        elif backend == "ray":
            backend_info.update(_run_ray(pending, evaluation, out, workers, address, max_retries, record))
        elif not parallel:
            for c in pending:
                record(train_task(c, evaluation))
        else:
            _run_pool(pending, evaluation, workers, record)
    finally:
        if bar is not None:
            bar.close()
    runs = tuple(done[s] for s in seeds if s in done)
    write_json(out / SEEDS_FILE, {"seeds": list(seeds), "runs": list(runs), **backend_info})
    return SeedsOutcome(runs, len(pending), n_skipped,
                        sum(1 for r in runs if r.get("status") != "done"),
                        time.perf_counter() - start, backend_info)


def _failed(config: TrainConfig, reason: str) -> dict[str, Any]:
    """Record a seed whose task produced no summary (its worker died)."""
    saved = finished_run(Path(config.out_dir))
    if saved is not None:  # the worker died after writing its run
        return saved
    summary = {"status": "failed", "seed": config.seed, "out_dir": config.out_dir,
               "reason": reason, "wall_time_s": None}
    Path(config.out_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(config.out_dir) / RUN_FILE, summary)
    return summary


def _run_pool(pending: list[TrainConfig], evaluation: EvalSettings | None, workers: int,
              record: Callable[[dict[str, Any]], None]) -> None:
    """One spawned process per seed, ``workers`` at a time; a seed whose process died is
    run once more, then recorded as failed."""

    backends.map_on_pool(train_task, pending, lambda c: (c, evaluation),
                         lambda c, summary: record(summary),
                         lambda c, reason: record(_failed(c, reason)), workers=workers,
                         initializer=one_thread, max_retries=1)


def _run_ray(pending: list[TrainConfig], evaluation: EvalSettings | None, out: Path, workers: int,
             address: str | None, max_retries: int,
             record: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """One Ray task (1 CPU) per seed, after checking that every node writes to ``out``."""
    with backends.RaySession(address, num_cpus=workers) as session:
        session.check_store(out)
        tasks = session.map_unordered(
            train_task, pending, lambda c: (c, evaluation), lambda c, summary: record(summary),
            lambda c, reason: record(_failed(c, reason)), max_retries=max_retries,
        )
        return {"cpus": session.cpus(), "tasks": tasks}
