"""MPC solve-time benchmark: our three formulations, and Crocoddyl on the classical one.

For each formulation (classical, torque, force) this runs one closed-loop episode of the
polishing env (untilted table unless ``--tilt``, torque PID on, default noise) with the
formulation's agent, and reports per solve: median, p95 and max wall time
(``SolverStats.solve_time_s``) and mean SQP iterations. Goal on the project's 2-core machine:
median <= 0.5 ms per solve on an arm of 7 controlled joints or more, <= 0.4 ms on one of 6 or
fewer (the iiwa's 6 with A7 locked included). ``--robot NAME`` runs another registered arm
(``fbmpc_gym.robots.ROBOTS``; ``make bench ROBOT=NAME``); the Crocoddyl oracle is the iiwa's only.

For the classical formulation every solve is recorded as the solver got it (``recording.py``:
the delay-predicted x0, the node parameters of t + delay, the agent's warm start) and, when the
oracle environment ``.venv-bench`` exists (``make bench`` creates it), solved again with
Crocoddyl + mim_solvers' SQP on **our OCP exactly** (``crocoddyl_reference.py``: damping,
orientation, torque and velocity residuals compiled from ``oracle_models.cpp``). Two figures:

* **equal problems** (the comparison): every recorded problem from the same initial guess (our
  agent's warm start at that step) in both solvers, up to ``REPLAY_MAX_ITERATIONS``
  iterations. First the check that the problems and solutions are equal: the oracle's cost of
  our solutions against ours, our KKT residual at the oracle's solutions, and the first
  controls of both at ``AGREEMENT_TOLERANCE`` (goal ``|du0|/|u0| <= AGREEMENT_GOAL``). Then
  the time ratio ours / oracle per solve that both converged at ``REPLAY_TOLERANCE`` (each
  solver its own KKT measure): median, p95, and the iterations of each. Goal: ratio <= 1.0;
* **closed loop** (as before): each solver warm-starts from its own previous solution, at most
  8 iterations; the ratio of our closed-loop solve times (simulation between solves) and of our
  back-to-back re-solve of the sequence (``sequence``) to the oracle's.

Only the solve is timed on both sides (building the node parameters / setting the references
is not).

With ``--casadi`` (``make bench`` passes it) every formulation's recorded solves also go to the
CasADi oracles of ``casadi_oracles.py`` (FATROP; sqpmethod with HPIPM), built from our OCP, on the
same equal-problem terms: agreement of costs and first controls at ``AGREEMENT_TOLERANCE``,
time ratio on the solves both converged at ``REPLAY_TOLERANCE``.

Usage::

    .venv/bin/python benchmarks/mpc_solve.py                       # all three, 10 s episodes
    .venv/bin/python benchmarks/mpc_solve.py --duration 3 --formulations classical
    .venv/bin/python benchmarks/mpc_solve.py --robot ur5 --formulations force

Outputs go to ``--out-dir`` (default ``results/bench``): ``mpc_solve.json`` (the summary),
``classical_sequence.npz`` + ``classical_sequence.json`` (the oracle's input) and
``crocoddyl_reference.json`` + ``.npz`` (the oracle's output).
"""

from __future__ import annotations

import argparse
import json
import math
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
"""Median solve goal for 7 or more controlled joints, s."""
MEDIAN_GOAL_6DOF_S = 0.4e-3
"""Median solve goal for 6 or fewer controlled joints, s."""


def median_goal(nq: int) -> float:
    """The median solve-time goal (s) of an arm with ``nq`` controlled joints."""
    return MEDIAN_GOAL_S if nq >= 7 else MEDIAN_GOAL_6DOF_S
RATIO_GOAL = 1.0
REPLAY_TOLERANCE = 1e-4
"""KKT tolerance of the timed equal-problem replay (both solvers, each its own KKT measure)."""
AGREEMENT_TOLERANCE = 1e-9
"""KKT tolerance of the untimed replay whose first controls are compared."""
AGREEMENT_GOAL = 1e-6
"""|u0 ours - u0 oracle|_inf / |u0 ours|_inf at the agreement tolerance."""
REPLAY_MAX_ITERATIONS = 200
"""Iteration budget of the replays ("to convergence")."""


