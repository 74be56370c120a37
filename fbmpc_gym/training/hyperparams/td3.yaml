# TD3 on the polishing env, in the rl-baselines3-zoo layout: one section per env id, read as it
# is by `fbmpc train --algo td3` and by
#   python -m rl_zoo3.train --algo td3 --env fbmpc_gym/IiwaPolishing-v1 --gym-packages fbmpc_gym \
#       -conf fbmpc_gym/training/hyperparams/td3.yaml
# One policy step = `decimation` env steps of 2 ms; 500 policy steps per 10 s episode at 50 Hz.
fbmpc_gym/IiwaPolishing-v1: &polishing
  n_timesteps: 60000
  policy: MlpPolicy
  normalize:            # VecNormalize arguments; its gamma is the algorithm's (the zoo's rule)
    norm_obs: true
    norm_reward: true
  env_wrapper:          # fbmpc_gym.agents.wrappers.WrapperConfig fields
    - fbmpc_gym.agents.wrappers.rl_wrappers:
        action: impedance_residual
        decimation: 10
        observation: flat
        position_scale: 0.01
        force_scale: 10.0
  noise_type: normal    # the zoo's action noise: N(0, noise_std²) on every action component
  noise_std: 0.1
  # keyword arguments of stable_baselines3.TD3
  learning_rate: 0.001
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  tau: 0.005
  gamma: 0.98
  train_freq: 1
  gradient_steps: 1
  policy_kwargs:
    net_arch: [64, 64]

# The same section for the other ids of the env (any arm, and the first version).
fbmpc_gym/Polishing-v1: *polishing
fbmpc_gym/IiwaPolishing-v0: *polishing
fbmpc_gym/Polishing-v0: *polishing
