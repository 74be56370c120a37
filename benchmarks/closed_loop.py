"""Where the time of one closed-loop MPC step goes: solve, agent overhead, env step.

For each formulation, one episode of the polishing env (``--preset``, default "paper"; table
tilt ``--tilt``, default 2 deg; ``--steps`` steps of 2 ms, default 5000 = 10 s) is run with the
formulation's agent through ``gym.make``, and every step is split into

* **solve**: the wall time of ``GaussNewtonSQP.solve`` (``SolverStats.solve_time_s``);
* **agent overhead**: the rest of ``agent.predict`` (observation handling, the pre-solve
  stage's one C call (estimator, disturbance observer, delay predictor), node parameters and
  reference, command rule, and the C call that subtracts d̂, clips and records the command);
* **env.step**: the wall time of ``env.step`` (through the ``gym.make`` wrappers).

All figures are medians and means over the episode in microseconds, printed with their ratio
to baselines measured in the same process just before: an empty Python function call, and
the raw ``mujoco.mj_step`` calls of one env step on the same scene. A second,
instrumented pass of the same episode times the agent's stages one by one (each wrapped in a
timer, which adds about one empty call each) to show where the overhead goes, and splits
``env.step`` into its one C call (``fbmpc_env_step``: the plant period with its 4 ``mj_step``,
the ground truth with the contact force, the observation) and the Python around it.

The same pass then replays the episode's actions on a fresh env (same seed: the same states)
without the agent in between, and compares per step in contact (t >= the approach's end) the
C call and ``env.step`` in the loop with the same calls warm, and with 4 ``mj_step`` from
copies of those states: what the solve's eviction of the plant's code and data costs.

After the episode, the pre-solve stage is also timed alone, in a tight loop with warm caches
(its whole call, its C arithmetic and the compiled models inside): the in-loop stage time
minus this is what the solve's and the env step's eviction of its code and data costs.

Goals: agent overhead <= 30 us and env.step <= 40 us per step (median). On a shared machine,
run ``--repeat 3`` and read the range (the summary gives each figure's median over the
episode, min-max over repeats).

Usage::

    .venv/bin/python benchmarks/closed_loop.py                         # all three, 5000 steps
    .venv/bin/python benchmarks/closed_loop.py --formulations classical --steps 2000
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Callable

import numpy as np

FORMULATIONS = ("classical", "torque", "force")
OVERHEAD_GOAL_US = 30.0
ENV_STEP_GOAL_US = 40.0


def _agent_class(formulation: str):
    from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC

    return {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC}[formulation]


def _make_env(formulation: str, preset: str, tilt: float):
    import gymnasium as gym

    import fbmpc_gym  # noqa: F401  (registers the env id)

    return gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant=formulation, preset=preset, tilt_deg=tilt)


def baselines(env, repeats: int = 20000) -> dict[str, float]:
    """Seconds per empty Python call and per env step's worth of raw mj_step calls (and that
    number of calls)."""
    import mujoco

    from fbmpc_gym.envs.polishing_env import CYCLES_PER_STEP

    def empty() -> None:
        return None

    t0 = time.perf_counter()
    for _ in range(repeats):
        empty()
    t_empty = (time.perf_counter() - t0) / repeats
    raw = env.unwrapped
    model, data = raw.model, mujoco.MjData(raw.model)
    nq = raw.robot.nq
    data.qpos[:nq] = raw.robot.q0
    mujoco.mj_forward(model, data)
    data.ctrl[:nq] = data.qfrc_bias[:nq]
    n_phys = repeats // 4 * CYCLES_PER_STEP
    t0 = time.perf_counter()
    for _ in range(n_phys):
        mujoco.mj_step(model, data)
    t_phys = (time.perf_counter() - t0) / n_phys
    return {"empty_call_s": t_empty, "mj_steps_of_one_env_step_s": CYCLES_PER_STEP * t_phys,
            "mj_steps_per_env_step": CYCLES_PER_STEP}


def _wrap(owner: Any, name: str, totals: dict[str, float], label: str,
          samples: list[float] | None = None) -> None:
    """Shadow ``owner.name`` by a timed wrapper accumulating into ``totals[label]`` (and
    appending each call's seconds to ``samples``)."""
    inner: Callable = getattr(owner, name)
    clock = time.perf_counter

    def timed(*args, **kwargs):
        t0 = clock()
        out = inner(*args, **kwargs)
        elapsed = clock() - t0
        totals[label] += elapsed
        if samples is not None:
            samples.append(elapsed)
        return out

    setattr(owner, name, timed)


_ENV_C = "env.step: C call"
# (where, attribute, label): the agent's stages outside the solve and the env step's C call,
# timed in the second pass
_STAGES = (
    ("agent", "_state_from_observation", "measured state"),
    ("presolve", "run", "pre-solve stage (C: estimator, observer, predictor)"),
    ("agent", "solve_parameters", "node parameters + reference"),
    ("agent", "_command", "command rule"),
    ("presolve", "send", "send (C: − d̂, clip, record)"),
    ("plant", "_c_step", _ENV_C),
)


def run(formulation: str, steps: int, preset: str, tilt: float, seed: int, instrument: bool) -> dict:
    """One episode; per-step solve, overhead and env.step times (s), and stage totals (s)."""
    env = _make_env(formulation, preset, tilt)
    agent = _agent_class(formulation)(env)
    stage_totals: dict[str, float] = {}
    c_samples: list[float] = []
    if instrument:
        owners = {"agent": agent, "presolve": agent._presolve, "plant": env.unwrapped._plant}
        for where, name, label in _STAGES:
            owner = owners[where]
            if owner is not None and hasattr(owner, name):
                stage_totals[label] = 0.0
                _wrap(owner, name, stage_totals, label, c_samples if label == _ENV_C else None)
    obs, _ = env.reset(seed=seed)
    agent.reset()
    clock = time.perf_counter
    predict_s = np.zeros(steps)
    solve_s = np.zeros(steps)
    env_s = np.zeros(steps)
    actions = np.zeros((steps, env.unwrapped.robot.nq))
    done = 0
    for k in range(steps):
        t0 = clock()
        action, _ = agent.predict(obs)
        t1 = clock()
        obs, _, terminated, truncated, _ = env.step(action)
        t2 = clock()
        stats = agent.solver_stats
        predict_s[k] = t1 - t0
        solve_s[k] = stats.solve_time_s if stats is not None else 0.0
        env_s[k] = t2 - t1
        actions[k] = action
        done = k + 1
        if terminated or truncated:
            break
    alone = _stage_alone(agent) if not instrument else {}
    contact_from = int(round(env.unwrapped.task.approach_end / env.unwrapped.dt))
    env.close()
    predict_s, solve_s, env_s = predict_s[:done], solve_s[:done], env_s[:done]
    result = {
        "formulation": formulation, "steps": done, "failures": agent.failure_count,
        "predict_s": predict_s, "solve_s": solve_s, "overhead_s": predict_s - solve_s, "env_s": env_s,
        "stages_s": {label: total / done for label, total in stage_totals.items()},
        "alone_s": alone,
    }
    if instrument and len(c_samples) == done:
        result["replay"] = _replay(formulation, preset, tilt, seed, actions[:done], contact_from,
                                   np.array(c_samples), env_s)
    return result


def _replay(formulation: str, preset: str, tilt: float, seed: int, actions: np.ndarray,
            contact_from: int, c_loop_s: np.ndarray, env_loop_s: np.ndarray) -> dict[str, float]:
    """Median seconds per step in contact (steps >= ``contact_from``) of the env's C call and
    of ``env.step``: in the closed loop (``c_loop_s``, ``env_loop_s``), replayed warm (the same
    actions on a fresh env of the same seed, nothing in between), and of 4 ``mj_step`` from
    copies of the replayed states."""
    import mujoco

    env = _make_env(formulation, preset, tilt)
    raw = env.unwrapped
    totals = {_ENV_C: 0.0}
    c_warm: list[float] = []
    _wrap(raw._plant, "_c_step", totals, _ENV_C, c_warm)
    env.reset(seed=seed)
    scratch = mujoco.MjData(raw.model)
    clock = time.perf_counter
    env_warm = np.zeros(len(actions))
    physics = []
    for k, action in enumerate(actions):
        t0 = clock()
        env.step(action)
        env_warm[k] = clock() - t0
        if k >= contact_from:
            mujoco.mj_copyData(scratch, raw.model, raw.data)
            t0 = clock()
            for _ in range(raw._plant.cycles_per_period):
                mujoco.mj_step(raw.model, scratch)
            physics.append(clock() - t0)
    env.close()
    c_warm_s = np.array(c_warm)
    if len(actions) <= contact_from or len(c_warm_s) != len(actions):
        return {}
    window = slice(contact_from, len(actions))
    return {
        "steps in contact": len(actions) - contact_from,
        "C call in the loop": float(np.median(c_loop_s[window])),
        "C call replayed warm": float(np.median(c_warm_s[window])),
        "4 mj_step from the same states": float(np.median(physics)),
        "env.step in the loop": float(np.median(env_loop_s[window])),
        "env.step replayed warm": float(np.median(env_warm[window])),
    }


def _stage_alone(agent, repeats: int = 5000) -> dict[str, float]:
    """Seconds per call of the pre-solve stage timed alone, in a tight loop from the agent's
    last memory (no solve, no env step in between: warm caches): the whole ``run``, its one C
    call, and the compiled models the C call runs."""
    stage = agent._presolve
    memory, sent = agent._estimates.get(0), agent._sent.get(0)
    if memory is None:
        return {}
    t = memory.time + agent.control_dt
    measured = memory.measured
    calls = {"PresolveStage.run": lambda: stage.run(t, measured, memory.estimate, agent.control_dt,
                                                    memory.disturbance, sent, agent.gravity_compensation),
             "  its arithmetic (fbmpc_presolve)": lambda: stage._presolve(stage._address)}
    residual, predictor = stage.residual_model, stage.predictor_model
    if residual is not None:
        calls["    observer's residual model"] = residual
    if predictor is not None:
        calls["    predictor's model"] = predictor
    out = {}
    for label, call in calls.items():
        call()
        start = time.perf_counter()
        for _ in range(repeats):
            call()
        out[label] = (time.perf_counter() - start) / repeats
    return out


def _us(seconds: float) -> str:
    return f"{1e6 * seconds:8.1f}"


def print_result(result: dict, base: dict[str, float]) -> None:
    """The per-step table of one episode, with ratios to the baselines."""
    empty, phys = base["empty_call_s"], base["mj_steps_of_one_env_step_s"]
    print(f"\n{result['formulation']}: {result['steps']} steps, {result['failures']} failed solves")
    print(f"  {'per step':28s} {'median us':>9s} {'mean us':>8s}  ratios (median)")
    rows = (("predict (solve + overhead)", result["predict_s"]), ("  solve", result["solve_s"]),
            ("  agent overhead", result["overhead_s"]), ("env.step (gym.make)", result["env_s"]))
    for name, values in rows:
        median = float(np.median(values))
        print(f"  {name:28s} {_us(median)} {_us(float(np.mean(values)))}  "
              f"{median / empty:7.0f} empty calls, {median / phys:5.2f} x {base['mj_steps_per_env_step']} mj_step")
    for label, seconds in result["alone_s"].items():
        print(f"  {label:28s} {_us(seconds)}           {seconds / empty:7.0f} empty calls (alone, warm caches)")
    overhead = float(np.median(result["overhead_s"]))
    ratio = overhead / float(np.median(result["solve_s"]))
    verdict = "ok" if 1e6 * overhead <= OVERHEAD_GOAL_US else "ABOVE GOAL"
    env_step = float(np.median(result["env_s"]))
    env_verdict = "ok" if 1e6 * env_step <= ENV_STEP_GOAL_US else "ABOVE GOAL"
    print(f"  overhead / solve = {ratio:.2f}; overhead goal <= {OVERHEAD_GOAL_US:.0f} us: {verdict}; "
          f"env.step goal <= {ENV_STEP_GOAL_US:.0f} us: {env_verdict}")


def print_stages(result: dict) -> None:
    """The instrumented pass: mean time per step of each stage outside the solve, and of the
    env step's C call and the Python around it."""
    print(f"  {result['formulation']} stages (instrumented pass, mean us per step):")
    stages = dict(result["stages_s"])
    env_c = stages.pop(_ENV_C, None)
    for label, seconds in stages.items():
        print(f"    {label:30s} {_us(seconds)}")
    print(f"    {'agent overhead (this pass)':30s} {_us(float(np.mean(result['overhead_s'])))}")
    env_s = float(np.mean(result["env_s"]))
    print(f"    {'env.step (this pass)':30s} {_us(env_s)}")
    if env_c is not None:
        print(f"    {'  C call (fbmpc_env_step)':30s} {_us(env_c)}")
        print(f"    {'  Python and wrappers':30s} {_us(env_s - env_c)}")
    replay = result.get("replay")
    if replay:
        print(f"  {result['formulation']} env step in contact ({replay['steps in contact']} steps, "
              "median us per step):")
        for label, seconds in replay.items():
            if label != "steps in contact":
                print(f"    {label:30s} {_us(seconds)}")
        python_loop = replay["env.step in the loop"] - replay["C call in the loop"]
        python_warm = replay["env.step replayed warm"] - replay["C call replayed warm"]
        print(f"    {'Python and wrappers, loop/warm':30s} {_us(python_loop)} {_us(python_warm).strip()}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--formulations", nargs="+", default=list(FORMULATIONS), choices=FORMULATIONS)
    parser.add_argument("--steps", type=int, default=5000, help="env steps per episode (2 ms each)")
    parser.add_argument("--preset", default="paper", help="the env's perturbation preset")
    parser.add_argument("--tilt", type=float, default=2.0, help="table tilt, deg")
    parser.add_argument("--seed", type=int, default=0, help="env reset seed")
    parser.add_argument("--no-stages", action="store_true", help="skip the instrumented pass")
    parser.add_argument("--repeat", type=int, default=1, help="episodes per formulation (summary: min-max)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1, got {args.repeat}")
    print(f"preset={args.preset}, tilt={args.tilt} deg, seed={args.seed}, {args.steps} steps")
    medians: dict[str, list[tuple[float, ...]]] = {f: [] for f in args.formulations}
    for k in range(args.repeat):
        base = baselines(_make_env(args.formulations[0], args.preset, args.tilt))
        print(f"[repeat {k + 1}/{args.repeat}] baselines: empty Python call {1e9 * base['empty_call_s']:.0f} ns, "
              f"{base['mj_steps_per_env_step']} x mj_step {_us(base['mj_steps_of_one_env_step_s']).strip()} us")
        for formulation in args.formulations:
            result = run(formulation, args.steps, args.preset, args.tilt, args.seed, False)
            print_result(result, base)
            medians[formulation].append(tuple(1e6 * float(np.median(result[key]))
                                              for key in ("solve_s", "overhead_s", "env_s")))
            if not args.no_stages:
                print_stages(run(formulation, args.steps, args.preset, args.tilt, args.seed, True))
    print("\nsummary, median us per step (min-max over repeats):")
    for formulation, rows in medians.items():
        cols = list(zip(*rows))
        text = ", ".join(f"{name} {min(c):.1f}-{max(c):.1f}" for name, c in zip(("solve", "overhead", "env.step"), cols))
        print(f"  {formulation:10s} {text}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
