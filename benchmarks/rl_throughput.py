"""Throughput of RL training on the polishing env, and where an env step's time goes.

Run: ``.venv/bin/python benchmarks/rl_throughput.py [--steps 3000] [--train-steps 2000]
[--repeat 3] [--n-envs 1,2] [--out results/rl_throughput.json]``.

Part 1, one env step (2 ms of simulation) of the RL env, in microseconds (the fastest of
the chunks of 100 calls, so that other processes disturb it less), the same zero action each
step (``impedance_residual``: the plain impedance baseline), from one reset:

* ``bare``: the raw env's ``step`` alone, fed the torques the wrapped run computed;
* ``base_law``: :meth:`~fbmpc_gym.agents.baselines.ImpedanceController.torque` alone on the
  same observations (the impedance base law of the residual);
* ``action_map``: :meth:`~fbmpc_gym.agents.wrappers.ActionMap.torque` (the base law plus
  the action's checks and offsets);
* ``parametrized``: the env under ``ParametrizedAction``;
* ``wrapped``: the whole RL env (``wrap_env``: ParametrizedAction, ActionRepeat,
  EpisodeRewardTerms, FlattenObservation), per env step (a policy step / decimation);
* ``training_env``: ``make_training_env`` (also Monitor and the checkpoints' EpisodeLog).

and the shares of the wrapped step: the base law, the rest of the action map, the other
wrappers (``wrapped − parametrized``), and the bare env.

Part 2, ``fbmpc train``'s PPO (the shipped ``ppo.yaml``) for ``--train-steps`` policy steps
with ``--n-envs`` 1 and 2 (``LocalFirstVecEnv``), no evaluation: policy steps per second over
``learn`` (rollouts and updates), and the speed-up of 2 envs over 1.

Part 3, what the machine allows, in the same rounds as part 2 (so that both see the same load):
the wrapped env stepped with the zero action, in policy steps per second,

* ``independent``: in 1 process, then in 2 processes at once that share nothing (the ceiling
  of any two-env scheme on this machine);
* ``vec``: in a ``DummyVecEnv`` of 1 env; then 2 envs in SB3's ``SubprocVecEnv`` (a process
  each: every policy step wakes two processes and waits on two pipes), and in the
  ``LocalFirstVecEnv`` that training uses (env 0 steps in the learner's process meanwhile).

The speed-ups are medians over the rounds, since one round's figure scatters with the
machine's load.

Every figure is printed with the load average (``os.getloadavg``) at its end: the machine
may be shared, so read the ratios beside the load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym import ENV_ID


def _load() -> float:
    return round(os.getloadavg()[0], 2)


_CHUNK = 100


def _per_step(times: list[float], steps_per_call: int = 1) -> float:
    """Seconds per env step: the fastest chunk of :data:`_CHUNK` calls (the least disturbed
    by other processes on a shared machine)."""
    return min(times) / (_CHUNK * steps_per_call)


def time_env_step(steps: int, variant: str) -> dict[str, float]:
    """Part 1 (module docstring): microseconds per env step of each layer."""
    from fbmpc_gym.agents.wrappers import ParametrizedAction, WrapperConfig, wrap_env
    from fbmpc_gym.training.trainer import make_training_env

    config = WrapperConfig(decimation=10)
    zero = np.zeros(3, dtype=np.float32)
    steps -= steps % (_CHUNK * config.decimation)

    # the observations and torques of a zero-residual run, recorded to replay the parts alone
    env = ParametrizedAction(gym.make(ENV_ID, state_variant=variant), config)
    obs, _ = env.reset(seed=0)
    observations, torques, chunks = [], [], []
    for _ in range(steps // _CHUNK):
        t0 = time.perf_counter()
        for _ in range(_CHUNK):
            observations.append(obs)
            obs, _, terminated, truncated, info = env.step(zero)
            torques.append(info["desired_torque"])
            if terminated or truncated:
                raise RuntimeError("the episode ended: use fewer --steps")
        chunks.append(time.perf_counter() - t0)
    parametrized = _per_step(chunks)

    def replay(call, items) -> float:
        chunks = []
        for k in range(0, len(items), _CHUNK):
            t0 = time.perf_counter()
            for item in items[k:k + _CHUNK]:
                call(item)
            chunks.append(time.perf_counter() - t0)
        return _per_step(chunks)

    bare_env = gym.make(ENV_ID, state_variant=variant)
    bare_env.reset(seed=0)
    bare = replay(bare_env.step, torques)
    impedance = env.action_map.impedance
    base_law = replay(lambda o: impedance.torque(o["q"], o["dq"], float(o["time"][0]),
                                                 position_offset=(0.0, 0.0, 0.0), force_offset=0.0),
                      observations)
    mapped = replay(lambda o: env.action_map.torque(o, zero), observations)

    def per_env_step(make) -> float:
        wrapped_env = make()
        wrapped_env.reset(seed=0)
        return replay(lambda _: wrapped_env.step(zero), list(range(steps // config.decimation))) / config.decimation

    wrapped = per_env_step(lambda: wrap_env(gym.make(ENV_ID, state_variant=variant), config))
    training = per_env_step(lambda: make_training_env({"state_variant": variant}, config))
    us = 1e6
    return {
        "bare_us": bare * us, "base_law_us": base_law * us, "action_map_us": mapped * us,
        "parametrized_us": parametrized * us, "wrapped_us": wrapped * us,
        "training_env_us": training * us,
        "share_base_law": base_law / wrapped, "share_action_checks": (mapped - base_law) / wrapped,
        "share_other_wrappers": (wrapped - parametrized) / wrapped, "share_bare": bare / wrapped,
        "load": _load(),
    }


def time_training(n_envs: int, train_steps: int) -> dict[str, float]:
    """Part 2 (module docstring): PPO policy steps per second with ``n_envs`` envs."""
    from fbmpc_gym.training.trainer import TrainConfig, train

    with tempfile.TemporaryDirectory() as tmp:
        config = TrainConfig(algo="ppo", state_variant="force", timesteps=train_steps,
                             n_envs=n_envs, out_dir=tmp, progress_bar=False)
        result = train(config)
    return {"n_envs": n_envs, "policy_steps": result.timesteps, "wall_s": result.wall_time_s,
            "policy_steps_per_s": result.timesteps / result.wall_time_s, "load": _load()}


_MACHINE_STEPS = 1500


def _wrapped_training_env() -> gym.Env:
    from fbmpc_gym.agents.wrappers import WrapperConfig
    from fbmpc_gym.training.trainer import load_hyperparams, make_training_env

    params = load_hyperparams("ppo")
    return make_training_env({"state_variant": "force"}, WrapperConfig(**params["wrapper"]))


def _step_alone(_: int) -> float:
    """Policy steps per second of one wrapped env in this process (a pool worker)."""
    env = _wrapped_training_env()
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    for _ in range(50):
        env.step(action)
    start = time.perf_counter()
    for _ in range(_MACHINE_STEPS):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return _MACHINE_STEPS / (time.perf_counter() - start)


def _step_vec(n_envs: int, subproc: bool = False) -> float:
    """Policy steps per second (all envs) of the training ``VecEnv`` of ``n_envs`` envs, or of
    SB3's ``SubprocVecEnv`` of them (``subproc``)."""
    import functools

    from stable_baselines3.common.vec_env import SubprocVecEnv

    from fbmpc_gym.agents.wrappers import WrapperConfig
    from fbmpc_gym.training.trainer import TrainConfig, load_hyperparams, make_training_env, make_vec_env

    wrapper = WrapperConfig(**load_hyperparams("ppo")["wrapper"])
    with tempfile.TemporaryDirectory() as tmp:
        if subproc:
            env_fn = functools.partial(make_training_env, {"state_variant": "force"}, wrapper)
            venv = SubprocVecEnv([env_fn] * n_envs, start_method="spawn")
        else:
            venv = make_vec_env(TrainConfig(algo="ppo", n_envs=n_envs, out_dir=tmp), wrapper, None)
        try:
            venv.reset()
            action = np.zeros((n_envs, *venv.action_space.shape), dtype=venv.action_space.dtype)
            for _ in range(50):
                venv.step(action)
            start = time.perf_counter()
            for _ in range(_MACHINE_STEPS):
                venv.step(action)
            rate = _MACHINE_STEPS * n_envs / (time.perf_counter() - start)
        finally:
            venv.close()
    return rate