def _agent_class(formulation: str):
    from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC

    return {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}[
        formulation
    ]


def run_episode(formulation: str, duration: float, seed: int, tilt_deg: float = 0.0,
                robot: str = "iiwa14") -> dict:
    """One closed-loop episode on ``robot``; per-solve statistics and the recorded solves."""
    import gymnasium as gym

    import fbmpc_gym  # noqa: F401  (registers the env ids)
    from recording import run_recorded_episode

    env = gym.make(
        fbmpc_gym.GENERIC_ENV_ID, robot=robot, state_variant=formulation, torque_pid=True,
        tilt_deg=tilt_deg,
    )
    t_build = time.perf_counter()
    agent = _agent_class(formulation)(env)
    build_s = time.perf_counter() - t_build
    episode = run_recorded_episode(agent, env, duration, seed)
    env.close()
    solves = episode["solves"]
    times = np.array([r.stats.solve_time_s for r in solves])
    status = np.array([r.stats.status for r in solves])
    iterations = [int(r.stats.iterations) for r in solves]
    max_abs_dq = episode["max_abs_dq"]
    result = {
        "formulation": formulation,
        "robot": robot,
        "nq": int(agent.nq),
        "goal_median_s": median_goal(agent.nq),
        "n_solves": int(len(times)),
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(np.max(times)),
        "mean_s": float(np.mean(times)),
        "mean_iterations": float(np.mean(iterations)),
        "max_iterations_hit": int(np.sum(status == "max_iterations")),
        "failures": int(agent.failure_count),
        "median_kkt": float(np.nanmedian([r.stats.kkt for r in solves])),
        "max_abs_dq": max_abs_dq.tolist(),
        "over_velocity_limit": bool(np.any(max_abs_dq > agent.robot.velocity_limits)),
        "agent_build_s": build_s,
        "episode_wall_s": episode["wall_s"],
        "solve_times_s": times.tolist(),
        "iterations": iterations,
    }
    return {"result": result, "solves": solves, "agent": agent}


def replay_sequence(agent, solves) -> dict:
    """Re-solve a recorded sequence with our solver, back to back, as the oracle's sequence run.

    Same x0 and node parameters, warm start from our own previous solution shifted by one node
    (as the agent does), the first solve from the recorded cold start. Without the simulation
    between solves this is the like-for-like figure of the oracle's ``sequence`` run.
    """
    from fbmpc_gym.agents.solver import shift_trajectory

    solver = agent.solver
    solver.reset()
    times, iterations = [], []
    xs = us = None
    for r in solves:
        if xs is None:
            xs_init, us_init = r.xs_init, r.us_init
        else:
            xs_init, us_init = shift_trajectory(xs, us)
        stats = solver.solve(r.x0, r.params, xs_init, us_init)
        times.append(stats.solve_time_s)
        iterations.append(stats.iterations)
        xs, us = solver.xs, solver.us
    times = np.array(times)
    return {
        "n_solves": int(len(times)),
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(np.max(times)),
        "mean_s": float(np.mean(times)),
        "mean_iterations": float(np.mean(iterations)),
    }


def replay_equal(agent, solves, tolerance: float, max_iterations: int) -> dict:
    """Every recorded solve from its recorded initial guess, with our solver, to ``tolerance``.

    A solver of the agent's problem and options, but for the KKT tolerance and the iteration
    budget. :return: arrays ``solve_times`` (s), ``iterations``, ``converged``, ``kkt``, ``u0``,
    ``xs``, ``us`` (one row per solve).
    """
    import dataclasses

    from fbmpc_gym.agents.solver import GaussNewtonSQP

    options = dataclasses.replace(agent.solver.options, kkt_tolerance=tolerance, max_iterations=max_iterations)
    solver = GaussNewtonSQP(agent.problem, options)
    for r in solves[:20]:  # warm-up: first calls touch cold caches
        solver.solve(r.x0, r.params, r.xs_init, r.us_init)
    out = {k: [] for k in ("solve_times", "iterations", "converged", "kkt", "u0", "xs", "us")}
    for r in solves:
        stats = solver.solve(r.x0, r.params, r.xs_init, r.us_init)
        out["solve_times"].append(stats.solve_time_s)
        out["iterations"].append(stats.iterations)
        out["converged"].append(stats.status == "converged")
        out["kkt"].append(stats.kkt)
        xs, us = solver.xs, solver.us
        out["u0"].append(us[0])
        out["xs"].append(xs)
        out["us"].append(us)
    return {k: np.array(v) for k, v in out.items()}


