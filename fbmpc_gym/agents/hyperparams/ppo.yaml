# PPO on the polishing env (rl-baselines3-zoo layout: one section per env id).
fbmpc_gym/IiwaPolishing-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  normalize:
    norm_obs: true
    norm_reward: true
    gamma: 0.98
  wrapper:
    action: impedance_residual
    decimation: 10
    observation: flat
    position_scale: 0.01
    force_scale: 10.0
  model:                # keyword arguments of stable_baselines3.PPO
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
      net_arch: [64, 64]
      activation_fn: tanh
