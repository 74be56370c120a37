"""The three MPC agents of the paper as policies: classical, torque-feedback, force-feedback.

All three are one :class:`MPCAgent` over one OCP and one solver (paper Fig. 1); they differ
only in their dynamics model (state, control, dynamics, extra cost term, see
:mod:`fbmpc_gym.agents.dynamics`), their weights and their command rule:

==========================  ==============  =========  ============================================
agent                       state           control    torque sent
==========================  ==============  =========  ============================================
:class:`ClassicalMPC`       (q, dq)         tau        u₀*
:class:`TorqueFeedbackMPC`  (q, dq, τ̂)      w          τ̂ + ε(τ₁* − τ̂), ε = control period / Δt
:class:`ForceFeedbackMPC`   (q, dq, λ̂)      tau        u₀*
==========================  ==============  =========  ============================================

An agent satisfies stable-baselines3's ``PolicyPredictor`` protocol: ``predict(observation,
state, episode_start, deterministic)`` takes one observation dict or a batch of them (arrays
with a leading ``n_envs`` axis, as ``evaluate_policy`` passes), and ``episode_start`` clears
the warm start of the environments that just reset.

Everything about the task (phases, references, time step, torque limits, robot) is read from
the environment's public attributes; the weights are per-controller dataclasses.

One solve goes through the same stages for every formulation (paper Fig. 1, plus the sensing
path of Fig. 2):

    observation → measured x̂ → :class:`~fbmpc_gym.agents.estimation.StateEstimator` →
    disturbance observer → delay predictor (the agent's own model over the OCP delay) →
    touch stage (:mod:`fbmpc_gym.agents.touch`: the contact phase from the measured touch) →
    OCP (:mod:`.ocp`, one Gauss-Newton SQP) → command rule → τd

The stages before the touch stage are one compiled call per step
(:class:`~fbmpc_gym.agents.presolve.PresolveStage`); the touch stage watches the sensed λ̂
(force-feedback) or the torque signature of the formulation's own free-space model
(classical, torque-feedback), and sets the contact flags of the next steps' models and the
plan's contact phase (:meth:`MPCAgent.touch_parameters`).

An agent remembers, per env of a batch, its warm start, its estimate, its reach start pose and
the commands in flight. It forgets them when ``episode_start`` is True, when ``reset()`` is
called, and by itself when the observed time goes back (a new episode), so one agent can be
reused across episodes without calling ``reset()``.

Agents pickle and deep-copy: the copy is rebuilt from the configuration (the compiled solver
comes back from the disk cache) and carries the memory along, so it continues with identical
actions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import pickle
from typing import Any, ClassVar, Mapping, NamedTuple

import numpy as np
import pinocchio as pin

from fbmpc_gym.agents import codegen
from fbmpc_gym.agents._config import check_nonnegative_fields
from fbmpc_gym.agents.costs import ROTATION_REFERENCE, PolishingStageModel, rotation_parameter
from fbmpc_gym.agents.dynamics import (
    ContactDynamicsModel,
    DynamicsLowPassActuation,
    DynamicsRigidContact,
    DynamicsSoftContact,
)
from fbmpc_gym.agents.estimation import DisturbanceObserver, EstimatorConfig, StateEstimator
from fbmpc_gym.agents.ocp import OptimalControlProblem
from fbmpc_gym.agents.policy import BatchedPolicy, single_env, vector_env_size
from fbmpc_gym.agents.presolve import PresolveStage, SentCommands
from fbmpc_gym.agents.circle_start import CircleStartConfig, CircleStartReference
from fbmpc_gym.agents.reach import REACH_PROFILES, ReachProfile, ReachReference, measured_reach
from fbmpc_gym.agents.solver import GaussNewtonSQP, SolverStats, SQPOptions, shift_trajectory
from fbmpc_gym.agents.sqp_iteration import build_iteration
from fbmpc_gym.agents.symbolic import SymbolicRobot
from fbmpc_gym.agents.touch import commands_acted, TouchConfig, TouchStage, TouchState
from fbmpc_gym.envs.task import Phase, PolishingTask
from fbmpc_gym.robots.iiwa import Robot
from fbmpc_gym.robots import per_joint, torque_scale, velocity_scale
from fbmpc_gym.validation import check_int, check_real

__all__ = [
    "MPCWeights",
    "ClassicalWeights",
    "TorqueFeedbackWeights",
    "ForceFeedbackWeights",
    "MPCAgent",
    "ClassicalMPC",
    "TorqueFeedbackMPC",
    "ForceFeedbackMPC",
]


@dataclasses.dataclass(frozen=True)
class MPCWeights:
    """Cost weights c (and per-joint activations Q) of the common cost ℓ⁰ (paper Eq. 25).

    The defaults here are the reference implementation's classical values; each
    controller's subclass holds its tuned values.

    Crocoddyl's convention: a term costs c·½Σ(Qᵢrᵢ)², running terms times Δt. A per-joint
    field is one number (every joint), one number per joint of the arm, or 7 numbers for the
    reference joints (:func:`fbmpc_gym.robots.per_joint`). The torque terms (N·m) are weighed
    by 1/sᵢ on every arm, sᵢ the arm's torque scale (:func:`fbmpc_gym.robots.torque_scale`,
    1 on the iiwa), and the joint velocities (rad/s) by 1/vᵢ, vᵢ its velocity scale
    (:func:`fbmpc_gym.robots.velocity_scale`, 1 on the iiwa; in the contact phases only with
    ``velocity_scale_in_contact``), so that the weights tuned on the iiwa carry over.
    """

    posture: float = 0.02
    """c₁ of the joint-state regularisation (q − q̄ and dq)."""
    posture_q: float | tuple[float, ...] = (20.0, 20.0, 20.0, 10.0, 10.0, 10.0, 10.0)
    """Q₁ per joint on q − q̄ (here per reference joint: the reference implementation's)."""
    posture_dq: float | tuple[float, ...] = 2.0
    """Q₂ per joint on dq (same c₁, as in the reference's state regularisation)."""
    torque: float = 1e-4
    """c₃ of tau − τg(q, λ)."""
    translation_reach: float = 65.0
    """c₄ of the contact-frame position in the reach phase."""
    translation_terminal: float = 100.0
    """c₄ of the terminal node in the reach and approach phases."""
    translation_approach_ramp: tuple[float, float] = (2.0, 5.0)
    """Approach phase: c₄ = min(slope·k, cap) at node k (a ramp along the horizon)."""
    translation_contact: float = 2.0
    """c₄ in the contact phase."""
    translation_circle: float = 60.0
    """c₄ in the circle phase."""
    translation_circle_ramp: float = 0.0
    """Time, s, over which c₄ rises linearly from ``translation_contact`` to
    ``translation_circle`` at the start of the circle (node times in [circle_start,
    circle_start + ramp)); 0 is a step. The circle's reference starts at full speed, so a step
    to a high c₄ asks for the whole speed at once."""
    track_z_in_contact: bool = True
    """Whether the position term keeps its z axis in contact (False: x, y only)."""
    velocity_scale_in_contact: bool = True
    """Whether the joint-velocity weights keep the 1/vᵢ of the velocity scale in the contact
    phases (False: per rad/s there, as on the iiwa; before contact they always have it). No
    effect on the iiwa, where vᵢ = 1."""
    velocity: float = 0.05
    """c₅ of the contact-frame linear velocity."""
    velocity_terminal: float = 1.0
    """c₅ at the terminal node."""
    rotation: float = 20.0
    """c of the orientation term (tool z axis down)."""
    force: float = 1000.0
    """c₆ of λ − λ̄ (contact phases only)."""
    force_terminal: float = 1000.0
    """c₆ at the terminal node (for models whose force is a function of the state)."""
    extra: float = 0.0
    """c of the formulation's extra term: c_w (Eq. 28) or c_λ (Eq. 29)."""

    def __post_init__(self) -> None:
        for name in ("posture_q", "posture_dq"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, tuple)) or value == ():
                raise TypeError(f"{name} must be a number or a non-empty tuple of numbers (one "
                                f"per joint), got {value!r}")
        check_nonnegative_fields(self, skip=("track_z_in_contact", "velocity_scale_in_contact"))


