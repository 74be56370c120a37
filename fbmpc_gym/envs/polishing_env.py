"""The polishing environment: a torque-controlled iiwa 14 pushing 50 N on a tilted table while
drawing a circle (paper Section VI)."""

from __future__ import annotations

import inspect
import math
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from fbmpc_gym.envs.plant_config import (
    SIM_DT,
    ActuationConfig,
    SensingConfig,
    StiffnessJump,
    TorqueControlConfig,
    GAIN_LIMITS,
    OFFSET_LIMITS,
    PLANT_PARAMETERS,
    plant_parameters,
    PRESETS,
    check_bool,
    plant_config,
)
from fbmpc_gym.envs.plant import GroundTruthKernel, PerturbedPlant
from fbmpc_gym.envs.disturbances import ARM_BODIES, TOOL_BODIES, Push, push_table
from fbmpc_gym.envs.rendering import HumanViewer, offscreen_renderer, viewer_unavailable_reason
from fbmpc_gym.envs.scene import (
    CONTACT_MODELS,
    TIP_VERSIONS,
    ContactParams,
    build_scene,
    set_table_tilt,
    table_normal,
    table_tangents,
)
from fbmpc_gym.envs.task import Phase, PolishingTask, Reference
from fbmpc_gym.robots.iiwa import ROBOT_VARIANTS, TIP_RADIUS_M
from fbmpc_gym.robots import (
    REFERENCE_ROBOT,
    ROBOTS,
    IiwaArm,
    load_robot,
    reference_joints,
    robot_choices,
    torque_scale,
)
from fbmpc_gym.validation import check_choice, check_int, check_pair, check_real, dataclass_from_fields

__all__ = ["ENV_VERSIONS", "IiwaPolishingEnv", "PolishingEnv", "STATE_VARIANTS"]

STATE_VARIANTS: tuple[str, ...] = ("classical", "torque", "force")
ENV_VERSIONS: tuple[int, ...] = tuple(TIP_VERSIONS)
"""The env versions (``version=``; registered as ``fbmpc_gym/Polishing-v<N>`` and
``fbmpc_gym/IiwaPolishing-v<N>``)."""
MAX_TILT_DEG = 15.0
"""Largest table tilt magnitude, deg."""
DEFAULT_TILT_RANGE = (-6.0, 6.0)
"""Tilt range drawn from when ``tilt_deg`` is None, deg (the paper's ±6°)."""
CONTROL_DT = 0.002
CYCLES_PER_STEP = int(round(CONTROL_DT / SIM_DT))
CONTACT_THRESHOLD_N = 1e-3
"""Normal force above which the tool counts as in contact, N (the paper's γ)."""
_REFERENCE_COLUMNS = {"time": (0,), "p_ref": (1, 2, 3), "force_ref": (4,), "phase": (5,)}
"""Observation key -> its fields of :class:`~fbmpc_gym.envs.task.Reference` (the plant's
noise-free observation values are a Reference)."""
_FLOAT64 = np.dtype(np.float64)
_STATUS_REASONS = (None, "non_finite_state", "joint_limit")
"""Termination reason of each status code of ``fbmpc_truth_eval``."""


class GroundTruth(NamedTuple):
    """What one evaluation of the state gives ``step`` and ``reset``."""

    info: dict[str, Any]
    """The info dict (see the env's Info section), without the reward terms."""
    reference: Reference
    """The task references at the state's instant."""
    reward_position: float
    """-position_weight · ‖e_t‖."""
    reward_ctrl: float
    """-ctrl_cost_weight · Σ (τd,i / τmax,i)²."""


