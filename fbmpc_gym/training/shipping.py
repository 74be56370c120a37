"""Ship a grid's plateau agents with the package: per entry, the seed with the lowest J at its
last evaluation, copied with a README that gives its curve, budget, wall time and failure modes.

The choice reads only the grid's evaluations (:data:`~fbmpc_gym.training.grid.CURVE_EVALUATION`:
tilts and seeds that no published table uses), never a study run. The agent that a shipped
name held before, if trained on another env version, moves to ``<root>/<version>/<name>``
(``v0/ppo_force``): the tables made with it keep their agent, as ``ppo:pretrained/v0/ppo_force``.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path
from typing import Any, Mapping, Sequence

from fbmpc_gym.agents.rl import CONFIG_FILE, MODEL_FILE, STATS_FILE, read_run_config
from fbmpc_gym.training.curves import read_curve
from fbmpc_gym.training.grid import GridConfig, GridEntry
from fbmpc_gym.training.seeds import finished_run, seed_dir

__all__ = ["REQUIRED_FILES", "SHIPPED_FILES", "SeedChoice", "agent_readme", "choose_seed", "failure_modes", "ship_agent",
           "ship_grid"]

REQUIRED_FILES: tuple[str, ...] = (MODEL_FILE, STATS_FILE, CONFIG_FILE, "evaluations.csv")
"""The files a run directory must have to be shipped: what loading needs, and its curve."""
SHIPPED_FILES: tuple[str, ...] = (*REQUIRED_FILES, "baseline.json", "learning_curve.png")
"""The files of a run directory that a shipped agent keeps (those of them that exist)."""

LANDING_LIMIT_N = 5.0
"""Landing overshoot above which the README lists the landing as a failure mode, N."""
CIRCLE_START_LIMIT_N = 8.0
"""Circle-start error above which the README lists the circle start as a failure mode, N."""


@dataclasses.dataclass(frozen=True)
class SeedChoice:
    """The seed chosen for an entry, and every ended seed's last evaluation."""

    entry: GridEntry
    seed: int
    run_dir: Path
    last_evaluations: Mapping[int, Mapping[str, Any]]
    """Ended seed -> its last row of ``evaluations.csv``."""
    runs: Mapping[int, Mapping[str, Any]]
    """Ended seed -> its ``run.json``."""


def choose_seed(config: GridConfig, entry: GridEntry, require_all: bool = True) -> SeedChoice:
    """The ended seed of ``entry`` with the lowest J (``objective``) at its last evaluation;
    ties go to the lower seed.

    :param require_all: refuse while a seed of the entry has not ended (budget or flat).
    :raises ValueError: naming the seeds that have not ended, or if none has.
    """
    root = Path(config.out_dir) / entry.name
    runs, rows = {}, {}
    for seed in entry.seeds:
        run = finished_run(seed_dir(root, seed))
        curve = read_curve(seed_dir(root, seed))
        if run is not None and curve:
            runs[seed], rows[seed] = run, curve[-1]
    missing = [s for s in entry.seeds if s not in runs]
    if not runs or (require_all and missing):
        raise ValueError(f"{entry.name}: seeds {missing} of {list(entry.seeds)} have not ended in "
                         f"{root}; ship once they have")
    scores = {s: _number(rows[s].get("objective")) for s in runs}
    finite = [s for s in runs if math.isfinite(scores[s])]
    if not finite:
        raise ValueError(f"{entry.name}: no ended seed has a finite J at its last evaluation "
                         f"({scores}); nothing to ship")
    best = min(finite, key=lambda s: (scores[s], s))
    return SeedChoice(entry, best, seed_dir(root, best), rows, runs)


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _plan(choice: SeedChoice, root: Path, name: str) -> tuple[Path, Path | None]:
    """Where ``choice`` goes, and where the agent there now moves (None: it is replaced or
    there is none), or ValueError before anything is written."""
    dest = (root / name).resolve()
    run_dir = choice.run_dir.resolve()
    grid_dir = run_dir.parent.parent
    for inside in (run_dir, grid_dir):
        if dest == inside or inside in dest.parents or dest in inside.parents:
            raise ValueError(f"root: {root} would put the agent in {dest}, inside or around the "
                             f"grid's {inside}; ship somewhere else")
    missing = [f for f in REQUIRED_FILES if not (run_dir / f).is_file()]
    if missing:
        raise ValueError(f"{choice.entry.name}: {run_dir} lacks {missing}; nothing to ship")
    if not (dest / CONFIG_FILE).is_file():
        return dest, None
    old_env, env_id = read_run_config(dest)["env_id"], read_run_config(run_dir)["env_id"]
    if old_env == env_id:
        return dest, None
    archive = root.resolve() / old_env.rpartition("-")[2] / name
    if archive.exists():
        raise ValueError(f"root: {archive} exists; the agent in {dest} ({old_env}) has nowhere to go")
    return dest, archive


