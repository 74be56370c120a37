"""The MPC agents' pre-solve stage: one C call per control step from the measured state to the
solve's initial state, and one after the solve for the command it sends.

    measured x̂ → state estimate → disturbance observer d̂ → plan state → delay predictor → x₀
    command rule's torque → − d̂ → clip → recorded among the commands in flight → τd

The stage is one object shared by the three formulations (:class:`PresolveStage`); what differs
is the state layout (``torque_in_state``) and the compiled models it is given: the observer's
one-period residual and the delay predictor's sub-steps, both built from the formulation's own
dynamics by :mod:`fbmpc_gym.agents.mpc`. The equations are those of
:class:`~fbmpc_gym.agents.estimation.StateEstimator`,
:class:`~fbmpc_gym.agents.estimation.DisturbanceObserver` and the agents' delay predictor.

The arithmetic is the C extension ``fbmpc_gym.agents._presolve`` (``_presolve.c``), built when
the package is installed with no fused multiply-add, so that it rounds as numpy does; a numpy
oracle of the whole stage in the tests checks it bit for bit. Python keeps only the choices:
which memory is the previous estimate, which update interval's gains apply, and the models'
contact (the agent's touch stage, :mod:`fbmpc_gym.agents.touch`, or the task's schedule). Both per-step calls are the extension's Python functions (``step``, ``send``),
which take arrays and numbers as they are; the set-up goes through ctypes.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any, NamedTuple

import numpy as np

from fbmpc_gym._extensions import c_struct, load_extension, missing_message

__all__ = [
    "EXTENSION",
    "PresolveStage",
    "SentCommands",
    "presolve_functions",
]

EXTENSION = "fbmpc_gym.agents._presolve"
"""The extension module of the pre-solve stage (``_presolve.c``), built when the package is
installed."""
EXTENSION_MISSING = missing_message(EXTENSION, "fbmpc_gym/agents/_presolve.c",
                                    "the MPC agents' pre-solve stage")


class PresolveFunctions(NamedTuple):
    """The functions of ``_presolve.c`` and its struct mirror."""

    step: Any
    """The module function ``step(state address, t, measured, previous, dt, disturbance,
    contact_previous, contact_now) -> status`` (see :meth:`PresolveStage.run`)."""
    send: Any
    """The module function ``send(state address, t, torque, subtract_disturbance, record)``
    (see :meth:`PresolveStage.send`)."""
    sent_append: Any
    """``fbmpc_sent_append(times*, commands*, window*, capacity, rows, nq, t, command*)``."""
    presolve: Any
    """``fbmpc_presolve(state*) -> 0, NOT_FINITE or NEEDS_GRAVITY``."""
    predict: Any
    """``fbmpc_presolve_predict(state*) -> 0 or NEEDS_GRAVITY``."""
    state_struct: type
    """ctypes mirror of ``fbmpc_presolve_state``."""
    not_finite: int
    """Return code: the measurement is not finite."""
    needs_gravity: int
    """Return code: the predictor needs the gravity torque of the estimate."""


@functools.lru_cache(maxsize=None)
def presolve_functions() -> PresolveFunctions:
    """The functions of the extension module :data:`EXTENSION`, loaded once per process.

    :raises ImportError: if the extension is not built (the message says how to build it).
    """
    module, lib = load_extension(EXTENSION, EXTENSION_MISSING)
    pointer, integer = ctypes.c_void_p, ctypes.c_int64
    functions = {}
    for name in ("presolve", "presolve_predict"):
        fn = getattr(lib, "fbmpc_" + name)
        fn.argtypes, fn.restype = [pointer], integer
        functions[name] = fn
    sent_append = lib.fbmpc_sent_append
    sent_append.argtypes = [pointer] * 3 + [integer] * 3 + [ctypes.c_double, pointer]
    sent_append.restype = None
    codes = []
    for name in ("not_finite", "needs_gravity"):
        fn = getattr(lib, "fbmpc_presolve_code_" + name)
        fn.argtypes, fn.restype = [], integer
        codes.append(int(fn()))
    return PresolveFunctions(module.step, module.send, sent_append, functions["presolve"],
                             functions["presolve_predict"],
                             c_struct(lib, "fbmpc_presolve_layout"), *codes)


def _float_array(value: Any, name: str, size: int) -> np.ndarray:
    array = np.ascontiguousarray(value, dtype=np.float64)
    if array.size != size:
        raise ValueError(f"{name} must have {size} entries, got shape {array.shape}")
    return array


class SentCommands:
    """The last commands sent to one env, oldest first, as (time s, command N·m) pairs: at most
    ``capacity`` (an older one is dropped), in the arrays the pre-solve stage reads.

    ``len``, indexing (``sent[-1]`` is the newest pair; the command is a view), iteration,
    :meth:`append` and :meth:`pop` work as on a deque of pairs.

    The pairs in use are rows ``window[0]`` to ``window[0] + window[1]`` of the arrays:
    dropping the oldest moves the window on, and its rows move back to the front only when it
    reaches the arrays' end (once every ``spare`` appends), so an append copies one row. The
    C stage appends the agent's commands itself (:meth:`PresolveStage.send`).
    """

    __slots__ = ("times", "commands", "window", "capacity")

    def __init__(self, capacity: int, nq: int, spare: int = 64) -> None:
        self.capacity = capacity
        """Most pairs kept."""
        self.times = np.zeros(capacity + spare)
        """(capacity + spare,) send times, s; the window's rows in use."""
        self.commands = np.zeros((capacity + spare, nq))
        """(capacity + spare, nq) commands, N·m; the same rows."""
        self.window = np.zeros(2, dtype=np.int64)
        """(first row in use, rows in use)."""

    def __len__(self) -> int:
        return int(self.window[1])

    def __getitem__(self, k: int) -> tuple[float, np.ndarray]:
        start, count = self.window.tolist()
        if not -count <= k < count:
            raise IndexError("SentCommands index out of range")
        row = start + k % count
        return float(self.times[row]), self.commands[row]

    def __iter__(self):
        return (self[k] for k in range(len(self)))

    def append(self, entry: tuple[float, np.ndarray]) -> None:
        """Record ``(time s, command N·m)``, sent after every recorded one."""
        t, command = entry
        command = _float_array(command, "command", self.commands.shape[1])
        presolve_functions().sent_append(
            self.times.ctypes.data, self.commands.ctypes.data, self.window.ctypes.data,
            self.capacity, len(self.times), self.commands.shape[1], float(t), command.ctypes.data)

    def pop(self) -> tuple[float, np.ndarray]:
        """Forget the newest pair (a command replaced before it was sent), and return it."""
        entry = self[-1]
        self.window[1] -= 1
        return entry


