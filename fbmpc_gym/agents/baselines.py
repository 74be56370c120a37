"""Non-learned baselines: Cartesian impedance control with a normal force feed-forward.

:class:`ImpedanceController` is indirect force control (paper §II-A): a spring-damper pulls
the contact frame towards p̄(t) and the tool axis towards the downward orientation, gravity
is compensated, and from the contact phase on the normal stiffness is dropped and the
reference force λ̄(t) is commanded open loop along −z (the nominal table normal):

    F = Kp (p̄ + Δp − p) + Kd (ṗ̄ − ṗ) − (λ̄(t) + Δλ)·e_z   (N, world, force of the tool on the table)
    M = −Kr·vee(R̄ᵀR − RᵀR̄)/2 − Dr·(ω − ω̄)                (N·m, world)
    tau = g(q) + Jᵀ (F, M) + Kq (q0 − q) − D_joint·dq     (N·m)

=========  =======  ======================================================================
symbol     unit     meaning
=========  =======  ======================================================================
p, ṗ       m, m/s   contact-frame position and velocity (world), from the measured q, dq
p̄, ṗ̄       m, m/s   the position target and its derivative: the reach path in the reach
                    phase, then the task's position reference
R, R̄       -        contact-frame orientation and its target: the reach path, then the tool
                    pointing down
ω, ω̄       rad/s    contact-frame angular velocity (world) and the reach path's (0 after it)
λ̄          N        the task's normal-force reference
Δp, Δλ     m, N     offsets to the position target and the force feed-forward (0 for the
                    plain baseline; the ``impedance_residual`` RL action sets them)
Kq         N·m/rad  weak joint-space posture stiffness towards the start posture q0
=========  =======  ======================================================================

**The reach.** The task's position reference is the contact target from t = 0, a step of
about 10 cm and 15° from the start pose; pulled straight at it, the arm drives its joints at
several times their velocity limits. With ``reach="minimum_jerk"`` (the default) the targets
p̄, R̄ and their rates ṗ̄, ω̄ instead follow the MPC agents' path
(:class:`~fbmpc_gym.agents.reach.ReachReference`) over the reach phase [0, ``task.reach_end``),
from the contact-frame pose measured at the episode's first observation; ``reach="step"`` keeps
the task's step. :meth:`ImpedanceController.torque` follows a path only when it is given one,
so its direct callers (the RL wrappers) keep the step.

It measures only q and dq, so it runs on every state variant. Without force feedback, its
force error is whatever the unmodelled friction, actuation bias and tilt leave.

Its contact phase (the normal stiffness dropped, the force feed-forward on) starts by
default at the task's ``approach_end`` (:attr:`ImpedanceController.default_touch`, the
schedule, which the equal tuning on v1 chose). With ``touch=TouchConfig()`` it starts at the
measured touch instead, from the same touch stage as the MPCs (:mod:`fbmpc_gym.agents.touch`):
the F/T reading λ̂ on an env whose observation has ``force``, else the torque signature of
its own rigid-body model (the commands it sent, acting after the env's OCP delay), with the
stage's guarded approach before the touch. :meth:`ImpedanceController.torque` called directly
(the RL wrappers' residual action) keeps the schedule.

The default gains (:class:`ImpedanceGains`) and touch stage are the equal tuning's on
``fbmpc_gym/IiwaPolishing-v1``, paper preset, with the minimum-jerk reach (``docs/tuning.md``
§15, "The impedance baseline's reach"); the preset's delays bound the loop gains on the light
wrist (§11). The asserted bounds are in ``tests/agents/test_baselines.py``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

import numpy as np
import pinocchio as pin

from fbmpc_gym.agents._config import check_nonnegative_fields
from fbmpc_gym.agents.costs import ROTATION_REFERENCE
from fbmpc_gym.agents.policy import BatchedPolicy, single_env, vector_env_size
from fbmpc_gym.agents.reach import REACH_PROFILES, ReachProfile, ReachReference, measured_reach
from fbmpc_gym.agents.touch import commands_acted, TouchConfig, TouchStage, TouchState
from fbmpc_gym.envs.task import PolishingTask
from fbmpc_gym.robots.iiwa import Robot
from fbmpc_gym.robots import reference_damping, torque_scale

__all__ = ["ImpedanceGains", "ImpedanceController", "JointPDPolicy"]


@dataclasses.dataclass(frozen=True)
class ImpedanceGains:
    """Gains of the Cartesian impedance baseline (SI units); defaults tuned for the paper
    preset on the iiwa (v1's equal tuning, ``docs/tuning.md`` §15; kept by the validation on
    two arms, §17). On another arm the joint-space gains
    (``posture_stiffness``, ``joint_damping``) are multiplied per joint by the arm's torque
    scale (:func:`fbmpc_gym.robots.torque_scale`, 1 on the iiwa); the Cartesian ones are the
    task's and stay. A joint with less viscous damping than its iiwa reference joint gets the
    difference added to ``joint_damping`` (:attr:`ImpedanceController.joint_damping`)."""

    stiffness_xy: float = 6450.0
    """Translational stiffness along world x and y, N/m."""
    stiffness_z_free: float = 7280.0
    """Stiffness along z before contact (reach and approach), N/m."""
    damping_xy: float = 32.2
    """Translational damping along x and y, N·s/m."""
    damping_z: float = 77.9
    """Damping along z (also in contact, where it damps the force), N·s/m."""
    rotational_stiffness: float = 33.8
    """Orientation stiffness, N·m/rad."""
    rotational_damping: float = 1.27
    """Orientation damping, N·m·s/rad."""
    posture_stiffness: float = 5.44
    """Joint-space stiffness towards the start posture q0, N·m/rad (stops the arm drifting)."""
    joint_damping: float = 0.0
    """Extra joint-space damping, N·m·s/rad."""

    def __post_init__(self) -> None:
        check_nonnegative_fields(self)


class ImpedanceController(BatchedPolicy):
    """Cartesian impedance with force feed-forward, as a policy with the agents' API.

    ``predict(obs, state, episode_start, deterministic)`` takes the env's Dict observation
    (one or a batch; ``q``, ``dq``, ``time`` and, on the force variant, ``force`` are read)
    and returns the desired joint torques, N·m, shape (nq,) or (n_envs, nq). Its memory, per
    env, is its reach path, the touch stage's and the last commands (for the torque
    signature); an episode start (or the observed time going back) clears it.

    :param env: a polishing env (robot, task and torque limits are read from
        ``env.unwrapped``), or None with ``robot`` and ``task``.
    :param robot: the robot (when ``env`` is None).
    :param task: the task schedule (when ``env`` is None).
    :param torque_limits: τmax, N·m, shape (nq,); default the robot's.
    :param gains: the impedance gains; None is :attr:`default_gains` (tuned).
    :param reach: ``"minimum_jerk"`` (follow a minimum-jerk path from the pose measured at the
        episode's first observation to the task's target over the reach phase,
        :mod:`fbmpc_gym.agents.reach`) or ``"step"`` (the task's target from t = 0).
    :param touch: the touch stage's settings; None is :attr:`default_touch` (the task's
        schedule); ``TouchConfig()`` starts the contact phase at the measured touch.
    :param force_signal: whether the touch stage watches λ̂ (the observation's ``force``);
        None: when the env's state variant is ``"force"`` (False without an env).
    :param command_delay: the delay before a command acts, s (the torque signature's model);
        None reads the env's OCP delay, 0 without an env.
    """

    default_touch: ClassVar[TouchConfig] = TouchConfig(source="schedule")
    """The touch stage a controller gets when built without ``touch=``."""
    default_gains: ClassVar[ImpedanceGains] = ImpedanceGains()
    """The gains a controller gets when built without ``gains=``."""

    def __init__(
        self,
        env: Any = None,
        *,
        robot: Robot | None = None,
        task: PolishingTask | None = None,
        torque_limits: np.ndarray | None = None,
        gains: ImpedanceGains | None = None,
        reach: ReachProfile = "minimum_jerk",
        touch: TouchConfig | None = None,
        force_signal: bool | None = None,
        command_delay: float | None = None,
        control_dt: float | None = None,
    ) -> None:
        if env is not None:
            base = single_env(env)  # a TypeError naming what env must be
            self.n_envs = vector_env_size(env)
            robot, task, torque_limits = base.robot, base.task, base.torque_limits
            control_dt = base.dt if control_dt is None else control_dt
            if force_signal is None:
                force_signal = getattr(base, "state_variant", None) == "force"
            if command_delay is None:
                config = getattr(base, "actuation_config", None)
                command_delay = float(getattr(config, "ocp_delay", 0.0) or 0.0)
        if robot is None or task is None:
            raise ValueError("pass an env, or both robot and task")
        if reach not in REACH_PROFILES:
            raise ValueError(f"reach must be one of {REACH_PROFILES}, got {reach!r}")
        self.reach = reach
        """``"minimum_jerk"`` or ``"step"``: the reach reference :meth:`predict` follows."""
        self.robot = robot
        self.task = task
        self.gains = gains if gains is not None else self.default_gains
        if not isinstance(self.gains, ImpedanceGains):
            raise TypeError(f"gains must be an ImpedanceGains, got {type(self.gains).__name__}")
        self.model = robot.pinocchio_model()
        self.data = self.model.createData()
        self.frame_id = self.model.getFrameId("contact")
        self.nq = self.model.nq
        self.q_posture = np.asarray(robot.q0, dtype=float)[: self.nq]
        scale = torque_scale(robot)
        self.posture_gain = self.gains.posture_stiffness * scale
        """Kq per joint, N·m/rad: ``gains.posture_stiffness`` times the torque scale."""
        # The gains were tuned on the iiwa, whose joints have 0.5 N·m·s/rad of viscous damping;
        # an arm with less (the UR arms and the Panda have about none) gets the difference, so
        # that the loop keeps the damping it was tuned with (docs/robots.md, "Per-joint
        # numbers on any arm"). A
        # physical damping, so not scaled by the torque scale.
        damping = np.asarray(self.model.damping, dtype=float)
        self.joint_damping = self.gains.joint_damping * scale + np.maximum(
            reference_damping(robot) - damping, 0.0)
        """D_joint per joint, N·m·s/rad: ``gains.joint_damping`` times the torque scale, plus
        what the arm's own joint damping lacks of its reference joint's on the iiwa
        (:func:`fbmpc_gym.robots.reference_damping`; 0 on the iiwa)."""
        self.torque_limits = (
            robot.torque_limits if torque_limits is None else np.asarray(torque_limits, float)
        )
        g = self.gains
        # constants of torque(), built once
        self._stiffness = {
            True: np.array([g.stiffness_xy, g.stiffness_xy, 0.0]),
            False: np.array([g.stiffness_xy, g.stiffness_xy, g.stiffness_z_free]),
        }
        self._damping = np.array([g.damping_xy, g.damping_xy, g.damping_z])
        self._wrench = np.zeros(6)
        self.control_dt = 0.002 if control_dt is None else float(control_dt)
        """The control period, s (the torque signature's model step)."""
        self.command_delay = 0.0 if command_delay is None else float(command_delay)
        """Delay before a sent command acts, s."""
        self.force_signal = bool(force_signal)
        self.touch = TouchStage(self.default_touch if touch is None else touch, task,
                                self.control_dt, "force" if self.force_signal else "torque")
        """The touch stage (its settings: ``touch.config``)."""
        if self.force_signal:
            self.observation_keys = ("q", "dq", "force", "time")
        self._touches: dict[int, TouchState] = {}
        self._history: dict[int, tuple[float, np.ndarray, np.ndarray, list]] = {}
        """Per env: (time s, q, dq of the last observation, [(time, command)] sent lately)."""
        self._reach_paths: dict[int, ReachReference] = {}
        """Per env: the reach path started at the episode's first observation."""
        self._init = dict(robot=robot, task=task, torque_limits=self.torque_limits.copy(),
                          gains=self.gains, reach=self.reach, touch=self.touch.config,
                          force_signal=self.force_signal, command_delay=self.command_delay,
                          control_dt=self.control_dt)

    def __reduce__(self):
        memory = {"_touches": self._touches, "_history": self._history,
                  "_reach_paths": self._reach_paths}
        return (_rebuild_impedance, (dict(self._init), memory))

    def _forget(self, i: int | None) -> None:
        for memory in (self._touches, self._history, self._reach_paths):
            if i is None:
                memory.clear()
            else:
                memory.pop(i, None)

    def touch_time(self, env_index: int = 0) -> float | None:
        """The touch detected in env ``env_index``'s episode, s (None: not yet)."""
        state = self._touches.get(env_index)
        return None if state is None else state.touch_time

    def reach_path(self, env_index: int = 0) -> ReachReference | None:
        """The reach path env ``env_index``'s episode follows (None: the task's step, or no
        observation of the reach phase yet)."""
        return self._reach_paths.get(env_index)

    def _start_reach(self, i: int, q: np.ndarray, t: float) -> None:
        """Start env ``i``'s reach path at time ``t`` (s) from the contact-frame pose of joint
        positions ``q`` (rad); none with the step reach or after the reach phase."""
        if self.reach != "minimum_jerk":
            return
        path = measured_reach(self.model, self.data, self.frame_id, q, t, self.task,
                              ROTATION_REFERENCE)
        if path is not None:
            self._reach_paths[i] = path

    def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        q, dq = obs["q"][i], obs["dq"][i]
        t = float(obs["time"][i][0])
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            return np.zeros(self.nq)
        history = self._history.get(i)
        if history is not None and t < history[0]:
            self._forget(i)  # time went back: a new episode
            history = None
        if history is None:
            self._start_reach(i, q, t)
        reach = self._reach_paths.get(i)
        if self.touch.scheduled:
            self._history[i] = (t, q.copy(), dq.copy(), [])  # its time tells a new episode
            return self.torque(q, dq, t, reach=reach)
        state = self._touches.setdefault(i, TouchState())
        if history is not None and t == history[0]:
            # the same instant again: no new sample
            return self.torque(q, dq, t, touch=state, reach=reach)
        if state.touch_time is None:
            value = None
            if self.force_signal:
                value = float(obs["force"][i][2])
            elif history is not None and abs(t - history[0] - self.control_dt) <= 1e-9:
                value = self._signature(t, q, dq, history)
            self.touch.update(state, t, value)
        tau = self.torque(q, dq, t, touch=state, reach=reach)
        sent = [] if history is None else history[3]
        if state.touch_time is None:
            sent.append((t, tau.copy()))
            del sent[:-8]
        self._history[i] = (t, q.copy(), dq.copy(), sent)
        return tau

    def _signature(self, t: float, q: np.ndarray, dq: np.ndarray, history) -> float | None:
        """The torque signature λ̃ (N) over [t − dt, t): the normal force that explains the
        measured velocity change beyond what the free-space model predicts from the command
        that acted (:mod:`fbmpc_gym.agents.touch`); None before a command has acted."""
        t_previous, q_previous, dq_previous, sent = history
        acted = commands_acted([sent_time for sent_time, _ in sent], t, self.control_dt,
                               self.command_delay)
        if not acted:
            return None
        torque = sent[acted - 1][1]
        model, data = self.model, self.data
        damping = np.asarray(model.damping, dtype=float)
        ddq = pin.aba(model, data, q_previous, dq_previous, torque - damping * dq_previous)
        dq_model = dq_previous + self.control_dt * ddq
        pin.computeJointJacobians(model, data, q_previous)
        pin.framesForwardKinematics(model, data, q_previous)
        jz = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)[2]
        minv = pin.computeMinverse(model, data, q_previous)
        minv = np.triu(minv) + np.triu(minv, 1).T
        return float(jz @ (dq - dq_model) / (self.control_dt * (jz @ minv @ jz)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity compensation g(q), N·m, shape (nq,), at joint positions ``q`` (rad)."""
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, float)).copy()

    def torque(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        t: float,
        position_offset: np.ndarray | None = None,
        force_offset: float = 0.0,
        touch: TouchState | None = None,
        reach: ReachReference | None = None,
    ) -> np.ndarray:
        """The commanded joint torque, N·m, shape (nq,), clipped to ±τmax.

        :param q: joint positions, rad, shape (nq,).
        :param dq: joint velocities, rad/s, shape (nq,).
        :param t: time since reset, s (selects the references and the contact phase).
        :param position_offset: Δp added to the position target p̄(t), m, world, shape (3,)
            (its z component only acts before contact, where z is stiff); None = 0.
        :param force_offset: Δλ added to the force feed-forward λ̄(t) from the contact phase
            on, N (positive pushes harder).
        :param touch: the env's touch memory (:attr:`touch`): the contact phase from its
            touch, the guarded approach before it; None: the task's schedule.
        :param reach: a reach path: before its ``end_time`` the position and orientation
            targets and their rates are its pose and velocity at ``t``; None: the task's step
            (the position reference and the tool pointing down from t = 0).
        """
        model, data, g = self.model, self.data, self.gains
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        jacobian = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        placement = data.oMf[self.frame_id]
        twist = jacobian @ dq
        if touch is None:
            in_contact = bool(self.task.in_contact_phase(t))
        else:
            in_contact = bool(self.touch.in_contact(touch, t))
        stiffness = self._stiffness[in_contact]
        damping = self._damping
        on_path = reach is not None and t < reach.end_time
        if on_path:
            target, rotation_target = reach.at(t)
            velocity_target, angular_velocity_target = reach.velocity(t)
        else:
            target, rotation_target = self.task.position_reference(t), ROTATION_REFERENCE
            velocity_target = self.task.velocity_reference(t)
        if touch is not None and not in_contact:
            target = target - np.array([0.0, 0.0, float(self.touch.descent(t))])
        if position_offset is not None:
            target = target + np.asarray(position_offset, dtype=float)
        position_error = target - placement.translation
        velocity_error = velocity_target - twist[:3]
        force = stiffness * position_error + damping * velocity_error
        if in_contact:
            reference = self.task.force_reference(t)
            if touch is not None and touch.touch_time is not None:
                reference = float(self.touch.force_reference(touch.touch_time, t, reference))
            force[2] -= reference + float(force_offset)
        rotation = placement.rotation
        error = rotation_target.T @ rotation - rotation.T @ rotation_target
        rotation_error = rotation @ (0.5 * np.array([error[2, 1], error[0, 2], error[1, 0]]))
        angular_velocity = twist[3:]
        if on_path:
            angular_velocity = angular_velocity - angular_velocity_target
        moment = -g.rotational_stiffness * rotation_error - g.rotational_damping * angular_velocity
        wrench = self._wrench
        wrench[:3] = force
        wrench[3:] = moment
        tau = (
            pin.computeGeneralizedGravity(model, data, q)
            + jacobian.T @ wrench
            + self.posture_gain * (self.q_posture - q)
            - self.joint_damping * dq
        )
        return np.clip(tau, -self.torque_limits, self.torque_limits)


def _rebuild_impedance(init: dict, memory: dict) -> ImpedanceController:
    """Unpickle an impedance controller: build it from its configuration, restore its memory."""
    controller = ImpedanceController(**init)
    for name, value in memory.items():
        setattr(controller, name, value)
    return controller


class JointPDPolicy:
    """Gravity compensation plus a joint PD around the first observed configuration: the study's
    ``hold`` controller.

    ``τ = g(q) + kp (q₀ − q) − kd dq`` (N·m), g from the Pinocchio model of
    ``env.unwrapped.robot``. It never touches the table: a cheap, deterministic reference for
    the harness (a smoke test of a study).

    :param env: the real polishing env.
    :param kp: joint stiffness, N·m/rad.
    :param kd: joint damping, N·m·s/rad.
    """

    observation_keys: tuple[str, ...] = ("q", "dq")
    """The observation entries it reads."""

    def __init__(self, env: Any, kp: float = 50.0, kd: float = 5.0) -> None:
        import pinocchio as pin  # noqa: PLC0415 - only the real env needs it

        self._pin = pin
        self.model = env.unwrapped.robot.pinocchio_model()
        self.data = self.model.createData()
        self.kp, self.kd = float(kp), float(kd)
        self._q0: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the held configuration."""
        self._q0 = None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Joint torques, shape (nq,), N·m."""
        q = np.asarray(observation["q"], float)
        dq = np.asarray(observation["dq"], float)
        if self._q0 is None or (episode_start is not None and np.any(episode_start)):
            self._q0 = q.copy()
        g = self._pin.computeGeneralizedGravity(self.model, self.data, q)
        return g + self.kp * (self._q0 - q) - self.kd * dq, state
