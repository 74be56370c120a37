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
  search_space:         # what `fbmpc sweep` varies (fbmpc_gym/training/sweeps.py)
    model.learning_rate: {log_uniform: [1.0e-4, 1.0e-3]}
    model.n_steps: {choice: [500, 1000, 2000]}
    model.n_epochs: {int: [5, 20]}
    model.gae_lambda: {uniform: [0.9, 0.99]}
    model.clip_range: {choice: [0.1, 0.2, 0.3]}
    model.policy_kwargs.log_std_init: {uniform: [-2.0, -0.5]}
