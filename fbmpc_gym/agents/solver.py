r"""Gauss-Newton SQP over multiple shooting with a Riccati recursion, one compiled C call per iteration.

The solver of :class:`~fbmpc_gym.agents.ocp.OptimalControlProblem` (paper Section III-A, Eq. 2)::

    min  sum_{k<N} 1/2 ||r_k(x_k, u_k, p_k)||^2 + 1/2 ||r_N(x_N, p_N)||^2
    s.t. x_0 = x_hat,  x_{k+1} = f(x_k, u_k, p_k)

**One SQP iteration** is a single CasADi function compiled to C, built phase by phase in
:mod:`fbmpc_gym.agents.sqp_iteration` (the phases of Crocoddyl's DDP solver, each with its
equations there):

1. *linearise* every node at the iterate (x, u): Jacobians Rx, Ru, Fx, Fu, gaps
   fbar_k = f(x_k, u_k, p_k) - x_{k+1}, Gauss-Newton Hessian J^T J and gradient J^T r;
2. *backward pass*: the Riccati recursion of the regularised QP
   ``min 1/2 d^T (H + mu I) d + g^T d  s.t.  dx_{k+1} = Fx dx_k + Fu du_k + fbar_k, dx_0 = 0``
   (x_0 is set to x_hat before the first iteration, so the initial constraint holds
   throughout); Quu is factorised by Cholesky, and a non-positive-definite Quu gives NaN, which
   the loop answers by raising mu;
3. *forward pass* of the linear step, du_k = k_k + K_k dx_k, dx_{k+1} = Fx dx_k + Fu du_k +
   fbar_k (a full step closes the linearised gaps), and the multipliers
   lambda_k = Vx_k + Vxx_k dx_k;
4. the *stopping test*'s KKT residual (below) of the current iterate;
5. *trial steps*: the cost and gaps at (x, u) + alpha (dx, du) for the step lengths of
   ``SQPOptions.line_search_step_lengths``; the first one passing the line-search test (below)
   is taken (none: the old iterate is returned). The step lengths after the first are a
   conditional branch, evaluated only when the first is rejected.

**The loop around the iterations** (the stopping test, the regularisation update and the
filter's bookkeeping) is ``sqp_driver.c``, compiled into the same library: a solve is one call
from Python. The iteration's ``info`` output and the loop's options and results are laid out
once, in :data:`~fbmpc_gym.agents.sqp_iteration.INFO_FIELDS` and this module's
``_DRIVER_*_FIELDS``; the C file gets them as generated ``#define``s. A C compiler is required
(gcc by default, ``SQPOptions.compiler``), as for CasADi's code generation.

**KKT residual** (the stopping test ``kkt <= SQPOptions.kkt_tolerance``)::

    kkt = max( ||grad_x L||_inf over x_1..x_N,  ||grad_u L||_inf over u_0..u_{N-1},  ||fbar||_inf )
    L = sum_k l_k + l_N + sum_k lambda_{k+1}^T (f(x_k, u_k, p_k) - x_{k+1})
    grad_{x_k} L = lx_k + Fx_k^T lambda_{k+1} - lambda_k,  grad_{x_N} L = lx_N - lambda_N,
    grad_{u_k} L = lu_k + Fu_k^T lambda_{k+1}

evaluated at the current iterate with the multipliers lambda_k = Vx_k + Vxx_k dx_k of the
backward pass (the QP subproblem's multipliers, as in mim_solvers' SQP). x_0 is fixed, so its
stationarity (absorbed by the initial-state multiplier lambda_0) is not counted.

**Line search**: backtracking over a fixed set of step lengths; the first trial point
(x, u) + alpha (dx, du) passing the acceptance test is taken. Two tests
(``SQPOptions.line_search``):

* ``"merit"``: the Armijo condition on the l1 merit function
  ``phi(x, u) = cost + c * sum_k ||fbar_k||_1``:
  ``phi(alpha) <= phi(0) + eta * alpha * min(Dphi, 0) + 1e-12 (1 + |phi(0)|)``, where
  ``Dphi = g^T d - c ||fbar||_1`` is the directional derivative along the step. The penalty is
  ``c = max(c_previous, merit_penalty_factor * ||lambda_1..N||_inf, merit_penalty_min)``,
  non-decreasing within a solve (c > ||lambda||_inf makes the step a descent direction of phi).
* ``"filter"`` (default): the merit test above, **or** a filter test on the pair
  (theta, cost), theta = sum_k ||fbar_k||_1 the gaps' l1 norm. A trial passes the filter test
  if it is inside the bounds ``theta <= theta_max = 1e4 max(1, theta_first)`` and
  ``cost <= cost_first`` (of the solve's first iterate), is not dominated by a filter entry
  (entry (theta_e, cost_e) dominates when ``theta >= theta_e and cost >= cost_e``), and either
  satisfies the Armijo condition on the cost, ``cost(alpha) <= cost(0) + eta alpha g^T d`` with
  ``g^T d < 0`` (accepted_by "cost"), or reduces the gaps, ``theta(alpha) <= (1 - gamma) theta(0)``
  (accepted_by "gap"). Every iterate the solve leaves enters the filter as
  ``((1 - gamma) theta, cost - gamma theta)``, gamma = 1e-5 (entries it dominates are removed;
  at most ``SQPOptions.filter_size`` entries, the oldest dropped first); the filter starts
  empty at every solve.

  Why: the multiple-shooting step closes the *linearised* gaps; on the robot OCPs a full
  Gauss-Newton step from a cold start reopens gaps of second order while it lowers the cost,
  the merit's penalty on them rejects it, and every rejection costs an iteration and raises
  mu (measured in ``docs/solver.md``). The filter cannot cycle (the iterates left are
  dominated), and the bounds keep cost and gaps within those of the start (a step trading a
  large cost increase for closed gaps is rejected).

**Levenberg-Marquardt**: mu I is added to Lxx and Luu (a proximal term on the whole step).
mu is divided by ``regularization_factor`` after an accepted step (down to the minimum) and
multiplied by it after a rejected step or a failed factorisation; past the maximum the solve
fails. mu starts at ``regularization_initial`` at every solve.

Symbols (dimensions; units are those of the model's state, control and residual):

===========  ================  ==========================================================
symbol       dimension         meaning
===========  ================  ==========================================================
N            --                horizon (running nodes); nodes k = 0..N
x, dx        nx                state, state step
u, du        nu                control, control step
p            n_params          node parameters
r, r_N       nr, nr_N          running / terminal residual
f            nx                discrete dynamics f(x_k, u_k, p_k)
fbar         nx                gap f(x_k, u_k, p_k) - x_{k+1}
Fx, Fu       nx x nx, nx x nu  dynamics Jacobians
Rx, Ru       nr x nx, nr x nu  residual Jacobians
lx, lu       nx, nu            cost gradients Rx^T r, Ru^T r
Lxx,Lxu,Luu  nx x nx, ...      Gauss-Newton Hessian blocks Rx^T Rx, Rx^T Ru, Ru^T Ru
mu           --                Levenberg-Marquardt regularisation
Vxx, Vx      nx x nx, nx       value-function Hessian and gradient (at dx = 0)
Qx, Qu       nx, nu            Q-function gradient
Qxx,Qxu,Quu  nx x nx, ...      Q-function Hessian blocks (Quu includes mu I)
k, K         nu, nu x nx       feed-forward step and feedback gain: du = k + K dx
lambda       nx                multiplier of the dynamics constraint entering node k
c            --                l1 merit penalty
theta        --                gaps' l1 norm sum_k ||fbar_k||_1 (the filter's infeasibility)
alpha        --                step length
===========  ================  ==========================================================
"""