# The shipped values are the best trials of benchmarks/tune.py (Optuna, the same budget for
# every controller, on tilts and seeds disjoint from the published study's), started from the
# hand-tuned values; the history and the measurements behind every change are in
# docs/tuning.md.


@dataclasses.dataclass(frozen=True)
class ClassicalWeights(MPCWeights):
    """Classical MPC weights (docs/tuning.md): tuned, and x, y only in contact like the others."""

    posture_q: float | tuple[float, ...] = 1.0
    torque: float = 1.28e-5
    rotation: float = 2870.0
    translation_contact: float = 200.0
    translation_circle: float = 1.25e4
    translation_circle_ramp: float = 0.1
    track_z_in_contact: bool = False
    velocity: float = 0.196
    force: float = 2720.0
    force_terminal: float = 2720.0


@dataclasses.dataclass(frozen=True)
class TorqueFeedbackWeights(MPCWeights):
    """Torque-feedback MPC weights (docs/tuning.md)."""

    posture_q: float | tuple[float, ...] = 1.0
    torque: float = 4.51e-5
    rotation: float = 1280.0
    translation_contact: float = 200.0
    translation_circle: float = 1.06e4
    translation_circle_ramp: float = 0.1
    track_z_in_contact: bool = False
    velocity: float = 0.0304
    force: float = 1080.0
    force_terminal: float = 1080.0
    extra: float = 3.11e-6


@dataclasses.dataclass(frozen=True)
class ForceFeedbackWeights(MPCWeights):
    """Force-feedback MPC weights (docs/tuning.md): force terminal 0.05, translation contact 50."""

    posture_q: float | tuple[float, ...] = 1.0
    torque: float = 4.31e-5
    rotation: float = 395.0
    force: float = 0.488
    force_terminal: float = 0.05
    translation_contact: float = 50.0
    translation_circle: float = 4.93e4
    translation_circle_ramp: float = 0.1
    track_z_in_contact: bool = False
    # In contact the joint-velocity term also damps the force loop: this formulation keeps it
    # per rad/s there, the rigid-contact ones scaled (the UR3 grids: docs/tuning.md,
    # "Joint-velocity weights in contact").
    velocity_scale_in_contact: bool = False
    velocity: float = 0.0253
    extra: float = 4.31e-4


# Node parameters are computed for blocks of consecutive control steps at once (vectorised,
# far cheaper per step than one solve time at a time: docs/solver.md); a 10 s episode at
# 500 Hz is 10 blocks of about 0.8 MB. Past the cap (a 120 s run with one agent) the blocks
# start over.
_PARAMETER_BLOCK = 500
_PARAMETER_BLOCKS_MAX = 120
# Solve times off the control-step grid (a caller's own times): cached one by one.
_PARAMETER_CACHE_SIZE = 6000
_ROTATION_REFERENCE_PARAMETER = rotation_parameter(ROTATION_REFERENCE)


class _Estimate(NamedTuple):
    """One env's estimator memory: the estimate at ``time`` (s), the measurement it used, and
    the estimate and interval (s) it was updated from (to redo an update for a repeated call);
    with a disturbance observer, its state (d̂, N·m, first) at ``time`` and the one it
    was updated from."""

    time: float
    estimate: np.ndarray
    measured: np.ndarray
    previous: np.ndarray | None
    dt: float | None
    disturbance: np.ndarray | None = None
    previous_disturbance: np.ndarray | None = None
    previous_measured: np.ndarray | None = None
    """The measurement of the update ``previous`` came from (the touch stage's signature)."""


_JOINT_KEYS = frozenset(("q", "dq", "tau"))
"""Observation entries with one value per joint."""
_FLOAT64 = np.dtype(np.float64)


def _rebuild_agent(cls: type, init_args: dict[str, Any], memory: dict[str, Any]) -> "MPCAgent":
    """Unpickle an agent: build it from its configuration, then restore its memory."""
    agent = cls(**init_args)
    for name, value in memory.items():
        setattr(agent, name, value)
    return agent


def _env_command_delay(base: Any) -> float:
    """The env's OCP delay δo (s) if it publishes one, else 0."""
    config = getattr(base, "actuation_config", None)
    return float(getattr(config, "ocp_delay", 0.0) or 0.0)


