"""run_episode on the analytic fake env (known answers) and on the real env."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from fbmpc_gym.evaluation import METRIC_NAMES, EpisodeResult, run_episode
from fakes import FailingPolicy, FakePolishingEnv, ZeroTorquePolicy


def test_ok_episode_metrics_match_the_analytic_env():
    env = FakePolishingEnv(force_offset=3.0, position_offset=0.004)
    r = run_episode(env, ZeroTorquePolicy(env), seed=0, options={"bias_b": 0.5, "tilt_deg": 2.0})
    assert r.status == "ok" and r.reason is None
    assert r.series.n_steps == 5000 and r.series.time[-1] == pytest.approx(10.0)
    m = r.metrics
    assert m.n_samples == 3501  # t = 3.000 .. 10.000 s at 2 ms
    assert m.position_mae_mm == pytest.approx(4.0)
    assert m.force_mae_n == pytest.approx(3.5)  # offset 3 N + τ̂[0] = b = 0.5
    assert m.force_max_n == pytest.approx(53.5)
    assert m.break_pct == 0.0
    assert m.torque_mae_nm == pytest.approx(0.5)
    np.testing.assert_allclose(r.series.force_reference[-1], 50.0)
    assert r.series.phase[-1] == 3 and r.options == {"bias_b": 0.5, "tilt_deg": 2.0}
    assert r.solver_stats is None


def test_event_metrics_use_the_envs_task_and_pushes():
    """The fake env's force is λ̄ + 3.5 N: the overshoot and the circle-start error are 3.5 N,
    nothing lifts off, the circle is under 5 N at once; its pushes give the push windows."""
    from fbmpc_gym.envs.disturbances import Push

    env = FakePolishingEnv(force_offset=3.0)
    env.disturbances = (Push("iiwa_link_4", 4.5, 0.5, (0.0, 40.0, 0.0)),)
    m = run_episode(env, ZeroTorquePolicy(env), seed=0, options={"bias_b": 0.5}).metrics
    assert m.landing_overshoot_n == pytest.approx(3.5) and m.circle_start_error_n == pytest.approx(3.5)
    assert (m.liftoff_samples, m.liftoff_max_ms, m.circle_settle_s) == (0, 0.0, 0.0)
    assert m.push_force_mae_n == pytest.approx((3.5,)) and m.after_push_force_mae_n == pytest.approx((3.5,))


class RecordingPolicy(ZeroTorquePolicy):
    @dataclasses.dataclass(frozen=True)
    class Stats:
        status: str
        iterations: int
        solve_time_s: float

    def __init__(self, env):
        super().__init__(env)
        self.resets = 0
        self.starts = []
        self.solver_stats = None
        self.failure_count = 0

    def reset(self):
        self.resets += 1

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.starts.append(bool(np.asarray(episode_start).item()))
        k = len(self.starts)
        self.solver_stats = self.Stats("converged" if k % 2 else "max_iterations", k, 1e-4)
        return np.zeros(self.nq)[None, :], state  # a batched (1, nq) action is accepted


def test_reset_episode_start_and_solver_stats_logged_per_step():
    env = FakePolishingEnv()
    policy = RecordingPolicy(env)
    r = run_episode(env, policy, seed=1, max_steps=50)
    assert r.ok and r.metrics is None  # 0.1 s: never reaches the circle phase
    assert policy.resets == 1
    assert policy.starts[0] is True and not any(policy.starts[1:])
    assert r.solver_stats["iterations"].tolist() == list(range(1, 51))
    assert r.solver_stats["status"][:2].tolist() == ["converged", "max_iterations"]
    summary = r.solver_summary()
    assert summary["status_counts"] == {"converged": 25, "max_iterations": 25}
    assert summary["solve_time_s_max"] == pytest.approx(1e-4)
    assert r.policy_failure_count == 0


@pytest.mark.parametrize(
    ("policy_kwargs", "env_kwargs", "reason"),
    [
        ({"fail_at_step": 7, "mode": "raise"}, {}, "policy raised RuntimeError: deliberate failure at step 7"),
        ({"fail_at_step": 7, "mode": "nan"}, {}, "non-finite action at step 7"),
        ({"fail_at_step": 10**9}, {"terminate_at_step": 7}, "env terminated at t = 0.014 s: fake_termination"),
    ],
)
def test_failures_are_recorded_not_raised(policy_kwargs, env_kwargs, reason):
    env = FakePolishingEnv(**env_kwargs)
    r = run_episode(env, FailingPolicy(env, **policy_kwargs), seed=0)
    assert r.status == "failed" and not r.ok
    assert reason in r.reason
    assert r.metrics is None
    assert r.series.n_steps == 7
    record = r.to_record()
    assert record["metrics"] is None and record["status"] == "failed"


def test_bad_action_shape_and_non_policy():
    env = FakePolishingEnv()

    class WrongShape(ZeroTorquePolicy):
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return np.zeros(3), state

    r = run_episode(env, WrongShape(env), seed=0)
    assert r.status == "failed" and "shape (3,)" in r.reason
    with pytest.raises(TypeError, match="predict"):
        run_episode(env, object())
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(env, ZeroTorquePolicy(env), max_steps=0)


def test_save_and_load_round_trip(tmp_path):
    env = FakePolishingEnv(force_offset=1.0)
    r = run_episode(env, RecordingPolicy(env), seed=3, options={"bias_b": 0.0}, max_steps=1600)
    path = r.save(tmp_path, "run", extra={"controller": "x"})
    assert path.with_suffix(".npz").exists()
    back = EpisodeResult.load(path)
    assert back.metrics == r.metrics and back.status == "ok" and back.seed == 3
    np.testing.assert_array_equal(back.series.force_normal, r.series.force_normal)
    np.testing.assert_array_equal(back.solver_stats["status"], r.solver_stats["status"])


def test_real_env_short_episode_is_finite_and_seeded():
    gym = pytest.importorskip("gymnasium")
    import fbmpc_gym  # noqa: F401
    from fbmpc_gym.agents.baselines import JointPDPolicy

    env = gym.make(fbmpc_gym.ENV_ID, state_variant="classical", torque_pid=False)
    policy = JointPDPolicy(env)
    a = run_episode(env, policy, seed=5, options={"tilt_deg": 4.0}, max_steps=1600)
    b = run_episode(env, policy, seed=5, options={"tilt_deg": 4.0}, max_steps=1600)
    assert a.ok and a.metrics is not None and a.metrics.n_samples == 101
    values = a.metrics.as_dict()
    assert all(np.isfinite(values[k]) for k in METRIC_NAMES + ("chatter_nm", "velocity_ratio_max"))
    # The PD policy has no solver: its solver metrics are unknown, not zero.
    assert values["converged_pct"] is None and values["mean_iterations"] is None
    # Without PID the applied torque differs from the desired one by the actuation bias.
    assert a.metrics.torque_mae_nm > 0.1
    np.testing.assert_array_equal(a.series.applied_torque, b.series.applied_torque)
    assert a.series.desired_torque.shape == (1600, env.action_space.shape[0])
    env.close()


class SleepingPolicy(ZeroTorquePolicy):
    """Sleeps ``pause_s`` at the first step: the rollout waits without using the CPU."""

    def __init__(self, env, pause_s):
        super().__init__(env)
        self.pause_s = pause_s

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if bool(np.asarray(episode_start).item()):
            time.sleep(self.pause_s)
        return super().predict(observation, state, episode_start, deterministic)


CLOCK_TOLERANCE_S = 0.01  # the thread and wall clocks are read one after the other


def test_cpu_time_and_preemptions_are_recorded_and_waiting_is_not_cpu_time(tmp_path):
    env = FakePolishingEnv()
    r = run_episode(env, SleepingPolicy(env, pause_s=0.3), seed=0, max_steps=1600)
    assert r.ok and r.cpu_time_s > 0
    assert r.cpu_time_s <= r.wall_time_s + CLOCK_TOLERANCE_S
    assert r.wall_time_s - r.cpu_time_s >= 0.3  # the sleep is wall time, not CPU time
    if sys.platform.startswith("linux"):
        assert isinstance(r.involuntary_context_switches, int) and r.involuntary_context_switches >= 0
    record = r.to_record()
    assert (record["cpu_time_s"], record["involuntary_context_switches"]) == \
        (r.cpu_time_s, r.involuntary_context_switches)
    back = EpisodeResult.load(r.save(tmp_path, "run"))
    assert (back.cpu_time_s, back.involuntary_context_switches) == \
        (r.cpu_time_s, r.involuntary_context_switches)


def test_a_record_saved_before_cpu_time_was_logged_still_loads(tmp_path):
    env = FakePolishingEnv()
    path = run_episode(env, ZeroTorquePolicy(env), seed=0, max_steps=1600).save(tmp_path, "old")
    record = json.loads(path.read_text())
    del record["cpu_time_s"], record["involuntary_context_switches"]
    path.write_text(json.dumps(record))
    back = EpisodeResult.load(path)
    assert back.ok and back.wall_time_s > 0
    assert (back.cpu_time_s, back.involuntary_context_switches) == (None, None)


_CONTENDED_EPISODE = """
import os, subprocess, sys
from fbmpc_gym.evaluation import run_episode
from fakes import FakePolishingEnv, ZeroTorquePolicy
os.sched_setaffinity(0, {0})  # this process and the spinner below share one core
spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
try:
    env = FakePolishingEnv()
    r = run_episode(env, ZeroTorquePolicy(env), seed=0)
finally:
    spinner.kill()
print(r.wall_time_s, r.cpu_time_s, r.involuntary_context_switches)
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
def test_an_episode_sharing_its_core_counts_its_preemptions():
    out = subprocess.run([sys.executable, "-c", _CONTENDED_EPISODE], capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    wall, cpu, switches = float(out[0]), float(out[1]), int(out[2])
    # the scheduler shares the core by preempting the rollout's thread
    assert switches >= 1 and 0 < cpu <= wall + CLOCK_TOLERANCE_S


def test_write_atomic_replaces_whole_files_and_leaves_no_temporary(tmp_path, monkeypatch):
    import os  # noqa: PLC0415

    from fbmpc_gym.evaluation.episodes import write_atomic  # noqa: PLC0415

    path = tmp_path / "run.json"
    write_atomic(path, b"first")
    write_atomic(path, b"second")
    assert path.read_bytes() == b"second" and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]

    def refused(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", refused)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, b"third")
    assert path.read_bytes() == b"second" and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]
