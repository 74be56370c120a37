"""Per-iteration convergence of our Gauss-Newton SQP against mim_solvers' SolverSQP on the same OCP.

For each MPC formulation (classical, torque, force) this builds the agent from the polishing
env, takes the first solve of an episode (``env.reset(seed)``: x0 from the observation, node
parameters at t = 0, the agent's cold start: x0 repeated and its initial control), and solves
it twice from that same guess, up to ``--max-iterations`` linearisations each:

* ours: :class:`fbmpc_gym.agents.solver.GaussNewtonSQP` (the agent's problem, our options but
  the iteration budget), traced by the solve's ``callback``;
* the oracle: ``mim_solvers.SolverSQP`` (filter line search, the settings of
  ``benchmarks/crocoddyl_reference.py``) on **exactly our OCP**: every node is a Python
  ``crocoddyl.ActionModelAbstract`` evaluating our own CasADi stage functions (dynamics and
  residuals with their Jacobians, Gauss-Newton Hessian R^T R), so there is no modelling
  difference at all (joint damping, rotation residual, contact model are ours on both sides).
  It runs in ``.venv-bench`` (crocoddyl 3.2.1 / mim_solvers 0.3.0 need pin 4.0.0): this script
  saves the CasADi functions and the problem data to a temporary directory and runs itself
  there with ``--oracle-worker DIR``. CasADi is not installed in ``.venv-bench``; the worker
  imports the main environment's casadi package by path (same Python and numpy versions).

Every oracle iterate is re-evaluated with our KKT definition (``evaluate_iteration``), so both
columns of KKT are the same measure; mim_solvers' own KKT is printed too.

Usage::

    .venv/bin/python benchmarks/solver_vs_oracle.py                        # all three
    .venv/bin/python benchmarks/solver_vs_oracle.py --formulations classical --max-iterations 50
    .venv/bin/python benchmarks/solver_vs_oracle.py --damping zero          # damping 0 in our model

Output: a per-iteration table per formulation and ``--out`` (JSON, default
``results/bench/solver_vs_oracle.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH_PYTHON = REPO / ".venv-bench" / "bin" / "python"
FORMULATIONS = ("classical", "torque", "force")


# ================================================================== oracle worker (.venv-bench)
def oracle_worker(directory: pathlib.Path) -> None:
    """Run mim_solvers' SQP on the saved problem; write the per-iteration trace as npz."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import pinocchio  # noqa: F401  (before crocoddyl, as the oracle script does)
    import crocoddyl
    import mim_solvers

    casadi_dir = pathlib.Path(directory / "casadi_path").read_text().strip()
    sys.path.insert(0, casadi_dir)
    import casadi as ca

    data = np.load(directory / "problem.npz")
    x0, params = data["x0"], data["params"]
    xs_init, us_init = data["xs_init"], data["us_init"]
    settings = json.loads((directory / "settings.json").read_text())
    running = ca.Function.load(str(directory / "running.casadi"))
    terminal = ca.Function.load(str(directory / "terminal.casadi"))
    n, nx = us_init.shape[0], xs_init.shape[1]
    nu = us_init.shape[1]
    state = crocoddyl.StateVector(nx)

    class Running(crocoddyl.ActionModelAbstract):
        """One running node of our OCP: x+ = f(x, u, p), cost 1/2 ||r(x, u, p)||^2 (Gauss-Newton)."""

        def __init__(self, p):
            crocoddyl.ActionModelAbstract.__init__(self, state, nu, 0)
            self.p = p

        def calc(self, d, x, u=None):
            if u is None:
                u = np.zeros(nu)
            f, _, _, r, _, _ = running(x, u, self.p)
            r = np.asarray(r).ravel()
            d.xnext[:] = np.asarray(f).ravel()
            d.cost = 0.5 * float(r @ r)

        def calcDiff(self, d, x, u=None):
            if u is None:
                u = np.zeros(nu)
            _, fx, fu, r, rx, ru = (np.asarray(v) for v in running(x, u, self.p))
            r = r.ravel()
            d.Fx[:, :] = fx
            d.Fu[:, :] = fu
            d.Lx[:] = rx.T @ r
            d.Lu[:] = ru.T @ r
            d.Lxx[:, :] = rx.T @ rx
            d.Lxu[:, :] = rx.T @ ru
            d.Luu[:, :] = ru.T @ ru

    class Terminal(crocoddyl.ActionModelAbstract):
        def __init__(self, p):
            crocoddyl.ActionModelAbstract.__init__(self, state, nu, 0)
            self.p = p

        def calc(self, d, x, u=None):
            r = np.asarray(terminal(x, self.p)[0]).ravel()
            d.xnext[:] = x
            d.cost = 0.5 * float(r @ r)

        def calcDiff(self, d, x, u=None):
            r, rx = (np.asarray(v) for v in terminal(x, self.p))
            r = r.ravel()
            d.Lx[:] = rx.T @ r
            d.Lxx[:, :] = rx.T @ rx

    models = [Running(params[k]) for k in range(n)]
    problem = crocoddyl.ShootingProblem(x0, models, Terminal(params[n]))
    problem.nthreads = 1
    solver = mim_solvers.SolverSQP(problem)
    solver.termination_tolerance = float(settings["tolerance"])
    solver.use_filter_line_search = True
    solver.with_callbacks = False

    trace = {k: [] for k in ("cost", "kkt", "step_length", "regularization", "gap_l1", "xs", "us")}

    class Recorder(mim_solvers.CallbackAbstract):
        def __init__(self):
            mim_solvers.CallbackAbstract.__init__(self)

        def __call__(self, s, *args):
            trace["cost"].append(float(s.cost))
            trace["kkt"].append(float(s.KKT))
            trace["step_length"].append(float(s.stepLength))
            trace["regularization"].append(float(s.preg))
            trace["gap_l1"].append(float(s.gap_norm) if hasattr(s, "gap_norm") else float(s.feas))
            trace["xs"].append(np.array(s.xs))
            trace["us"].append(np.array(s.us))

    solver.setCallbacks([Recorder()])
    converged = solver.solve(list(xs_init), list(us_init), int(settings["max_iterations"]), False)
    np.savez(
        directory / "oracle.npz",
        converged=bool(converged), iterations=int(solver.iter),
        final_cost=float(solver.cost), final_kkt=float(solver.KKT),
        xs_final=np.array(solver.xs), us_final=np.array(solver.us),
        **{k: np.array(v) for k, v in trace.items()},
    )