class PolishingEnv(gym.Env):
    r"""
    ## Description
    Registered as ``fbmpc_gym/Polishing-v1`` (any arm, ``robot=``) and ``fbmpc_gym/IiwaPolishing-v1``
    (the same env; the iiwa by default), and as ``-v0`` of both (``version=0``, see Version
    History). Below, the iiwa's numbers; another arm brings its own
    joints, torque limits, start pose and table point (:mod:`fbmpc_gym.robots`).

    A KUKA LBR iiwa 14 R820 (MuJoCo, 6 torque-controlled joints by default, A7 locked at 0)
    carries a polishing tool with a 6-axis force/torque sensor at the flange and a 15 mm ball
    tip. The task (paper Section VI, :class:`~fbmpc_gym.envs.task.PolishingTask`, also
    ``env.unwrapped.task``): reach the table point (0.65, 0, 0.01) m [0, 0.5) s, approach
    [0.5, 1) s, push with a force ramping 5 → 50 N over [1, 2) s, then draw a circle of radius
    0.07 m at 3 rad/s from t = 3 s while pushing 50 N, for 10 s. The table is tilted by an
    angle θ about world x through the table point, unknown to the controller (drawn at reset).

    The contact has real force dynamics (a compliant tip: K = 1e4 N/m, B = 1e2 N·s/m, μ = 0.5,
    see :mod:`fbmpc_gym.envs.scene`), and the robot is seen through the paper's sensing,
    actuation and low-level torque-control models (Eq. 30-33,
    :mod:`fbmpc_gym.envs.plant_config`): noisy, delayed measurements; actuation gain a and
    offset b drawn per episode, friction, noise and delays; an optional 1 kHz torque PID; the
    desired torque takes effect after an OCP delay δo = 5 ms.

    External pushes (``disturbances=``, :mod:`fbmpc_gym.envs.disturbances`) act on a named
    body through ``mjData.xfrc_applied``. The F/T sensor sits between ``tool`` and
    ``iiwa_link_7``: a push on ``tool`` or ``tip_ball`` (below it) reads as contact force
    (λ̂ = λ + push, up to the tool's inertia), a push on ``iiwa_link_1`` .. ``iiwa_link_7``
    (above it) does not show in λ̂ and changes it only through the contact. This decides what
    force feedback can reject: the first as a force error, the second as a motion error.

    One ``step`` is one control period of 2 ms (500 Hz, ``env.unwrapped.dt``) made of 4
    simulation steps of 0.5 ms (``env.unwrapped.sim_dt``).

    ## Action Space
    ``Box(-τmax, τmax, (nq,), float64)``: the desired joint torque τd, N·m, one per active
    joint in ``robot.joint_names`` order, bounded by the torque limits τmax = (320, 320, 176,
    176, 110, 40[, 40]) N·m (``env.unwrapped.torque_limits``). Out-of-range components are
    clipped (counted in ``info["clipped_action"]``); NaN, inf, a wrong shape or a non-real
    dtype (bool, complex, str, object) raise a ``ValueError``.

    ## Observation Space
    A flat ``Dict`` (keys in the order of ``observation_space``, which sorts them;
    ``env.unwrapped.observation_structure`` maps key -> size). All entries are float64 arrays.

    | Key         | Size | Variants  | Observation                                              | Unit  |
    |-------------|------|-----------|----------------------------------------------------------|-------|
    | `q`         | nq   | all       | measured joint positions q̂ = q(t − δs) + νq              | rad   |
    | `dq`        | nq   | all       | measured joint velocities dq̂ = dq(t − δs) + νdq          | rad/s |
    | `tau`       | nq   | torque    | measured joint torque τ̂ (the applied torque, Eq. 31)     | N·m   |
    | `force`     | 3    | force     | measured contact force λ̂, world frame, force of the table on the tool (F/T sensor, tool weight removed): its z component is positive while the tool pushes down | N |
    | `time`      | 1    | all       | time since reset                                         | s     |
    | `p_ref`     | 3    | all       | position reference p̄(t) of the contact frame, world     | m     |
    | `force_ref` | 1    | all       | normal-force reference λ̄(t)                             | N     |
    | `phase`     | 1    | all       | task phase, the int of :class:`~fbmpc_gym.envs.task.Phase` (0 reach, 1 approach, 2 contact, 3 circle) | - |

    ## Rewards
    The reward is ``reward_position + reward_force + reward_ctrl`` (each in ``info``):

    - ``reward_position = -position_weight * ‖e_t‖``, with e_t (m) the tool position minus p̄
      in the tangent axes of the actual (tilted) table;
    - ``reward_force = -force_weight * |λn − λ̄|`` from the contact phase on (t ≥ 1 s), 0
      before, with λn the true normal force (N). Breaking contact costs ``force_weight * λ̄``.
    - ``reward_ctrl = -ctrl_cost_weight * Σ (τd,i / τmax,i)²`` on the clipped action.

    ## Starting State
    q = q0 = (0, π/3, 0, −1.13446, 0.2, π/4[, 0]) rad, dq = 0 (the tool above the table). The
    tilt θ, the actuation gain a ~ U[0.8, 1.2] and offset b ~ U[−2, 2] N·m per joint (paper
    preset; on another arm, joint i's range times its torque scale:
    ``env.unwrapped.actuation_offset_bounds``) and all noise are drawn from ``self.np_random``.
    ``reset(options=...)`` fixes ``"tilt_deg"`` (deg), ``"bias_a"``, ``"bias_b"`` (N·m, as
    given on every arm; a number or nq numbers) and
    ``"noise_seed"`` (int: the noise comes from its own generator). The values of the episode
    are the read-only ``env.unwrapped.tilt_deg`` (deg) and the arrays ``bias_a``, ``bias_b``.

    ## Episode End
    Termination (``info["termination_reason"]``): ``"non_finite_state"`` (NaN/inf, or MuJoCo
    detected an unstable acceleration), ``"simulation_error"`` (MuJoCo raised inside
    ``mj_step``, e.g. its arena overflowed; the message is ``info["simulation_error"]``),
    ``"joint_limit"`` (a joint outside its range), ``"contact_force_limit"`` (true normal
    force above ``max_contact_force``, default 500 N, about 2.4× the paper's largest observed
    force) or, only with ``terminate_on_velocity_limit=True``, ``"joint_velocity_limit"`` (a
    joint faster than its velocity limit, ``info["joint_velocity_ratio"]`` > 1). Truncation:
    at ``task.duration`` (10 s by default), and ``gym.make`` adds a 10 s time limit
    (``max_episode_steps=5000``; pass a larger one for a longer task).

    ## Arguments
    The plant parameters (the fields of ``sensing``, ``actuation`` and ``torque_control``, from
    ``sensing_delay`` on below) are also keyword arguments of their own: one left at ``None``
    takes the value of the config given, else of ``preset`` (columns "paper" and "reference");
    see :mod:`fbmpc_gym.envs.plant_config` for the model.

    | Parameter                | Type        | Default          | paper | reference | Description |
    |--------------------------|-------------|------------------|-------|-----------|-------------|
    | `state_variant`          | str         | `"force"`        |       |           | `"classical"`, `"torque"` or `"force"`: which measurement the observation adds |
    | `tilt_deg`               | float, tuple, None | `None`    |       |           | table tilt θ, deg: fixed, a (low, high) uniform range, or None for (−6, 6); within [−15, 15] |
    | `contact`                | str         | `"viscoelastic"` |       |           | `"viscoelastic"` (compliant tip) or `"mujoco_soft"` (native soft contact, feedthrough) |
    | `contact_stiffness`      | float       | `10000.0`        |       |           | static contact stiffness K, N/m |
    | `contact_damping`        | float       | `100.0`          |       |           | contact damping B, N·s/m (reference implementation: 500) |
    | `contact_friction`       | float       | `0.5`            |       |           | sliding friction coefficient μ |
    | `contact_stiffness_jump_depth` | float, None | `None`     |       |           | foam compression past which the tip's stiffness jumps, m, in (0, 0.04); viscoelastic contact only (paper VII-A3: the foam bottoms out on the plastic mount); None: off |
    | `contact_stiffness_jump_factor` | float  | `10.0`           |       |           | factor of the foam stiffness past that depth, >= 1 |
    | `contact_native_impedance` | float, None | `None`         |       |           | impedance d of the compliant tip's native ball-table contact, in [0.2, 0.95], its time constant scaled to keep the static stiffness; viscoelastic contact only (a sliding MuJoCo contact lifts by about 2·timeconst·μ·v, and the ball hops once that reaches its static penetration); None: the version's, v1 0.3 (2.14 ms), v0 0.95 (8 ms) |
    | `version`                | int         | `1`              |       |           | the env version, one of 0, 1 (the registered ids set it; see Version History) |
    | `robot`                  | str         | `"iiwa14"`       |       |           | the arm, a key of :data:`fbmpc_gym.robots.ROBOTS` (`"iiwa14"`, `"panda"`, `"ur3"`, `"ur5"`, `"ur10"`, `"xarm7"`, `"z1"` or a user's): torque limits, q0, table point, per-joint noise and offset range (scaled by :func:`~fbmpc_gym.robots.torque_scale`) come from it |
    | `robot_variant`          | str, None   | `None`           |       |           | iiwa only: inertial variant of :func:`~fbmpc_gym.robots.iiwa.load_iiwa` (`"drake"` or `"reference"`); None: `"drake"` |
    | `locked_joints`          | tuple, None | `None`           |       |           | iiwa only: joints locked at 0; None: `("A7",)`; `()` gives 7 joints |
    | `task`                   | PolishingTask, dict, None | `None` |    |           | the task (force profile, circle, hold-still, phase times); a dict holds fields of :class:`~fbmpc_gym.envs.task.PolishingTask`; None: the paper's. The env truncates at ``task.duration`` |
    | `disturbances`           | tuple, callable | `()`         |       |           | external pushes: :class:`~fbmpc_gym.envs.disturbances.Push` objects (body, start s, duration s, force N world, torque N·m world), or a callable ``rng -> pushes`` called at every reset with a generator spawned from ``self.np_random`` (e.g. ``functools.partial(random_pushes, n=3)``), which leaves the env's other draws unchanged |
    | `preset`                 | str         | `"paper"`        |       |           | `"paper"` or `"reference"`: defaults of the arguments below |
    | `sensing`                | SensingConfig, None | `None`   |       |           | the sensing model; None: the preset's |
    | `actuation`              | ActuationConfig, None | `None` |       |           | the actuation model and OCP delay; None: the preset's |
    | `torque_control`         | TorqueControlConfig, None | `None` |   |           | the low-level torque PID; None: the preset's |
PLANT_PARAMETER_ROWS
    | `position_weight`        | float       | `100.0`          |       |           | weight of `reward_position`, 1/m |
    | `force_weight`           | float       | `0.02`           |       |           | weight of `reward_force`, 1/N |
    | `ctrl_cost_weight`       | float       | `0.001`          |       |           | weight of `reward_ctrl` |
    | `max_contact_force`      | float       | `500.0`          |       |           | safety bound on the true normal force, N |
    | `terminate_on_velocity_limit` | bool   | `False`          |       |           | end the episode when a joint exceeds its velocity limit (off by default, so studies stay comparable) |
    | `render_mode`            | str, None   | `None`           |       |           | `None`, `"rgb_array"` (offscreen frames) or `"human"` (MuJoCo viewer, real time; needs a display) |
    | `width`                  | int         | `640`            |       |           | rendered image width, px |
    | `height`                 | int         | `480`            |       |           | rendered image height, px |
    | `camera_name`            | str         | `"side"`         |       |           | camera of the scene used by `render` |

    ## Info
    Ground truth after the step (no wall-clock times): ``contact_force`` (3, N, world, force of
    the table on the tool), ``contact_force_normal`` (N, along the actual table normal, positive
    pushing), ``tool_position`` (3, m, contact frame), ``tangential_position_error`` (2, m, tool
    position minus p̄ in the tilted table's tangent axes x and cos θ·y + sin θ·z),
    ``force_error`` (N, normal force minus λ̄), ``in_contact`` (normal force > 1e-3 N),
    ``applied_torque`` (nq, N·m, the τ̂ applied in the last simulation cycle), ``desired_torque``
    (nq, N·m, the clipped action), ``phase`` (int), ``time`` (s), ``tilt_deg``,
    ``clipped_action`` (number of clipped action components this step),
    ``joint_velocity_ratio`` (nq, true |dq_i| / dq_max,i: above 1 a joint exceeds its
    velocity limit), ``applied_wrench`` (6, N and N·m, world: the external wrench of the last
    simulation cycle, summed over the pushes), ``push_body`` (the pushed body, names joined by
    "+" for several, or None), ``termination_reason`` (str or None) and, after ``step``,
    ``reward_position``, ``reward_force``, ``reward_ctrl``.
    Contact forces are MuJoCo's, computed at the start of the last simulation cycle (0.5 ms
    before ``time``); positions are at ``time``.

    ## Version History
    * v1: the compliant tip's foam spring is sized from the native contact's actual static
      stiffness, so that K is 1e4 N/m (v0: 9.5e3), and its native contact has impedance 0.3
      (time constant 2.14 ms): a sliding ball no longer hops off the table below 1.3 m/s at
      50 N (v0: from 0.36 m/s, below the 6 rad/s circle's 0.42 m/s). Friction (0.50) and the
      force dynamics are unchanged (:data:`~fbmpc_gym.envs.scene.TIP_VERSIONS`).
    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(
        self,
        state_variant: str = "force",
        tilt_deg: float | tuple[float, float] | None = None,
        contact: str = "viscoelastic",
        contact_stiffness: float = 10000.0,
        contact_damping: float = 100.0,
        contact_friction: float = 0.5,
        contact_stiffness_jump_depth: float | None = None,
        contact_stiffness_jump_factor: float = 10.0,
        contact_native_impedance: float | None = None,
        robot: str = REFERENCE_ROBOT,
        robot_variant: str | None = None,
        locked_joints: Sequence[str] | None = None,
        task: PolishingTask | dict[str, Any] | None = None,
        disturbances: Sequence[Push] | Callable[[np.random.Generator], Sequence[Push]] = (),
        preset: str = "paper",
        sensing: SensingConfig | None = None,
        actuation: ActuationConfig | None = None,
        torque_control: TorqueControlConfig | None = None,
        position_weight: float = 100.0,
        force_weight: float = 0.02,
        ctrl_cost_weight: float = 0.001,
        max_contact_force: float = 500.0,
        terminate_on_velocity_limit: bool = False,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        camera_name: str = "side",
        version: int = ENV_VERSIONS[-1],
        **plant_parameters: Any,
    ) -> None:
        check_choice("state_variant", state_variant, STATE_VARIANTS)
        check_choice("contact", contact, CONTACT_MODELS)
        if render_mode is not None:
            check_choice("render_mode", render_mode, self.metadata["render_modes"])
        for name, value in (
            ("position_weight", position_weight),
            ("force_weight", force_weight),
            ("ctrl_cost_weight", ctrl_cost_weight),
        ):
            check_real(name, value, 0.0)
        check_real("max_contact_force", max_contact_force, 0.0, strict_low=True)
        check_bool("terminate_on_velocity_limit", terminate_on_velocity_limit)
        check_int("width", width, 1)
        check_int("height", height, 1)
        if isinstance(version, bool):
            raise ValueError(f"version must be one of {ENV_VERSIONS}, got {version!r}")
        check_choice("version", version, ENV_VERSIONS)
        self._tilt_range = _parse_tilt("tilt_deg", tilt_deg)
        # The version's tip, then the arguments given (the native impedance when not None).
        fields = dict(TIP_VERSIONS[version]) if contact == "viscoelastic" else {}
        if contact_native_impedance is not None:
            fields["native_impedance"] = contact_native_impedance
        try:
            params = ContactParams(
                stiffness=contact_stiffness, damping=contact_damping, friction=contact_friction,
                stiffness_jump_depth=contact_stiffness_jump_depth,
                stiffness_jump_factor=contact_stiffness_jump_factor, **fields,
            )
        except (TypeError, ValueError) as err:
            # ContactParams messages start with the field name: prefix it as the argument name.
            raise type(err)(f"contact_{err}") from None
        self.robot = _load_env_robot(robot, robot_variant, locked_joints)
        """The robot (:func:`fbmpc_gym.robots.load_robot`: joint order, limits, q0, table
        point, Pinocchio model)."""
        configs = plant_config(preset, sensing, actuation, torque_control,
                               **_robot_plant_parameters(robot, sensing, actuation,
                                                         torque_control, plant_parameters))
        self.task = _parse_task(task, self.robot)
        """The task schedule and references shared with the controllers."""
        self.dt = CONTROL_DT
        """Control period, s (one ``step``)."""
        self.sim_dt = SIM_DT
        """Simulation step, s."""
        self.state_variant = state_variant
        """``"classical"``, ``"torque"`` or ``"force"``."""
        self.torque_limits = self.robot.torque_limits
        """Joint torque limits, N·m, shape (nq,)."""
        self.contact = contact
        self.version = int(version)
        """The env version (0 or 1, see Version History)."""
        self.sensing_config: SensingConfig = configs.sensing
        """The sensing model of the plant (Eq. 30, 32)."""
        self.actuation_config: ActuationConfig = configs.actuation
        """The actuation model of the plant (Eq. 31) and the OCP delay."""
        self.torque_control_config: TorqueControlConfig = configs.torque_control
        """The low-level torque PID (Eq. 33)."""
        self.position_weight = float(position_weight)
        self.force_weight = float(force_weight)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.max_contact_force = float(max_contact_force)
        self.terminate_on_velocity_limit = bool(terminate_on_velocity_limit)
        """Whether a joint faster than its velocity limit ends the episode."""
        self.render_mode = render_mode
        self.width, self.height, self.camera_name = int(width), int(height), camera_name
        if render_mode == "human" and (why := viewer_unavailable_reason()) is not None:
            # A warning, not an error: Gymnasium's check_env makes every declared render mode.
            gym.logger.warn(why)

        try:
            self.scene = build_scene(self.robot, contact, params)
        except ValueError as err:
            raise _renamed(_renamed(err, "stiffness_jump", "contact_stiffness_jump"),
                           "native_impedance", "contact_native_impedance") from None
        _check_task_geometry(self.task, self.scene)
        self._pushable = {name: int(mujoco.mj_name2id(self.scene.model, mujoco.mjtObj.mjOBJ_BODY, name))
                          for name in ARM_BODIES + TOOL_BODIES}
        self._pushable = {k: v for k, v in self._pushable.items() if v >= 0}
        if callable(disturbances):
            self._disturbance_source = disturbances
            self.disturbances: tuple[Push, ...] = ()
        else:
            self._disturbance_source = None
            self.disturbances = self._check_pushes("disturbances", disturbances)
        """The pushes of the current episode (:class:`~fbmpc_gym.envs.disturbances.Push`)."""
        self.model = self.scene.model
        """The MuJoCo model (read it; do not edit it during an episode)."""
        self.data = mujoco.MjData(self.model)
        """The MuJoCo data (ground truth; controllers should use observations)."""
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name) < 0:
            raise ValueError(f"camera_name must be a camera of the scene ('side'), got {camera_name!r}")
        nq = self.robot.nq
        self._nq = nq
        scale = torque_scale(self.robot)
        self._plant = PerturbedPlant(
            self.model, self.data, nq, reference_joints(self.robot), self.torque_limits, self.sensing_config, self.actuation_config,
            self.torque_control_config, self.scene.ft_site, self.scene.ft_force_adr,
            self.scene.tool_mass, CYCLES_PER_STEP, measure_force=state_variant == "force",
            kinematics=True, stiffness_jump=_stiffness_jump(self.scene),
            noise_scale=scale,
        )
        self.actuation_offset_bounds = self.actuation_config.actuation_offset_bounds(scale)
        """Range (low, high) of each joint's actuation offset b drawn at reset, N·m, shape
        (nq, 2): the preset's range times the joint's torque scale
        (:meth:`~fbmpc_gym.envs.plant_config.ActuationConfig.actuation_offset_bounds`; the
        range itself on the iiwa)."""
        self.actuation_offset_bounds.flags.writeable = False
        self._set_pushes(self.disturbances)
        self._lim = self.torque_limits.tolist()
        self._truth = GroundTruthKernel(
            self.model, self.data, nq, self.scene.contact_site, self.scene.tip_geom,
            self.model.jnt_range[:nq].T, self.torque_limits, self.robot.velocity_limits)
        # Its output: contact force, tool position, tangential error, applied and desired
        # torque, ‖e_t‖, Σ (τd,i/τmax,i)² and the velocity ratios (_info_slices, _reward_index).
        self._truth_out = self._truth.out

        self.action_space = spaces.Box(
            low=-self.torque_limits, high=self.torque_limits, dtype=np.float64
        )
        inf = np.inf
        obs = {
            "q": spaces.Box(-inf, inf, (nq,), np.float64),
            "dq": spaces.Box(-inf, inf, (nq,), np.float64),
            "time": spaces.Box(0.0, inf, (1,), np.float64),
            "p_ref": spaces.Box(-inf, inf, (3,), np.float64),
            "force_ref": spaces.Box(0.0, inf, (1,), np.float64),
            "phase": spaces.Box(0.0, float(max(Phase)), (1,), np.float64),
        }
        if state_variant == "torque":
            obs["tau"] = spaces.Box(-inf, inf, (nq,), np.float64)
        elif state_variant == "force":
            obs["force"] = spaces.Box(-inf, inf, (3,), np.float64)
        self.observation_space = spaces.Dict(obs)
        self.observation_structure: dict[str, int] = {
            key: int(space.shape[0]) for key, space in self.observation_space.spaces.items()
        }
        """Observation key -> size, in ``observation_space`` order."""
        # Observations are built as one fresh flat array per call, handed out as views of it
        # (slices in observation_space order; never written to after being returned).
        self._obs_slices: list[tuple[str, slice]] = []
        start = 0
        for key, size in self.observation_structure.items():
            self._obs_slices.append((key, slice(start, start + size)))
            start += size
        self._plant.set_observation_layout(list(self.observation_structure.items()),
                                           _REFERENCE_COLUMNS)
        self._action_shape = (nq,)
        s3, s8 = 3 + 3, 3 + 3 + 2
        self._reward_index = s8 + 2 * nq
        self._info_slices = (slice(0, 3), slice(3, s3), slice(s3, s8), slice(s8, s8 + nq),
                             slice(s8 + nq, s8 + 2 * nq),
                             slice(self._reward_index + 2, self._reward_index + 2 + nq))
        self._renderer = None
        self._viewer: HumanViewer | None = None
        self._tilt_deg = 0.0
        self._normal = table_normal(0.0)
        self._tangents = table_tangents(0.0)

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; see the class docstring (Starting State) for ``options``."""
        super().reset(seed=seed)
        if options is not None and not isinstance(options, Mapping):
            raise TypeError(
                "options must be a dict with keys among 'tilt_deg', 'bias_a', 'bias_b', "
                f"'noise_seed', or None; got {type(options).__name__} {options!r:.60}")
        options = {} if options is None else dict(options)
        unknown = set(options) - {"tilt_deg", "bias_a", "bias_b", "noise_seed"}
        if unknown:
            raise ValueError(
                f"options has unknown keys {sorted(unknown)}; allowed: 'tilt_deg', 'bias_a', "
                "'bias_b', 'noise_seed'"
            )
        rng = self.np_random
        nq = self._nq
        # Draw order is fixed: tilt, a, b, then the noise.
        low, high = self._tilt_range
        tilt = float(rng.uniform(low, high))
        if options.get("tilt_deg") is not None:
            lo, hi = _parse_tilt("options['tilt_deg']", options["tilt_deg"])
            tilt = lo if lo == hi else float(rng.uniform(lo, hi))
        act = self.actuation_config
        a = rng.uniform(*act.actuation_gain_range, size=nq)
        b = rng.uniform(self.actuation_offset_bounds[:, 0], self.actuation_offset_bounds[:, 1])
        if options.get("bias_a") is not None:
            a = _parse_bias("options['bias_a']", options["bias_a"], nq, *GAIN_LIMITS)
        if options.get("bias_b") is not None:
            b = _parse_bias("options['bias_b']", options["bias_b"], nq, *OFFSET_LIMITS)
        noise_rng = rng
        if options.get("noise_seed") is not None:
            seed_value = options["noise_seed"]
            if isinstance(seed_value, bool) or not isinstance(seed_value, (int, np.integer)) or seed_value < 0:
                raise ValueError(f"options['noise_seed'] must be an int >= 0, got {seed_value!r}")
            noise_rng = np.random.default_rng(int(seed_value))

        # Spawned generators for the pushes and the ripple phases: they leave the env's other
        # draws (tilt, a, b, noise) as they are without them.
        push_rng, ripple_rng = rng.spawn(2)
        if self._disturbance_source is not None:
            drawn = self._disturbance_source(push_rng)
            self._set_pushes(self._check_pushes("disturbances(rng)", drawn))
        ripple_phase = ripple_rng.uniform(0.0, 2.0 * math.pi, nq)

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._tilt_deg = tilt
        theta = math.radians(tilt)
        set_table_tilt(self.scene, theta)
        self._normal = table_normal(theta)
        self._tangents = table_tangents(theta)
        self._nvec = self._normal.tolist()
        d.qpos[:nq] = self.robot.q0
        mujoco.mj_forward(m, d)
        self._plant.reset(noise_rng, a, b, ripple_phase)
        self.bias_a = a.copy()
        """Actuation gains a of the episode, shape (nq,)."""
        self.bias_b = b.copy()
        """Actuation offsets b of the episode, N·m, shape (nq,)."""
        self._truth.tangents[:] = self._tangents.ravel()
        self._truth.start_episode()
        ref = self._reference()
        truth = self._ground_truth(ref, 0, self._evaluate(ref))
        if self.render_mode == "human":
            self._show(first=True)
        return self._observation(), truth.info

    @property
    def tilt_deg(self) -> float:
        """Table tilt θ of the current episode, deg (drawn or set by ``reset``; 0 before the
        first reset). Read-only: pass ``options={"tilt_deg": ...}`` to ``reset`` to set it."""
        return self._tilt_deg

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply the desired torque ``action`` (nq,) N·m for one 2 ms control period.

        :raises ValueError: for a wrong shape, a non-real dtype (bool, complex, ...) or
            non-finite values (out-of-range is clipped).
        """
        if not (type(action) is np.ndarray and action.dtype is _FLOAT64
                and action.shape == self._action_shape):
            action = self._checked_action(action)
        cycle = self._plant.cycle + CYCLES_PER_STEP
        ref = self.task.reference_at(cycle, SIM_DT, CYCLES_PER_STEP)  # of the instant stepped to
        clipped, status, simulation_error = self._advance(action, ref)
        if simulation_error is not None:
            # MuJoCo gave up inside mj_step (e.g. its arena overflowed): the episode ends here,
            # as for a non-finite state, instead of the exception ending a long evaluation. The
            # instant did not advance: evaluate the state MuJoCo left.
            ref = self._reference()
            status = self._evaluate(ref)
        truth = self._ground_truth(ref, clipped, status)
        info = truth.info
        if simulation_error is not None:
            info["termination_reason"] = "simulation_error"
            info["simulation_error"] = simulation_error
        reason = info["termination_reason"]
        if (
            reason is None
            and self.terminate_on_velocity_limit
            and info["joint_velocity_ratio"].max() > 1.0
        ):
            info["termination_reason"] = reason = "joint_velocity_limit"
        r_pos, r_ctrl = truth.reward_position, truth.reward_ctrl
        if info["time"] >= self.task.approach_end:
            r_force = -self.force_weight * abs(info["force_error"])
        else:
            r_force = 0.0
        reward = r_pos + r_force + r_ctrl
        if not math.isfinite(reward):
            reward = 0.0
        info["reward_position"] = r_pos
        info["reward_force"] = r_force
        info["reward_ctrl"] = r_ctrl
        obs = self._observation()
        if reason in ("non_finite_state", "simulation_error"):
            obs = {k: np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) for k, v in obs.items()}
        if self.render_mode == "human":
            self._show()
        terminated = reason is not None
        # half a cycle of slack: the instant is a multiple of the 0.5 ms cycle
        truncated = not terminated and info["time"] + 0.5 * SIM_DT >= self.task.duration
        return obs, float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """With ``render_mode="rgb_array"``: an RGB image (height, width, 3) uint8 from
        ``camera_name``. With ``"human"``: draws the MuJoCo viewer (``reset`` and ``step`` do
        it too, paced to the simulation time) and returns None. Without a render mode: None.

        :raises fbmpc_gym.envs.rendering.RenderingUnavailableError: if no OpenGL backend can
            render (the message says how to set ``MUJOCO_GL``); later calls raise it again
            without trying.
        """
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        if self.render_mode == "human":
            self._show(first=True)
            return None
        if self._renderer is None:
            self._renderer = offscreen_renderer(self.model, self.width, self.height)
        self._renderer.update_scene(self.data, camera=self.camera_name)
        return self._renderer.render()

    def _show(self, first: bool = False) -> None:
        """Draw the viewer if a frame is due (``first``: now), opening it on first use."""
        if self._viewer is None:
            if viewer_unavailable_reason() is not None:
                return  # warned at construction
            self._viewer = HumanViewer(self.model, self.data)
            cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera_name)
            self._viewer.handle.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._viewer.handle.cam.fixedcamid = cam
        t = self._plant.cycle * SIM_DT
        if not (self._viewer.due(t) or first):
            return
        force = self._truth_out[:3].copy()  # the ground truth of this instant
        ref = self.task.reference_at(self._plant.cycle, SIM_DT, CYCLES_PER_STEP)
        self._viewer.sync(
            t, float(self._normal @ force), ref.force_ref, phase=Phase(ref.phase).name.lower(),
            tilt_deg=self._tilt_deg, tool_position=self.data.site_xpos[self.scene.contact_site], contact_force=force,
            normal=self._normal,
        )

    def close(self) -> None:
        """Release the renderer and close the viewer window."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_viewer"] = None
        return state

    # ------------------------------------------------------------------ internals
    def _check_pushes(self, name: str, pushes: Any) -> tuple[Push, ...]:
        """``pushes`` as a tuple of :class:`Push` on bodies of this scene.

        :raises TypeError: for anything but a sequence of pushes.
        :raises ValueError: for a body the scene has not (the message lists the allowed ones).
        """
        try:
            pushes = tuple(pushes)
        except TypeError:
            raise TypeError(f"{name} must be a sequence of Push or a callable rng -> pushes, "
                            f"got {pushes!r}") from None
        for push in pushes:
            if not isinstance(push, Push):
                raise TypeError(f"{name} must hold Push objects, got {push!r}")
            if push.body not in self._pushable:
                raise ValueError(f"{name}: Push.body must be one of {tuple(self._pushable)}, "
                                 f"got {push.body!r}")
        return pushes

    def _set_pushes(self, pushes: tuple[Push, ...]) -> None:
        self.disturbances = pushes
        table = push_table(pushes, [self._pushable[p.body] for p in pushes], SIM_DT)
        self._plant.set_pushes(table)
        self._push_rows = table.tolist()

    def _push_info(self, cycle: int) -> tuple[np.ndarray, str | None]:
        """The external wrench of the last simulation cycle before instant ``cycle`` ((6,) N,
        N·m, world, summed over the pushes) and the pushed body (names joined by "+" when
        several), or None."""
        wrench = np.zeros(6)
        c = cycle - 1
        bodies = []
        for row, push in zip(self._push_rows, self.disturbances):
            if row[1] <= c < row[2]:
                wrench += row[3:]
                if push.body not in bodies:
                    bodies.append(push.body)
        return wrench, "+".join(bodies) if bodies else None

    def _checked_action(self, action: Any) -> np.ndarray:
        """``action`` as a float64 (nq,) array (the plant's conversion buffer) after checking
        its dtype and shape (finiteness and clipping are the C step's)."""
        nq = self._nq
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError):
            raise ValueError(
                f"action must be an array of {nq} desired joint torques (N·m), got {action!r}"
            ) from None
        if arr.dtype.kind not in "iuf":
            # float64 conversion would turn True into 1 N·m and drop an imaginary part silently
            raise ValueError(
                f"action must hold real numbers (desired joint torques, N·m), got dtype "
                f"{arr.dtype}: {action!r}"
            )
        if arr.shape != (nq,):
            raise ValueError(
                f"action must have shape ({nq},) (one desired torque per joint, N·m), got shape "
                f"{arr.shape}"
            )
        out = self._plant.action
        out[:] = arr
        return out

    def _reference(self) -> Reference:
        """The task references at the plant's instant."""
        return self.task.reference_at(self._plant.cycle, SIM_DT, CYCLES_PER_STEP)

    def _advance(self, action: np.ndarray, ref: Reference) -> tuple[int, int, str | None]:
        """One control period with ``action`` ((nq,) float64, N·m), then the ground-truth
        numbers (into ``_truth_out``) and the observation at the new instant, whose references
        are ``ref``.

        :return: (clipped action components, status of the ground truth, MuJoCo's error
            message if it gave up inside the period, else None).
        :raises ValueError: for a non-finite action component (nothing is changed).
        """
        plant = self._plant
        code = plant.step(action, self._truth.address, ref)
        if code < 0:
            raise ValueError(f"action must be finite, got {action.tolist()} "
                             f"(component {-1 - code})")
        if code < 65536:
            return code & 255, code >> 8, None
        return code & 255, (code >> 8) & 255, plant.error_message()

    def _evaluate(self, ref: Reference) -> int:
        """The ground-truth numbers (into ``_truth_out``) and the observation of the plant's
        current instant, whose references are ``ref``; returns the ground truth's status."""
        plant = self._plant
        plant.observation(ref)
        return self._truth.evaluate(plant, ref.p_ref)

    def _observation(self) -> dict[str, np.ndarray]:
        """A fresh observation, the last one :meth:`_advance` or :meth:`_evaluate` computed;
        its arrays are views of one new flat array, never written to by the env after being
        returned."""
        arr = self._plant._obs_out.copy()
        obs = {}
        for key, sl in self._obs_slices:
            obs[key] = arr[sl]
        return obs

    def _ground_truth(self, ref: Reference, clipped: int, status: int) -> GroundTruth:
        """The ground truth from the numbers in ``_truth_out`` (status ``status``), with the
        references ``ref`` of its instant, ``clipped`` the action components clipped in this
        step, and the reward terms that need no contact force."""
        arr = self._truth_out.copy()
        fx, fy, fz = arr[:3].tolist()
        n0, n1, n2 = self._nvec
        fn = n0 * fx + n1 * fy + n2 * fz
        reason = _STATUS_REASONS[status]
        if reason is None and fn > self.max_contact_force:
            reason = "contact_force_limit"
        k = self._reward_index
        return GroundTruth(
            self._info(arr, fn, ref, clipped, reason), ref,
            -self.position_weight * arr.item(k), -self.ctrl_cost_weight * arr.item(k + 1),
        )

    def _info(self, arr: np.ndarray, fn: float, ref: Reference, clipped: int,
              reason: str | None) -> dict[str, Any]:
        """The info dict: ``arr`` holds contact force, tool position, tangential error, applied
        and desired torque (laid out by ``_info_slices``); ``fn`` the normal force (N), ``ref``
        the references of the instant."""
        s_f, s_p, s_e, s_a, s_d, s_v = self._info_slices
        if self._push_rows:
            wrench, body = self._push_info(self._plant.cycle)
        else:
            wrench, body = np.zeros(6), None
        return {
            "contact_force": arr[s_f],
            "contact_force_normal": fn,
            "tool_position": arr[s_p],
            "tangential_position_error": arr[s_e],
            "force_error": fn - ref.force_ref,
            "in_contact": fn > CONTACT_THRESHOLD_N,
            "applied_torque": arr[s_a],
            "desired_torque": arr[s_d],
            "phase": ref.phase,
            "time": ref.time,
            "tilt_deg": self._tilt_deg,
            "clipped_action": clipped,
            "termination_reason": reason,
            "joint_velocity_ratio": arr[s_v],
            "applied_wrench": wrench,
            "push_body": body,
        }