def ship_agent(choice: SeedChoice, root: str | Path, name: str | None = None,
               command: str = "") -> Path:
    """Copy the chosen run into ``root/name`` (default the entry's name) with its README.

    A previous agent in ``root/name`` trained on another env id moves to
    ``root/<its version>/name`` (``v0`` for ``...-v0``); one on the same env id is replaced.
    Every check comes first, and the new agent is assembled beside the old one before they
    swap, so a refusal or a failed copy leaves ``root`` as it was.

    :param command: the command that trained the grid, quoted in the README.
    :return: the agent's directory.
    :raises ValueError: if ``root/name`` lies inside the grid (or holds it), the run lacks a
        file of :data:`REQUIRED_FILES`, or the old agent's archive place is taken.
    """
    root = Path(root)
    name = name or choice.entry.name
    dest, archive = _plan(choice, root, name)
    readme = agent_readme(choice, name, command)
    partial = dest.with_name(f".{dest.name}.partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    for file in SHIPPED_FILES:
        if (choice.run_dir / file).is_file():
            shutil.copy2(choice.run_dir / file, partial / file)
    (partial / "README.md").write_text(readme)
    old = None
    if dest.exists():
        if archive is not None:
            archive.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(dest), str(archive))
        else:
            old = dest.with_name(f".{dest.name}.old")
            if old.exists():
                shutil.rmtree(old)
            dest.rename(old)
    partial.rename(dest)
    if old is not None:
        shutil.rmtree(old)
    return dest