# ================================================================== main process (.venv)
class _RobotWithoutDamping:
    """A Robot proxy whose Pinocchio model has its joint damping set to zero."""

    def __init__(self, robot):
        self._robot = robot

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def pinocchio_model(self):
        model = self._robot.pinocchio_model()
        model.damping[:] = 0.0
        return model


def build_case(formulation: str, seed: int, damping: str, max_iterations: int, time: float | None = None):
    """The agent, x0, params and the agent's cold-start guess of the first solve of an episode.

    ``time``: node parameters at that time instead of the reset observation's (x0 is still
    the reset state: a cold solve of another phase's OCP).
    """
    import gymnasium as gym

    import fbmpc_gym  # noqa: F401  (registers the env ids)
    from fbmpc_gym.agents import mpc
    from fbmpc_gym.agents.solver import SQPOptions

    env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=formulation)
    cls = {"classical": mpc.ClassicalMPC, "torque": mpc.TorqueFeedbackMPC, "force": mpc.ForceFeedbackMPC}[formulation]
    base = env.unwrapped
    robot = base.robot if damping == "model" else _RobotWithoutDamping(base.robot)
    agent = cls(robot=robot, task=base.task, control_dt=base.dt, torque_limits=base.torque_limits,
                state_variant=base.state_variant, solver_options=SQPOptions(max_iterations=max_iterations))
    obs, _ = env.reset(seed=seed)
    batch = {k: np.asarray(v)[None] for k, v in obs.items()}
    x0 = agent._state_from_observation(batch, 0)
    params = agent.node_parameters(float(batch["time"][0][0]) if time is None else float(time))
    xs_init = np.tile(x0, (agent.horizon + 1, 1))
    us_init = np.tile(agent._initial_control(batch, 0), (agent.horizon, 1))
    env.close()
    return agent, x0, params, xs_init, us_init


def run_ours(agent, x0, params, xs_init, us_init) -> dict:
    rows = []
    agent.solver.reset()
    stats = agent.solver.solve(x0, params, xs_init, us_init, callback=rows.append)
    return {"rows": rows, "stats": stats, "xs": agent.solver.xs, "us": agent.solver.us}