def _plant_parameter_rows() -> str:
    """The plant-parameter rows of the Arguments table, from the config fields."""
    rows = []
    for name, field, values in plant_parameters():
        presets = " | ".join(repr(v) for v in values.values())
        rows.append(f"    | `{name}` | {field.type.replace(' | ', ' or ')}, None | `None` | {presets} | "
                    f"{field.metadata['doc']} |")
    return "\n".join(rows)


def _signature() -> inspect.Signature:
    """The constructor's signature with the plant parameters as keyword-only arguments."""
    signature = inspect.signature(PolishingEnv.__init__)
    params = [p for p in signature.parameters.values() if p.kind is not p.VAR_KEYWORD]
    for name, field, _ in plant_parameters():
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None,
                                        annotation=f"{field.type} | None"))
    return signature.replace(parameters=params)


PolishingEnv.__doc__ = PolishingEnv.__doc__.replace(
    "PLANT_PARAMETER_ROWS", _plant_parameter_rows())
PolishingEnv.__init__.__signature__ = _signature()


def _renamed(err: Exception, field: str, arg: str) -> Exception:
    """``err`` with the leading parameter name ``field`` of its message replaced by the
    constructor argument ``arg`` that set it."""
    message = str(err)
    if message.startswith(field):
        message = arg + message[len(field):]
    return type(err)(message)


