"""The paper's state-variant question asked of RL: PPO on each state variant, 3 training seeds.

Three steps, each resumable (``OUT`` default ``results/showcase``)::

    # 1. train: 3 seeds per variant on Ray, the shipped PPO hyperparameters and budget
    fbmpc train --algo ppo --state-variant classical --timesteps 60000 --n-envs 1 \\
        --eval-freq 7500 --eval-tilts=-4,0,4 --seeds 0-2 --backend ray --out OUT/classical
    (the same for torque and force)

    # 2. score all nine under the full study's conditions
    python benchmarks/rl_state_variants.py score --out OUT [--backend ray] [--workers 2]

    # 3. the table (mean ± std over the training seeds beside the MPCs), the best seed per
    #    variant, and with --ship its files in fbmpc_gym/pretrained/v0/ppo_<variant>/
    python benchmarks/rl_state_variants.py report --out OUT --mpc-study results/study [--ship]

Step 2 is ``fbmpc study --controllers ppo:OUT/<variant>/seed_<s> (×9) --pid both --tilts
6,4,2,0,-2,-4,-6 --seeds 10 --preset paper`` into ``OUT/study``. Step 3 picks each variant's
best seed by the sweep's objective on the sweep's runs (``fbmpc_gym.training.sweeps.
SWEEP_RUNS``: tilts and seeds the study never uses), not by the study's own numbers, and
scores the v0 tables' ``v0/ppo_force`` on the same runs. ``--ship`` writes
``v0/ppo_classical`` and ``v0/ppo_torque``; ``v0/ppo_force`` is replaced only with
``--replace-force`` and only by a force seed with a lower objective there (its numbers are
quoted in the v0 study and experiment tables, which would have to be run again). This is the
60 000-step showcase of the v0 tables: the agents shipped as ``pretrained/ppo_<variant>`` are
the plateau agents of ``benchmarks/learning_curves.py ship``, which this script never writes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from fbmpc_gym.agents.rl import pretrained_dir
from fbmpc_gym.envs import STATE_VARIANTS
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fbmpc_gym.training.sweeps import score_run_dir
from fbmpc_gym.training.seeds import seed_dir

SEEDS = (0, 1, 2)
SHIPPED_FILES = ("model.zip", "vecnormalize.json", "config.yaml", "evaluations.csv",
                 "learning_curve.png", "baseline.json")
# (label, metric, aggregate of the runs of one controller): means, or maxima over runs
ROWS = (("E_P (mm)", "position_mae_mm", "mean"), ("E_λ (N)", "force_mae_n", "mean"),
        ("λ_max (N)", "force_max_n", "max"), ("t_break (%)", "break_pct", "max"),
        ("E_τ (N·m)", "torque_mae_nm", "mean"))


def controllers(out: Path) -> list[str]:
    """The nine ``ppo:DIR`` names, variant by variant."""
    return [f"ppo:{seed_dir(out / v, s)}" for v in STATE_VARIANTS for s in SEEDS]


def score(args: argparse.Namespace) -> None:
    out = Path(args.out).resolve()
    config = StudyConfig(out_dir=str(out / "study"), controllers=tuple(controllers(out)),
                         pid=(False, True), preset="paper", workers=args.workers,
                         backend=args.backend)
    outcome = run_study(config, title="PPO per state variant, 3 training seeds")
    print(f"new runs {outcome.n_new}, skipped {outcome.n_skipped}, failed {outcome.n_failed}, "
          f"wall {outcome.wall_time_s:.0f} s ({args.backend}, {args.workers} CPU(s))")


def _groups(study: Path) -> dict[tuple[str, bool], dict]:
    table = json.loads((study / "table.json").read_text())
    return {(g["controller"], bool(g["pid"])): g for g in table["groups"]}


def _value(group: dict, metric: str, aggregate: str) -> float:
    summary = group["metrics"][metric]
    return float(summary["max"] if aggregate == "max" else summary["mean"])


def _cell(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def report(args: argparse.Namespace) -> None:
    out = Path(args.out).resolve()
    ours = _groups(out / "study")
    mpc = _groups(Path(args.mpc_study)) if args.mpc_study else {}
    names = {v: [f"ppo:{seed_dir(out / v, s)}" for s in SEEDS] for v in STATE_VARIANTS}
    lines = []
    for pid in (True, False):
        head = [f"{v} MPC" for v in STATE_VARIANTS if (v, pid) in mpc] + [f"PPO {v}" for v in STATE_VARIANTS]
        lines += [f"**{'With' if pid else 'Without'} the PID** (PPO: mean ± std over 3 training "
                  "seeds of each seed's 70-run value)", "",
                  "| metric | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
        for label, metric, aggregate in ROWS:
            cells = [(f"{_value(mpc[(v, pid)], metric, aggregate):.2f}") for v in STATE_VARIANTS
                     if (v, pid) in mpc]
            cells += [_cell([_value(ours[(n, pid)], metric, aggregate) for n in names[v]])
                      for v in STATE_VARIANTS]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        failed = [str(sum(ours[(n, pid)]["n_failed"] for n in names[v])) for v in STATE_VARIANTS]
        ok = [str(sum(ours[(n, pid)]["n_ok"] for n in names[v])) for v in STATE_VARIANTS]
        lines.append("| runs ok / failed | " + " | ".join(
            [f"{mpc[(v, pid)]['n_ok']} / {mpc[(v, pid)]['n_failed']}" for v in STATE_VARIANTS if (v, pid) in mpc]
            + [f"{o} / {f}" for o, f in zip(ok, failed)]) + " |")
        lines.append("")
    delta = ["| ΔE_λ (N), without − with PID | " + " | ".join(
        [f"{_value(mpc[(v, False)], 'force_mae_n', 'mean') - _value(mpc[(v, True)], 'force_mae_n', 'mean'):.2f}"
         for v in STATE_VARIANTS if (v, True) in mpc and (v, False) in mpc]
        + [_cell([_value(ours[(n, False)], "force_mae_n", "mean") - _value(ours[(n, True)], "force_mae_n", "mean")
                  for n in names[v]]) for v in STATE_VARIANTS]) + " |"]
    lines += delta
    text = "\n".join(lines)
    print(text)
    (out / "table.md").write_text(text + "\n")

    print("\nSelection on the sweep's runs (PID on; J = mean(E_λ + E_P) + failure penalty):")
    selection = {}
    for v in STATE_VARIANTS:
        scored = []
        for s in SEEDS:
            run = seed_dir(out / v, s)
            result = score_run_dir(run)
            train = json.loads((run / "run.json").read_text())
            scored.append((result["objective"], s, result, train["wall_time_s"]))
            print(f"  {v} seed {s}: J {result['objective']:.3f} (E_λ {result['force_mae_n']:.2f} N, "
                  f"E_P {result['position_mae_mm']:.2f} mm), trained in {train['wall_time_s']} s")
        best = min(scored, key=lambda item: item[0])
        selection[v] = {"seed": best[1], "objective": best[0], "all": {s: j for j, s, *_ in scored}}
    shipped = score_run_dir(pretrained_dir("v0/ppo_force"))
    print(f"  v0/ppo_force: J {shipped['objective']:.3f} (E_λ {shipped['force_mae_n']:.2f} N, "
          f"E_P {shipped['position_mae_mm']:.2f} mm)")
    selection["shipped_ppo_force"] = {"objective": shipped["objective"]}
    (out / "selection.json").write_text(json.dumps(selection, indent=2))
    if not args.ship:
        return
    for v in STATE_VARIANTS:
        if v == "force" and (not args.replace_force or selection[v]["objective"] >= shipped["objective"]):
            print(f"  v0/ppo_force kept (J {shipped['objective']:.3f}); the best new force seed: seed "
                  f"{selection[v]['seed']}, J {selection[v]['objective']:.3f}")
            continue
        source = seed_dir(out / v, selection[v]["seed"])
        target = Path(__file__).resolve().parents[1] / "fbmpc_gym" / "pretrained" / "v0" / f"ppo_{v}"
        target.mkdir(parents=True, exist_ok=True)
        for name in SHIPPED_FILES:
            shutil.copyfile(source / name, target / name)
        print(f"  shipped {source} -> {target}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="step", required=True)
    s = sub.add_parser("score", help="the study of the nine agents")
    s.add_argument("--out", default="results/showcase")
    s.add_argument("--backend", default="ray", choices=("pool", "ray"))
    s.add_argument("--workers", type=int, default=2)
    r = sub.add_parser("report", help="table, selection, --ship")
    r.add_argument("--out", default="results/showcase")
    r.add_argument("--mpc-study", default=None,
                   help="a study directory with the classical, torque and force MPC rows")
    r.add_argument("--ship", action="store_true",
                   help="copy the best seed per variant into fbmpc_gym/pretrained/v0/ppo_<variant>/")
    r.add_argument("--replace-force", action="store_true",
                   help="with --ship: replace v0/ppo_force by the best force seed if its J is lower")
    args = parser.parse_args(argv)
    if args.step == "score":
        score(args)
    else:
        report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