class PresolveStage:
    """The pre-solve stage of one agent, bound to its buffers: :meth:`run` once per step before
    the solve, :meth:`send` once after it.

    :param estimator: the agent's :class:`~fbmpc_gym.agents.estimation.StateEstimator`.
    :param torque_in_state: whether state entries 2n..3n are the sensed torque τ̂.
    :param observer: the agent's :class:`~fbmpc_gym.agents.estimation.DisturbanceObserver`,
        or None.
    :param residual: the observer's compiled residual (a
        :class:`~fbmpc_gym.agents.codegen.BoundFunction` of (x_previous, torque, contact, dq,
        the previous d̂)),
        or None without an observer.
    :param predictor: the delay predictor's compiled model (a ``BoundFunction`` of (x, torques
        (nq, substeps), contact)), or None without delay compensation.
    :param substep_offsets: t_j − t of each predictor sub-step's middle, s, (substeps,).
    :param delay: the command delay δ the agent compensates, s.
    :param task: the agent's task (its contact phase, when :meth:`run` is not given the
        contact flags).
    :param torque_limits: the agent's torque limits, N·m, (nq,): the clip of :meth:`send`.
    """

    def __init__(self, estimator: Any, *, torque_in_state: bool, observer: Any, residual: Any,
                 predictor: Any, substep_offsets: np.ndarray, delay: float, task: Any,
                 torque_limits: np.ndarray) -> None:
        functions = presolve_functions()
        self._step, self._send = functions.step, functions.send
        self._presolve, self._predict = functions.presolve, functions.predict
        self.not_finite, self.needs_gravity = functions.not_finite, functions.needs_gravity
        nq, nx = estimator.nq, estimator.nx
        self.estimator = estimator
        self.task = task
        self.observer_on = observer is not None
        self.predictor_on = predictor is not None
        self.measured = np.zeros(nx)
        """(nx,) the measurement x̂ of the last :meth:`run`."""
        self._previous = np.zeros(nx)
        size = observer.state_size if observer is not None else nq
        self._disturbance_previous = np.zeros(size)
        self.estimate = np.zeros(nx)
        """(nx,) out: the state estimate."""
        self.plan_state = np.zeros(nx)
        """(nx,) out: the solve's initial state (estimate, + d̂ on τ̂, predicted over δ)."""
        self.observer_state = np.zeros(size)
        """(observer state size,) out: the observer's state, d̂ first (the agent keeps it per
        env and passes it back as the next step's ``disturbance``)."""
        self.disturbance = self.observer_state[:nq]
        """(nq,) out: d̂, N·m (zeros without an observer), a view of :attr:`observer_state`."""
        self.gravity = np.zeros(nq)
        """(nq,) the torque the predictor applies before the first command, N·m."""
        self.command = np.zeros(nq)
        """(nq,) out of :meth:`send`: the command to send, N·m."""
        self._torque_limits = _float_array(torque_limits, "torque_limits", nq).copy()
        self._offsets = np.ascontiguousarray(substep_offsets, dtype=np.float64)
        # the struct holds the models' buffer addresses: the stage keeps the models alive
        self.residual_model = residual
        """The observer's compiled residual (None without an observer)."""
        self.predictor_model = predictor
        """The delay predictor's compiled model (None without delay compensation)."""
        s = self.state = functions.state_struct()
        s.nq, s.nx, s.torque_in_state = nq, nx, int(torque_in_state)
        s.passthrough = int(estimator.passthrough)
        s.measured, s.previous = self.measured.ctypes.data, self._previous.ctypes.data
        s.estimate, s.plan_state = self.estimate.ctypes.data, self.plan_state.ctypes.data
        s.disturbance = self.observer_state.ctypes.data
        s.observer_size = size
        s.disturbance_previous = self._disturbance_previous.ctypes.data
        s.delay = float(delay)
        self._bound_gains: Any = None
        self._bound_sent: SentCommands | None = None
        s.sent_window = None
        s.torque_limits = self._torque_limits.ctypes.data
        s.command = self.command.ctypes.data
        s.observer_on = int(self.observer_on)
        if observer is not None:
            s.observer_period, s.observer_gain = observer.dt, observer.gain
            s.jump_on = int(observer.jump_on)
            s.jump_fast_gain, s.jump_slow_gain = observer.jump_fast_gain, observer.jump_slow_gain
            s.jump_gate, s.jump_hold, s.jump_gain = observer.jump_gate, observer.jump_hold, observer.jump_gain
            self._limit = np.ascontiguousarray(observer.limit, dtype=np.float64)
            s.observer_limit = self._limit.ctypes.data
            s.residual = residual.address
            s.residual_arg, s.residual_res = ctypes.addressof(residual.arg), ctypes.addressof(residual.res)
            s.residual_iw, s.residual_w = residual.iw.ctypes.data, residual.w.ctypes.data
            x, torque, contact, dq, disturbance = residual.inputs
            s.residual_x, s.residual_torque = x.ctypes.data, torque.ctypes.data
            s.residual_contact, s.residual_dq = contact.ctypes.data, dq.ctypes.data
            s.residual_disturbance = disturbance.ctypes.data
            s.residual_out = residual.output.ctypes.data
        s.predictor_on = int(self.predictor_on)
        if predictor is not None:
            x, torques, contact = predictor.inputs
            s.substeps = len(self._offsets)
            s.substep_offsets = self._offsets.ctypes.data
            s.predictor = predictor.address
            s.predictor_arg = ctypes.addressof(predictor.arg)
            s.predictor_res = ctypes.addressof(predictor.res)
            s.predictor_iw, s.predictor_w = predictor.iw.ctypes.data, predictor.w.ctypes.data
            s.predictor_x, s.predictor_torques = x.ctypes.data, torques.ctypes.data
            s.predictor_contact = contact.ctypes.data
            s.predictor_out = predictor.output.ctypes.data
        s.gravity = None
        self._gravity_address = self.gravity.ctypes.data
        self._address = ctypes.addressof(s)

    def run(self, t: float, measured: np.ndarray, previous: np.ndarray | None,
            dt: float | None, disturbance: np.ndarray | None, sent: SentCommands | None,
            gravity: Any, contact_previous: bool | None = None,
            contact_now: bool | None = None) -> int:
        """One step from the measurement ``measured`` (nx,) taken at ``t`` (s).

        :param previous: the previous estimate, or None (an episode's start).
        :param dt: s since ``previous`` (None with it).
        :param disturbance: the previous observer state (:attr:`observer_state`: d̂ N·m first),
            or None (an episode's start).
        :param sent: the commands sent so far (none: None).
        :param gravity: ``gravity(q) -> g(q)`` N·m, called when no command acts yet.
        :param contact_previous: whether the model's contact was on over [t − dt, t) (the
            observer's residual), None: the task's contact phase at t − dt.
        :param contact_now: whether it is on at ``t`` (the predictor), None: the task's contact
            phase at t.
        :return: 0 (outputs in :attr:`estimate`, :attr:`disturbance`, :attr:`plan_state`), or
            :attr:`not_finite` (the measurement has a NaN or inf; nothing computed).
        """
        s = self.state
        contact = 0.0
        if previous is not None:
            gains = self.estimator.gains(dt)
            if gains is not self._bound_gains:
                s.gain_a, s.gain_b = gains.A.ctypes.data, gains.B.ctypes.data
                self._bound_gains = gains
            if self.observer_on and disturbance is not None:
                if contact_previous is None:
                    contact_previous = self.task.in_contact_phase(t - dt)
                contact = 1.0 if contact_previous else 0.0
        if sent is not self._bound_sent:
            self._bind_sent(sent)
        now = 0.0
        if self.predictor_on:
            if contact_now is None:
                contact_now = self.task.in_contact_phase(t)
            now = 1.0 if contact_now else 0.0
        # one call: the inputs into the state, the estimate, d̂, the plan state, the prediction
        status = self._step(self._address, t, measured, previous, dt, disturbance,
                            contact, now)
        if status == self.needs_gravity:
            self.gravity[:] = gravity(self.estimate[: self.estimator.nq])
            s.gravity = self._gravity_address
            status = self._predict(self._address)
            s.gravity = None
        return status

    def send(self, t: float, torque: np.ndarray, subtract_disturbance: bool,
             sent: SentCommands | None) -> np.ndarray:
        """The command to send at ``t`` (s) from the command rule's ``torque`` ((nq,) N·m):
        ``torque`` − d̂ of the last :meth:`run` if ``subtract_disturbance`` (the plan's torque
        is what acts: command + d̂), clipped to the torque limits; appended to ``sent`` unless
        it is None.

        :return: the command, N·m, a new array.
        """
        if sent is not self._bound_sent:
            self._bind_sent(sent)
        self._send(self._address, t, torque, subtract_disturbance, sent is not None)
        return self.command.copy()

    def _bind_sent(self, sent: SentCommands | None) -> None:
        """Point the C state at the arrays of ``sent`` (None: no command in flight)."""
        s = self.state
        if sent is None:
            s.sent_window = None
        else:
            s.sent_times_base = sent.times.ctypes.data
            s.sent_commands_base = sent.commands.ctypes.data
            s.sent_window = sent.window.ctypes.data
            s.sent_capacity, s.sent_rows = sent.capacity, len(sent.times)
        self._bound_sent = sent