def _parse_task(value: Any, robot: Any) -> PolishingTask:
    """The env's task from ``task=``: a :class:`PolishingTask`, a dict of its fields or None
    (None, or a dict without ``table_point``, takes the robot's table point).

    :raises TypeError: for another type or an unknown field.
    :raises ValueError: for a field out of range, or a table point or tip radius other than
        the scene's (the scene's table and tool are fixed).
    """
    table_point = tuple(float(v) for v in robot.table_point)
    if value is None:
        return PolishingTask(table_point=table_point)
    if isinstance(value, dict) and "table_point" not in value:
        value = {**value, "table_point": table_point}
    return dataclass_from_fields("task", value, PolishingTask)


def _load_env_robot(robot: Any, variant: Any, locked_joints: Any) -> Any:
    """The env's robot from ``robot=``, ``robot_variant=`` and ``locked_joints=`` (the last two
    are the iiwa's options; None takes the registry entry's).

    :raises ValueError: for an unknown robot (listing the robots, and pointing an inertial
        variant name to ``robot_variant``), an unknown variant (listing the variants, and
        pointing a robot name to ``robot``), or iiwa options given for another arm.
    """
    if not isinstance(robot, str) or robot not in ROBOTS:
        hint = (f" ({robot!r} is an inertial variant of the iiwa: pass robot_variant={robot!r})"
                if isinstance(robot, str) and robot in ROBOT_VARIANTS else "")
        raise ValueError(f"robot must be one of {robot_choices()}, got {robot!r}{hint}")
    options = {k: v for k, v in (("variant", variant), ("locked_joints", locked_joints))
               if v is not None}
    if not isinstance(ROBOTS[robot], IiwaArm):
        if options:
            given = ", ".join(("robot_variant" if k == "variant" else k) for k in options)
            raise ValueError(f"{given} only apply to the hand-written iiwa (robot='iiwa14'); "
                             f"robot={robot!r} takes none (leave them None)")
        return load_robot(robot)
    if variant is not None and variant not in ROBOT_VARIANTS:
        hint = (f" ({variant!r} is a robot: pass robot={variant!r})"
                if isinstance(variant, str) and variant in ROBOTS else "")
        raise ValueError(
            f"robot_variant must be one of {sorted(ROBOT_VARIANTS)}, got {variant!r}{hint}")
    try:
        return load_robot(robot, **options)
    except (TypeError, ValueError) as err:
        raise _renamed(err, "variant", "robot_variant") from None