# ------------------------------------------------------------------------- oracle input
def _solver_option(agent, name: str, default):
    options = getattr(agent.solver, "options", None)
    return getattr(options, name, default)


def oracle_comparable(agent, solves) -> list:
    """The recorded solves the oracle can pose exactly: those whose orientation reference is the
    fixed tool-down one (in the reach phase the agent's moves along its minimum-jerk path)."""
    from fbmpc_gym.agents.costs import ROTATION_REFERENCE, rotation_parameter

    fixed = rotation_parameter(ROTATION_REFERENCE)
    rotation = agent.stage_model.layout["R_ref"]
    return [r for r in solves if np.allclose(r.params[:, rotation], fixed, rtol=0, atol=1e-15)]


def oracle_inputs(agent, solves, ours_agreement: dict | None = None) -> tuple[dict, dict, list[str]]:
    """The oracle's npz arrays and weights JSON from a classical run; plus consistency problems.

    The translation weight varies per node (phase ramps, xy-only), so it goes per node and axis
    into the npz (``translation``: c = w² / scale with scale = Δt on running nodes, 1 on the
    terminal one); every other weight is a constant of ``agent.weights``, checked here against
    the parameters the agent really used. ``ours_agreement``: our replay at the agreement
    tolerance (:func:`replay_equal`), whose solutions the oracle evaluates in its problem.
    """
    layout = agent.stage_model.layout
    N, dt = agent.horizon, agent.node_dt
    w = agent.weights
    from fbmpc_gym.agents.costs import ROTATION_REFERENCE, rotation_parameter
    from fbmpc_gym.robots import per_joint

    params = np.array([r.params for r in solves])  # (T, N+1, n_params)
    scale = np.array([dt] * N + [1.0])[None, :, None]
    translation = params[:, :, layout["w_translation"]] ** 2 / scale
    # rpy of our rotation reference (roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll))
    R = ROTATION_REFERENCE
    rpy = [float(np.arctan2(R[2, 1], R[2, 2])), float(np.arcsin(-R[2, 0])), float(np.arctan2(R[1, 0], R[0, 0]))]
    weights = {
        "dt": dt,
        "horizon": N,
        "q_ref": np.asarray(agent.robot.q0, float).tolist(),
        "posture": w.posture,
        "posture_q": per_joint(agent.robot, "posture_q", w.posture_q).tolist(),
        "posture_dq": per_joint(agent.robot, "posture_dq", w.posture_dq).tolist(),
        "torque": w.torque,
        "translation": "npz",
        "velocity": w.velocity,
        "velocity_terminal": w.velocity_terminal,
        "rotation": w.rotation,
        "rotation_rpy": rpy,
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
    expect("R_ref", rotation_parameter(ROTATION_REFERENCE))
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
        "times": np.array([r.t for r in solves]),
        "x0": np.array([r.x0 for r in solves]),
        "p_ref": params[:, :, layout["p_ref"]],
        "force_ref": params[:, :, layout["force_ref"]][..., 0],
        "contact_active": contact,
        "translation": translation,
        "xs_init": np.array([r.xs_init for r in solves]),
        "us_init": np.array([r.us_init for r in solves]),
        "u0": np.array([r.us[0] for r in solves]),
    }
    if ours_agreement is not None:
        arrays["ours_xs"], arrays["ours_us"] = ours_agreement["xs"], ours_agreement["us"]
    return arrays, weights, problems