def run_oracle(agent, x0, params, xs_init, us_init, max_iterations: int, tolerance: float) -> dict | None:
    import casadi as ca

    from fbmpc_gym.agents.solver import linearization_functions

    if not BENCH_PYTHON.exists():
        print(".venv-bench does not exist (make bench creates it): no oracle", file=sys.stderr)
        return None
    with tempfile.TemporaryDirectory(prefix="fbmpc_oracle_") as tmp:
        d = pathlib.Path(tmp)
        running, terminal = linearization_functions(agent.problem)
        running.save(str(d / "running.casadi"))
        terminal.save(str(d / "terminal.casadi"))
        link = d / "cas"
        link.mkdir()
        (link / "casadi").symlink_to(pathlib.Path(ca.__file__).parent)
        (d / "casadi_path").write_text(str(link))
        np.savez(d / "problem.npz", x0=x0, params=params, xs_init=xs_init, us_init=us_init)
        (d / "settings.json").write_text(json.dumps({"max_iterations": max_iterations, "tolerance": tolerance}))
        proc = subprocess.run([str(BENCH_PYTHON), __file__, "--oracle-worker", str(d)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stdout, proc.stderr, file=sys.stderr)
            raise RuntimeError("oracle worker failed")
        out = dict(np.load(d / "oracle.npz"))
    # our KKT measure on every oracle iterate (and on its final one)
    ours_kkt = []
    for xs, us in zip(out["xs"], out["us"]):
        ours_kkt.append(agent.solver.evaluate_iteration(xs, us, params, 1e-9)["kkt"])
    out["kkt_ours"] = np.array(ours_kkt)
    final = agent.solver.evaluate_iteration(out["xs_final"], out["us_final"], params, 1e-9)
    out["final_kkt_ours"] = final["kkt"]
    out["final_cost_ours"] = final["cost"]
    return out


def print_trace(formulation: str, ours: dict, oracle: dict | None) -> None:
    print(f"\n=== {formulation}: ours {ours['stats'].status} after {ours['stats'].iterations} linearisations, "
          f"cost {ours['stats'].cost:.6f}, KKT {ours['stats'].kkt:.2e}")
    if oracle is not None:
        n_lin = int(oracle["iterations"]) + (1 if bool(oracle["converged"]) else 0)
        print(f"    mim_solvers SQP converged={bool(oracle['converged'])} after {n_lin} linearisations, "
              f"cost {float(oracle['final_cost']):.6f}, its KKT {float(oracle['final_kkt']):.2e}, "
              f"our KKT of its solution {float(oracle['final_kkt_ours']):.2e}")
    print("(cost and KKT of the iterate linearised at that iteration; alpha: the step taken from it;"
          " test: the line-search test that accepted it)")
    print(" it |   ours: cost         KKT     alpha     mu    test  |  mim: cost         KKT(ours) KKT(mim)  alpha    reg")
    n_rows = max(len(ours["rows"]), 0 if oracle is None else len(oracle["cost"]))
    for i in range(n_rows):
        left = ""
        if i < len(ours["rows"]):
            r = ours["rows"][i]
            left = (f"{r['cost']:14.6f} {r['kkt']:9.2e} {r['step_length']:7.4f} {r['regularization']:8.0e} "
                    f"{r.get('accepted_by', ''):>5s}")
        right = ""
        if oracle is not None and i < len(oracle["cost"]):
            right = (f"{oracle['cost'][i]:14.6f} {oracle['kkt_ours'][i]:9.2e} {oracle['kkt'][i]:9.2e} "
                     f"{oracle['step_length'][i]:7.4f} {oracle['regularization'][i]:8.0e}")
        print(f"{i + 1:3d} | {left:51s} | {right}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--formulations", nargs="+", default=list(FORMULATIONS), choices=FORMULATIONS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--times", type=float, nargs="+", default=[None],
                        help="node-parameter times (s) of the cold solves (default: the reset time)")
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--damping", choices=("model", "zero"), default="model",
                        help="joint damping of our model (the oracle uses our model either way)")
    parser.add_argument("--out", type=pathlib.Path, default=REPO / "results" / "bench" / "solver_vs_oracle.json")
    parser.add_argument("--oracle-worker", type=pathlib.Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.oracle_worker is not None:
        oracle_worker(args.oracle_worker)
        return 0
    report = {}
    cases = [(f, t) for f in args.formulations for t in args.times]
    for formulation, t in cases:
        label = formulation if t is None else f"{formulation}@t={t:g}s"
        agent, x0, params, xs_init, us_init = build_case(formulation, args.seed, args.damping, args.max_iterations, t)
        ours = run_ours(agent, x0, params, xs_init, us_init)
        oracle = run_oracle(agent, x0, params, xs_init, us_init, args.max_iterations,
                            agent.solver.options.kkt_tolerance)
        print_trace(label, ours, oracle)
        entry = {
            "ours": {"status": ours["stats"].status, "iterations": ours["stats"].iterations,
                     "cost": ours["stats"].cost, "kkt": ours["stats"].kkt, "trace": ours["rows"]},
        }
        if oracle is not None:
            entry["mim_solvers"] = {
                "converged": bool(oracle["converged"]),
                "linearisations": int(oracle["iterations"]) + (1 if bool(oracle["converged"]) else 0),
                "cost": float(oracle["final_cost"]), "kkt_mim": float(oracle["final_kkt"]),
                "kkt_ours_definition": float(oracle["final_kkt_ours"]),
                "trace": {k: np.asarray(oracle[k]).tolist() for k in ("cost", "kkt", "kkt_ours", "step_length", "regularization")},
            }
        report[label] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"seed": args.seed, "damping": args.damping,
                                    "max_iterations": args.max_iterations, "results": report}, indent=1))
    print(f"\nwrote {os.path.relpath(args.out, REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
