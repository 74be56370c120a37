# TD3 on the polishing env (rl-baselines3-zoo layout: one section per env id).
fbmpc_gym/IiwaPolishing-v0:
  n_timesteps: 60000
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
  model:                # keyword arguments of stable_baselines3.TD3
    learning_rate: 0.001
    buffer_size: 100000
    learning_starts: 1000
    batch_size: 256
    tau: 0.005
    gamma: 0.98
    train_freq: 1
    gradient_steps: 1
    action_noise: {type: normal, sigma: 0.1}
    policy_kwargs:
      net_arch: [64, 64]