def _robot_plant_parameters(robot: str, sensing: Any, actuation: Any, torque_control: Any,
                            parameters: dict[str, Any]) -> dict[str, Any]:
    """The plant parameters for :func:`plant_config`: the robot entry's ``plant_defaults``
    (except those of a config given whole), then the env's own arguments that are not None."""
    given = {"sensing": sensing, "actuation": actuation, "torque_control": torque_control}
    defaults = dict(getattr(ROBOTS[robot], "plant_defaults", {}))
    unknown = sorted(set(defaults) - set(PLANT_PARAMETERS))
    if unknown:
        raise TypeError(f"plant_defaults of robot {robot!r} has unknown plant parameters "
                        f"{unknown}; allowed: {list(PLANT_PARAMETERS)}")
    merged = {k: v for k, v in defaults.items() if given[PLANT_PARAMETERS[k]] is None}
    merged.update({k: v for k, v in parameters.items() if v is not None or k not in merged})
    return merged


def _stiffness_jump(scene: Any) -> StiffnessJump | None:
    """The plant's stiffness jump from the scene's contact parameters, or None."""
    params = scene.params
    if params.stiffness_jump_depth is None:
        return None
    return StiffnessJump(scene.slide_qpos_adr, scene.slide_dof_adr,
                         float(params.stiffness_jump_depth),
                         (params.stiffness_jump_factor - 1.0) * scene.slide_stiffness)


