"""Golden trajectories of the polishing env: speed work on the env must not change behaviour.

``tests/data/env_golden.npz`` holds, for a few configurations (variants, presets, PID on/off,
both contact models, delays, averaging, torque noise, clipping, reset options, a reset in the
middle), a fixed action sequence and the observation, reward and info of every step, recorded
with the reference code named below. The test replays the actions and requires
bit-identical results. The observations are stacked only after the whole rollout, so an env
that mutated an observation or info array it had already returned would fail too.

The values were recorded with the env code of commit 215daf4 (before the speed work), on the
scene of 257655d (native contact time constant 8 ms).

Re-record only for an intended behaviour change:
``.venv/bin/python tests/test_env_trajectory.py --record``.
"""

from __future__ import annotations

import pathlib
import sys

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401
from pushers import DownPusher

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
GOLDEN = pathlib.Path(__file__).parent / "data" / "env_golden.npz"

# name -> (gym.make kwargs, reset seed, reset options, steps, steps after a second reset)
CASES: dict[str, tuple[dict, int, dict | None, int, int]] = {
    "paper_force_pid": ({}, 0, None, 400, 20),
    "reference_torque_noise": (
        dict(state_variant="torque", preset="reference", torque_noise_std=0.05), 1, None, 300, 0,
    ),
    "classical_nopid_soft": (
        dict(state_variant="classical", torque_pid=False, contact="mujoco_soft"), 2, None, 300, 0,
    ),
    "force_avg_delays_7dof": (
        dict(measurement_averaging=3, sensing_delay=2, actuation_delay=3, ocp_delay=0.0015,
             locked_joints=()),
        3, {"tilt_deg": 5.0, "bias_a": 1.1, "noise_seed": 11}, 300, 0,
    ),
}


def _rollout(name: str, actions: np.ndarray | None = None, env_id: str = ENV_ID):
    kwargs, seed, options, n1, n2 = CASES[name]
    env = gym.make(env_id, **kwargs).unwrapped  # unwrapped: the checker wrapper copies nothing
    policy = DownPusher(env, seed)
    obs_list, info_list, rewards, flags, acts = [], [], [], [], []
    obs, info = env.reset(seed=seed, options=options)
    obs_list.append(obs)
    info_list.append(info)
    k = 0
    for n, reset_before in ((n1, False), (n2, True)):
        if reset_before and n:
            obs, info = env.reset()
            obs_list.append(obs)
            info_list.append(info)
        for _ in range(n):
            a = policy() if actions is None else actions[k]
            acts.append(np.array(a, dtype=float))
            k += 1
            obs, r, term, trunc, info = env.step(a)
            obs_list.append(obs)
            info_list.append(info)
            rewards.append(r)
            flags.append((term, trunc))
            assert not term, info["termination_reason"]
    return obs_list, info_list, np.array(rewards), np.array(flags), np.array(acts)


def _stack(name: str, obs_list, info_list, rewards, flags, acts) -> dict[str, np.ndarray]:
    out = {f"{name}/actions": acts, f"{name}/reward": rewards, f"{name}/flags": flags}
    for key in obs_list[0]:
        out[f"{name}/obs/{key}"] = np.array([o[key] for o in obs_list])
    keys = sorted({k for i in info_list for k in i})
    for key in keys:
        values = [i.get(key, np.nan) for i in info_list]
        if key == "termination_reason":
            values = ["" if v is None else v for v in values]
        out[f"{name}/info/{key}"] = np.array(values)
        out[f"{name}/type/{key}"] = np.array(
            [type(i[key]).__name__ if key in i else "" for i in info_list]
        )
    for key in obs_list[0]:
        out[f"{name}/otype/{key}"] = np.array(
            [f"{type(o[key]).__name__}:{o[key].dtype}:{o[key].shape}" for o in obs_list]
        )
    out[f"{name}/obskeys"] = np.array([",".join(o) for o in obs_list])
    return out


def _versions() -> list[str]:
    import mujoco

    return [f"mujoco {mujoco.__version__}", f"numpy {np.__version__}"]


def record() -> None:
    data: dict[str, np.ndarray] = {}
    for name in CASES:
        run = _rollout(name)
        infos = run[1]
        print(f"{name}: steps {len(run[4])}, max normal force "
              f"{max(i['contact_force_normal'] for i in infos):.1f} N, contact steps "
              f"{sum(bool(i['in_contact']) for i in infos)}, clipped "
              f"{sum(i['clipped_action'] for i in infos)}")
        data.update(_stack(name, *run))
    data["versions"] = np.array(_versions())
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **data)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")


@pytest.mark.parametrize("name", list(CASES))
def test_trajectory_matches_golden(name: str) -> None:
    golden = np.load(GOLDEN)
    recorded = golden["versions"].tolist()
    if recorded[0] != _versions()[0]:
        pytest.skip(f"golden values recorded with {recorded[0]}; re-record for {_versions()[0]}")
    expected = {k: golden[k] for k in golden.files if k.startswith(f"{name}/")}
    run = _rollout(name, actions=expected[f"{name}/actions"])
    for info in run[1]:  # keys added after the recording (disturbances): zero / None here
        assert not info.pop("applied_wrench").any() and info.pop("push_body") is None
    got = _stack(name, *run)
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key, strict=True)


if __name__ == "__main__":
    if "--record" in sys.argv:
        record()
    else:
        print(__doc__)