def run_oracle(npz: pathlib.Path, out: pathlib.Path, extra: list[str]) -> tuple[dict, dict] | None:
    """Run ``crocoddyl_reference.py`` on ``npz`` in .venv-bench; its JSON report and arrays."""
    if not BENCH_PYTHON.exists():
        print(
            "\n.venv-bench does not exist: no Crocoddyl reference. `make bench` creates it (the\n"
            "Makefile's BENCH_ORACLE packages) and reruns this script."
        )
        return None
    command = [str(BENCH_PYTHON), str(ORACLE), "--npz", str(npz), "--out", str(out)] + extra
    print("\n$ " + " ".join(os.path.relpath(c, REPO) if c.startswith(str(REPO)) else c
                            for c in command), flush=True)
    completed = subprocess.run(command, cwd=REPO)
    if completed.returncode != 0:
        print(f"the Crocoddyl reference failed (exit {completed.returncode})")
        return None
    return json.loads(out.read_text()), dict(np.load(out.with_suffix(".npz")))


def compare_equal_problems(agent, solves, ours: dict, ours_agreement: dict, theirs: dict) -> dict:
    """Equal problems, same initial guesses: equality of the OCPs, agreement, time ratio.

    * equality: the oracle's cost of our agreement solutions against ours (relative), and our
      KKT residual at the oracle's agreement solutions;
    * agreement: ``|u0 ours - u0 oracle|_inf / |u0 ours|_inf`` on the solves both solvers
      converged at the agreement tolerance; the goal is <= ``AGREEMENT_GOAL``;
    * time: on the solves both converged at the replay tolerance, the per-solve ratio
      ours / oracle (median), the medians of each and their iterations.
    """
    layout_params = [r.params for r in solves]
    mu = agent.solver.options.regularization_min
    our_cost = np.array([agent.solver.evaluate_iteration(xs, us, p, mu)["cost"]
                         for xs, us, p in zip(ours_agreement["xs"], ours_agreement["us"], layout_params)])
    their_cost = theirs["ours_cost"]
    cost_rel = np.abs(their_cost - our_cost) / np.maximum(np.abs(our_cost), 1e-12)
    kkt_ours_at_theirs = np.array([
        agent.solver.evaluate_iteration(xs, us, p, mu)["kkt"]
        for xs, us, p in zip(theirs["agreement_xs"], theirs["agreement_us"], layout_params)])
    both = ours_agreement["converged"] & theirs["agreement_converged"]
    u_ours, u_theirs = ours_agreement["u0"], theirs["agreement_u0"]
    rel = np.max(np.abs(u_ours - u_theirs), axis=1) / np.maximum(np.max(np.abs(u_ours), axis=1), 1e-12)
    agreement = {
        "n_solves": int(len(rel)),
        "both_converged": int(np.sum(both)),
        "ours_converged": int(np.sum(ours_agreement["converged"])),
        "oracle_converged": int(np.sum(theirs["agreement_converged"])),
        "u0_relative_median": float(np.median(rel[both])) if both.any() else math.nan,
        "u0_relative_max": float(np.max(rel[both])) if both.any() else math.nan,
        "within_goal": int(np.sum(rel[both] <= AGREEMENT_GOAL)),
        "goal": AGREEMENT_GOAL,
        "cost_relative_max": float(np.max(cost_rel)),
        "cost_relative_median": float(np.median(cost_rel)),
        "oracle_gap_of_ours_max": float(np.max(theirs["ours_gap"])),
        "our_kkt_at_oracle_median": float(np.median(kkt_ours_at_theirs)),
        "our_kkt_at_oracle_max": float(np.max(kkt_ours_at_theirs)),
    }
    conv = ours["converged"] & theirs["replay_converged"]
    t_ours, t_theirs = ours["solve_times"], theirs["replay_solve_times"]
    it_ours, it_theirs = ours["iterations"], theirs["replay_iterations"]
    ratio = t_ours[conv] / t_theirs[conv]
    timing = {
        "n_solves": int(len(t_ours)),
        "both_converged": int(np.sum(conv)),
        "ours_converged": int(np.sum(ours["converged"])),
        "oracle_converged": int(np.sum(theirs["replay_converged"])),
    }
    if not conv.any():  # nothing to compare: the counts say why
        return {"agreement": agreement, "timing": timing}
    timing |= {
        "ratio_median": float(np.median(ratio)),
        "ratio_p95": float(np.percentile(ratio, 95)),
        "ratio_of_medians": float(np.median(t_ours[conv]) / np.median(t_theirs[conv])),
        "ours_median_s": float(np.median(t_ours[conv])),
        "oracle_median_s": float(np.median(t_theirs[conv])),
        "ours_iterations_median": float(np.median(it_ours[conv])),
        "oracle_iterations_median": float(np.median(it_theirs[conv])),
        "ours_iterations_mean": float(np.mean(it_ours[conv])),
        "oracle_iterations_mean": float(np.mean(it_theirs[conv])),
        "per_iteration_ratio_median": float(np.median(ratio * it_theirs[conv] / it_ours[conv])),
    }
    return {"agreement": agreement, "timing": timing}


