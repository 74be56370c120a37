"""Shared fixtures of the evaluation tests."""

import pytest

TINY_PPO = """\
fbmpc_gym/IiwaPolishing-v0:
  n_timesteps: 64
  policy: MlpPolicy
  normalize: {norm_obs: true, norm_reward: true, gamma: 0.98}
  wrapper: {action: impedance_residual, decimation: 10, observation: flat}
  model: {learning_rate: 0.0003, n_steps: 32, batch_size: 16, n_epochs: 1,
          policy_kwargs: {net_arch: [16, 16], activation_fn: tanh}}
"""


@pytest.fixture(scope="session")
def tiny_ppo_text():
    """A PPO hyperparameter section that trains in seconds: 32-step rollouts, a 16x16 net."""
    return TINY_PPO


@pytest.fixture()
def tiny_yaml(tmp_path, tiny_ppo_text):
    """:func:`tiny_ppo_text` as a file."""
    path = tmp_path / "tiny.yaml"
    path.write_text(tiny_ppo_text)
    return path
