"""Shared test setup and fixtures. Being the rootdir's conftest, this file puts ``tests/`` on
``sys.path`` (and on the ``PYTHONPATH`` of the interpreters the tests start), so that every test
imports the helpers here (``fakes``, ``plant_oracle``, ``processes``, ``pushers``) by name."""

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import default_sigint

REPO = Path(__file__).resolve().parents[1]
TESTS = REPO / "tests"
# Interpreters the tests start (scripts, CLI runs, pool and Ray workers) import the helpers too.
os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + [p for p in [os.environ.get("PYTHONPATH")] if p])

TINY_PPO = """\
  n_timesteps: 64
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true, gamma: 0.98}
  wrapper: {action: impedance_residual, decimation: 10, observation: flat}
  model: {learning_rate: 0.0003, n_steps: 32, batch_size: 16, n_epochs: 1,
          policy_kwargs: {net_arch: [16, 16], activation_fn: tanh}}
"""


@pytest.fixture(scope="session")
def tiny_ppo_text():
    """A PPO hyperparameter section that trains in seconds: 32-step rollouts, a 16x16 net
    (the section of the default env id)."""
    from fbmpc_gym import ENV_ID  # noqa: PLC0415

    return f"{ENV_ID}:\n" + TINY_PPO


@pytest.fixture()
def tiny_yaml(tmp_path, tiny_ppo_text):
    """:func:`tiny_ppo_text` as a file."""
    path = tmp_path / "tiny.yaml"
    path.write_text(tiny_ppo_text)
    return path


def _group_alive(pgid):
    """Processes of process group ``pgid`` that are alive (not zombies)."""
    alive = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append(int(entry))
    return alive


def interrupt_cli(argv, ready, cwd, timeout_s=180.0):
    """Run ``python -m fbmpc_gym.cli ARGV`` in a session of its own, wait until ``ready()``,
    then press Ctrl-C (SIGINT to its whole process group, as a terminal does).

    :return: (exit code, stderr, the group's processes still alive 30 s after the exit).
    """
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-m", "fbmpc_gym.cli", *argv], cwd=cwd,
                            env={**os.environ, "PYTHONPATH": path}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_sigint)
    try:
        end = time.monotonic() + timeout_s
        while not ready():
            assert proc.poll() is None, f"ended before the interrupt: {proc.communicate()}"
            assert time.monotonic() < end, "never became ready to interrupt"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
        end = time.monotonic() + 30
        while (left := _group_alive(proc.pid)) and time.monotonic() < end:
            time.sleep(0.2)
        return proc.returncode, stderr, left
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.fixture(scope="session")
def ctrl_c():
    """:func:`interrupt_cli` (Linux: it reads process groups from /proc)."""
    if not Path("/proc/self/stat").is_file():
        pytest.skip("needs /proc")
    return interrupt_cli