# ------------------------------------------------------------------------- report
def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:7.3f}"


def print_table(results: list[dict]) -> None:
    print("\nsolve time per formulation (one closed-loop episode each)")
    print(f"{'robot':<8} {'nq':>2} {'formulation':<12} {'solves':>6} {'median ms':>9} {'p95 ms':>7} "
          f"{'max ms':>7} {'mean it':>7} {'>8 it':>5} {'fail':>4}  goal median")
    for r in results:
        goal = r.get("goal_median_s", MEDIAN_GOAL_S)
        verdict = "met" if r["median_s"] <= goal else "NOT met"
        print(f"{r.get('robot', 'iiwa14'):<8} {r.get('nq', 6):>2} {r['formulation']:<12} "
              f"{r['n_solves']:>6} {_ms(r['median_s']):>9} "
              f"{_ms(r['p95_s'])} {_ms(r['max_s'])} {r['mean_iterations']:>7.2f} "
              f"{r['max_iterations_hit']:>5} {r['failures']:>4}  <= {goal * 1e3:.1f} ms: {verdict}")
    for r in results:
        if r["over_velocity_limit"]:
            print(f"  WARNING: the {r['formulation']} closed loop exceeded the joint velocity limits "
                  f"(max |dq| = {np.round(r['max_abs_dq'], 1).tolist()} rad/s): its solve sequence "
                  "is not a representative one")