def _check_task_geometry(task: PolishingTask, scene: Any) -> None:
    """The task's table point and tip radius must be the scene's (the scene's table and tool
    are fixed): else the references would sit off the table."""
    given = (tuple(float(v) for v in task.table_point), float(task.tip_radius))
    actual = (tuple(scene.table_point.tolist()), TIP_RADIUS_M)
    for name, g, a in zip(("table_point", "tip_radius"), given, actual):
        if g != a:
            raise ValueError(f"task.{name} must be the scene's {a!r}, got {g!r}")


def _parse_tilt(name: str, value: Any) -> tuple[float, float]:
    """(low, high) tilt range, deg, from None ((-6, 6)), a number or a (low, high) pair, within
    ±:data:`MAX_TILT_DEG`: the one tilt check of the env (constructor and reset options)."""
    if value is None:
        return DEFAULT_TILT_RANGE
    if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        tilt = check_real(name, value, -MAX_TILT_DEG, MAX_TILT_DEG)
        return (tilt, tilt)
    return check_pair(name, value, -MAX_TILT_DEG, MAX_TILT_DEG)


def _parse_bias(name: str, value: Any, nq: int, low: float, high: float) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (nq,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or {nq} numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)) or np.any(arr < low) or np.any(arr > high):
        raise ValueError(f"{name} must lie in [{low}, {high}], got {value!r}")
    return arr


IiwaPolishingEnv = PolishingEnv
"""The env's earlier name (it serves every arm); kept as an alias."""
