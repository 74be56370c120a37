# SAC on the polishing env (rl-baselines3-zoo layout: one section per env id).
# One policy step = `wrapper.decimation` env steps of 2 ms; 500 policy steps per 10 s episode at 50 Hz.
fbmpc_gym/IiwaPolishing-v0:
  n_timesteps: 60000
  policy: MlpPolicy
  normalize:            # VecNormalize arguments
    norm_obs: true
    norm_reward: true
    gamma: 0.98
  wrapper:              # fbmpc_gym.agents.wrappers.WrapperConfig
    action: impedance_residual
    decimation: 10
    observation: flat
    position_scale: 0.01
    force_scale: 10.0
  model:                # keyword arguments of stable_baselines3.SAC
    learning_rate: 0.0003
    buffer_size: 100000
    learning_starts: 1000
    batch_size: 256
    tau: 0.02
    gamma: 0.98
    train_freq: 1
    gradient_steps: 1
    ent_coef: auto
    policy_kwargs:
      net_arch: [64, 64]
