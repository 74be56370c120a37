"""Golden trajectories of the env's version 1 (``fbmpc_gym/IiwaPolishing-v1``): its own file,
``tests/data/env_golden_v1.npz``, the cases and the replay of ``tests/test_env_trajectory.py``
(which keeps v0's, unchanged). v1 changed only the compliant tip, so the case on the
``mujoco_soft`` contact also replays v0's golden values bit for bit.

Re-record only for an intended behaviour change of v1 (a new version is the rule once v1 is
published): ``.venv/bin/python tests/test_env_trajectory_v1.py --record``.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

import fbmpc_gym
from test_env_trajectory import CASES, GOLDEN as GOLDEN_V0, _rollout, _stack, _versions

ENV_ID = fbmpc_gym.ENV_ID
GOLDEN = pathlib.Path(__file__).parent / "data" / "env_golden_v1.npz"
assert ENV_ID.endswith("-v1")


def _without_push_keys(infos: list[dict]) -> None:
    """Drop the push keys (no case pushes: zero and None; v0's file predates them)."""
    for info in infos:
        assert not info.pop("applied_wrench").any() and info.pop("push_body") is None


def record() -> None:
    data: dict[str, np.ndarray] = {}
    for name in CASES:
        run = _rollout(name, env_id=ENV_ID)
        infos = run[1]
        _without_push_keys(infos)
        print(f"{name}: steps {len(run[4])}, max normal force "
              f"{max(i['contact_force_normal'] for i in infos):.1f} N, contact steps "
              f"{sum(bool(i['in_contact']) for i in infos)}")
        data.update(_stack(name, *run))
    data["versions"] = np.array(_versions())
    np.savez_compressed(GOLDEN, **data)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")


def _replay(name: str, golden_path: pathlib.Path) -> int:
    golden = np.load(golden_path)
    recorded = golden["versions"].tolist()
    if recorded[0] != _versions()[0]:
        pytest.skip(f"golden values recorded with {recorded[0]}; re-record for {_versions()[0]}")
    expected = {k: golden[k] for k in golden.files if k.startswith(f"{name}/")}
    run = _rollout(name, actions=expected[f"{name}/actions"], env_id=ENV_ID)
    _without_push_keys(run[1])
    got = _stack(name, *run)
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key, strict=True)
    return len(expected)


@pytest.mark.parametrize("name", list(CASES))
def test_v1_trajectory_matches_its_golden(name: str) -> None:
    assert _replay(name, GOLDEN) > 0  # the arrays compared, each bit for bit


def test_v1_differs_from_v0_on_the_tip_only() -> None:
    """The soft-contact case is v0's bit for bit; a case on the compliant tip is not."""
    _replay("classical_nopid_soft", GOLDEN_V0)
    v0, v1 = np.load(GOLDEN_V0), np.load(GOLDEN)
    key = "paper_force_pid/info/contact_force_normal"
    assert not np.array_equal(v0[key], v1[key])


if __name__ == "__main__":
    if "--record" in sys.argv:
        record()
    else:
        print(__doc__)
