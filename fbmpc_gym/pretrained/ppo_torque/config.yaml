algo: ppo
env_id: fbmpc_gym/IiwaPolishing-v1
env_kwargs:
  state_variant: torque
  torque_pid: true
  preset: paper
state_variant: torque
seed: 2
n_envs: 1
timesteps: 1000000
env_steps: 10000000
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
hyperparams_file: fbmpc_gym/training/hyperparams/ppo.yaml
n_threads: 1
evaluation:
- eval_freq: 50000
  tilts:
  - 5.0
  - -3.0
  seeds:
  - 300
  - 301
  state_variant: null
  env_kwargs: null
  max_steps: null
  stop_when_flat:
    metric: objective
    window: 3
    tolerance: 0.05
checkpoint_freq: 50000
versions:
  python: 3.11.7
  stable_baselines3: 2.9.2
  torch: 2.13.0+cpu
  gymnasium: 1.4.0
status: done
wall_time_s: 1699.8
trained_timesteps: 250000
trained_env_steps: 2500000
