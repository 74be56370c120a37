"""Training the learned baselines: stable-baselines3 runs on the polishing env
(:mod:`~fbmpc_gym.training.trainer`), one run per seed on a process pool or Ray
(:mod:`~fbmpc_gym.training.seeds`), periodic evaluation with the study metrics
(:mod:`~fbmpc_gym.training.callbacks`), learning curves and the flat rule
(:mod:`~fbmpc_gym.training.curves`), the declared grid of runs to their plateau
(:mod:`~fbmpc_gym.training.grid`) and Optuna sweeps over a yaml's search space
(:mod:`~fbmpc_gym.training.sweeps`). The hyperparameters are the yaml files of
``fbmpc_gym/training/hyperparams/``. A trained run is loaded back as a policy by
:func:`fbmpc_gym.agents.rl.load_policy`.

Needs the ``rl`` extra (stable-baselines3, torch, pyyaml).
"""

from fbmpc_gym.training.trainer import TrainConfig, TrainResult, load_hyperparams, train

__all__ = ["TrainConfig", "TrainResult", "load_hyperparams", "train"]