def _print_equal_problems(cmp: dict) -> None:
    a, t = cmp["agreement"], cmp["timing"]
    print(f"\nequal problems (our OCP in both; every recorded solve from our agent's initial guess):")
    print(f"  OCP equality: the oracle's cost of our solutions = ours to {a['cost_relative_max']:.1e} "
          f"(relative, max), its gaps of them {a['oracle_gap_of_ours_max']:.1e}; our KKT at its "
          f"solutions: median {a['our_kkt_at_oracle_median']:.1e}, max {a['our_kkt_at_oracle_max']:.1e}")
    verdict = "met" if a["both_converged"] and a["within_goal"] == a["both_converged"] else "NOT met"
    print(f"  agreement (KKT <= {AGREEMENT_TOLERANCE:g} on both sides): {a['both_converged']}/{a['n_solves']} "
          f"solves converged in both (ours {a['ours_converged']}, oracle {a['oracle_converged']}); "
          f"|du0|/|u0| median {a['u0_relative_median']:.1e}, max {a['u0_relative_max']:.1e}; "
          f"{a['within_goal']} within {a['goal']:g}: {verdict}")
    if "ratio_median" not in t:
        print(f"  time per converged solve: no solve converged in both (ours {t['ours_converged']}, "
              f"oracle {t['oracle_converged']} of {t['n_solves']}): no ratio")
        return
    verdict = "met" if t["ratio_median"] <= RATIO_GOAL else "NOT met"
    print(f"  time per converged solve (KKT <= {REPLAY_TOLERANCE:g}, {t['both_converged']}/{t['n_solves']} "
          f"converged in both; ours {t['ours_converged']}, oracle {t['oracle_converged']}): ours / oracle "
          f"median {t['ratio_median']:.2f}x (p95 {t['ratio_p95']:.2f}x; ratio of medians "
          f"{t['ratio_of_medians']:.2f}x: {_ms(t['ours_median_s']).strip()} / {_ms(t['oracle_median_s']).strip()} ms); "
          f"iterations median {t['ours_iterations_median']:.0f} / {t['oracle_iterations_median']:.0f}, mean "
          f"{t['ours_iterations_mean']:.2f} / {t['oracle_iterations_mean']:.2f}; per iteration "
          f"{t['per_iteration_ratio_median']:.2f}x: {verdict} (goal <= {RATIO_GOAL:.1f}x)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="episode length, s")
    parser.add_argument("--formulations", nargs="+", default=list(FORMULATIONS),
                        choices=FORMULATIONS, help="which MPCs to run")
    parser.add_argument("--seed", type=int, default=0, help="env reset seed")
    parser.add_argument("--tilt", type=float, default=0.0, help="table tilt, deg")
    parser.add_argument("--robot", default="iiwa14",
                        help="the arm, a key of fbmpc_gym.robots.ROBOTS (default iiwa14); the "
                             "Crocoddyl oracle runs for the iiwa only")
    parser.add_argument("--out-dir", type=pathlib.Path, default=REPO / "results" / "bench")
    parser.add_argument("--no-crocoddyl", action="store_true", help="skip the Crocoddyl reference")
    parser.add_argument("--native", action="store_true",
                        help="the oracle with Crocoddyl's native models only (not our OCP)")
    import casadi_oracles

    parser.add_argument("--casadi", action="store_true",
                        help="also the CasADi oracles (casadi_oracles.py: FATROP, sqpmethod + HPIPM) on "
                             "every formulation's recorded solves")
    parser.add_argument("--casadi-oracles", nargs="+", default=list(casadi_oracles.DEFAULT_ORACLES),
                        choices=list(casadi_oracles.ORACLES), help="which CasADi oracles (with --casadi)")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration must be > 0 s, got {args.duration}")
    from fbmpc_gym.robots import robot_choices

    if args.robot not in robot_choices():
        parser.error(f"--robot must be one of {robot_choices()}, got {args.robot!r}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f} (shared machine: timings vary with load)")

    results = []
    classical = None
    casadi_results = {}
    for formulation in args.formulations:
        print(f"running {formulation} ({args.duration:g} s episode) ...", flush=True)
        run = run_episode(formulation, args.duration, args.seed, args.tilt, args.robot)
        results.append(run["result"])
        r = run["result"]
        print(f"  {r['n_solves']} solves, median {_ms(r['median_s']).strip()} ms, agent built in "
              f"{r['agent_build_s']:.1f} s, episode {r['episode_wall_s']:.1f} s", flush=True)
        if formulation == "classical":
            classical = run
            r["sequence"] = replay_sequence(run["agent"], run["solves"])
            p = r["sequence"]
            print(f"  the same {p['n_solves']} problems back to back, own warm start: median "
                  f"{_ms(p['median_s']).strip()} ms, p95 {_ms(p['p95_s']).strip()} ms, max "
                  f"{_ms(p['max_s']).strip()} ms, mean iterations {p['mean_iterations']:.2f}",
                  flush=True)
        if args.casadi:
            print(f"  the same {r['n_solves']} problems with ours and the CasADi oracles "
                  f"{', '.join(args.casadi_oracles)} ...", flush=True)
            casadi_results[formulation] = casadi_oracles.run_comparison(
                run["agent"], run["solves"], args.casadi_oracles)
    print_table(results)
    if casadi_results:
        casadi_oracles.print_report(casadi_results)

    report = {
        "duration_s": args.duration,
        "seed": args.seed,
        "tilt_deg": args.tilt,
        "load_average": os.getloadavg()[0],
        "robot": args.robot,
        "goal_median_s": results[0]["goal_median_s"] if results else MEDIAN_GOAL_S,
        "formulations": {r["formulation"]: {k: v for k, v in r.items()} for r in results},
    }
    if casadi_results:
        report["casadi_oracles"] = casadi_results
    if classical is not None and not args.no_crocoddyl and args.robot != "iiwa14":
        print("\nthe Crocoddyl oracle models the iiwa only: skipped for --robot "
              f"{args.robot}")
    elif classical is not None and not args.no_crocoddyl:
        agent, solves = classical["agent"], classical["solves"]
        comparable = oracle_comparable(agent, solves)
        if len(comparable) < len(solves):
            print(f"  {len(solves) - len(comparable)} solves of the reach phase left out (moving "
                  "orientation reference, which the oracle does not model)")
        solves = comparable
        print(f"\nour solver on the {len(solves)} recorded problems from the recorded initial guesses "
              f"(up to {REPLAY_MAX_ITERATIONS} iterations) ...", flush=True)
        ours = replay_equal(agent, solves, REPLAY_TOLERANCE, REPLAY_MAX_ITERATIONS)
        ours_agreement = replay_equal(agent, solves, AGREEMENT_TOLERANCE, REPLAY_MAX_ITERATIONS)
        arrays, weights, problems = oracle_inputs(agent, solves, ours_agreement)
        npz = args.out_dir / "classical_sequence.npz"
        np.savez(npz, **arrays)
        npz.with_suffix(".json").write_text(json.dumps(weights, indent=2))
        print(f"saved the classical solve sequence to {os.path.relpath(npz, REPO)} (+ .json)")
        for problem in problems:
            print(f"  WARNING: {problem}; the oracle's OCP differs from ours")
        extra = ["--replay-tolerance", str(REPLAY_TOLERANCE), "--agreement-tolerance", str(AGREEMENT_TOLERANCE),
                 "--replay-max-iterations", str(REPLAY_MAX_ITERATIONS)] + (["--native"] if args.native else [])
        oracle = run_oracle(npz, args.out_dir / "crocoddyl_reference.json", extra)
        if oracle is not None:
            theirs_report, theirs = oracle
            report["crocoddyl"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("solve_times_s", "iterations")}
                                   if isinstance(v, dict) else v for k, v in theirs_report.items()}
            seq = theirs_report["sequence"]["summary"]
            print("\nclosed-loop figure, ours / Crocoddyl+mim_solvers, each from its own warm start, "
                  f"at most 8 iterations (Crocoddyl median {_ms(seq['median_s']).strip()} ms, mean "
                  f"iterations {seq['mean_iterations']:.2f}, {seq['not_converged']} not converged):")
            ratios = {}
            for label, mine in (("closed_loop", report["formulations"]["classical"]),
                                ("sequence", report["formulations"]["classical"]["sequence"])):
                ratio = {
                    "median": mine["median_s"] / seq["median_s"],
                    "p95": mine["p95_s"] / seq["p95_s"],
                    "mean": mine["mean_s"] / seq["mean_s"],
                    "per_iteration": (mine["mean_s"] / max(mine["mean_iterations"], 1e-9))
                    / (seq["mean_s"] / max(seq["mean_iterations"], 1e-9)),
                }
                ratios[label] = ratio
                print(f"  {label:<11}: median {ratio['median']:.2f}x "
                      f"({_ms(mine['median_s']).strip()} ms), p95 {ratio['p95']:.2f}x, mean "
                      f"{ratio['mean']:.2f}x, per iteration {ratio['per_iteration']:.2f}x "
                      f"(ours {mine['mean_iterations']:.2f} iterations)")
            report["ratio"] = ratios
            if "replay_converged" in theirs:
                report["equal_problems"] = compare_equal_problems(agent, solves, ours, ours_agreement, theirs)
                _print_equal_problems(report["equal_problems"])
    out = args.out_dir / "mpc_solve.json"
    out.write_text(json.dumps(report, default=casadi_oracles.json_default))
    print(f"\nwrote {os.path.relpath(out, REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
