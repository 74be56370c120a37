"""fbmpc-gym: force-feedback MPC versus RL on a MuJoCo KUKA iiwa polishing task.

Importing the package registers the Gymnasium environment ``"fbmpc_gym/Polishing-v0"``
(:class:`fbmpc_gym.envs.PolishingEnv`, 2 ms per step, 10 s episodes) on any arm of
:data:`fbmpc_gym.robots.ROBOTS` (``robot="iiwa14"`` by default), and its iiwa alias
``"fbmpc_gym/IiwaPolishing-v0"``::

    import gymnasium as gym
    import fbmpc_gym  # noqa: F401

    env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant="force", torque_pid=True)
    env = gym.make("fbmpc_gym/Polishing-v0", robot="ur5", state_variant="force")

Importing it first also picks MuJoCo's OpenGL backend on a headless Linux machine when
``MUJOCO_GL`` is unset (EGL, else OSMesa; see :mod:`fbmpc_gym._gl`).
"""

# Before anything imports mujoco: MuJoCo reads MUJOCO_GL once, at its own import.
from fbmpc_gym._gl import select_backend as _select_backend

_select_backend()

from gymnasium.envs.registration import register, registry  # noqa: E402

__version__ = "0.1.0"

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
"""Gymnasium id of the polishing environment on the iiwa (the studies' id)."""
GENERIC_ENV_ID = "fbmpc_gym/Polishing-v0"
"""Gymnasium id of the polishing environment on any registered arm (``robot=``, default
``"iiwa14"``: the same env as :data:`ENV_ID`)."""
EPISODE_STEPS = 5000
"""Steps in a 10 s episode at 2 ms per step."""

for _env_id in (GENERIC_ENV_ID, ENV_ID):
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="fbmpc_gym.envs.polishing_env:PolishingEnv",
            max_episode_steps=EPISODE_STEPS,
        )