def time_machine() -> dict[str, float]:
    """Part 3 (module docstring): one round of the independent and lock-step figures."""
    import multiprocessing

    spawn = multiprocessing.get_context("spawn")
    with spawn.Pool(1) as pool:
        one = pool.map(_step_alone, [0])[0]
    with spawn.Pool(2) as pool:
        two = sum(pool.map(_step_alone, [0, 1]))
    vec_one, subproc_two, local_first_two = _step_vec(1), _step_vec(2, subproc=True), _step_vec(2)
    return {"independent_1": one, "independent_2": two, "independent_speedup": two / one,
            "vec_1": vec_one, "subproc_2": subproc_two, "subproc_speedup": subproc_two / vec_one,
            "local_first_2": local_first_two, "local_first_speedup": local_first_two / vec_one,
            "load": _load()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps of part 1 (< 5000)")
    parser.add_argument("--train-steps", type=int, default=2000, help="PPO policy steps of part 2")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--n-envs", default="1,2")
    parser.add_argument("--variant", default="force")
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--out", default=None, help="write the figures as JSON")
    args = parser.parse_args()
    print(f"{platform.node()}, {os.cpu_count()} cores, load at start {_load()}")
    steps_rows = []
    for r in range(args.repeat):
        row = time_env_step(args.steps, args.variant)
        steps_rows.append(row)
        print(f"[{r}] env step, us: bare {row['bare_us']:.1f}, base law {row['base_law_us']:.1f}, "
              f"action map {row['action_map_us']:.1f}, parametrized {row['parametrized_us']:.1f}, "
              f"wrapped {row['wrapped_us']:.1f}, training env {row['training_env_us']:.1f}; shares of "
              f"the wrapped step: base law {row['share_base_law']:.0%}, action checks "
              f"{row['share_action_checks']:.0%}, other wrappers {row['share_other_wrappers']:.0%}, "
              f"bare env {row['share_bare']:.0%} (load {row['load']})")
    train_rows, machine_rows, speedups = [], [], []
    if not args.skip_training:
        for r in range(args.repeat):
            rates = {}
            for n in (int(x) for x in args.n_envs.split(",")):
                row = time_training(n, args.train_steps)
                train_rows.append(row)
                rates[n] = row["policy_steps_per_s"]
                print(f"[{r}] PPO, {n} env(s): {row['policy_steps_per_s']:.0f} policy steps/s "
                      f"({row['policy_steps']} in {row['wall_s']:.1f} s, load {row['load']})")
            machine = time_machine()
            machine_rows.append(machine)
            print(f"[{r}] machine: independent 1 {machine['independent_1']:.0f}, 2 "
                  f"{machine['independent_2']:.0f} policy steps/s "
                  f"({machine['independent_speedup']:.2f}x); DummyVecEnv 1 {machine['vec_1']:.0f}, "
                  f"SubprocVecEnv 2 {machine['subproc_2']:.0f} ({machine['subproc_speedup']:.2f}x), "
                  f"LocalFirstVecEnv 2 {machine['local_first_2']:.0f} "
                  f"({machine['local_first_speedup']:.2f}x) (load {machine['load']})")
            if 1 in rates and 2 in rates:
                speedups.append(rates[2] / rates[1])
        if speedups:
            median = lambda key: float(np.median([m[key] for m in machine_rows]))  # noqa: E731
            print(f"median speed-ups over {len(speedups)} rounds: PPO 2 envs / 1 env "
                  f"{np.median(speedups):.2f}x; stepping alone, SubprocVecEnv "
                  f"{median('subproc_speedup'):.2f}x, LocalFirstVecEnv "
                  f"{median('local_first_speedup'):.2f}x, independent {median('independent_speedup'):.2f}x")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"env_step": steps_rows, "training": train_rows,
                                              "machine": machine_rows}, indent=1))


if __name__ == "__main__":
    main()