def _cell(value: Any, digits: int = 2) -> str:
    value = _number(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else "—"


def _seed_row(label: str, steps: str, stopped: str, row: Mapping[str, Any]) -> str:
    """A row of the README's seed table: J, E_λ, E_P and the event metrics of ``row``."""
    cells = [_cell(row.get("objective"), 3)] + [
        _cell(row.get(key), digits) for key, digits in (
            ("force_mae_n", 2), ("position_mae_mm", 2), ("landing_overshoot_n", 2),
            ("liftoff_samples", 1), ("circle_start_error_n", 2))]
    return f"| {label} | {steps} | {stopped} | {' | '.join(cells)} |"


def failure_modes(row: Mapping[str, Any], baseline: Mapping[str, Any] | None = None) -> list[str]:
    """What the evaluation row ``row`` shows going wrong, one sentence each, with its number
    (and the zero residual's, from ``baseline``)."""
    base = baseline or {}

    def beside(key: str, unit: str, digits: int = 2) -> str:
        return f" (the zero residual: {_cell(base.get(key), digits)} {unit})" if key in base else ""

    modes = []
    missing = [k for k in ("liftoff_samples", "landing_overshoot_n", "circle_start_error_n",
                           "break_pct", "n_failed") if not math.isfinite(_number(row.get(k)))]
    if missing:
        modes.append(f"**Not measured:** {', '.join(missing)} (the run's evaluations lack them).")
    if _number(row.get("n_failed")) > 0:
        modes.append(f"**Failed episodes:** {int(row['n_failed'])} of the evaluation's.")
    if _number(row.get("liftoff_samples")) > 0:
        modes.append(f"**Lift-offs after the first touch:** {_cell(row['liftoff_samples'], 1)} "
                     f"samples of 2 ms per episode on average"
                     f"{beside('liftoff_samples', 'samples', 1)}.")
    if _number(row.get("landing_overshoot_n")) > LANDING_LIMIT_N:
        modes.append(f"**Landing overshoot** above {LANDING_LIMIT_N:g} N: "
                     f"{_cell(row['landing_overshoot_n'])} N{beside('landing_overshoot_n', 'N')}.")
    if _number(row.get("circle_start_error_n")) > CIRCLE_START_LIMIT_N:
        modes.append(f"**Circle start:** max |λ − λ̄| over its first second "
                     f"{_cell(row['circle_start_error_n'])} N, above {CIRCLE_START_LIMIT_N:g} N"
                     f"{beside('circle_start_error_n', 'N')}.")
    if _number(row.get("break_pct")) > 0:
        modes.append(f"**Contact breaks:** {_cell(row['break_pct'])} % of the circle.")
    return modes or ["None of the event metrics' limits is crossed on the evaluation episodes."]


def agent_readme(choice: SeedChoice, name: str, command: str = "") -> str:
    """The README of a shipped agent (module docstring)."""
    run = choice.runs[choice.seed]
    row = choice.last_evaluations[choice.seed]
    config = read_run_config(choice.run_dir)
    evaluation = (config.get("evaluation") or [{}])[0]
    baseline = run.get("baseline") or {}
    stopped = run.get("stopped", "budget")
    lines = [
        f"# {name}: {choice.entry.algo.upper()} on the `{choice.entry.state_variant}` state "
        f"variant, trained to its plateau",
        "",
        f"Env `{config['env_id']}` ({', '.join(f'{k}={v}' for k, v in config['env_kwargs'].items())}), "
        f"`{config['wrapper']['action']}` actions every {config['wrapper']['decimation']} env steps. "
        f"Seed {choice.seed} of the grid entry `{choice.entry.name}` ({len(choice.runs)} of its "
        f"seeds {', '.join(map(str, choice.entry.seeds))} ended), chosen for the lowest J at its last "
        f"evaluation on the grid's evaluation episodes (tilts "
        f"{', '.join(f'{t:g}' for t in evaluation.get('tilts', []))}°, reset seeds "
        f"{', '.join(map(str, evaluation.get('seeds', [])))}), which no published table uses.",
        "",
        f"- **Budget:** {int(run['timesteps']):,} policy steps = {int(run['env_steps']):,} env steps "
        f"(stopped: {stopped}; the declared budget {int(choice.entry.timesteps):,}).",
        f"- **Wall time:** {float(run['wall_time_s']):,.0f} s with {int(config.get('n_envs', 1))} "
        f"env(s) and {int(run.get('torch_threads', 1))} torch thread(s)"
        f"{' (resumed from a checkpoint)' if run.get('resumed_from') else ''}.",
        "- **Curve:** `learning_curve.png` and `evaluations.csv` (every "
        f"{int(evaluation.get('eval_freq', 0)):,} policy steps); `baseline.json` is the zero "
        "residual on the same episodes.",
    ]
    lines += ["", "![The chosen seed's learning curve](learning_curve.png)"]
    if command:
        lines += ["", "Trained by", "", f"    {command}"]
    lines += [
        "", "## The seeds at their last evaluation", "",
        "| seed | policy steps | stopped | J | E_λ (N) | E_P (mm) | landing overshoot (N) | "
        "lift-off samples | circle-start error (N) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in sorted(choice.last_evaluations):
        r = choice.last_evaluations[seed]
        mark = "**" if seed == choice.seed else ""
        lines.append(_seed_row(f"{mark}{seed}{mark}", f"{int(r['timesteps']):,}",
                               choice.runs[seed].get("stopped", "budget"), r))
    if baseline:
        lines.append(_seed_row("zero residual", "0", "—", baseline))
    lines += ["", "## Failure modes (the chosen seed's last evaluation)", ""]
    lines += [f"- {m}" for m in failure_modes(row, baseline)]
    lines += ["", "Use it as `fbmpc study --controllers "
              f"{choice.entry.algo}:pretrained/{name}`.", ""]
    return "\n".join(lines)


def ship_grid(config: GridConfig, root: str | Path, entries: Sequence[GridEntry] | None = None,
              require_all: bool = True, command: str = "") -> list[Path]:
    """:func:`ship_agent` for every entry of ``config`` (or of ``entries``); every choice and
    every check is made before anything is copied, so that a missing seed or a taken place
    stops the whole call."""
    chosen = config.entries if entries is None else tuple(entries)
    if not chosen:
        raise ValueError("entries must name at least one entry of the grid, got none")
    choices = [choose_seed(config, e, require_all) for e in chosen]
    for c in choices:
        _plan(c, Path(root), c.entry.name)
    return [ship_agent(c, root, command=command) for c in choices]