class MPCAgent(BatchedPolicy):
    """An MPC policy over the polishing OCP; subclasses choose the formulation.

    Build it from an environment, ``ForceFeedbackMPC(env)``, or from explicit configuration
    (``robot``, ``task``, ``control_dt``, ``torque_limits``, ``state_variant``).

    :param env: a polishing env (``env.unwrapped`` gives robot, task, dt, torque limits and
        state variant), or None with the explicit arguments.
    :param weights: cost weights, default the formulation's dataclass.
    :param horizon: number of OCP running nodes N.
    :param node_dt: OCP node duration Δt, s.
    :param solver_options: SQP options (max 8 iterations, KKT tolerance 1e-4 by default).
    :param delay_compensation: command delay δ (s, in [0, 0.05]) over which (q, dq) are
        predicted with the agent's own model before each solve; None reads the env's OCP
        delay δo (``env.unwrapped.actuation_config.ocp_delay``), or 0 without an env. 0 is the
        paper's literal scheme.
    :param estimator: the state estimator's settings; None takes the formulation's
        :attr:`default_estimator`; ``EstimatorConfig(kind="none")`` plans from the raw
        measurement (the paper's literal scheme).
    :param reach: ``"minimum_jerk"`` (plan the reach phase along a minimum-jerk path from the
        measured start pose, :mod:`fbmpc_gym.agents.reach`) or ``"step"`` (the task's target
        from t = 0).
    :param touch: the touch stage's settings (:class:`~fbmpc_gym.agents.touch.TouchConfig`);
        None takes the formulation's :attr:`default_touch`: the contact phase starts at the
        measured touch.
        ``TouchConfig(source="schedule")`` starts it at the task's ``approach_end``.
    :param circle_reference: the circle-start prefilter's settings
        (:class:`~fbmpc_gym.agents.circle_start.CircleStartConfig`, or a dict of its fields);
        None takes the formulation's :attr:`default_circle_reference`;
        ``CircleStartConfig()`` is the task's reference unchanged (off).
    :raises ValueError: if the env's state variant is not the one this formulation needs.
    """

    formulation: ClassVar[str] = ""
    weights_class: ClassVar[type[MPCWeights]] = MPCWeights
    _PER_ENV_MEMORY: ClassVar[tuple[str, ...]] = (
        "_warm", "_sent", "_estimates", "_reach_paths", "_last_time", "_touches"
    )
    """The per-env dicts an episode start clears (and a pickle carries)."""
    default_estimator: ClassVar[EstimatorConfig] = EstimatorConfig()
    """The estimator an agent gets when built without ``estimator=``."""
    default_touch: ClassVar[TouchConfig] = TouchConfig()
    """The touch stage an agent gets when built without ``touch=``."""
    default_circle_reference: ClassVar[CircleStartConfig] = CircleStartConfig()
    """The circle-start prefilter an agent gets when built without ``circle_reference=``."""
    torque_in_state: ClassVar[bool] = False
    """Whether the state holds the sensed joint torque τ̂ (entries 2n..3n). The disturbance
    observer then explains what τ̂ does not (the sensor already sees the actuation's gain and
    bias), and the plan starts from τ̂ + d̂; otherwise it explains what the sent command does
    not, and the plan's torques are command + d̂ by construction."""
    touch_signal: ClassVar[str] = "torque"
    """What the touch stage watches (:mod:`fbmpc_gym.agents.touch`): ``"force"``, the sensed
    λ̂ of the state, or ``"torque"``, the torque signature of the formulation's own model."""

    def __init__(
        self,
        env: Any = None,
        *,
        robot: Robot | None = None,
        task: PolishingTask | None = None,
        control_dt: float | None = None,
        torque_limits: np.ndarray | None = None,
        state_variant: str | None = None,
        weights: MPCWeights | None = None,
        horizon: int = 5,
        node_dt: float = 0.003,
        solver_options: SQPOptions | None = None,
        delay_compensation: float | None = None,
        estimator: EstimatorConfig | None = None,
        reach: ReachProfile = "minimum_jerk",
        touch: TouchConfig | None = None,
        circle_reference: CircleStartConfig | Mapping[str, Any] | None = None,
    ) -> None:
        if env is not None:
            base = single_env(env)
            self.n_envs = vector_env_size(env)
            robot, task = base.robot, base.task
            control_dt, torque_limits = base.dt, base.torque_limits
            state_variant = base.state_variant
            if delay_compensation is None:
                delay_compensation = _env_command_delay(base)
        missing = [
            name
            for name, value in (
                ("robot", robot),
                ("task", task),
                ("control_dt", control_dt),
                ("state_variant", state_variant),
            )
            if value is None
        ]
        if missing:
            raise ValueError(f"pass an env, or all of robot, task, control_dt, state_variant; missing {missing}")
        if state_variant != self.formulation:
            raise ValueError(
                f"{type(self).__name__} needs the {self.formulation!r} state variant (observation "
                f"{self._variant_description()}), but the env has state_variant={state_variant!r}: "
                f"make the env with state_variant={self.formulation!r}"
            )
        horizon = check_int("horizon", horizon, 1)  # numpy integers too
        node_dt = check_real("node_dt", node_dt, 0.0, strict_low=True)  # s; finite
        if reach not in REACH_PROFILES:
            raise ValueError(f"reach must be one of {REACH_PROFILES}, got {reach!r}")
        delay_compensation = (0.0 if delay_compensation is None
                              else check_real("delay_compensation", delay_compensation, 0.0, 0.05))
        self.delay_compensation = delay_compensation
        """Command delay (s) the agent predicts its measured state over before solving."""
        self.robot = robot
        self.task = task
        self.control_dt = float(control_dt)
        self.horizon = horizon
        self.node_dt = float(node_dt)
        self.weights = weights if weights is not None else self.weights_class()
        if not isinstance(self.weights, MPCWeights):
            raise TypeError(f"weights must be an MPCWeights, got {type(self.weights).__name__}")
        self.pin_model = robot.pinocchio_model()
        self._pin_data = self.pin_model.createData()
        self.nq = self.pin_model.nq
        self._row_shapes = tuple((key, (self.nq,) if key in _JOINT_KEYS else None)
                                 for key in self.observation_keys)
        limits = robot.torque_limits if torque_limits is None else np.asarray(torque_limits, float)
        self.torque_limits = limits
        estimator_config = self.default_estimator if estimator is None else estimator
        options = solver_options or SQPOptions()
        touch_config = self.default_touch if touch is None else touch
        if not isinstance(touch_config, TouchConfig):
            raise TypeError(f"touch must be a TouchConfig, got {type(touch_config).__name__}")
        with_signature = touch_config.source != "schedule" and self.touch_signal == "torque"
        model = _agent_model(self, options, _residual_kind(estimator_config), with_signature)
        self.dynamics = model.dynamics
        self.stage_model = model.stage_model
        self.problem = model.problem
        self.solver = GaussNewtonSQP(self.problem, options, iteration=model.iteration)
        # The per-joint weights on this arm; torque residuals in units of its torque scale,
        # joint velocities in units of its velocity scale (in contact only if the weights say
        # so: velocity_scale_in_contact).
        self._posture_q = per_joint(robot, "weights.posture_q", self.weights.posture_q)
        self._posture_dq_free = (per_joint(robot, "weights.posture_dq", self.weights.posture_dq)
                                 / velocity_scale(robot))
        self._posture_dq_contact = (
            self._posture_dq_free if self.weights.velocity_scale_in_contact
            else per_joint(robot, "weights.posture_dq", self.weights.posture_dq))
        self._torque_weight_scale = 1.0 / torque_scale(robot)
        self._templates = self._weight_templates()
        self._node_offsets = np.arange(horizon + 1) * self.node_dt
        """k·Δt of the nodes, s (the doubles of node_parameters' node times)."""
        layout = self.stage_model.layout
        self._touch_columns = (layout["contact_active"], layout["force_ref"], layout["p_ref"])
        # indexed by (phase, node): the templates of every phase in one array
        self._template_table = np.stack([self._templates[phase] for phase in sorted(Phase)])
        self._parameter_blocks: dict[int, np.ndarray] = {}
        self._parameter_cache: dict[float, np.ndarray] = {}
        self.estimator = StateEstimator(estimator_config, self.nq, self.dynamics.nx,
                                        self.control_dt)
        """The state estimator (its settings: ``estimator.config``)."""
        self.reach = reach
        """``"minimum_jerk"`` or ``"step"``: the reach reference the agent plans with."""
        if circle_reference is None:
            circle_reference = self.default_circle_reference
        elif isinstance(circle_reference, Mapping):
            circle_reference = CircleStartConfig(**circle_reference)
        self.circle_reference = CircleStartReference(circle_reference, task)
        """The circle-start prefilter (:mod:`fbmpc_gym.agents.circle_start`; its settings:
        ``circle_reference.config``): the p̄ the nodes track around ``task.circle_start``."""
        self._frame_id = self.pin_model.getFrameId("contact")
        # Per-env memory, keyed by the env's index in the batch.
        self._warm: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._estimates: dict[int, _Estimate] = {}
        self._reach_paths: dict[int, ReachReference] = {}
        self._last_time: dict[int, float] = {}
        self._touches: dict[int, tuple[TouchState, TouchState]] = {}
        """Per env: (the touch memory before the latest step's update, after it)."""
        self._solver_env: int | None = None
        """The env whose plan the solver's buffers hold (its warm start is the solver's own shift)."""
        # The commands that can still act within the next delay window, and no more (the
        # disturbance observer looks back to t − period/2 − δ, also within them).
        self._sent_capacity = int(math.ceil(self.delay_compensation / self.control_dt - 1e-9)) + 2
        self._sent: dict[int, SentCommands] = {}
        self._init_args: dict[str, Any] = dict(
            robot=robot, task=task, control_dt=self.control_dt, torque_limits=limits.copy(),
            state_variant=state_variant, weights=self.weights, horizon=horizon,
            node_dt=self.node_dt, solver_options=solver_options,
            delay_compensation=self.delay_compensation, estimator=self.estimator.config,
            reach=reach, touch=touch, circle_reference=circle_reference,
        )
        self._predictor = (
            _DelayPredictor(model.predictor, self.delay_compensation, options)
            if self.delay_compensation > 0 else None
        )
        self.disturbance_observer: DisturbanceObserver | None = None
        """The input-disturbance observer, when ``estimator.disturbance_cutoff_hz`` is set."""
        residual = None
        if self.estimator.config.disturbance_cutoff_hz is not None:
            n, nx = self.nq, self.dynamics.nx
            residual = _bind(model.residual, "fbmpc_residual", options,
                             (np.zeros(nx), np.zeros(n), np.zeros(1), np.zeros(n), np.zeros(n)),
                             np.zeros(n))
            self.disturbance_observer = DisturbanceObserver(
                self.estimator.config, limits, self.control_dt)
        self.touch = TouchStage(touch_config, task, self.control_dt, self.touch_signal)
        """The touch stage (its settings: ``touch.config``): the contact phase starts at the
        measured touch, or by the schedule with ``TouchConfig(source="schedule")``."""
        self._touch_signature = None
        if self.touch.needs_signature:
            n, nx = self.nq, self.dynamics.nx
            self._touch_signature = _bind(model.signature, "fbmpc_touch", options,
                                          (np.zeros(nx), np.zeros(n), np.zeros(n)), np.zeros(1))
        self._records_sent = (self._predictor is not None or self.disturbance_observer is not None
                              or self._touch_signature is not None)
        self._presolve = PresolveStage(
            self.estimator, torque_in_state=self.torque_in_state,
            observer=self.disturbance_observer,
            residual=residual,
            predictor=None if self._predictor is None else self._predictor.bound,
            substep_offsets=np.zeros(0) if self._predictor is None else self._predictor.offsets,
            delay=self.delay_compensation, task=task, torque_limits=limits,
        )
        self.solver_stats: SolverStats | None = None
        """Statistics of the latest solve (status, iterations, KKT residual, solve time)."""
        self.failure_count = 0
        """Number of solves that failed (a fallback command was sent instead)."""
        self.solve_count = 0
        """Number of solves since construction."""

    # ----------------------------------------------------------- formulation hooks
    def _make_dynamics(self, robot: SymbolicRobot, dt: float) -> ContactDynamicsModel:
        raise NotImplementedError

    def _dynamics_parameters(self) -> tuple[float, ...]:
        """The numbers :meth:`_make_dynamics` reads from the agent (part of its model's key)."""
        return ()

    def _variant_description(self) -> str:
        return {"classical": "q, dq", "torque": "q, dq, tau", "force": "q, dq, force"}[
            self.formulation
        ]

    def _state_from_observation(self, row: Mapping[str, np.ndarray]) -> np.ndarray:
        """The measured state x̂ (a new array) from one env's observation entries."""
        return np.concatenate((row["q"], row["dq"]))

    # ----------------------------------------------------------- pickling
    def __reduce__(self):
        names = self._PER_ENV_MEMORY + ("solver_stats", "failure_count", "solve_count", "n_envs")
        memory = {name: getattr(self, name) for name in names}
        return (_rebuild_agent, (type(self), dict(self._init_args), memory))

    def _command(self, row: Mapping[str, np.ndarray], xs, us) -> np.ndarray:
        """The formulation's command rule: the torque to send (N·m) from the plan ``xs``
        (N+1, nx), ``us`` (N, nu), before − d̂ and the clip. It must be a 1-D float64 array of
        nq values (a view is fine): the stage's C ``send`` reads it through the buffer protocol
        and raises a TypeError for anything else."""
        return us[0]


    # ----------------------------------------------------------- weights schedule
    def _weight_templates(self) -> dict[Phase, np.ndarray]:
        """Per phase, a (N+1, n_params) array of weights and constant references."""
        w = self.weights
        layout = self.stage_model.layout
        q_ref = self.robot.q0
        torque_scale = self._torque_weight_scale
        templates = {}
        for phase in Phase:
            rows = np.zeros((self.horizon + 1, layout.size))
            for k in range(self.horizon + 1):
                terminal = k == self.horizon
                scale = 1.0 if terminal else self.node_dt
                contact = phase >= Phase.CONTACT

                def root(c: float) -> float:
                    return float(np.sqrt(c * scale))

                row = rows[k]
                row[layout["q_ref"]] = q_ref
                row[layout["R_ref"]] = _ROTATION_REFERENCE_PARAMETER
                row[layout["w_posture"]] = root(w.posture) * self._posture_q
                row[layout["w_velocity_q"]] = root(w.posture) * (
                    self._posture_dq_contact if contact else self._posture_dq_free)
                row[layout["w_torque"]] = 0.0 if terminal else root(w.torque) * torque_scale
                if phase == Phase.REACH:
                    c_translation = w.translation_terminal if terminal else w.translation_reach
                elif phase == Phase.APPROACH:
                    slope, cap = w.translation_approach_ramp
                    c_translation = w.translation_terminal if terminal else min(slope * k, cap)
                elif phase == Phase.CONTACT:
                    c_translation = w.translation_contact
                else:
                    c_translation = w.translation_circle
                axes = np.array([1.0, 1.0, 1.0 if (w.track_z_in_contact or not contact) else 0.0])
                row[layout["w_translation"]] = root(c_translation) * axes
                row[layout["w_velocity"]] = root(w.velocity_terminal if terminal else w.velocity)
                row[layout["w_rotation"]] = root(w.rotation)
                c_force = w.force_terminal if terminal else w.force
                row[layout["w_force"]] = root(c_force) if contact else 0.0
                extra = layout["w_extra"]
                if isinstance(self.dynamics, DynamicsLowPassActuation):  # w − τg, N·m
                    row[extra] = 0.0 if terminal else root(w.extra) * torque_scale
                elif extra.stop > extra.start:
                    row[extra] = 0.0 if terminal else root(w.extra)
            templates[phase] = rows
        return templates

    def node_parameters(self, t: float) -> np.ndarray:
        """The (N+1, n_params) parameters of a solve at time ``t`` (s), read-only.

        Each node k has its own time t + k·Δt, hence its own phase weights, references and
        contact flag. The solve times of a closed loop, m·control_dt + delay_compensation, are
        computed a block of control steps at a time (vectorised, the same doubles as one at a
        time); any other time is computed alone and cached by ``t``.
        """
        m = round((t - self.delay_compensation) / self.control_dt)
        if m >= 0 and m * self.control_dt + self.delay_compensation == t:
            block, row = divmod(m, _PARAMETER_BLOCK)
            table = self._parameter_blocks.get(block)
            if table is None:
                table = self._parameter_block(block)
            return table[row]
        cached = self._parameter_cache.get(t)
        if cached is not None:
            return cached
        layout = self.stage_model.layout
        params = np.empty((self.horizon + 1, layout.size))
        task = self.task
        for k in range(self.horizon + 1):
            t_k = t + k * self.node_dt
            params[k] = self._templates[task.phase(t_k)][k]
            params[k, layout["p_ref"]] = task.position_reference(t_k)
            params[k, layout["force_ref"]] = task.force_reference(t_k)
            params[k, layout["contact_active"]] = 1.0 if task.in_contact_phase(t_k) else 0.0
        node_times = t + np.arange(self.horizon + 1) * self.node_dt
        self.circle_reference.overwrite(params[:, layout["p_ref"]], node_times)
        self._ramp_translation(params, node_times, np.arange(self.horizon + 1))
        params.flags.writeable = False
        if len(self._parameter_cache) < _PARAMETER_CACHE_SIZE:
            self._parameter_cache[t] = params
        return params

    def _ramp_translation(self, params: np.ndarray, node_times: np.ndarray,
                          nodes: np.ndarray) -> None:
        """Overwrite, in ``params`` (rows of node parameters at ``node_times`` s, node indices
        ``nodes``), the translation weights of the nodes inside the circle's weight ramp
        (:attr:`MPCWeights.translation_circle_ramp`); elementwise, so one row at a time and a
        block give the same doubles. The ramp starts at ``task.circle_start``, or where the
        circle-start prefilter's reference starts to move (:attr:`CircleStartReference.weight_ramp_start`,
        before ``circle_start``; the nodes between the ramp's end and ``circle_start`` then get
        the circle's c₄)."""
        w = self.weights
        ramp = w.translation_circle_ramp
        circle_start = self.task.circle_start
        # the circle-start prefilter moves the ramp to where its reference starts to move
        start = self.circle_reference.weight_ramp_start
        if ramp <= 0.0 and start >= circle_start:
            return
        inside = np.flatnonzero((node_times >= start)
                                & (node_times < max(start + ramp, circle_start)))
        if inside.size == 0:
            return
        fraction = ((node_times[inside] - start) / ramp if ramp > 0.0
                    else np.ones(inside.size))
        if start < circle_start:
            fraction = np.minimum(fraction, 1.0)
        c = w.translation_contact + (w.translation_circle - w.translation_contact) * fraction
        scale = np.where(nodes[inside] == self.horizon, 1.0, self.node_dt)
        columns = self.stage_model.layout["w_translation"]
        axes = params[inside, columns] > 0.0  # the template's tracked axes
        params[inside, columns] = np.sqrt(c * scale)[:, None] * axes

    def _parameter_block(self, block: int) -> np.ndarray:
        """Node parameters of the solve times m·control_dt + delay_compensation for the
        control steps m of ``block``, shape (_PARAMETER_BLOCK, N+1, n_params), read-only (the
        doubles of the one-time path of :meth:`node_parameters`)."""
        if len(self._parameter_blocks) >= _PARAMETER_BLOCKS_MAX:
            self._parameter_blocks.clear()
        layout = self.stage_model.layout
        task = self.task
        steps = np.arange(block * _PARAMETER_BLOCK, (block + 1) * _PARAMETER_BLOCK)
        solve_times = steps * self.control_dt + self.delay_compensation
        node_times = solve_times[:, None] + np.arange(self.horizon + 1) * self.node_dt
        flat = node_times.ravel()
        p_ref, force_ref, phase = task.references(flat)
        if type(task).in_contact_phase is PolishingTask.in_contact_phase:
            contact = flat >= task.approach_end
        else:
            contact = np.array([task.in_contact_phase(t_k) for t_k in flat.tolist()])
        nodes = np.tile(np.arange(self.horizon + 1), _PARAMETER_BLOCK)
        params = self._template_table[phase, nodes]
        self.circle_reference.overwrite(p_ref, flat)
        params[:, layout["p_ref"]] = p_ref
        params[:, layout["force_ref"]] = force_ref[:, None]
        params[:, layout["contact_active"]] = contact.astype(float)[:, None]
        self._ramp_translation(params, flat, nodes)
        table = params.reshape(_PARAMETER_BLOCK, self.horizon + 1, layout.size)
        table.flags.writeable = False
        self._parameter_blocks[block] = table
        return table

    def solve_parameters(self, t: float, env_index: int = 0) -> np.ndarray:
        """The (N+1, n_params) parameters the agent solves with at time ``t`` (s) for env
        ``env_index`` of its batch: :meth:`node_parameters`, with that env's reach path (from
        the pose it measured at the episode's first step) on the nodes in the reach phase, and
        with that env's contact phase from its touch (:meth:`touch_parameters`)."""
        params = self.node_parameters(t)
        if not self.touch.scheduled:
            entry = self._touches.get(env_index)
            params = self.touch_parameters(params, t, None if entry is None else entry[1].touch_time)
        path = self._reach_paths.get(env_index)
        if path is None or t >= path.end_time:
            return params
        params = params.copy()
        layout = self.stage_model.layout
        for k in range(self.horizon + 1):
            t_k = t + k * self.node_dt
            if t_k >= path.end_time:
                break
            position, rotation = path.at(t_k)
            params[k, layout["p_ref"]] = position
            params[k, layout["R_ref"]] = rotation_parameter(rotation)
        return params

    def touch_parameters(self, params: np.ndarray, t: float,
                         touch_time: float | None) -> np.ndarray:
        """The node parameters ``params`` of a solve at ``t`` (s) by the schedule
        (:meth:`node_parameters`) with the contact phase from the touch at ``touch_time`` (s;
        None: not touched yet) instead: before the touch the nodes the schedule puts in
        contact keep the approach's weights, contact model off and λ̄ = 0; after it every node
        is in contact (the contact phase's weights before ``approach_end``) with the force
        reference of :meth:`TouchStage.force_reference`. ``params`` itself when nothing
        changes, else a new array."""
        task = self.task
        if touch_time is not None:
            late = touch_time - task.approach_end
            if t >= task.approach_end and (late <= 0.0 or t >= task.force_ramp_end + late):
                return params  # the schedule's contact phase and force reference from here on
        contact_active, force_ref, p_ref = self._touch_columns
        if touch_time is None:
            if t + self._node_offsets[-1] < self.touch.arm_time:
                return params  # the reach: no guarded descent yet
            node_times = t + self._node_offsets
            rows = np.flatnonzero(node_times >= task.approach_end)
            phase = Phase.APPROACH
        else:
            node_times = t + self._node_offsets
            rows = np.flatnonzero(node_times < task.approach_end)
            late = touch_time - task.approach_end
            if rows.size == 0 and not (late > 0.0 and node_times[0] < task.force_ramp_end + late):
                return params
            phase = Phase.CONTACT
        out = params.copy()
        if rows.size:
            # the phase's weights; the references the schedule set stay (p̄ is the contact
            # target before the circle in both phases)
            out[rows] = self._templates[phase][rows]
            out[rows, p_ref] = params[rows, p_ref]
        if touch_time is None:
            out[rows, force_ref] = 0.0
            out[rows, contact_active] = 0.0
            out[:, p_ref.stop - 1] -= self.touch.descent(node_times)  # the guarded approach
        else:
            out[:, contact_active] = 1.0
            out[:, force_ref.start] = self.touch.force_reference(
                touch_time, node_times, params[:, force_ref.start])
        return out

    def _start_reach(self, i: int, q: np.ndarray, t: float) -> None:
        """Start env ``i``'s reach path at time ``t`` (s) from the contact-frame pose of joint
        positions ``q`` (none when the memory starts after the reach phase)."""
        if self.reach != "minimum_jerk":
            return
        path = measured_reach(self.pin_model, self._pin_data, self._frame_id, q, t, self.task,
                              ROTATION_REFERENCE)
        if path is not None:
            self._reach_paths[i] = path

    # ----------------------------------------------------------- policy API
    def _forget(self, i: int | None) -> None:
        for name in self._PER_ENV_MEMORY:
            memory = getattr(self, name)
            if i is None:
                memory.clear()
            else:
                memory.pop(i, None)
        if i is None or i == self._solver_env:
            self._solver_env = None
        if i is None:
            self.solver.reset()
            self.solver_stats = None

    def gravity_compensation(self, q: np.ndarray) -> np.ndarray:
        """g(q), N·m: the command sent when no plan exists."""
        return pin.computeGeneralizedGravity(self.pin_model, self._pin_data, q).copy()

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """:meth:`BatchedPolicy.predict`; one env's observation as the env returns it (a dict
        of float64 arrays of the documented shapes, no ``episode_start``) goes straight to the
        controller, without the batch's conversions."""
        if episode_start is None and state is None and self.n_envs is None and type(observation) is dict:
            for key, shape in self._row_shapes:
                value = observation.get(key)
                # ``is`` on the dtype: the common array's; any other float64 takes the batch path
                if type(value) is not np.ndarray or value.dtype is not _FLOAT64 or value.ndim != 1 or (
                    shape is not None and value.shape != shape
                ):
                    break
            else:
                return self._act_row(observation, 0), state  # a new array
        return super().predict(observation, state, episode_start, deterministic)

    def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        return self._act_row({key: obs[key][i] for key in self.observation_keys}, i)

    def _act_row(self, row: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        """The command (nq,) N·m, a new array, for env ``i`` from its observation entries
        ``row`` (1-D)."""
        t = row["time"].item(0)
        if not t - t == 0.0:  # NaN or ±inf (arithmetic: no call on the per-step path)
            raise ValueError(f"observation['time'] must be a finite time, s, got {t!r}")
        measured = self._state_from_observation(row)
        last = self._last_time.get(i)
        repeated = False
        if last is not None:
            if t < last:
                self._forget(i)  # time went back: a new episode without episode_start or reset()
            elif t == last:
                previous = self._estimates.get(i)
                if previous is not None and not np.array_equal(previous.measured, measured):
                    self._forget(i)  # another state at the same time: a new episode
                else:
                    repeated = True  # the same observation again: plan again, do not advance
        self._last_time[i] = t
        torque, subtract_disturbance = self._plan(row, i, t, measured, repeated)
        sent = None
        if self._records_sent:
            sent = self._sent.get(i)
            if sent is None:
                sent = self._sent[i] = SentCommands(self._sent_capacity, self.nq)
            if repeated and sent and sent[-1][0] == t:
                sent.pop()  # the command sent at t is replaced, not sent twice
        # − d̂ if the plan's, clipped to the torque limits, recorded among the commands in flight
        return self._presolve.send(t, torque, subtract_disturbance, sent)

    def _plan(self, row: Mapping[str, np.ndarray], i: int, t: float, measured: np.ndarray,
              repeated: bool) -> tuple[np.ndarray, bool]:
        """The torque to send before the clip (N·m, (nq,)), and whether it is the plan's, from
        which the disturbance estimate is still to be subtracted (else a fallback's)."""
        self.solve_count += 1
        warm = self._warm.get(i)
        memory = self._estimates.get(i)
        if repeated and memory is not None:
            previous, dt, disturbance = memory.previous, memory.dt, memory.previous_disturbance
            previous_measured = memory.previous_measured
        elif memory is not None:
            previous, dt, disturbance = memory.estimate, t - memory.time, memory.disturbance
            previous_measured = memory.measured
        else:
            previous = dt = disturbance = previous_measured = None
        stage = self._presolve
        touch = self._touch_memory(i, repeated)
        # the contact the models assume: the touch as detected before this step's sample
        # (None: the stage's own schedule)
        contact_previous = contact_now = None
        if not self.touch.scheduled:
            touched = touch.touch_time
            contact_now = touched is not None and t >= touched
            contact_previous = contact_now and previous is not None and t - dt >= touched
        sent = self._sent.get(i)
        if stage.run(t, measured, previous, dt, disturbance, sent, self.gravity_compensation,
                     contact_previous, contact_now) == stage.not_finite:
            self.failure_count += 1
            self.solver_stats = None  # no solve at this step
            return self._fallback(row, i, warm), False
        estimate = stage.estimate.copy()
        new_disturbance = stage.observer_state.copy() if stage.observer_on else None
        self._estimates[i] = _Estimate(t, estimate, measured, previous, dt, new_disturbance,
                                       disturbance, previous_measured)
        if previous is None:
            self._start_reach(i, estimate[: self.nq], t)
        self._update_touch(touch, t, measured, previous_measured, dt, sent)
        x0 = stage.plan_state
        params = self.solve_parameters(t + self.delay_compensation, i)
        solver = self.solver
        if warm is None:
            xs_init = np.tile(x0, (self.horizon + 1, 1))
            us_init = np.tile(self._initial_control(row), (self.horizon, 1))
            stats = solver.solve(x0, params, xs_init, us_init)
        elif self._solver_env == i:
            # the solver still holds this env's plan: its own shift is the same warm start
            stats = solver.solve(x0, params)
        else:
            stats = solver.solve(x0, params, *shift_trajectory(*warm))
        self.solver_stats = stats
        if stats.status == "failed":
            # the solver keeps its last finite iterate, but a failed plan is not sent
            self.failure_count += 1
            self._solver_env = None
            return self._fallback(row, i, warm), False
        self._solver_env = i
        xs, us = solver.xs, solver.us  # copies, finite by the solver's contract
        self._warm[i] = (xs, us)
        return self._command(row, xs, us), new_disturbance is not None

    def _initial_control(self, row: Mapping[str, np.ndarray]) -> np.ndarray:
        return self.gravity_compensation(row["q"])

    # ----------------------------------------------------------- touch stage
    def _touch_memory(self, i: int, repeated: bool) -> TouchState:
        """Env ``i``'s touch memory to update at this step (the one before the previous
        step's update again for a repeated observation)."""
        entry = self._touches.get(i)
        if entry is None:
            state = TouchState()
            self._touches[i] = (state.copy(), state)
            return state
        before, after = entry
        if repeated:
            state = before.copy()
            self._touches[i] = (before, state)
            return state
        if after.touch_time is not None or self.touch.scheduled:
            return after  # latched: nothing changes any more
        self._touches[i] = (after.copy(), after)
        return after

    def _update_touch(self, touch: TouchState, t: float, measured: np.ndarray,
                      previous: np.ndarray | None, dt: float | None,
                      sent: SentCommands | None) -> None:
        """Feed the touch stage this step's sample: λ̂ of the measured state, or the torque
        signature over [t − dt, t) from the measurements at t − dt (``previous``) and t (none
        before a command has acted, or over an interval other than the control period). The
        measured, not the estimated, velocities: the estimator smooths out the velocity change
        that a touch makes."""
        stage = self.touch
        if stage.scheduled or touch.touch_time is not None:
            return
        n = self.nq
        value = None
        if stage.signal == "force":
            value = float(measured[2 * n])
        elif previous is not None and abs(dt - self.control_dt) <= 1e-9:
            if self.torque_in_state:
                torque = previous[2 * n : 3 * n]
            else:
                torque = None
                if sent is not None:
                    start, count = sent.window.tolist()
                    acted = commands_acted(sent.times[start : start + count].tolist(), t, dt,
                                           self.delay_compensation)
                    if acted:
                        torque = sent.commands[start + acted - 1]
            if torque is not None:
                signature = self._touch_signature
                x, u, dq = signature.inputs
                x[:] = previous
                u[:] = torque
                dq[:] = measured[n : 2 * n]
                value = float(signature()[0])
        stage.update(touch, t, value)

    def touch_time(self, env_index: int = 0) -> float | None:
        """The touch the agent detected in env ``env_index``'s episode, s (None: not yet, or
        the schedule's agent)."""
        entry = self._touches.get(env_index)
        return None if entry is None else entry[1].touch_time

    def _fallback(self, row, i, warm) -> np.ndarray:
        """The shifted previous plan's first command, else gravity compensation (N·m, before
        the clip)."""
        if warm is not None:
            xs, us = shift_trajectory(*warm)
            self._warm[i] = (xs, us)
            command = self._command(row, xs, us)
            if np.all(np.isfinite(command)):
                return command
        q = row["q"]
        if not np.all(np.isfinite(q)):
            return np.zeros(self.nq)
        return self.gravity_compensation(q)


def _bind(function: Any, name: str, options: SQPOptions, inputs: tuple[np.ndarray, ...],
          output: np.ndarray) -> codegen.BoundFunction:
    """``function`` compiled like the solver (which has already checked the compiler) and
    bound to the float64 arrays ``inputs`` and ``output``."""
    return codegen.BoundFunction(
        function, name=name, inputs=inputs, output=output, cache_dir=options.cache_dir,
        optimization_flag=options.optimization_flag, compiler=options.compiler,
        native_cpu=options.native_cpu,
    )


class _DelayPredictor:
    """The model that predicts the measured state over the command delay, compiled like the
    solver; the pre-solve stage (:class:`~fbmpc_gym.agents.presolve.PresolveStage`) runs it.

    A command sent at time s acts on the plant during [s + δ, s + δ + control period). Before
    solving at time t, the state is integrated over [t, t + δ) in sub-steps of at most 1 ms with
    the commands already sent that act in that window (gravity compensation before the first),
    plus the disturbance estimate d̂, so that the plan's first control is computed for the state
    it will act on. The model is the formulation's own (rigid, low-pass or soft contact). A
    prediction that is not finite is dropped (the plan starts from the estimate).

    Only (q, dq) are taken from the prediction; the sensed τ̂ or λ̂ stays as estimated. The
    augmented state is what makes these MPCs torque- or force-*feedback*: replacing it by a
    model prediction would cut the feedback. For the force, the prediction would also be poor:
    the MPC's contact model is deliberately softer than the plant (K = 1e3 against 1e4 N/m;
    docs/tuning.md, "The delay predictor keeps the sensed force").
    """

    def __init__(self, function: Any, delay: float, options: SQPOptions) -> None:
        n_state = function.nnz_in(0)
        self.substeps = function.size2_in(1)
        """Number of sub-steps over δ."""
        substep_dt = delay / self.substeps
        buffers = (np.zeros(n_state), np.zeros((self.substeps, function.size1_in(1))),
                   np.zeros(1))  # torques: (n, substeps) column-major
        self.bound = _bind(function, "fbmpc_delay", options, buffers, np.zeros(n_state))
        """The compiled model of (x, torques (n, substeps), contact) -> x(t + δ)."""
        # t_j + 1e-9 - t of each sub-step's middle t_j (the tolerance absorbs the rounding of
        # sent times)
        self.offsets = np.array([(j + 0.5) * substep_dt - delay + 1e-9 for j in range(self.substeps)])
        """(substeps,) s."""


def _delay_model(agent: "MPCAgent", robot: SymbolicRobot) -> Any:
    """The formulation's model over the command delay, in sub-steps of at most 1 ms: a CasADi
    function of (x, torques (n, substeps), contact) -> x(t + δ) (see :class:`_DelayPredictor`)."""
    import casadi as ca

    delay = agent.delay_compensation
    substeps = max(1, int(round(delay / 1e-3)))
    dynamics = agent._make_dynamics(robot, delay / substeps)
    n, nx = agent.nq, dynamics.nx
    x = ca.SX.sym("x", nx)
    torques = ca.SX.sym("torques", n, substeps)
    contact = ca.SX.sym("contact")
    state = x
    for j in range(substeps):
        # the torque on the plant is the command in flight
        state = dynamics.with_plant_torque(state, torques[:, j])
        state = dynamics.step(state, torques[:, j], contact).x_next
    return ca.Function("delay_predictor", [x, torques, contact], [state], {"cse": True})


ResidualKind = tuple[float | None, str | None]
"""The observer residual's (stick speed, stick mode), :func:`_residual_kind`."""


def _residual_kind(estimator: EstimatorConfig) -> ResidualKind | None:
    """What the observer's residual model is built from: None without an observer, else the
    stick split's (speed, mode), (None, None) without it (the key of :func:`_agent_model`)."""
    if estimator.disturbance_cutoff_hz is None:
        return None
    if estimator.disturbance_stick_speed is None:
        return None, None
    return estimator.disturbance_stick_speed, estimator.disturbance_stick_mode


STICK_MIN_CONDITION = 1e-4
"""The observer's stick split applies where 4·det(A)/trace(A)² of A = J_t M⁻¹ J_tᵀ exceeds this
(1 for a tool equally mobile along x and y, 0 at a singular pose)."""


def _residual_model(agent: "MPCAgent", robot: SymbolicRobot, stick_speed: float | None = None,
                    stick_mode: str | None = "hold") -> Any:
    """r = M(q)·(dq − dq_model)/dt (N·m): the formulation's one-period velocity mismatch as a
    joint torque, the disturbance observer's model: a CasADi function of (x_previous, torque,
    contact, dq, d̂_previous) that the pre-solve stage calls, compiled.

    With a ``stick_speed`` v_s (m/s), in the contact phase (contact = 1) it returns
    r − w·J_tᵀ·f_t, with J_t the tool's linear Jacobian (rows world x and y),
    w = exp(−|J_t·dq|²/v_s²) and f_t = (J_t M⁻¹ J_tᵀ)⁻¹ J_t M⁻¹ e the force along the table at
    the tool whose acceleration matches e's: e = r − d̂_previous for ``stick_mode="hold"``, so
    that the observer's update d̂ + β(r − d̂) leaves d̂'s part along the table as it was while
    the tool sticks; e = r for ``"decay"``, so that it decays
    (:attr:`~fbmpc_gym.agents.estimation.EstimatorConfig.disturbance_stick_speed`). Either way
    it learns that part while the tool slides. Otherwise, and at poses where J_t M⁻¹ J_tᵀ is
    ill-conditioned (:data:`STICK_MIN_CONDITION`), it is r, and d̂_previous is not used.
    "Along the table" is world x and y at the contact frame's origin: the controllers do not
    know the tilt, and the friction's moment about that origin stays in d̂."""
    import casadi as ca

    dt = agent.control_dt
    dynamics = agent._make_dynamics(robot, dt)
    n, nx = agent.nq, dynamics.nx
    x = ca.SX.sym("x", nx)
    torque = ca.SX.sym("torque", n)
    contact = ca.SX.sym("contact")
    dq = ca.SX.sym("dq", n)
    disturbance = ca.SX.sym("disturbance", n)
    state = dynamics.with_plant_torque(x, torque)
    predicted = dynamics.step(state, torque, contact).x_next[n : 2 * n]
    residual = ca.mtimes(robot.mass_matrix(x[:n]), dq - predicted) / dt
    if stick_speed is not None:
        q = x[:n]
        tangent = robot.frame_jacobian(q)[0:2, :]  # (2, n)
        mobility = ca.mtimes(tangent, robot.inverse_mass_times(q, tangent.T))  # J_t M⁻¹ J_tᵀ
        explained = residual - disturbance if stick_mode == "hold" else residual
        innovation = robot.inverse_mass_times(q, explained)
        friction = ca.solve(mobility, ca.mtimes(tangent, innovation))
        sticking = ca.exp(-ca.sumsqr(ca.mtimes(tangent, dq)) / stick_speed ** 2)
        # 4·det/trace² = 4σ₁σ₂/(σ₁+σ₂)² of J_t M⁻¹ J_tᵀ: near a singular pose the split is
        # ill-conditioned (or NaN), and the observer takes the whole residual; if_else keeps
        # a NaN of the branch not taken out of the result
        conditioned = 4.0 * ca.det(mobility) > STICK_MIN_CONDITION * ca.trace(mobility) ** 2
        split = ca.if_else(ca.logic_and(contact > 0.0, conditioned),
                           contact * sticking * ca.mtimes(tangent.T, friction), ca.SX.zeros(n))
        residual = residual - split
    return ca.Function("model_residual", [x, torque, contact, dq, disturbance], [residual],
                       {"cse": True})


class _AgentModel:
    """What an agent builds from its structure alone, the symbolic and compiled part of its
    construction: the dynamics, stage model and OCP, the SQP iteration, and the delay and
    residual models. Agents of the same structure in one process share one (:func:`_agent_model`);
    their buffers and memories stay their own."""

    def __init__(self, agent: "MPCAgent", options: SQPOptions, residual: ResidualKind | None,
                 with_signature: bool) -> None:
        symbolic = SymbolicRobot(agent.pin_model, "contact")
        self.dynamics = agent._make_dynamics(symbolic, agent.node_dt)
        self.stage_model = PolishingStageModel(self.dynamics)
        self.problem = OptimalControlProblem(self.stage_model, agent.horizon)
        self.iteration = build_iteration(self.problem, options)
        self.predictor = _delay_model(agent, symbolic) if agent.delay_compensation > 0 else None
        self.residual = None if residual is None else _residual_model(agent, symbolic, *residual)
        self.signature = _signature_model(agent, symbolic) if with_signature else None


_AGENT_MODELS: dict[tuple, _AgentModel] = {}
_AGENT_MODELS_MAX = 8  # a tuning run may vary the model (K, B, N, Δt): keep the recent ones


def _agent_model(agent: "MPCAgent", options: SQPOptions, residual: ResidualKind | None,
                 with_signature: bool) -> _AgentModel:
    """The :class:`_AgentModel` of ``agent``'s structure, built on first use in this process.

    Its key is everything the model is built from: the formulation, the Pinocchio model (its
    serialised bytes), N, Δt, the control period, the delay, the observer's residual
    (:func:`_residual_kind`), whether the touch stage's signature is needed, the dynamics' own
    numbers and the solver options.
    """
    key = (type(agent).__module__, type(agent).__qualname__,
           hashlib.sha256(pickle.dumps(agent.pin_model)).hexdigest(), agent.horizon,
           agent.node_dt, agent.control_dt, agent.delay_compensation, residual,
           with_signature, agent._dynamics_parameters(), options)
    model = _AGENT_MODELS.pop(key, None)
    if model is None:
        model = _AgentModel(agent, options, residual, with_signature)
    _AGENT_MODELS[key] = model  # the most recent last
    if len(_AGENT_MODELS) > _AGENT_MODELS_MAX:
        del _AGENT_MODELS[next(iter(_AGENT_MODELS))]
    return model


def _signature_model(agent: "MPCAgent", robot: SymbolicRobot) -> Any:
    """λ̃ = Λz·Jz(dq − dq_model)/dt (N): the normal force that explains the formulation's
    free-space one-period velocity mismatch, the touch stage's torque signature
    (:mod:`fbmpc_gym.agents.touch`): a CasADi function of (x_previous, torque, dq) that the
    agent calls, compiled."""
    import casadi as ca

    dt = agent.control_dt
    dynamics = agent._make_dynamics(robot, dt)
    n, nx = agent.nq, dynamics.nx
    x = ca.SX.sym("x", nx)
    torque = ca.SX.sym("torque", n)
    dq = ca.SX.sym("dq", n)
    state = dynamics.with_plant_torque(x, torque)
    predicted = dynamics.step(state, torque, 0.0).x_next[n : 2 * n]
    q = x[:n]
    jz = robot.frame_jacobian(q)[2, :]
    minv_jzt = robot.inverse_mass_times(q, jz.T)
    signature = (jz @ (dq - predicted)) / (dt * (jz @ minv_jzt))
    return ca.Function("touch_signature", [x, torque, dq], [signature], {"cse": True})


class ClassicalMPC(MPCAgent):
    """Classical MPC: state (q, dq), control tau, rigid 1D contact; sends u₀* (paper §III-C)."""

    formulation = "classical"
    weights_class = ClassicalWeights
    default_estimator = EstimatorConfig(acceleration_std=13.4, position_noise_std=2.14e-3,
                                        disturbance_cutoff_hz=0.5)
    # The prefilter's scan on the shipped settings and the held-out runs of both arms
    # (docs/tuning.md §17) chose T.
    default_circle_reference = CircleStartConfig("smooth", 0.1)

    def _make_dynamics(self, robot, dt):
        return DynamicsRigidContact(robot, dt)


class TorqueFeedbackMPC(MPCAgent):
    """Torque-feedback MPC: state (q, dq, τ), control w, low-pass actuation (paper §IV).

    Sends τ̂ + ε(τ₁* − τ̂) with ε = control period / Δt (Eq. 15), τ̂ the measured torque.
    """

    formulation = "torque"
    weights_class = TorqueFeedbackWeights
    torque_in_state = True
    observation_keys = ("q", "dq", "tau", "time")
    # With the PID on, the loop τ̂ → command → PID → τ̂ rings through the OCP delay; a low-pass
    # on τ̂ damps it (docs/tuning.md, "The estimator stage"); cutoff, noise: benchmarks/tune.py.
    # The validation of round two on the iiwa and the UR3 (docs/tuning.md §17) kept round one's
    # settings: its three best trials, all with the observer's stick split, failed UR3 runs.
    default_estimator = EstimatorConfig(
        acceleration_std=24.1, position_noise_std=3.50e-4, extra_cutoff_hz=62.5,
        disturbance_cutoff_hz=1.90,
    )
    default_touch = TouchConfig(signature_threshold_n=4.76, signature_release_n=1.36)

    def _make_dynamics(self, robot, dt):
        return DynamicsLowPassActuation(robot, dt)

    @property
    def interpolation(self) -> float:
        """ε of Eq. 15: control period / OCP node duration."""
        return self.control_dt / self.node_dt

    def _state_from_observation(self, row):
        return np.concatenate((row["q"], row["dq"], row["tau"]))

    def _initial_control(self, row):
        return row["tau"]


    def _command(self, row, xs, us):
        # τ₀* is the plan's initial torque, the measured τ̂ (Eq. 15); τ is the state's last nq.
        # In Python floats: the doubles of numpy's (τ₁* − τ₀*)·ε + τ₀*, without three ufunc
        # calls right after the solve, which leaves their code out of the caches.
        tau_initial, tau_next = xs[:2, 2 * self.nq :].tolist()
        epsilon = self.interpolation
        return np.array([(b - a) * epsilon + a for a, b in zip(tau_initial, tau_next)])


class ForceFeedbackMPC(MPCAgent):
    """Force-feedback MPC: state (q, dq, λ), control tau, soft contact (paper §V); sends u₀*.

    λ is the measured normal force: the world z component of the observation's ``force``.
    """

    formulation = "force"
    weights_class = ForceFeedbackWeights
    touch_signal = "force"
    observation_keys = ("q", "dq", "force", "time")
    # The equal tuning on v1 (docs/tuning.md §15) searched the observer's jump detector too;
    # the setting it chose leaves the detector off.
    default_estimator = EstimatorConfig(acceleration_std=141.0, position_noise_std=5.46e-4,
                                        disturbance_cutoff_hz=2.68)
    default_touch = TouchConfig(force_threshold_n=1.03, force_release_n=0.309)
    # The prefilter's scan on the shipped settings (docs/tuning.md §16, again on the held-out
    # runs of both arms in §17) chose T.
    default_circle_reference = CircleStartConfig("smooth", 0.2)

    def __init__(self, env: Any = None, *, contact_stiffness: float = 1e3,
                 contact_damping: float = 1e2, **kwargs: Any) -> None:
        self.contact_stiffness = float(contact_stiffness)
        """K of the MPC's soft contact model, N/m."""
        self.contact_damping = float(contact_damping)
        """B of the MPC's soft contact model, N·s/m."""
        super().__init__(env, **kwargs)
        self._init_args.update(
            contact_stiffness=self.contact_stiffness, contact_damping=self.contact_damping
        )

    def _make_dynamics(self, robot, dt):
        return DynamicsSoftContact(robot, dt, self.contact_stiffness, self.contact_damping)

    def _dynamics_parameters(self):
        return (self.contact_stiffness, self.contact_damping)

    def _state_from_observation(self, row):
        return np.concatenate((row["q"], row["dq"], row["force"][2:3]))

