"""The ``fbmpc`` command: the paper's simulation study, single episodes, videos and tables.

Usage::

    fbmpc study --controllers classical,torque,force --pid both --tilts 6,4,2,0,-2,-4,-6 \\
        --seeds 10 --preset paper --workers 2 --out results/study
    fbmpc episode --controller force --tilt 4 --pid on --out results/episode
    fbmpc episode --controller force --tilt 4 --video out.mp4
    fbmpc table results/study          # re-aggregate the saved runs, run nothing
    fbmpc experiment --list            # the paper's hardware experiments in simulation
    fbmpc experiment horizon --quick --out results/horizon
    fbmpc train --algo sac --state-variant force --timesteps 60000 --seed 0 --out runs/sac
    fbmpc train --algo ppo --seeds 0-4 --backend ray --out runs/ppo   # runs/ppo/seed_<s>/
    fbmpc sweep --algo ppo --trials 20 --timesteps 60000 --out runs/sweep
    fbmpc study --controllers force,impedance,sac:runs/sac --pid on --tilts 0 --seeds 1 --out results/rl
    fbmpc study --robots panda,ur5 --controllers force --pid on --tilts 0 --seeds 1 --out results/arms
    fbmpc episode --robot ur5 --controller force --tilt 0 --out results/ur5

``study`` is resumable: runs saved in ``--out`` are skipped. It prints the tables (paper
layout, ours beside the paper's values) and writes them as markdown, CSV and JSON, plus the
figures. ``MUJOCO_GL`` is set to ``egl`` (headless rendering) when unset, before mujoco is
imported.

Exit codes: 0 success; 130 interrupted (Ctrl-C; a study resumes); 1 a failed episode, a write that failed while running, or a missing
optional package; 2 an invalid argument (an ``--out`` or ``--video`` that cannot be written
included, checked before anything runs); 141 (128 + SIGPIPE, without a message) when the
reader of stdout went away, as in ``fbmpc table D | head -1``. Errors are one line on stderr
naming the option.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any, Sequence

from fbmpc_gym import ENV_ID, ENV_IDS, option_lists
from fbmpc_gym.envs import CONTACT_MODELS, PRESETS, STATE_VARIANTS
from fbmpc_gym.envs.polishing_env import MAX_TILT_DEG
from fbmpc_gym.validation import check_choice, check_int, check_tilt

__all__ = ["main", "build_parser"]


_PRESET_HELP = f"env preset: one of {', '.join(PRESETS)} (default %(default)s)"
_LISTS = "comma-separated, no empty item, no repeat"
_SEEDS_HELP = ("seeds: a count N (0..N-1), or a list of seeds and inclusive ranges like 0,3,7 or "
               "0-4,9 (one seed S alone: S-S)")
_ENV_ID_HELP = (f"the env's Gymnasium id, one of {', '.join(ENV_IDS)} (default %(default)s; "
                "-v0: the first version, whose tip hops off the table above 0.36 m/s)")


def _add_env_id(parser: argparse.ArgumentParser) -> None:
    """--env-id: the env version the runs use."""
    parser.add_argument("--env-id", default=ENV_ID, choices=ENV_IDS, help=_ENV_ID_HELP)


def _controller_forms() -> str:
    """The controller names the registry knows, for the help texts."""
    from fbmpc_gym.agents.rl import ALGOS  # noqa: PLC0415 - the registry and agents: only here
    from fbmpc_gym.evaluation.registry import MPC_CONTROLLERS, controller_names  # noqa: PLC0415

    others = [n for n in controller_names() if ":" not in n and n not in MPC_CONTROLLERS]
    return (
        f"{', '.join(MPC_CONTROLLERS)} (the MPCs), {', '.join(others)}, or a trained "
        f"stable-baselines3 agent as {', '.join(f'{a}:PATH' for a in ALGOS)} (PATH: an `fbmpc "
        "train` run directory, its model.zip, or `pretrained` for the shipped PPO agent). The "
        "entries SB3 pickles into model.zip are rebuilt from config.yaml and the env, not "
        "unpickled; a model.zip with other pickled entries needs --allow-pickle (unpickling "
        "runs code from the file: only for models you trust)"
    )

_ALLOW_PICKLE_HELP = (
    "let sac:/td3:/ppo: runs unpickle what SB3 pickled into model.zip and, for runs written "
    "before vecnormalize.json, their vecnormalize.pkl (unpickling runs code from the file: only "
    "for files you trust)"
)


def _write_error(path: Path, exc: OSError) -> str:
    """Why ``path`` cannot be written, in words."""
    for p in (path, *path.parents):
        if p.exists():
            if p != path and not p.is_dir():
                return f"{str(p)!r} is a file, not a directory"
            break
    return exc.strerror or str(exc)


def _output_dir(path: str, option: str) -> Path:
    """Create the directory ``path`` and check that files can be written in it.

    :raises ValueError: naming ``option`` if it is a file or not writable.
    """
    import tempfile  # noqa: PLC0415

    if not path:  # Path("") is the current directory
        raise ValueError(f"{option} must name a directory, got ''")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option}: cannot write to {str(out)!r}: it is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".fbmpc-write-test-"):
            pass
    except OSError as exc:
        raise ValueError(f"{option}: cannot write to {str(out)!r}: {_write_error(out, exc)}") from None
    return out


def _output_file(path: str, option: str) -> Path:
    """Check that the file ``path`` can be written (creating its directory).

    :raises ValueError: naming ``option`` if it is a directory or cannot be written.
    """
    if not path:
        raise ValueError(f"{option} must name a file, got ''")
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"{option}: {str(out)!r} is a directory, not a file")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        existed = out.exists()
        with open(out, "ab"):
            pass
        if not existed:
            out.unlink()
    except OSError as exc:
        raise ValueError(f"{option}: cannot write {str(out)!r}: {_write_error(out, exc)}") from None
    return out



def _add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend, --address and --max-retries: where the runs of a study or experiment run."""
    parser.add_argument("--backend", default="pool", choices=("pool", "ray"),
                        help="pool: this machine's processes (default); ray: one Ray task per run "
                             "(pip install 'fbmpc-gym[distributed]')")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: auto or HOST:PORT of a running Ray cluster (`ray "
                             "start --head`), whose CPUs then run the runs; --out must be on "
                             "storage every node mounts at the same path. Default: a local Ray runtime")
    parser.add_argument("--max-retries", type=int, default=2,
                        help="with --backend ray: restarts of a run whose worker process died (killed, "
                             "out of memory) before it is saved as failed (default %(default)s)")

