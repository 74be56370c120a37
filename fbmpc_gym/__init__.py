"""fbmpc-gym: force-feedback MPC versus RL on a MuJoCo KUKA iiwa polishing task.

Importing the package registers the Gymnasium environment ``"fbmpc_gym/Polishing-v1"``
(:class:`fbmpc_gym.envs.PolishingEnv`, 2 ms per step, 10 s episodes) on any arm of
:data:`fbmpc_gym.robots.ROBOTS` (``robot="iiwa14"`` by default), and its iiwa alias
``"fbmpc_gym/IiwaPolishing-v1"``::

    import gymnasium as gym
    import fbmpc_gym  # noqa: F401

    env = gym.make("fbmpc_gym/IiwaPolishing-v1", state_variant="force", torque_pid=True)
    env = gym.make("fbmpc_gym/Polishing-v1", robot="ur5", state_variant="force")

The ``-v0`` ids (``"fbmpc_gym/Polishing-v0"``, ``"fbmpc_gym/IiwaPolishing-v0"``) keep the
first version of the env unchanged (its compliant tip hops off the table above 0.36 m/s of
sliding; the env's Version History says what v1 changed).

Importing it first also picks MuJoCo's OpenGL backend on a headless Linux machine when
``MUJOCO_GL`` is unset (EGL, else OSMesa; see :mod:`fbmpc_gym._gl`).
"""

# Before anything imports mujoco: MuJoCo reads MUJOCO_GL once, at its own import.
from fbmpc_gym._gl import select_backend as _select_backend

_select_backend()

from gymnasium.envs.registration import register, registry  # noqa: E402

__version__ = "0.1.0"

ENV_ID = "fbmpc_gym/IiwaPolishing-v1"
"""Gymnasium id of the polishing environment on the iiwa (the studies' default id)."""
GENERIC_ENV_ID = "fbmpc_gym/Polishing-v1"
"""Gymnasium id of the polishing environment on any registered arm (``robot=``, default
``"iiwa14"``: the same env as :data:`ENV_ID`)."""
ENV_ID_V0 = "fbmpc_gym/IiwaPolishing-v0"
"""The first version of :data:`ENV_ID` (``--env-id`` picks it)."""
GENERIC_ENV_ID_V0 = "fbmpc_gym/Polishing-v0"
"""The first version of :data:`GENERIC_ENV_ID`."""
ENV_IDS: tuple[str, ...] = (ENV_ID, GENERIC_ENV_ID, ENV_ID_V0, GENERIC_ENV_ID_V0)
"""The registered ids, the default first; each ends in ``-v<version>``, the env's
``version`` argument."""
EPISODE_STEPS = 5000
"""Steps in a 10 s episode at 2 ms per step."""


def env_version(env_id: str) -> int:
    """The version of one of :data:`ENV_IDS` (``"fbmpc_gym/IiwaPolishing-v1"`` -> 1).

    :raises ValueError: for another id (listing them).
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"env id must be one of {ENV_IDS}, got {env_id!r}")
    return int(env_id.rsplit("-v", 1)[1])


for _env_id in ENV_IDS:
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="fbmpc_gym.envs.polishing_env:PolishingEnv",
            max_episode_steps=EPISODE_STEPS,
            kwargs={"version": env_version(_env_id)},
        )