from __future__ import annotations

import ctypes
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import casadi as ca
import numpy as np

from fbmpc_gym.agents import codegen
from fbmpc_gym.agents.ocp import OptimalControlProblem
from fbmpc_gym.agents.sqp_iteration import (
    ACCEPT_TESTS,
    FILTER_MARGIN,
    INFO_FIELDS,
    build_iteration,
    build_state_guess,
    linearization_functions,
)

__all__ = ["GaussNewtonSQP", "SQPOptions", "SolverStats", "all_finite", "driver_source", "linearization_functions"]

_OPT_FLAGS = ("-O0", "-O1", "-O2", "-O3", "-Os", "-Ofast")

# The compiled solve loop (sqp_driver.c): the layouts of its options, results and per-iteration
# trace, its status and failure codes. driver_source() turns them into the C file's #defines.
_DRIVER_SOURCE = Path(__file__).with_name("sqp_driver.c")
_DRIVER_OPTION_FIELDS = (
    "max_iterations", "kkt_tolerance", "regularization_initial", "regularization_min", "regularization_max",
    "regularization_factor", "merit_penalty_min", "use_filter", "filter_size", "filter_margin",
)
_DRIVER_RESULT_FIELDS = (
    "status", "failure", "iterations", "kkt", "stationarity", "cost", "gap_norm", "regularization",
    "step_length", "buffer",
)
_TRACE_EXTRA_FIELDS = ("regularization_used", "step_taken", "kkt_checked", "stationarity_checked")
"""A trace row is the iteration's info, then: the mu it used, the step length the loop took (0:
none, or converged), the KKT residual and stationarity the stopping test saw (NaN if the
iterate's finite check failed)."""
_TRACE_FIELDS = INFO_FIELDS + _TRACE_EXTRA_FIELDS
_STATUS = ("max_iterations", "converged", "failed")
_FAILURES = {
    "none": "",
    "non_finite_iterate": "non-finite cost or dynamics at the current iterate (check x0, params, guesses)",
    "non_finite_step": "non-finite step (singular or non-finite derivatives)",
    "no_acceptable_step": "line search found no acceptable step",
}
_FAILURE_MESSAGES = tuple(_FAILURES.values())
_FAILURES_AT_MAX_MU = frozenset(list(_FAILURES).index(name) for name in ("non_finite_step", "no_acceptable_step"))
_INFO = {name: i for i, name in enumerate(INFO_FIELDS)}
_RESULT = {name: i for i, name in enumerate(_DRIVER_RESULT_FIELDS)}


