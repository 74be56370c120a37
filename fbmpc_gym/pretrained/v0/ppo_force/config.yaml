algo: ppo
env_id: fbmpc_gym/IiwaPolishing-v0
env_kwargs:
  state_variant: force
  torque_pid: true
  preset: paper
state_variant: force
seed: 0
n_envs: 1
timesteps: 60000
env_steps: 600000
policy_rate_hz: 50.0
wrapper:
  action: impedance_residual
  decimation: 10
  observation: flat
  torque_scale: 0.05
  position_scale: 0.01
  force_scale: 10.0
policy: MlpPolicy
normalize:
  norm_obs: true
  norm_reward: true
  gamma: 0.98
model:
  learning_rate: 0.0003
  n_steps: 1000
  batch_size: 100
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs:
    log_std_init: -1.0
    net_arch:
    - 64
    - 64
    activation_fn: tanh
hyperparams_file: fbmpc_gym/agents/hyperparams/ppo.yaml
n_threads: 1
versions:
  python: 3.11.7
  stable_baselines3: 2.9.2
  torch: 2.13.0+cpu
  gymnasium: 1.4.0
status: done
wall_time_s: 212.0
trained_timesteps: 60000
trained_env_steps: 600000
