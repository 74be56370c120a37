"""Compiler flags of the SQP iteration: time of one compiled iteration call per flag set.

For one formulation, this runs the agent in a closed loop up to a contact-phase state (t = 3.2 s,
untilted, PID on), then compiles the same CasADi iteration function with each flag set and
times the calls on that state, interleaving the variants over repeats (so that machine load
hits them alike). It prints the median call time and the ratio to the first flag set.

    .venv/bin/python benchmarks/solver_flags.py --formulation torque
    .venv/bin/python benchmarks/solver_flags.py --flags "-O1" "-O2 -march=native"

Measured here (2-core Xeon, rocketlake): -O2 -march=native ran 0.67x (classical) and 0.69x
(torque-feedback) of -O1; -O2 or -O3 alone 0.97-0.99x; -ffast-math no better than without.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import tempfile
import time

import casadi as ca
import numpy as np

DEFAULT_FLAGS = ("-O1", "-O2", "-O3", "-O1 -march=native", "-O2 -march=native")


def main() -> None:
    import gymnasium as gym

    import fbmpc_gym  # noqa: F401  (registers the env)
    from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--formulation", default="classical", choices=("classical", "torque", "force"))
    parser.add_argument("--flags", nargs="+", default=list(DEFAULT_FLAGS),
                        help="flag sets, each one string; the first is the baseline")
    parser.add_argument("--repeat", type=int, default=15, help="interleaved repeats")
    parser.add_argument("--calls", type=int, default=300, help="calls per repeat and variant")
    args = parser.parse_args()

    cls = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}
    env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=args.formulation, tilt_deg=0.0)
    agent = cls[args.formulation](env)
    obs, _ = env.reset(seed=0)
    agent.reset()
    for _ in range(1600):
        action, _ = agent.predict(obs)
        obs, *_ = env.step(action)
    solver = agent.solver
    cur = solver._cur
    inputs = (solver._x[cur], solver._u[cur], solver._p, solver._mu, solver._c, solver._ls)
    solver._mu[0] = solver.options.regularization_min

    with tempfile.TemporaryDirectory() as tmp:
        fn = solver.function_vm
        sym = fn.mx_in()
        named = ca.Function("iteration", sym, fn.call(sym), fn.name_in(), fn.name_out())
        source = pathlib.Path(tmp) / "iteration.c"
        generator = ca.CodeGenerator("iteration.c", {"with_header": False})
        generator.add(named)
        source.write_text(generator.dump())
        variants = []
        for i, flags in enumerate(args.flags):
            library = pathlib.Path(tmp) / f"iteration_{i}.so"
            t0 = time.perf_counter()
            subprocess.run(["gcc", *flags.split(), "-shared", "-fPIC", "-o", str(library), str(source), "-lm"],
                           check=True)
            print(f"compiled {flags!r} in {time.perf_counter() - t0:.1f} s", flush=True)
            function = ca.external("iteration", str(library))
            buf, trigger = function.buffer()
            for j, arr in enumerate(inputs):
                buf.set_arg(j, memoryview(arr))
            outputs = [np.zeros(np.asarray(function.size_out(j)).prod()) for j in range(function.n_out())]
            for j, arr in enumerate(outputs):
                buf.set_res(j, memoryview(arr))
            variants.append((flags, buf, trigger, outputs))
        times: list[list[float]] = [[] for _ in variants]
        for _ in range(args.repeat):
            for k, (_, _, trigger, _) in enumerate(variants):
                t0 = time.perf_counter()
                for _ in range(args.calls):
                    trigger()
                times[k].append((time.perf_counter() - t0) / args.calls)
        base = float(np.median(times[0]))
        print(f"{args.formulation}: nx={solver._nx}, nu={solver._nu}, N={solver._n}; one iteration call")
        for (flags, _, _, outputs), t in zip(variants, times):
            diff = np.abs(outputs[-1] - variants[0][3][-1]).max()
            print(f"  {flags:28s} median {1e6 * np.median(t):7.1f} us   ratio {np.median(t) / base:5.3f}"
                  f"   (info differs from the baseline by {diff:.1e})")


if __name__ == "__main__":
    main()