def driver_source() -> str:
    """The C source of the solve loop: ``sqp_driver.c`` after the ``#define`` lines of every layout
    and code it uses, generated from this module's field tuples and
    :data:`~fbmpc_gym.agents.sqp_iteration.INFO_FIELDS` (one definition of each)."""
    lines = ["/* generated by fbmpc_gym.agents.solver.driver_source() */"]

    def block(prefix: str, names) -> None:
        lines.extend(f"#define FB_{prefix}_{name.upper()} {i}" for i, name in enumerate(names))

    block("INFO", INFO_FIELDS)
    block("OPT", _DRIVER_OPTION_FIELDS)
    block("RES", _DRIVER_RESULT_FIELDS)
    block("TRACE", _TRACE_FIELDS)
    block("STATUS", _STATUS)
    block("FAILURE", _FAILURES)
    lines += [f"#define FB_N_INFO {len(INFO_FIELDS)}", f"#define FB_N_TRACE {len(_TRACE_FIELDS)}", ""]
    return "\n".join(lines) + _DRIVER_SOURCE.read_text()


@dataclass(frozen=True)
class SQPOptions:
    """Options of :class:`GaussNewtonSQP`. Every field is validated at construction."""

    max_iterations: int = 8
    """Maximum SQP iterations (linearisations) per solve. Legal: int in [1, 100000]."""
    kkt_tolerance: float = 1e-4
    """Stop when the KKT residual (module docstring) is <= this. Legal: float > 0."""
    regularization_initial: float = 1e-9
    """Levenberg-Marquardt mu at the start of every solve. Legal: min <= value <= max."""
    regularization_min: float = 1e-9
    """Lower bound of mu. Legal: float > 0."""
    regularization_max: float = 1e9
    """Upper bound of mu; a rejected step beyond it fails the solve. Legal: float > min."""
    regularization_factor: float = 10.0
    """mu is multiplied by this after a rejected step, divided after an accepted one. Legal: > 1."""
    line_search_step_lengths: tuple[float, ...] = (1.0, 0.5, 0.25, 0.125)
    """Trial step lengths, tried in order inside the compiled iteration (the first one
    always, the others in one branch taken only if the first is rejected).
    Legal: non-empty, strictly decreasing, each in (0, 1]."""
    armijo_coefficient: float = 1e-4
    """eta of the Armijo sufficient-decrease tests (on the l1 merit, and on the cost in the
    filter test). Legal: 0 < value < 0.5."""
    merit_penalty_factor: float = 1.1
    """The l1-merit penalty c is at least this times ||lambda||_inf. Legal: float >= 1."""
    merit_penalty_min: float = 1e-6
    """Lower bound of the merit penalty c. Legal: float >= 0."""
    line_search: Literal["filter", "merit"] = "filter"
    """Acceptance test of a trial step (module docstring, *Line search*): "merit": Armijo on
    the l1 merit only; "filter": that, or Armijo on the cost with the gaps bounded and the
    trial not dominated by the filter of the iterates the solve has left."""
    filter_size: int = 8
    """Capacity of the filter (the oldest entry is dropped when it is full); it sizes an input
    of the compiled iteration. Legal: int in [1, 64]."""
    state_guess: Literal["given", "predict_last", "rollout"] = "given"
    """What the solve does with the state guess before the first iteration (row 0 is x0 in
    every case): "given": nothing; "predict_last": the last state becomes f(x_{N-1}, u_{N-1},
    p_{N-1}) (an MPC's shifted warm start repeats it, so the new last node's state disagrees
    with its control); "rollout": every state becomes the rollout of the control guess from
    x0 (no gaps). Their convergence on closed-loop solves: ``docs/solver.md``.
    Legal: "given", "predict_last", "rollout"."""
    optimization_flag: str = "-O2"
    """Compiler optimisation flag (the flags' speed-ups: ``docs/solver.md``).
    Legal: "-O0", "-O1", "-O2", "-O3", "-Os", "-Ofast"."""
    native_cpu: bool = True
    """Compile for this machine's CPU (``-march=native``: fused multiply-add and vector units).
    The library is cached per CPU (:func:`fbmpc_gym.agents.codegen.cpu_identity`), and built
    without the flag by a compiler that rejects it. Legal: bool."""
    compiler: str = "gcc"
    """C compiler executable (gcc-compatible command line); the solver is compiled C, so it must
    exist. Legal: non-empty string."""
    cache_dir: str | None = None
    """Directory of compiled libraries; None -> platformdirs user cache dir / "fbmpc_gym"."""

    def __post_init__(self) -> None:
        def fail(field: str, legal: str) -> None:
            raise ValueError(f"SQPOptions.{field} must be {legal}, got {getattr(self, field)!r}")

        def is_int(v: object) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        def is_real(v: object) -> bool:
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)

        if not is_int(self.max_iterations) or not 1 <= self.max_iterations <= 100_000:
            fail("max_iterations", "an int in [1, 100000]")
        if not is_real(self.kkt_tolerance) or self.kkt_tolerance <= 0:
            fail("kkt_tolerance", "a finite float > 0")
        if not is_real(self.regularization_min) or self.regularization_min <= 0:
            fail("regularization_min", "a finite float > 0")
        if not is_real(self.regularization_max) or self.regularization_max <= self.regularization_min:
            fail("regularization_max", f"a finite float > regularization_min ({self.regularization_min})")
        if not is_real(self.regularization_initial) or not (
            self.regularization_min <= self.regularization_initial <= self.regularization_max
        ):
            fail("regularization_initial", "a float in [regularization_min, regularization_max]")
        if not is_real(self.regularization_factor) or self.regularization_factor <= 1:
            fail("regularization_factor", "a finite float > 1")
        steps = self.line_search_step_lengths
        if (
            not isinstance(steps, tuple)
            or len(steps) == 0
            or not all(is_real(a) and 0 < a <= 1 for a in steps)
            or any(b >= a for a, b in zip(steps, steps[1:]))
        ):
            fail("line_search_step_lengths", "a non-empty, strictly decreasing tuple of floats in (0, 1]")
        if not is_real(self.armijo_coefficient) or not 0 < self.armijo_coefficient < 0.5:
            fail("armijo_coefficient", "a float in (0, 0.5)")
        if not is_real(self.merit_penalty_factor) or self.merit_penalty_factor < 1:
            fail("merit_penalty_factor", "a finite float >= 1")
        if not is_real(self.merit_penalty_min) or self.merit_penalty_min < 0:
            fail("merit_penalty_min", "a finite float >= 0")
        if self.line_search not in ("filter", "merit"):
            fail("line_search", 'one of "filter", "merit"')
        if not is_int(self.filter_size) or not 1 <= self.filter_size <= 64:
            fail("filter_size", "an int in [1, 64]")
        if self.optimization_flag not in _OPT_FLAGS:
            fail("optimization_flag", "one of " + ", ".join(f'"{f}"' for f in _OPT_FLAGS))
        if not isinstance(self.native_cpu, (bool, np.bool_)):
            fail("native_cpu", "a bool")
        if self.state_guess not in ("given", "predict_last", "rollout"):
            fail("state_guess", 'one of "given", "predict_last", "rollout"')
        if not isinstance(self.compiler, str) or not self.compiler:
            fail("compiler", "a non-empty string")
        if self.cache_dir is not None and not isinstance(self.cache_dir, str):
            fail("cache_dir", "None or a str path")
        # Python numbers: hashable, printable, and exactly the doubles the compiled loop reads
        for name in ("kkt_tolerance", "regularization_initial", "regularization_min", "regularization_max",
                     "regularization_factor", "armijo_coefficient", "merit_penalty_factor", "merit_penalty_min"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("max_iterations", "filter_size"):
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "line_search_step_lengths", tuple(float(a) for a in self.line_search_step_lengths))
        object.__setattr__(self, "native_cpu", bool(self.native_cpu))


