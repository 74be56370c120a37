# PPO on the polishing env, in the rl-baselines3-zoo layout: one section per env id, read as it
# is by `fbmpc train --algo ppo` and by
#   python -m rl_zoo3.train --algo ppo --env fbmpc_gym/IiwaPolishing-v1 --gym-packages fbmpc_gym \
#       -conf fbmpc_gym/training/hyperparams/ppo.yaml
# One policy step = `decimation` env steps of 2 ms; 500 policy steps per 10 s episode at 50 Hz.
fbmpc_gym/IiwaPolishing-v1: &polishing
  n_timesteps: 100000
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
  # keyword arguments of stable_baselines3.PPO
  learning_rate: 0.0003
  n_steps: 1000
  batch_size: 100
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs:        # activation: PPO's default, nn.Tanh
    log_std_init: -1.0
    net_arch: [64, 64]

# The same section for the other ids of the env (any arm, and the first version).
fbmpc_gym/Polishing-v1: *polishing
fbmpc_gym/IiwaPolishing-v0: *polishing
fbmpc_gym/Polishing-v0: *polishing

# What `fbmpc sweep` varies (fbmpc_gym/training/sweeps.py), per env id; rl_zoo3 reads only the
# env's section. Paths: model.<keyword argument>, wrapper.<WrapperConfig field>,
# normalize.<VecNormalize argument>.
search_space:
  fbmpc_gym/IiwaPolishing-v1: &space
    model.learning_rate: {log_uniform: [1.0e-4, 1.0e-3]}
    model.n_steps: {choice: [500, 1000, 2000]}
    model.n_epochs: {int: [5, 20]}
    model.gae_lambda: {uniform: [0.9, 0.99]}
    model.clip_range: {choice: [0.1, 0.2, 0.3]}
    model.policy_kwargs.log_std_init: {uniform: [-2.0, -0.5]}
  fbmpc_gym/Polishing-v1: *space
  fbmpc_gym/IiwaPolishing-v0: *space
  fbmpc_gym/Polishing-v0: *space
