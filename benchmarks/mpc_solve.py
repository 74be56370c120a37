"""MPC solve-time benchmark (issue 3 §7): our three formulations, and Crocoddyl on the classical one.

For each formulation (classical, torque, force) this runs one closed-loop episode of the
polishing env (untilted table, torque PID on, default noise) with the formulation's agent, and
reports per solve: median, p95 and max wall time (``agent.solver_stats.solve_time_s``) and
mean SQP iterations. Goal on the project's 2-core machine: median <= 0.5 ms per solve.

For the classical formulation it also saves the sequence of solves (initial states and per-node
references, see ``benchmarks/crocoddyl_reference.py`` for the file format) and, when the oracle
environment ``.venv-bench`` exists (``make bench`` creates it), re-solves that sequence with
Crocoddyl's native models and mim_solvers' SQP, then prints the time ratio ours / Crocoddyl.
Goal: ratio <= 1.0.

The two solvers see the same x0 sequence (ours, from the closed loop); each warm-starts from its
own previous solution shifted by one node. Only the solve is timed on both sides (building the
node parameters / setting the references is not). Two ratios are printed: the closed-loop one
(our solves timed inside the episode, with the simulation between them) and the replay one
(our solver re-solving the recorded sequence back to back, exactly as the oracle does: the
like-for-like figure). Deviations of the reference OCP from ours
(joint damping, the orientation residual, the KKT measure) are listed in the oracle's docstring.

Usage::

    .venv/bin/python benchmarks/mpc_solve.py                       # all three, 10 s episodes
    .venv/bin/python benchmarks/mpc_solve.py --duration 3 --formulations classical

Outputs go to ``--out-dir`` (default ``results/bench``): ``mpc_solve.json`` (the summary),
``classical_sequence.npz`` + ``classical_sequence.json`` (the oracle's input) and
``crocoddyl_reference.json`` (the oracle's output).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH_PYTHON = REPO / ".venv-bench" / "bin" / "python"
ORACLE = REPO / "benchmarks" / "crocoddyl_reference.py"
FORMULATIONS = ("classical", "torque", "force")
MEDIAN_GOAL_S = 0.5e-3
RATIO_GOAL = 1.0


def _agent_class(formulation: str):
    from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC

    return {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}[
        formulation
    ]


def run_episode(formulation: str, duration: float, seed: int) -> dict:
    """One closed-loop episode; per-solve statistics (and, for classical, the OCP sequence)."""
    import gymnasium as gym

    import fbmpc_gym  # noqa: F401  (registers the env ids)

    env = gym.make(
        "fbmpc_gym/IiwaPolishing-v0", state_variant=formulation, torque_pid=True, tilt_deg=0.0
    )
    t_build = time.perf_counter()
    agent = _agent_class(formulation)(env)
    build_s = time.perf_counter() - t_build
    obs, _ = env.reset(seed=seed)
    agent.reset()
    record = {"solve_time_s": [], "iterations": [], "status": [], "kkt": []}
    max_abs_dq = np.zeros(agent.nq)
    sequence = {"times": [], "x0": [], "params": [], "u0": []} if formulation == "classical" else None
    t_wall = time.perf_counter()
    while True:
        t = float(np.asarray(obs["time"]).reshape(-1)[0])
        if t >= duration - 1e-9:
            break
        max_abs_dq = np.maximum(max_abs_dq, np.abs(np.asarray(obs["dq"], float).reshape(-1)))
        out = agent.predict(obs)
        action = out[0] if isinstance(out, tuple) else out
        stats = agent.solver_stats
        if stats is None:  # no solve ran (non-finite observation): nothing to time
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
            continue
        record["solve_time_s"].append(stats.solve_time_s)
        record["iterations"].append(stats.iterations)
        record["status"].append(stats.status)
        record["kkt"].append(stats.kkt)
        if sequence is not None:
            sequence["times"].append(t)
            sequence["x0"].append(np.concatenate([obs["q"], obs["dq"]]).astype(float))
            sequence["params"].append(agent.node_parameters(t))
            sequence["u0"].append(np.array(agent.solver.us[0], dtype=float))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    episode_wall_s = time.perf_counter() - t_wall
    env.close()
    times = np.array(record["solve_time_s"])
    status = np.array(record["status"])
    result = {
        "formulation": formulation,
        "n_solves": int(len(times)),
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(np.max(times)),
        "mean_s": float(np.mean(times)),
        "mean_iterations": float(np.mean(record["iterations"])),
        "max_iterations_hit": int(np.sum(status == "max_iterations")),
        "failures": int(agent.failure_count),
        "median_kkt": float(np.nanmedian(record["kkt"])),
        "max_abs_dq": max_abs_dq.tolist(),
        "over_velocity_limit": bool(np.any(max_abs_dq > agent.robot.velocity_limits)),
        "agent_build_s": build_s,
        "episode_wall_s": episode_wall_s,
        "solve_times_s": times.tolist(),
        "iterations": [int(i) for i in record["iterations"]],
    }
    return {"result": result, "sequence": sequence, "agent": agent}


def replay(agent, sequence: dict) -> dict:
    """Re-solve a recorded classical sequence with our solver, back to back, as the oracle does.

    Same x0 and node parameters, warm start from our own previous solution shifted by one node
    (as the agent does), the first solve from x0 repeated and gravity compensation. Without
    the simulation between solves this is the like-for-like comparison with the oracle.
    """
    agent.reset()
    solver = agent.solver
    n = agent.horizon
    times, iterations = [], []
    xs = us = None
    for x0, params in zip(sequence["x0"], sequence["params"]):
        if xs is None:
            xs_init = np.tile(x0, (n + 1, 1))
            us_init = np.tile(agent.gravity_compensation(x0[: agent.nq]), (n, 1))
        else:
            xs_init = np.vstack([xs[1:], xs[-1:]])
            us_init = np.vstack([us[1:], us[-1:]])
        stats = solver.solve(x0, params, xs_init, us_init)
        times.append(stats.solve_time_s)
        iterations.append(stats.iterations)
        xs, us = np.array(solver.xs), np.array(solver.us)
    times = np.array(times)
    return {
        "n_solves": int(len(times)),
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(np.max(times)),
        "mean_s": float(np.mean(times)),
        "mean_iterations": float(np.mean(iterations)),
    }


# ------------------------------------------------------------------------- oracle input
def _solver_option(agent, name: str, default):
    options = getattr(agent.solver, "options", None)
    return getattr(options, name, default)


def oracle_inputs(agent, sequence: dict) -> tuple[dict, dict, list[str]]:
    """The oracle's npz arrays and weights JSON from a classical run; plus consistency problems.

    The translation weight varies per node (phase ramps, xy-only), so it goes per node and axis
    into the npz (``translation``: c = w² / scale with scale = Δt on running nodes, 1 on the
    terminal one); every other weight is a constant of ``agent.weights``, checked here against
    the parameters the agent really used.
    """
    layout = agent.stage_model.layout
    N, dt = agent.horizon, agent.node_dt
    w = agent.weights
    from fbmpc_gym.robot import ALL_JOINTS

    sel = [ALL_JOINTS.index(j) for j in agent.robot.joint_names]  # active among A1..A7
    params = np.array(sequence["params"])  # (T, N+1, n_params)
    scale = np.array([dt] * N + [1.0])[None, :, None]
    translation = params[:, :, layout["w_translation"]] ** 2 / scale
    weights = {
        "dt": dt,
        "horizon": N,
        "q_ref": np.asarray(agent.robot.q0, float).tolist(),
        "posture": w.posture,
        "posture_q": np.array(w.posture_q)[sel].tolist(),
        "posture_dq": np.array(w.posture_dq)[sel].tolist(),
        "torque": w.torque,
        "translation": "npz",
        "velocity": w.velocity,
        "velocity_terminal": w.velocity_terminal,
        "rotation": w.rotation,
        "rotation_rpy": [np.pi, 0.0, np.pi],
        "force": w.force,
        "baumgarte_gains": [0.0, float(agent.dynamics.baumgarte_gain)],
        "damping": np.asarray(agent.pin_model.damping, float).tolist(),
        "max_iterations": int(_solver_option(agent, "max_iterations", 8)),
        "tolerance": float(_solver_option(agent, "kkt_tolerance", 1e-4)),
    }
    problems = []

    def expect(name, value):
        got = params[:, :, layout[name]]
        if not np.allclose(got, np.broadcast_to(value, got.shape), rtol=1e-9, atol=1e-12):
            problems.append(f"{name} is not the constant the oracle assumes")

    root = np.sqrt(scale)  # (1, N+1, 1)
    expect("q_ref", np.array(weights["q_ref"]))
    expect("w_posture", np.sqrt(w.posture) * root * np.array(weights["posture_q"]))
    expect("w_velocity_q", np.sqrt(w.posture) * root * np.array(weights["posture_dq"]))
    expect("w_torque", np.concatenate([np.full((N, 1), np.sqrt(w.torque * dt)), [[0.0]]])[None])
    expect("w_velocity", np.concatenate(
        [np.full((N, 1), np.sqrt(w.velocity * dt)), [[np.sqrt(w.velocity_terminal)]]])[None])
    expect("w_rotation", np.sqrt(w.rotation) * root)
    contact = params[:, :, layout["contact_active"]][..., 0]
    w_force = params[:, :N, layout["w_force"]][..., 0]
    if not np.allclose(w_force, contact[:, :N] * np.sqrt(w.force * dt)):
        problems.append("w_force is not sqrt(force·Δt) on the contact nodes and 0 elsewhere")
    robot = agent.robot
    if robot.variant != "drake" or tuple(robot.locked_joints) != ("A7",):
        problems.append(
            f"the oracle models the drake robot with A7 locked; the env has variant "
            f"{robot.variant!r}, locked {robot.locked_joints}"
        )
    arrays = {
        "times": np.array(sequence["times"]),
        "x0": np.array(sequence["x0"]),
        "p_ref": params[:, :, layout["p_ref"]],
        "force_ref": params[:, :, layout["force_ref"]][..., 0],
        "contact_active": contact,
        "translation": translation,
        "u0": np.array(sequence["u0"]),
    }
    return arrays, weights, problems


def run_oracle(npz: pathlib.Path, out: pathlib.Path, damping_check: bool) -> dict | None:
    if not BENCH_PYTHON.exists():
        print(
            "\n.venv-bench does not exist: no Crocoddyl reference. Create it with `make bench`, or\n"
            "  python3 -m venv .venv-bench && .venv-bench/bin/pip install crocoddyl==3.2.1 "
            "mim-solvers==0.3.0 pin==4.0.0 numpy\nthen rerun this script."
        )
        return None
    command = [str(BENCH_PYTHON), str(ORACLE), "--npz", str(npz), "--out", str(out)]
    if damping_check:
        command.append("--damping-check")
    print("\n$ " + " ".join(os.path.relpath(c, REPO) if c.startswith(str(REPO)) else c
                            for c in command))
    completed = subprocess.run(command, cwd=REPO)
    if completed.returncode != 0:
        print(f"the Crocoddyl reference failed (exit {completed.returncode})")
        return None
    return json.loads(out.read_text())


# ------------------------------------------------------------------------- report
def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:7.3f}"


def print_table(results: list[dict]) -> None:
    print("\nsolve time per formulation (one closed-loop episode each)")
    print(f"{'formulation':<12} {'solves':>6} {'median ms':>9} {'p95 ms':>7} {'max ms':>7} "
          f"{'mean it':>7} {'>8 it':>5} {'fail':>4}  goal median <= 0.5 ms")
    for r in results:
        verdict = "met" if r["median_s"] <= MEDIAN_GOAL_S else "NOT met"
        print(f"{r['formulation']:<12} {r['n_solves']:>6} {_ms(r['median_s']):>9} "
              f"{_ms(r['p95_s'])} {_ms(r['max_s'])} {r['mean_iterations']:>7.2f} "
              f"{r['max_iterations_hit']:>5} {r['failures']:>4}  {verdict}")
    for r in results:
        if r["over_velocity_limit"]:
            print(f"  WARNING: the {r['formulation']} closed loop exceeded the joint velocity limits "
                  f"(max |dq| = {np.round(r['max_abs_dq'], 1).tolist()} rad/s): its solve sequence "
                  "is not a representative one")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="episode length, s")
    parser.add_argument("--formulations", nargs="+", default=list(FORMULATIONS),
                        choices=FORMULATIONS, help="which MPCs to run")
    parser.add_argument("--seed", type=int, default=0, help="env reset seed")
    parser.add_argument("--out-dir", type=pathlib.Path, default=REPO / "results" / "bench")
    parser.add_argument("--no-crocoddyl", action="store_true", help="skip the Crocoddyl reference")
    parser.add_argument("--no-damping-check", action="store_true",
                        help="skip the oracle's damped re-solve (Python actuation, untimed)")
    args = parser.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f} (shared machine: timings vary with load)")

    results = []
    classical_sequence = None
    for formulation in args.formulations:
        print(f"running {formulation} ({args.duration:g} s episode) ...", flush=True)
        run = run_episode(formulation, args.duration, args.seed)
        results.append(run["result"])
        r = run["result"]
        print(f"  {r['n_solves']} solves, median {_ms(r['median_s']).strip()} ms, agent built in "
              f"{r['agent_build_s']:.1f} s, episode {r['episode_wall_s']:.1f} s", flush=True)
        if formulation == "classical":
            classical_sequence = oracle_inputs(run["agent"], run["sequence"])
            r["replay"] = replay(run["agent"], run["sequence"])
            p = r["replay"]
            print(f"  replay of the same {p['n_solves']} solves back to back: median "
                  f"{_ms(p['median_s']).strip()} ms, p95 {_ms(p['p95_s']).strip()} ms, max "
                  f"{_ms(p['max_s']).strip()} ms, mean iterations {p['mean_iterations']:.2f}",
                  flush=True)
    print_table(results)

    report = {
        "duration_s": args.duration,
        "seed": args.seed,
        "load_average": os.getloadavg()[0],
        "goal_median_s": MEDIAN_GOAL_S,
        "formulations": {r["formulation"]: {k: v for k, v in r.items()} for r in results},
    }
    if classical_sequence is not None and not args.no_crocoddyl:
        arrays, weights, problems = classical_sequence
        npz = args.out_dir / "classical_sequence.npz"
        np.savez(npz, **arrays)
        npz.with_suffix(".json").write_text(json.dumps(weights, indent=2))
        print(f"\nsaved the classical solve sequence to {os.path.relpath(npz, REPO)} (+ .json)")
        for problem in problems:
            print(f"  WARNING: {problem}; the oracle's OCP differs from ours")
        oracle = run_oracle(npz, args.out_dir / "crocoddyl_reference.json",
                            not args.no_damping_check)
        if oracle is not None:
            theirs = oracle["summary"]
            report["crocoddyl"] = {k: v for k, v in oracle.items()
                                   if k not in ("solve_times_s", "iterations")}
            print("\nclassical OCP, ours / Crocoddyl+mim_solvers (goal <= "
                  f"{RATIO_GOAL:.1f}x; Crocoddyl median {_ms(theirs['median_s']).strip()} ms, "
                  f"mean iterations {theirs['mean_iterations']:.2f}):")
            ratios = {}
            for label, ours in (("closed_loop", report["formulations"]["classical"]),
                                ("replay", report["formulations"]["classical"]["replay"])):
                ratio = {
                    "median": ours["median_s"] / theirs["median_s"],
                    "p95": ours["p95_s"] / theirs["p95_s"],
                    "mean": ours["mean_s"] / theirs["mean_s"],
                    "per_iteration": (ours["mean_s"] / max(ours["mean_iterations"], 1e-9))
                    / (theirs["mean_s"] / max(theirs["mean_iterations"], 1e-9)),
                }
                ratios[label] = ratio
                verdict = "met" if ratio["median"] <= RATIO_GOAL else "NOT met"
                print(f"  {label:<11}: median {ratio['median']:.2f}x "
                      f"({_ms(ours['median_s']).strip()} ms), p95 {ratio['p95']:.2f}x, mean "
                      f"{ratio['mean']:.2f}x, per iteration {ratio['per_iteration']:.2f}x "
                      f"(ours {ours['mean_iterations']:.2f} iterations): {verdict}")
            report["ratio"] = ratios
    out = args.out_dir / "mpc_solve.json"
    out.write_text(json.dumps(report))
    print(f"\nwrote {os.path.relpath(out, REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