@dataclass
class SolverStats:
    """Statistics of one :meth:`GaussNewtonSQP.solve`."""

    status: Literal["converged", "max_iterations", "failed"]
    """"converged": kkt <= tolerance; "max_iterations": the budget ran out (the iterate is
    still usable); "failed": see ``message`` (the solver kept the last good iterate)."""
    message: str
    """Reason of a failure; "" otherwise."""
    iterations: int
    """SQP iterations (compiled linearisation calls) run."""
    kkt: float
    """KKT residual at the last linearisation: of the returned iterate if converged, of the
    iterate before the final step otherwise (NaN if it could not be computed)."""
    stationarity: float
    """Max-norm of the Lagrangian gradient at the last linearisation."""
    gap_norm: float
    """Max-norm of the gaps f(x_k, u_k, p_k) - x_{k+1} of the returned iterate."""
    cost: float
    """Cost of the returned iterate."""
    solve_time_s: float
    """Wall time of :meth:`GaussNewtonSQP.solve`, in s."""
    regularization: float
    """Levenberg-Marquardt mu at the end of the solve."""
    step_length: float
    """Last accepted step length (0.0 if none)."""


def shift_trajectory(xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory shifted by one node, the last node repeated (the MPC warm start).

    :param xs: states, shape (N + 1, nx). :param us: controls, shape (N, nu).
    :return: new arrays of the same shapes.
    """
    return np.concatenate([xs[1:], xs[-1:]]), np.concatenate([us[1:], us[-1:]])


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of the float array ``values`` is finite (as ``np.isfinite(values).all()``,
    faster on the small arrays of a control step)."""
    return all(map(math.isfinite, values.ravel().tolist()))


def _check_array(value: object, name: str, shape: tuple[int, ...], finite: bool) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (finite if ``finite``), else a clear error."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == shape and (
        not finite or all_finite(value)
    ):
        return value  # the common case: no conversion
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a float array of shape {shape}, got {type(value).__name__}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if finite and not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got non-finite entries at {np.argwhere(~np.isfinite(arr)).tolist()[:5]}")
    return arr


