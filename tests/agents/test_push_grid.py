"""Pushes on the arm above the F/T sensor: the grid of ``benchmarks/touch_and_pushes.py``
(12 pushes on ``iiwa_link_7``, three directions, 20-40 N, 0.2-0.5 s, tilts ±5 and ±3°, seeds
200-211, PID on, contact from the touch, v0 with ``contact_native_impedance=0.5``).

In every case the force-feedback MPC with its observer's jump detector
(``disturbance_jump_gate=0.13``; off by default until the faithful tip is the default env) has
the lowest push error of the three MPCs (as they ship), E_λ over the push and the second after
it, and no higher than with its integral action off. The default suite runs case 11, the case
where the observer without the jump detector was worse than none (2.55 against 2.38 N); the
whole grid is slow (48 episodes, about 15 min on one core).
"""

import pathlib
import sys

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import touch_and_pushes  # noqa: E402


def _push_errors(k: int) -> tuple[float, dict[str, float], float]:
    """Case k's push errors (N): the force-feedback MPC's with the jump detector, the other
    MPCs' as they ship, and the force-feedback MPC's with its integral action off."""
    errors = {name: touch_and_pushes.push_error(name, k) for name in ("classical", "torque")}
    errors["force"] = touch_and_pushes.push_error("force", k, observer="jump")
    for name, row in errors.items():
        assert row["ok"], (name, row["reason"])
    off = touch_and_pushes.push_error("force", k, observer="off")["push0_error_n"]
    others = {name: row["push0_error_n"] for name, row in errors.items() if name != "force"}
    return errors["force"]["push0_error_n"], others, off


def test_the_force_feedback_mpc_rejects_a_push_of_the_grid_best():
    force, others, off = _push_errors(11)
    assert all(force < value for value in others.values()), (force, others)
    assert force <= off, (force, off)


@pytest.mark.slow
@pytest.mark.parametrize("k", range(len(touch_and_pushes.PUSHES)))
def test_the_force_feedback_mpc_rejects_every_push_of_the_grid_best(k):
    force, others, off = _push_errors(k)
    assert all(force < value for value in others.values()), (force, others)
    assert force <= off, (force, off)