def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fbmpc`` (subcommands study, episode, experiment, table, train)."""
    from fbmpc_gym.evaluation.registry import MPC_CONTROLLERS  # noqa: PLC0415

    forms = _controller_forms()
    parser = argparse.ArgumentParser(
        prog="fbmpc", description="Force-feedback MPC polishing benchmark: studies, episodes, videos."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    study = sub.add_parser("study", help="run (or resume) a batch study and print Tables II-IV")
    study.add_argument("--controllers", default=",".join(MPC_CONTROLLERS),
                       help="a list (" + _LISTS + ") of controllers: " + forms + "; default %(default)s")
    study.add_argument("--robots", default="iiwa14",
                       help="a list of robots, a grid dimension (fbmpc_gym.robots.ROBOTS: "
                            "iiwa14, panda, ur3, ur5, ur10, xarm7, z1 or a registered one); "
                            "default %(default)s")
    study.add_argument("--pid", default="both", help="low-level torque PID: on, off or both (default)")
    study.add_argument("--tilts", default="6,4,2,0,-2,-4,-6",
                       help=f"a list of table tilts in deg, each in [-{MAX_TILT_DEG:g}, "
                            f"{MAX_TILT_DEG:g}]; default %(default)s")
    study.add_argument("--seeds", default="10", help=_SEEDS_HELP + "; default 10")
    study.add_argument("--preset", default="paper", help=_PRESET_HELP)
    _add_env_id(study)
    study.add_argument("--contact", default=None, choices=CONTACT_MODELS,
                       help="the env's contact model (default: the env's, viscoelastic); no MPC "
                            "works on mujoco_soft (README, Contact model)")
    study.add_argument("--allow-pickle", action="store_true", help=_ALLOW_PICKLE_HELP)
    study.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                       help="processes (default: the number of cores, here %(default)s); 1 = in-process; "
                            "with --backend ray the CPUs of the local Ray runtime")
    _add_backend_arguments(study)
    study.add_argument("--out", required=True, help="output directory (resumable)")
    study.add_argument("--max-steps", type=int, default=None,
                       help="steps per episode (2 ms each), default the full 10 s; metrics need t >= 3 s")
    study.add_argument("--smoothing", type=int, default=1,
                       help="causal moving-average window of the metrics, samples (1 = none, default; "
                            "21 = the reference scripts)")
    study.add_argument("--run-figures", action="store_true", help="also save the figure of every run")
    study.add_argument("--retry-failed", action="store_true", help="run again the runs saved as failed")
    study.add_argument("--no-progress", action="store_true", help="no progress bar")

    episode = sub.add_parser("episode", help="run one episode: figures, or a video with --video")
    episode.add_argument("--controller", default="force",
                         help="the controller (default %(default)s): " + forms)
    episode.add_argument("--robot", default="iiwa14",
                         help="the robot (a key of fbmpc_gym.robots.ROBOTS; default %(default)s)")
    episode.add_argument("--tilt", type=float, default=4.0, help="table tilt, deg (default 4)")
    episode.add_argument("--seed", type=int, default=0, help="env.reset seed (default 0)")
    episode.add_argument("--pid", default="on", help="low-level torque PID: on (default) or off")
    episode.add_argument("--preset", default="paper", help=_PRESET_HELP)
    _add_env_id(episode)
    episode.add_argument("--contact", default=None, choices=CONTACT_MODELS,
                         help="the env's contact model (default: the env's, viscoelastic)")
    episode.add_argument("--allow-pickle", action="store_true", help=_ALLOW_PICKLE_HELP)
    episode.add_argument("--max-steps", type=int, default=None, help="steps (2 ms each), default 10 s")
    episode.add_argument("--smoothing", type=int, default=1, help="metrics moving-average window")
    episode.add_argument("--out", default="results/episode",
                         help="directory of the run files and figures (default %(default)s)")
    episode.add_argument("--video", default=None, help="write a video (e.g. out.mp4) instead of figures")
    episode.add_argument("--fps", type=int, default=25, help="video frames per second (default 25)")
    episode.add_argument("--width", type=int, default=640, help="video frame width, px")
    episode.add_argument("--height", type=int, default=480,
                         help="video frame height, px, force panel included (default 480)")

    experiment = sub.add_parser(
        "experiment", help="run one of the paper's hardware experiments (or a user's file) in simulation")
    experiment.add_argument("name", nargs="?", default=None,
                            help="a built-in experiment (see --list) or a .yaml/.json experiment file")
    experiment.add_argument("--list", action="store_true", help="list the built-in experiments and exit")
    experiment.add_argument("--quick", action="store_true",
                            help="run the experiment's reduced grid (under a minute)")
    experiment.add_argument("--out", default=None,
                            help="output directory, resumable (default results/experiments/NAME[-quick])")
    experiment.add_argument("--workers", type=int, default=1,
                            help="processes (default 1 = in-process)")
    _add_env_id(experiment)
    _add_backend_arguments(experiment)
    experiment.add_argument("--allow-pickle", action="store_true", help=_ALLOW_PICKLE_HELP)
    experiment.add_argument("--retry-failed", action="store_true", help="run again the runs saved as failed")
    experiment.add_argument("--no-progress", action="store_true", help="no progress bar")

    table = sub.add_parser("table", help="aggregate the runs saved in a study directory")
    table.add_argument("out", help="study directory")
    _add_train_parser(sub)
    _add_sweep_parser(sub)
    return parser


def _allow_pickle(args: argparse.Namespace) -> None:
    """``--allow-pickle``: set :data:`~fbmpc_gym.agents.rl.ALLOW_PICKLE_ENV` for the rest of
    the process (spawned study workers inherit it)."""
    if args.allow_pickle:
        from fbmpc_gym.agents.rl import ALLOW_PICKLE_ENV  # noqa: PLC0415

        os.environ[ALLOW_PICKLE_ENV] = "1"  # read by the loaders, here and in the workers


def _study(args: argparse.Namespace) -> int:
    from fbmpc_gym.evaluation.registry import check_compile_cache, resolve_controller  # noqa: PLC0415
    from fbmpc_gym.evaluation.studies import StudyConfig, run_study  # noqa: PLC0415

    _allow_pickle(args)
    config = StudyConfig(
        out_dir=args.out,
        controllers=option_lists.parse_names("--controllers", args.controllers),
        robots=StudyConfig.parse_robots(args.robots),
        pid=StudyConfig.parse_pid(args.pid),
        tilts=StudyConfig.parse_tilts(args.tilts),
        seeds=StudyConfig.parse_seeds(args.seeds),
        preset=args.preset,
        contact=args.contact,
        env_id=args.env_id,
        workers=args.workers,
        max_steps=args.max_steps,
        smoothing_window=args.smoothing,
        run_figures=args.run_figures,
        retry_failed=args.retry_failed,
        backend=args.backend,
        address=args.address,
        max_retries=args.max_retries,
    )
    # an unknown or unloadable controller, an unsafe compile cache: before --out is made
    check_compile_cache([resolve_controller(name) for name in config.controllers])
    _output_dir(args.out, "--out")
    command = "fbmpc study " + " ".join(
        f"--{k} {v}" for k, v in (("robots", None if args.robots == "iiwa14" else args.robots),
                                  ("controllers", args.controllers), ("pid", args.pid),
                                  ("tilts", args.tilts), ("seeds", args.seeds), ("preset", args.preset),
                                  ("contact", args.contact), ("env-id", args.env_id)) if v is not None
    )
    _warn_short_episodes("study", config.max_steps)
    outcome = run_study(config, progress=not args.no_progress, title=command)
    print(outcome.table.to_markdown())
    info = outcome.backend_info
    if "nodes" in info:
        where = f"Ray: {info['cpus']} CPU(s) on {len(info['nodes'])} node(s)"
    elif config.backend == "ray":
        where = "Ray (not started: nothing to run)"
    else:
        where = f"{config.workers} worker(s)"
    print(
        f"new runs: {outcome.n_new}, skipped (already saved): {outcome.n_skipped}, "
        f"failed: {outcome.n_failed}{_without_metrics(outcome)}, wall time "
        f"{outcome.wall_time_s:.1f} s with {where}; files in {config.out_dir}"
    )
    return 0


def _without_metrics(outcome: Any) -> str:
    """The part of a study's summary line on its ok runs without metrics (counted as failed,
    as the table counts them)."""
    n = outcome.n_without_metrics
    return (f" ({n} of them ok but without metrics: the episode ended before the circle "
            "phase)" if n else "")


def _warn_short_episodes(command: str, max_steps: int | None) -> None:
    """A warning on stderr when ``--max-steps`` ends every episode before the metrics start."""
    from fbmpc_gym.envs.polishing_env import CONTROL_DT  # noqa: PLC0415
    from fbmpc_gym.evaluation.metrics import MetricsConfig  # noqa: PLC0415

    start = MetricsConfig().t_start
    if max_steps is not None and max_steps * CONTROL_DT < start:
        print(f"fbmpc {command}: warning: --max-steps {max_steps} ends each episode at "
              f"{max_steps * CONTROL_DT:g} s, before the metrics' window (t >= {start:g} s, "
              f"--max-steps >= {round(start / CONTROL_DT)}): no run will have metrics",
              file=sys.stderr)


def _episode(args: argparse.Namespace) -> int:
    from fbmpc_gym.evaluation.episodes import run_episode  # noqa: PLC0415
    from fbmpc_gym.evaluation.metrics import MetricsConfig  # noqa: PLC0415
    from fbmpc_gym.evaluation.plots import save_run_figures  # noqa: PLC0415
    from fbmpc_gym.evaluation.registry import (  # noqa: PLC0415
        check_compile_cache, make_study_env, resolve_controller,
    )
    from fbmpc_gym.evaluation.store import RunKey  # noqa: PLC0415

    if args.pid not in ("on", "off"):
        raise ValueError(f"--pid must be on or off for an episode, got {args.pid!r}")
    check_tilt("--tilt", args.tilt, MAX_TILT_DEG)
    check_int("--seed", args.seed, 0)
    check_choice("--preset", args.preset, PRESETS)
    pid = args.pid == "on"
    _allow_pickle(args)
    spec = resolve_controller(args.controller)
    from fbmpc_gym.robots import robot_choices  # noqa: PLC0415

    check_choice("--robot", args.robot, robot_choices())
    if args.robot != "iiwa14":
        import dataclasses  # noqa: PLC0415

        spec = dataclasses.replace(spec, env_kwargs=(*spec.env_kwargs, ("robot", args.robot)))
    check_compile_cache([spec])
    if args.video is not None:
        from fbmpc_gym.evaluation.video import check_video_path  # noqa: PLC0415

        check_video_path("--video", args.video)
        _output_file(args.video, "--video")
    else:
        _output_dir(args.out, "--out")
    metrics_config = MetricsConfig(smoothing_window=args.smoothing)
    _warn_short_episodes("episode", args.max_steps)
    key = RunKey(args.controller, pid, float(args.tilt), args.seed, args.robot)
    options = {"tilt_deg": float(args.tilt)}
    if args.video:
        from fbmpc_gym.evaluation.video import record_video, split_video_height  # noqa: PLC0415

        # --height is the video's: the scene frame leaves room for the force panel below it
        frame_height, trace_height = split_video_height(args.height)
        extra = dict(spec.env_kwargs) | {"width": args.width, "height": frame_height}
        import dataclasses  # noqa: PLC0415

        env = make_study_env(dataclasses.replace(spec, env_kwargs=tuple(extra.items())), pid,
                             args.preset, args.env_id, render_mode="rgb_array", contact=args.contact)
        policy = spec.build(env)
        try:
            result = record_video(env, policy, args.video, seed=args.seed, options=options,
                                  fps=args.fps, max_steps=args.max_steps,
                                  trace_height_px=trace_height, title=key.label(),
                                  metrics_config=metrics_config)
        except OSError as exc:  # e.g. the encoder died: its pipe broke
            raise OSError(f"--video: writing {args.video!r} failed: {exc}") from None
        video = Path(args.video)
        if not video.is_file() or video.stat().st_size == 0:
            # the ffmpeg writer reports a file it could not open only on its stderr
            raise OSError(f"--video: no video was written to {args.video!r} (see the encoder's "
                          "messages above)")
        written = [args.video]
    else:
        env = make_study_env(spec, pid, args.preset, args.env_id, contact=args.contact)
        policy = spec.build(env)
        result = run_episode(env, policy, seed=args.seed, options=options, max_steps=args.max_steps,
                             metrics_config=metrics_config)
        out = Path(args.out)
        written = [str(result.save(out, key.stem, extra={**key.as_dict(), "env_id": args.env_id}))]
        written += [str(p) for p in save_run_figures(result, out, key.stem, key.label())]
    env.close()
    m = result.metrics
    print(f"{key.label()}: status {result.status}" + (f" ({result.reason})" if result.reason else ""))
    if m is not None:
        print(f"E_P {m.position_mae_mm:.2f} mm, E_λ {m.force_mae_n:.2f} N, λ_max {m.force_max_n:.2f} N, "
              f"t_break {m.break_pct:.2f} %, E_τ {m.torque_mae_nm:.3f} N·m over {m.n_samples} samples")
    print("wrote " + ", ".join(written))
    return 0 if result.ok else 1


def _experiment(args: argparse.Namespace) -> int:
    from fbmpc_gym.evaluation.experiments import (  # noqa: PLC0415
        EXPERIMENTS, check_variants, missing_features, require_features, resolve_experiment,
        run_experiment, study_specs,
    )
    from fbmpc_gym.evaluation.registry import check_compile_cache  # noqa: PLC0415

    if args.list:
        for e in EXPERIMENTS.values():
            missing = missing_features(e)
            needs = f" [needs {', '.join(missing)}]" if missing else ""
            print(f"{e.name:20s} {e.paper_ref:28s} {e.description}{needs}")
        return 0
    if args.name is None:
        raise ValueError("NAME: give an experiment (one of "
                         f"{', '.join(EXPERIMENTS)}, or a .yaml/.json file), or --list")
    check_int("--workers", args.workers, 1)
    experiment = resolve_experiment(args.name)
    _allow_pickle(args)
    out = (args.out if args.out is not None
           else f"results/experiments/{experiment.name}{'-quick' if args.quick else ''}")
    grid = experiment.grid_for(args.quick)  # no quick grid, or an env without its features: before --out
    require_features(experiment, args.quick)
    check_variants(experiment, grid)  # a bad plant or task value: before any run
    check_compile_cache(spec for spec, _, _ in study_specs(experiment, grid).values())
    _output_dir(out, "--out")
    outcome = run_experiment(experiment, out, quick=args.quick, workers=args.workers,
                             progress=not args.no_progress, retry_failed=args.retry_failed,
                             backend=args.backend, address=args.address,
                             max_retries=args.max_retries, env_id=args.env_id)
    print(outcome.table.to_markdown())
    study = outcome.study
    print(f"new runs: {study.n_new}, skipped (already saved): {study.n_skipped}, failed: "
          f"{study.n_failed}{_without_metrics(study)}, wall time {outcome.wall_time_s:.1f} s with {args.workers} "
          f"{'Ray CPU(s)' if args.backend == 'ray' else 'worker(s)'}; "
          f"wrote {', '.join(outcome.files)}")
    return 0


def _table(args: argparse.Namespace) -> int:
    import json  # noqa: PLC0415

    from fbmpc_gym.evaluation.registry import sample_cost_of  # noqa: PLC0415
    from fbmpc_gym.evaluation.store import read_records  # noqa: PLC0415
    from fbmpc_gym.evaluation.studies import write_study_outputs  # noqa: PLC0415
    from fbmpc_gym.evaluation.tables import aggregate, sort_records  # noqa: PLC0415

    if not args.out:
        raise ValueError("out must name a study directory, got ''")
    out = Path(args.out)
    records, skipped = read_records(out)
    for path, reason in skipped:
        print(f"fbmpc table: warning: skipped {path}: {reason}", file=sys.stderr)
    if not records:
        raise ValueError(f"out: no run records in {out / 'runs'}; run `fbmpc study --out {out}` first")
    study = json.loads((out / "study.json").read_text()) if (out / "study.json").exists() else {}
    controllers = study.get("controllers") or list(dict.fromkeys(r["controller"] for r in records))
    # the saved runs do not say what their controllers cost: the registry does, by name
    table = aggregate(sort_records(records, controllers), title=study.get("title", ""),
                      skipped_files=tuple(str(p) for p, _ in skipped),
                      sample_costs={c: sample_cost_of(c) for c in
                                    dict.fromkeys(r["controller"] for r in records)})
    write_study_outputs(out, table, records, controllers)
    print(table.to_markdown())
    return 0


# --------------------------------------------------------------------------- fbmpc train
def _add_train_parser(sub: Any) -> None:
    """The ``train`` subcommand: stable-baselines3 training with study-metric evaluations."""
    train = sub.add_parser("train", help="train an SB3 agent (sac, td3, ppo) on the polishing env")
    train.add_argument("--algo", default="sac", help="sac (default), td3 or ppo")
    train.add_argument("--state-variant", default="force",
                       help=f"one of {', '.join(STATE_VARIANTS)} (default %(default)s)")
    train.add_argument("--timesteps", type=int, default=None,
                       help="policy steps (50 Hz by default); default the yaml's n_timesteps")
    train.add_argument("--seed", type=int, default=None, help="model and env seed (default 0)")
    train.add_argument("--seeds", default=None,
                       help="train one run per seed in parallel, into OUT/seed_<s>/: " + _SEEDS_HELP
                            + "; a re-run skips the seeds already trained")
    train.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                       help="with --seeds: runs at a time (processes, or the CPUs of a local Ray "
                            "runtime; default the number of cores, here %(default)s)")
    _add_backend_arguments(train)
    train.add_argument("--n-envs", type=int, default=1,
                       help="parallel envs; > 1 steps envs 1..K-1 in subprocesses")
    train.add_argument("--out", required=True,
                       help="run directory (model.zip, vecnormalize.json, config.yaml, logs); with "
                            "--seeds the directory of the seed_<s>/ runs")
    train.add_argument("--pid", default="on", help="low-level torque PID: on (default) or off")
    train.add_argument("--preset", default="paper", help=_PRESET_HELP)
    _add_env_id(train)
    train.add_argument("--hyperparams", default=None, help="yaml of hyperparameters (default: the package's)")
    train.add_argument("--action", default=None,
                       help="action parametrization: impedance_residual or torque (default: the yaml's)")
    train.add_argument("--decimation", type=int, default=None,
                       help="env steps per policy step (default: the yaml's, 10 = 50 Hz)")
    train.add_argument("--position-weight", type=float, default=None,
                       help="the training env's position_weight, 1/m (default the env's, 100)")
    train.add_argument("--force-weight", type=float, default=None,
                       help="the training env's force_weight, 1/N (default the env's, 0.02; 0.1 "
                            "makes 1 N cost as much as 1 mm)")
    train.add_argument("--eval-freq", type=int, default=10_000, help="policy steps between evaluations")
    train.add_argument("--eval-tilts", default="-4,0,4",
                       help="a list of evaluation tilts, deg (default %(default)s)")
    eval_seeds = train.add_mutually_exclusive_group()
    eval_seeds.add_argument("--eval-seed", type=int, default=None,
                            help="reset seed of the evaluation episodes (default 0)")
    eval_seeds.add_argument("--eval-seeds", default=None,
                            help="reset seeds of the evaluation episodes, one episode per tilt and "
                                 "seed: " + _SEEDS_HELP)
    train.add_argument("--eval-max-steps", type=int, default=None,
                       help="steps of each evaluation episode, 2 ms each (the metrics start at "
                            "3 s: at least 1510; default the whole 10 s episode)")
    train.add_argument("--stop-when-flat", action="store_true",
                       help="stop a run once its last 3 evaluations lie within 5 %% of each other "
                            "(the sweep's objective J; fbmpc_gym.training.curves.FlatRule)")
    train.add_argument("--checkpoint-freq", type=int, default=50_000,
                       help="policy steps between checkpoints in OUT/checkpoints (and one at the "
                            "end; 0 = none); the same command run again resumes from the last one "
                            "(default %(default)s)")
    train.add_argument("--tensorboard", action="store_true", help="TensorBoard logs in OUT/tensorboard")
    train.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")


def _train(args: argparse.Namespace) -> int:
    import dataclasses  # noqa: PLC0415

    from fbmpc_gym.agents.rl import ALGOS  # noqa: PLC0415
    from fbmpc_gym.training.trainer import (  # noqa: PLC0415
        TrainConfig,
        check_training_requirements,
        load_hyperparams,
        resolve_settings,
        run_state,
    )
    from fbmpc_gym.evaluation.studies import StudyConfig  # noqa: PLC0415
    from fbmpc_gym.training.curves import FlatRule  # noqa: PLC0415
    from fbmpc_gym.training.seeds import (  # noqa: PLC0415
        EVAL_MIN_STEPS,
        EvalSettings,
        evaluation_callbacks,
        parse_seed_range,
    )

    check_training_requirements(tensorboard=args.tensorboard)  # before anything is written
    if args.pid not in ("on", "off"):
        raise ValueError(f"--pid must be on or off, got {args.pid!r}")
    if args.algo in ALGOS:  # malformed YAML, an unknown key: named, before --out is made
        load_hyperparams(args.algo, args.hyperparams, env_id=args.env_id, option="--hyperparams")
    seeds = None
    if args.seeds is not None:
        if args.seed is not None:
            raise ValueError("--seed and --seeds exclude each other: give one seed or a list")
        seeds = parse_seed_range(args.seeds)
        check_int("--workers", args.workers, 1)
    elif args.backend != "pool" or args.address is not None:
        raise ValueError("--backend ray and --address train seeds in parallel: give --seeds (e.g. 0-4)")
    check_int("--checkpoint-freq", args.checkpoint_freq, 0)
    config = TrainConfig(
        algo=args.algo, state_variant=args.state_variant, timesteps=args.timesteps,
        seed=args.seed or 0, n_envs=args.n_envs, out_dir=args.out, torque_pid=args.pid == "on",
        preset=args.preset, hyperparams_file=args.hyperparams, tensorboard=args.tensorboard,
        progress_bar=not args.no_progress, n_threads=args.threads,
        checkpoint_freq=args.checkpoint_freq or None, env_id=args.env_id,
        position_weight=args.position_weight, force_weight=args.force_weight,
    )
    _, wrapper, _ = resolve_settings(config)
    changes = {k: v for k, v in (("action", args.action), ("decimation", args.decimation)) if v is not None}
    if changes:
        config = dataclasses.replace(config, wrapper=dataclasses.replace(wrapper, **changes))
    if args.eval_seeds is not None:
        eval_seeds = parse_seed_range(args.eval_seeds, "--eval-seeds")
    else:
        eval_seeds = (check_int("--eval-seed", 0 if args.eval_seed is None else args.eval_seed, 0),)
    if args.eval_max_steps is not None:  # EvalSettings' own check, by the option's name
        check_int("--eval-max-steps", args.eval_max_steps, EVAL_MIN_STEPS)
    evaluation = EvalSettings(args.eval_freq, StudyConfig.parse_tilts(args.eval_tilts, "--eval-tilts"),
                              eval_seeds, FlatRule() if args.stop_when_flat else None,
                              args.eval_max_steps)
    if seeds is None:  # another run in --out: refused before anything is written
        state = run_state(config, evaluation_callbacks(evaluation))
    _output_dir(args.out, "--out")
    if seeds is not None:
        return _train_seeds(args, config, seeds, evaluation)
    from fbmpc_gym.training.seeds import run_training  # noqa: PLC0415

    if state == "done":
        print(f"{args.out} holds this run trained to the end: nothing to do")
    run = run_training(config, evaluation)
    if run["resumed_from"] is not None and state == "resume":
        print(f"resumed from the checkpoint at {run['resumed_from']} policy steps")
    if run["stopped"] == "flat":
        print(f"stopped at {run['flat_at']} policy steps: the curve is flat")
    last, base = run["last_eval"], run["baseline"] or {}
    out = Path(run["out_dir"])
    print(f"trained {run['timesteps']} policy steps ({run['env_steps']} env steps) in "
          f"{run['wall_time_s']:.0f} s; last eval: return {last['return_mean']:.1f} "
          f"(zero residual {base.get('return_mean', float('nan')):.1f}), E_P {last['position_mae_mm']:.2f} mm, "
          f"E_λ {last['force_mae_n']:.2f} N; best mean return {run['best_return']:.1f} in {out / 'best'}")
    print(f"wrote {out / 'model.zip'}, {out / 'vecnormalize.json'}, {out / 'config.yaml'}, "
          f"{run['learning_curve']}")
    return 0


def _train_seeds(args: argparse.Namespace, config: Any, seeds: tuple[int, ...], evaluation: Any) -> int:
    """``fbmpc train --seeds``: one run per seed in OUT/seed_<s>/, on the pool or on Ray."""
    from fbmpc_gym.training.seeds import SEEDS_FILE, train_seeds  # noqa: PLC0415

    outcome = train_seeds(config, seeds, args.out, evaluation=evaluation, backend=args.backend,
                          workers=args.workers, address=args.address, max_retries=args.max_retries,
                          progress=not args.no_progress)
    for run in outcome.runs:
        last = run.get("last_eval") or {}
        if run["status"] == "done":
            print(f"seed {run['seed']}: {run['timesteps']} policy steps in {run['wall_time_s']} s; "
                  f"last eval return {last.get('return_mean', float('nan')):.1f}, E_P "
                  f"{last.get('position_mae_mm', float('nan')):.2f} mm, E_λ "
                  f"{last.get('force_mae_n', float('nan')):.2f} N; {run['out_dir']}")
        else:
            print(f"seed {run['seed']}: FAILED: {run.get('reason')}")
    where = (f"Ray, {outcome.backend_info['cpus']} CPU(s)" if "cpus" in outcome.backend_info
             else f"{args.workers} worker(s)")
    print(f"new seeds: {outcome.n_new}, skipped (already trained): {outcome.n_skipped}, failed: "
          f"{outcome.n_failed}, wall time {outcome.wall_time_s:.1f} s with {where}; "
          f"summary in {Path(args.out) / SEEDS_FILE}")
    return 1 if outcome.n_failed else 0


# --------------------------------------------------------------------------- fbmpc sweep
def _add_sweep_parser(sub: Any) -> None:
    """The ``sweep`` subcommand: Optuna over the yaml's search space, the study metrics as
    objective."""
    sweep = sub.add_parser("sweep", help="tune an SB3 agent's hyperparameters (Optuna; the yaml's "
                                         "search_space; objective E_λ + E_P + failure penalty)")
    sweep.add_argument("--algo", default="ppo", help="sac, td3 or ppo (default %(default)s)")
    sweep.add_argument("--state-variant", default="force",
                       help=f"one of {', '.join(STATE_VARIANTS)} (default %(default)s)")
    sweep.add_argument("--trials", type=int, default=20, help="trials to end (default %(default)s)")
    sweep.add_argument("--timesteps", type=int, default=None,
                       help="policy steps per trial (default: the yaml's n_timesteps)")
    sweep.add_argument("--hyperparams", default=None,
                       help="yaml with the search_space (default: the package's ALGO.yaml)")
    sweep.add_argument("--pid", default="on", help="low-level torque PID: on (default) or off")
    sweep.add_argument("--preset", default="paper", help=_PRESET_HELP)
    sweep.add_argument("--sampler-seed", type=int, default=0, help="TPE sampler seed (default 0)")
    sweep.add_argument("--score-steps", type=int, default=None,
                       help="steps of each scoring episode (2 ms each, >= 1500; default the full 10 s)")
    sweep.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                       help="trials at a time (processes, or CPUs of a local Ray runtime; default "
                            "the number of cores, here %(default)s)")
    _add_backend_arguments(sweep)
    sweep.add_argument("--out", required=True,
                       help="directory of the journal, trials and results (resumable)")
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")


def _sweep(args: argparse.Namespace) -> int:
    from fbmpc_gym.agents.rl import ALGOS  # noqa: PLC0415
    from fbmpc_gym.training.trainer import check_training_requirements  # noqa: PLC0415
    from fbmpc_gym.training.sweeps import SweepConfig, run_sweep  # noqa: PLC0415

    check_training_requirements()
    if args.pid not in ("on", "off"):
        raise ValueError(f"--pid must be on or off, got {args.pid!r}")
    config = SweepConfig(
        out_dir=args.out, algo=args.algo, state_variant=args.state_variant, trials=args.trials,
        timesteps=args.timesteps, hyperparams_file=args.hyperparams, torque_pid=args.pid == "on",
        preset=args.preset, sampler_seed=args.sampler_seed, score_max_steps=args.score_steps,
        backend=args.backend, workers=args.workers, address=args.address,
        max_retries=args.max_retries,
    )
    if args.algo in ALGOS:
        config.section(option="--hyperparams")  # malformed YAML, an unknown key: named
    config.space()  # a missing or malformed search space, an unknown key: before --out is made
    _output_dir(args.out, "--out")
    title = (f"fbmpc sweep --algo {args.algo} --state-variant {args.state_variant} --trials "
             f"{args.trials} --timesteps {args.timesteps} --pid {args.pid}")
    outcome = run_sweep(config, progress=not args.no_progress, title=title)
    print(outcome.table.to_markdown())
    best = outcome.table.best()
    if best is not None:
        print(f"best: trial {best['trial']}, J {best['objective']:.3f}; score it with `fbmpc study "
              f"--controllers {args.algo}:{best['out_dir']}`")
    print(f"new trials: {outcome.n_new}, wall time {outcome.wall_time_s:.1f} s; wrote "
          f"{', '.join(outcome.files)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fbmpc``; returns the exit code (module docstring: 2 on invalid
    arguments, 1 on a failed write, a missing package or a failed episode).

    :param argv: arguments without the program name; None reads ``sys.argv[1:]``.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"study": _study, "episode": _episode, "experiment": _experiment, "table": _table,
                "train": _train, "sweep": _sweep}
    try:
        code = handlers[args.command](args)
        sys.stdout.flush()  # a reader gone away is seen here, not at the interpreter's exit
        return code
    except BrokenPipeError:
        # The reader of stdout went away (`| head -1`); the harness catches the pipes of its
        # workers and video encoders itself. Quiet, as a Unix tool killed by SIGPIPE; stdout
        # to /dev/null so that the interpreter's last flush does not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 128 + signal.SIGPIPE
    except ValueError as exc:
        print(f"fbmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ImportError) as exc:
        print(f"fbmpc {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        # the runs saved so far are complete files: the same command resumes after them
        print(f"fbmpc {args.command}: interrupted; run the same command again to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