class GaussNewtonSQP:
    """Gauss-Newton SQP for an :class:`~fbmpc_gym.agents.ocp.OptimalControlProblem`.

    Construction builds the iteration function and compiles it with the solve loop (or loads
    both from the disk cache, see :mod:`fbmpc_gym.agents.codegen`); :meth:`solve` is then one
    call of the compiled loop, at most ``options.max_iterations`` iterations, on preallocated
    buffers.

    :param problem: the OCP (model and horizon N).
    :param options: solver options.
    :param iteration: :func:`~fbmpc_gym.agents.sqp_iteration.build_iteration` of ``problem``
        and ``options``, when the caller has it already (agents share it); None builds it.
    :raises CompilationError: if the C compiler ``options.compiler`` is missing or fails (the
        message names the compiler and the fix).

    Attributes after construction: ``library`` (the
    :class:`~fbmpc_gym.agents.codegen.CompiledLibrary`), ``function`` (the compiled iteration,
    a ``casadi.external``), ``function_vm`` (the same iteration as a CasADi graph), ``stats``
    (the last :class:`SolverStats` or None).
    """

    def __init__(self, problem: OptimalControlProblem, options: SQPOptions = SQPOptions(), *,
                 iteration: ca.Function | None = None) -> None:
        if not isinstance(problem, OptimalControlProblem):
            raise TypeError(f"problem must be an OptimalControlProblem, got {type(problem).__name__}")
        if not isinstance(options, SQPOptions):
            raise TypeError(f"options must be an SQPOptions, got {type(options).__name__}")
        self.problem = problem
        self.options = options
        n, nx, nu, npar = problem.horizon, problem.nx, problem.nu, problem.n_params
        self._n, self._nx, self._nu, self._np = n, nx, nu, npar
        self.function_vm = build_iteration(problem, options) if iteration is None else iteration
        if shutil.which(options.compiler) is None:
            raise codegen.CompilationError(
                f"GaussNewtonSQP compiles its solver to C, but the compiler SQPOptions.compiler="
                f"{options.compiler!r} was not found: install gcc (Debian/Ubuntu: apt-get install gcc) "
                "or pass SQPOptions(compiler=...) naming a gcc-compatible compiler"
            )
        try:
            fn, library = codegen.compile_function(
                self.function_vm, name="fbmpc_sqp", cache_dir=options.cache_dir,
                optimization_flag=options.optimization_flag, compiler=options.compiler,
                native_cpu=options.native_cpu, extra_source=driver_source(),
            )
        except codegen.CompilationError as exc:
            raise codegen.CompilationError(
                f"compiling the SQP solver with SQPOptions.compiler={options.compiler!r} failed: {exc}"
            ) from exc
        self.library: codegen.CompiledLibrary = library
        self.function = fn
        # Preallocated buffers. Two iterate buffers (A, B) are used ping-pong: the call that
        # reads A writes the new iterate to B, so an accepted step is a swap, not a copy.
        self._x = [np.zeros((n + 1, nx)), np.zeros((n + 1, nx))]
        self._u = [np.zeros((n, nu)), np.zeros((n, nu))]
        self._p = np.zeros((n + 1, npar))
        self._mu = np.zeros(1)
        self._c = np.zeros(1)
        self._ls = np.zeros(2 + 2 * options.filter_size)  # [theta_max, cost_max, filter (2, m) column-major]
        self._dx = np.zeros((n + 1, nx))
        self._du = np.zeros((n, nu))
        self._lam = np.zeros((n + 1, nx))
        self._k0 = np.zeros((nx, nu))  # CasADi (nu, nx) column-major == numpy (nx, nu) C-order
        self._info = np.zeros(len(INFO_FIELDS))
        self._buffers: list = []  # keep the CasADi buffer objects alive
        self._cur = 0
        self._has_solution = False
        self.stats: SolverStats | None = None
        self._driver = self._load_driver(library)
        self._x_guess = np.zeros((n + 1, nx))
        self._guess_triggers: list[Callable[[], None]] = []
        if options.state_guess != "given":
            self._guess_triggers = self._bind_state_guess(build_state_guess(problem, options.state_guess))

    def _bind_state_guess(self, fn: ca.Function) -> list[Callable[[], None]]:
        """Compile the state-guess function like the iteration and bind it: trigger ``cur``
        reads X, U of buffer ``cur`` and P, writes ``_x_guess``."""
        opts = self.options
        fn, _ = codegen.compile_function(
            fn, name=fn.name(), cache_dir=opts.cache_dir, optimization_flag=opts.optimization_flag,
            compiler=opts.compiler, native_cpu=opts.native_cpu,
        )
        triggers = []
        for cur in (0, 1):
            buf, trigger = fn.buffer()
            for i, arr in enumerate((self._x[cur], self._u[cur], self._p)):
                buf.set_arg(i, memoryview(arr))
            buf.set_res(0, memoryview(self._x_guess))
            self._buffers.append(buf)
            triggers.append(trigger)
        return triggers

    def _load_driver(self, library: codegen.CompiledLibrary) -> Callable[[int, int], int]:
        """Bind the compiled solve loop of ``library`` to this solver's buffers.

        :return: ``driver(cur, traced) -> 0``: runs the iterations from buffer ``cur``; the
            outcome is in ``self._driver_result`` (layout ``_DRIVER_RESULT_FIELDS``) and, if
            ``traced``, one row per iteration in ``self._trace`` (layout ``_TRACE_FIELDS``).
        """
        lib = ctypes.CDLL(str(library.path))
        sz_arg, sz_res, sz_iw, sz_w = codegen.work_sizes(lib, library.symbol)
        # the pointer arrays of the two ping-pong buffers
        pointers = []
        for cur in (0, 1):
            arg = (ctypes.c_void_p * sz_arg)()
            res = (ctypes.c_void_p * sz_res)()
            for i, a in enumerate((self._x[cur], self._u[cur], self._p, self._mu, self._c, self._ls)):
                arg[i] = a.ctypes.data
            for j, a in enumerate((self._x[1 - cur], self._u[1 - cur], self._dx, self._du, self._lam, self._k0,
                                   self._info)):
                res[j] = a.ctypes.data
            pointers += [arg, res]
        self._work_int = np.zeros(sz_iw, dtype=np.int64)
        self._work_real = np.zeros(sz_w)
        opts = self.options
        values = {
            "max_iterations": opts.max_iterations, "kkt_tolerance": opts.kkt_tolerance,
            "regularization_initial": opts.regularization_initial, "regularization_min": opts.regularization_min,
            "regularization_max": opts.regularization_max, "regularization_factor": opts.regularization_factor,
            "merit_penalty_min": opts.merit_penalty_min, "use_filter": 1.0 if opts.line_search == "filter" else 0.0,
            "filter_size": opts.filter_size, "filter_margin": FILTER_MARGIN,
        }
        self._driver_options = np.array([values[name] for name in _DRIVER_OPTION_FIELDS], dtype=np.float64)
        self._driver_result = np.zeros(len(_DRIVER_RESULT_FIELDS))
        self._trace = np.zeros((0, len(_TRACE_FIELDS)))  # allocated by the first traced solve
        self._driver_pointers = pointers  # keep alive
        solve = getattr(lib, library.symbol + "_solve")
        solve.restype = ctypes.c_int
        fixed = [ctypes.c_void_p(ctypes.addressof(p)) for p in pointers] + [
            ctypes.c_void_p(a.ctypes.data) for a in (self._work_int, self._work_real, self._mu, self._c, self._ls,
                                                     self._info, self._driver_options, self._driver_result)
        ]
        untraced = fixed + [ctypes.c_void_p(0)]
        self._driver_lib = lib

        def driver(cur: int, traced: int) -> int:
            if not traced:
                return solve(*untraced, cur)
            if self._trace.shape[0] != opts.max_iterations:
                self._trace = np.zeros((opts.max_iterations, len(_TRACE_FIELDS)))
            return solve(*fixed, ctypes.c_void_p(self._trace.ctypes.data), cur)

        return driver

    # ------------------------------------------------------------------ public state
    @property
    def xs(self) -> np.ndarray:
        """Latest solution (or warm start) states, shape (N + 1, nx) (a copy)."""
        return self._x[self._cur].copy()

    @property
    def us(self) -> np.ndarray:
        """Latest solution controls, shape (N, nu) (a copy)."""
        return self._u[self._cur].copy()

    @property
    def feedback_gains(self) -> np.ndarray:
        """Riccati gain K_0 of the last linearisation, shape (nu, nx): du_0 = K_0 dx_0 (a copy)."""
        return self._k0.T.copy()

    @property
    def multipliers(self) -> np.ndarray:
        """QP multipliers lambda_k of the last linearisation, shape (N + 1, nx) (a copy)."""
        return self._lam.copy()

    def reset(self) -> None:
        """Forget the warm start: the next solve without guesses starts from x0 repeated, zero u."""
        self._has_solution = False

    def shifted_warm_start(self) -> tuple[np.ndarray, np.ndarray]:
        """The previous solution shifted by one node, last node repeated.

        :return: (xs, us) of shapes (N + 1, nx), (N, nu) (new arrays). Zeros if never solved.
        """
        return shift_trajectory(self._x[self._cur], self._u[self._cur])

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        x0: np.ndarray,
        params: np.ndarray,
        xs_init: np.ndarray | None = None,
        us_init: np.ndarray | None = None,
        *,
        callback: Callable[[dict[str, float]], None] | None = None,
    ) -> SolverStats:
        """Solve the OCP from the measured state ``x0``. Never raises for numerical failures.

        :param x0: measured state x_hat, shape (nx,); must be finite.
        :param params: node parameters, shape (N + 1, n_params) (row N: terminal node).
        :param xs_init: state guess, shape (N + 1, nx); row 0 is replaced by x0. None -> the
            previous solution shifted by one node (x0 repeated if there is none). Then
            ``options.state_guess`` may replace the last row or every row (a prediction from
            the control guess).
        :param us_init: control guess, shape (N, nu). None -> the previous solution shifted by
            one node (zeros if there is none).
        :param callback: diagnostics only: called once per iteration, after the solve (the
            compiled loop records them), with a dict of the iteration's scalars:
            ``iteration``, ``cost``, ``kkt``, ``stationarity``, ``gap_norm``, ``gap_l1`` of the
            linearised iterate, ``regularization`` used, ``merit_penalty``,
            ``dphi``, ``dcost`` (directional derivatives of the merit and the cost),
            ``step_length`` taken (0: none, or converged), ``accepted_by`` ("merit", "cost", "gap"
            or "none": the line-search test that accepted it), ``cost_new``, ``gap_norm_new`` (of
            the next iterate).
        :return: :class:`SolverStats` (also in ``self.stats``); the solution is ``xs``/``us``.
        :raises ValueError, TypeError: for wrong shapes or types, or a non-finite x0/guess.
        """
        t0 = time.perf_counter()
        n, nx, nu = self._n, self._nx, self._nu
        x0 = _check_array(x0, "x0", (nx,), True)
        params = _check_array(params, "params", (n + 1, self._np), False)
        if xs_init is not None:
            xs_init = _check_array(xs_init, "xs_init", (n + 1, nx), True)
        if us_init is not None:
            us_init = _check_array(us_init, "us_init", (n, nu), True)
        cur = self._cur
        if self._has_solution and (xs_init is None or us_init is None):
            # shift into the other buffer, then make it current
            xa, xb, ua, ub = self._x[cur], self._x[1 - cur], self._u[cur], self._u[1 - cur]
            xb[:-1] = xa[1:]
            xb[-1] = xa[-1]
            ub[:-1] = ua[1:]
            ub[-1] = ua[-1]
            cur = 1 - cur
        xs, us = self._x[cur], self._u[cur]
        if xs_init is not None:
            xs[:] = xs_init
        elif not self._has_solution:
            xs[:] = x0
        if us_init is not None:
            us[:] = us_init
        elif not self._has_solution:
            us[:] = 0.0
        xs[0] = x0
        self._p[:] = params
        if self._guess_triggers:
            self._guess_triggers[cur]()
            xs[:] = self._x_guess

        self._driver(cur, callback is not None)
        r = self._driver_result
        status = _STATUS[int(r[_RESULT["status"]])]
        failure = int(r[_RESULT["failure"]])
        message = _FAILURE_MESSAGES[failure]
        if failure in _FAILURES_AT_MAX_MU:
            message += f" at the maximum regularization {self.options.regularization_max:g}"
        cur = int(r[_RESULT["buffer"]])
        iterations = int(r[_RESULT["iterations"]])
        self._cur = cur
        if status == "failed" and not (np.isfinite(self._x[cur]).all() and np.isfinite(self._u[cur]).all()):
            # cannot happen with finite guesses; guard the finiteness promise anyway
            self._x[cur][:] = x0
            self._u[cur][:] = 0.0
        self._has_solution = True
        stats = SolverStats(
            status=status, message=message, iterations=iterations, kkt=float(r[_RESULT["kkt"]]),
            stationarity=float(r[_RESULT["stationarity"]]), gap_norm=float(r[_RESULT["gap_norm"]]),
            cost=float(r[_RESULT["cost"]]), solve_time_s=time.perf_counter() - t0,
            regularization=float(r[_RESULT["regularization"]]), step_length=float(r[_RESULT["step_length"]]),
        )
        self.stats = stats
        if callback is not None:
            for k in range(iterations):
                callback(_trace_row(k + 1, self._trace[k]))
        return stats

    # ------------------------------------------------------------------ diagnostics
    def evaluate_iteration(
        self, xs: np.ndarray, us: np.ndarray, params: np.ndarray, regularization: float, merit_penalty: float = 0.0,
        filter_entries: list[tuple[float, float]] | None = None, theta_max: float = 0.0, cost_max: float = 0.0,
    ) -> dict[str, np.ndarray | float]:
        """Run one call of the compiled iteration outside the solve loop (slow path, for
        diagnostics and tests).

        :param filter_entries: (theta, cost) filter entries, margins already applied (at most
            ``options.filter_size``); None: an empty filter, as at the first iteration of a solve.
        :param theta_max, cost_max: bounds of the filter's steps; theta_max <= 0: both from this
            iterate, as at the first iteration of a solve.
        :return: dict with ``xs_new``, ``us_new``, ``dxs`` (N+1, nx), ``dus`` (N, nu),
            ``multipliers`` (N+1, nx), ``K0`` (nu, nx) and the scalars ``kkt``, ``stationarity``,
            ``gap_norm``, ``cost``, ``merit_penalty``, ``dphi``, ``step_length``, ``cost_new``,
            ``gap_norm_new``, ``multiplier_norm``, ``merit``, ``gap_l1``, ``dcost``,
            ``accepted_by`` (0 none, 1 merit, 2 cost, 3 gap), ``theta_max``, ``cost_max``.
        """
        n, nx, nu = self._n, self._nx, self._nu
        xs = _check_array(xs, "xs", (n + 1, nx), False)
        us = _check_array(us, "us", (n, nu), False)
        params = _check_array(params, "params", (n + 1, self._np), False)
        entries = list(filter_entries or [])
        if len(entries) > self.options.filter_size:
            raise ValueError(f"filter_entries holds at most {self.options.filter_size} entries, got {len(entries)}")
        ls = np.full(2 + 2 * self.options.filter_size, math.inf)
        ls[0], ls[1] = theta_max, cost_max
        for j, (t, c) in enumerate(entries):
            ls[2 + 2 * j], ls[3 + 2 * j] = t, c
        out = self.function(xs.T, us.T, params.T, regularization, merit_penalty, ls)
        info = np.asarray(out[6]).ravel()
        result: dict[str, np.ndarray | float] = {name: float(info[i]) for i, name in enumerate(INFO_FIELDS)}
        result.update(
            xs_new=np.asarray(out[0]).T, us_new=np.asarray(out[1]).T, dxs=np.asarray(out[2]).T,
            dus=np.asarray(out[3]).T, multipliers=np.asarray(out[4]).T, K0=np.asarray(out[5]),
        )
        return result


def _trace_row(iteration: int, row: np.ndarray) -> dict[str, float | int | str]:
    """The callback's dict of one iteration from its trace row (``_TRACE_FIELDS``)."""
    info = {name: float(row[i]) for i, name in enumerate(_TRACE_FIELDS)}
    taken = info["step_taken"]
    return {
        "iteration": iteration, "cost": info["cost"], "kkt": info["kkt_checked"],
        "stationarity": info["stationarity_checked"], "gap_norm": info["gap_norm"], "gap_l1": info["gap_l1"],
        "regularization": info["regularization_used"], "merit_penalty": info["merit_penalty"],
        "dphi": info["dphi"], "dcost": info["dcost"], "step_length": taken,
        "accepted_by": ACCEPT_TESTS[int(info["accepted_by"])] if taken > 0 else "none",
        "cost_new": info["cost_new"] if taken > 0 else info["cost"],
        "gap_norm_new": info["gap_norm_new"] if taken > 0 else info["gap_norm"],
    }
