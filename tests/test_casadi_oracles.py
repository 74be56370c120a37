"""The CasADi oracles of ``benchmarks/casadi_oracles.py``: FATROP and sqpmethod + HPIPM on our OCP.

Quick by construction (the default suite runs them): the NLP's derivatives and the solves are
checked on a two-link toy OCP (compiled in about a second), and on a short recorded sequence of
the classical robot MPC with the two Gauss-Newton oracles compiled at -O0 (their libraries are
cached, as our solver's are: the first run compiles them).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import types

import casadi as ca
import numpy as np
import pytest

from fbmpc_gym.agents.ocp import OptimalControlProblem
from fbmpc_gym.agents.solver import GaussNewtonSQP, SQPOptions, shift_trajectory
from fbmpc_gym.agents.toy_models import ToyArmModel

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))

import casadi_oracles as co  # noqa: E402
import mpc_solve  # noqa: E402
from recording import RecordedSolve  # noqa: E402

QUICK_BUILD = {"optimization_flag": "-O0", "native_cpu": False}
"""The oracles' libraries in these tests: -O0 compiles the robot's in seconds."""


def _toy_agent(horizon: int = 5):
    """A stand-in for an MPC agent over the two-link toy OCP: what the replay reads of one."""
    problem = OptimalControlProblem(ToyArmModel(n_joints=2), horizon)
    solver = GaussNewtonSQP(problem, SQPOptions(optimization_flag="-O0", native_cpu=False))
    return types.SimpleNamespace(problem=problem, solver=solver)


def _toy_sequence(agent, steps: int = 12) -> list[RecordedSolve]:
    """A closed loop of the toy OCP: each solve from the previous solution shifted, the first
    control applied through the model's dynamics, the tip target moving."""
    problem, solver = agent.problem, agent.solver
    n, nx, nu = problem.horizon, problem.nx, problem.nu
    dynamics = problem.stage_functions().dynamics
    x = np.array([0.3, -0.2, 0.0, 0.0])
    xs, us = np.tile(x, (n + 1, 1)), np.zeros((n, nu))
    solves = []
    for k in range(steps):
        params = np.tile([0.2 + 0.01 * k, 0.3, 3.0], (n + 1, 1))
        record = RecordedSolve(0.01 * k, x.copy(), params, xs.copy(), us.copy())
        stats = solver.solve(x, params, xs, us)
        record.stats, record.xs, record.us = stats, solver.xs, solver.us
        solves.append(record)
        x = np.asarray(dynamics(x, solver.us[0], params[0])).ravel()
        xs, us = shift_trajectory(solver.xs, solver.us)
    assert x.shape == (nx,)
    return solves


@pytest.fixture(scope="module")
def toy():
    agent = _toy_agent()
    return agent, _toy_sequence(agent)


def _reference_nlp(problem):
    """The NLP written out in plain SX and differentiated by CasADi: f, g, their derivatives,
    the exact Hessian of the Lagrangian and the Gauss-Newton one."""
    nlp = co.MultipleShootingNLP(problem)
    fns = problem.stage_functions()
    n, nx, nu, npar = problem.horizon, problem.nx, problem.nu, problem.n_params
    w, q = ca.SX.sym("w", nlp.n_w), ca.SX.sym("q", nlp.n_q)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", nlp.n_g)
    xs, us, offset = [q[:nx]], [w[:nu]], nu
    for _ in range(1, n):
        xs.append(w[offset:offset + nx])
        us.append(w[offset + nx:offset + nx + nu])
        offset += nx + nu
    xs.append(w[offset:offset + nx])
    ps = [q[nx + k * npar:nx + (k + 1) * npar] for k in range(n + 1)]
    residuals = [fns.running_residual(xs[k], us[k], ps[k]) for k in range(n)] + [fns.terminal_residual(xs[n], ps[n])]
    f = sum(0.5 * ca.dot(r, r) for r in residuals)
    g = ca.vertcat(*[xs[k + 1] - fns.dynamics(xs[k], us[k], ps[k]) for k in range(n)])
    lagrangian = lam_f * f + ca.dot(lam_g, g)
    jac_r = ca.jacobian(ca.vertcat(*residuals), w)
    reference = ca.Function("reference", [w, q, lam_f, lam_g], [
        f, g, ca.gradient(f, w), ca.jacobian(g, w), ca.gradient(lagrangian, w), ca.hessian(lagrangian, w)[0],
        lam_f * ca.mtimes(jac_r.T, jac_r), ca.gradient(lagrangian, q)])
    return nlp, reference


def test_nlp_derivatives_are_casadis_ad_of_the_nlp(toy):
    agent, solves = toy
    nlp, reference = _reference_nlp(agent.problem)
    rng = np.random.default_rng(3)
    r = solves[4]
    w = nlp.pack(r.xs, r.us) + 0.05 * rng.standard_normal(nlp.n_w)
    q = nlp.parameters(r.x0, r.params)
    lam = rng.standard_normal(nlp.n_g)
    f, g, grad_f, jac_g, grad_l, hess_exact, hess_gn, grad_l_q = (np.array(ca.DM(v)) for v in reference(w, q, 0.7, lam))
    close = dict(rtol=1e-10, atol=1e-12)
    for hessian, expected in (("exact", hess_exact), ("gauss_newton", hess_gn)):
        fatrop = {k: fn for k, fn in nlp.functions("fatrop", hessian).items()}
        np.testing.assert_allclose(np.array(fatrop["nlp_f"](w, q)), f, **close)
        np.testing.assert_allclose(np.array(fatrop["nlp_g"](w, q)), g, **close)
        np.testing.assert_allclose(np.array(fatrop["nlp_grad_f"](w, q)), grad_f, **close)
        g_j, jac = fatrop["nlp_jac_g"](w, q)
        np.testing.assert_allclose(np.array(g_j), g, **close)
        np.testing.assert_allclose(np.array(ca.DM(jac)), jac_g, **close)
        lag_grad, hess = fatrop["nlp_hess_l"](w, q, 0.7, lam)
        np.testing.assert_allclose(np.array(lag_grad), grad_l, **close)
        np.testing.assert_allclose(np.array(ca.DM(hess)), expected, **close)
        grad_out = fatrop["nlp_grad"](w, q, 0.7, lam)
        np.testing.assert_allclose(np.array(grad_out[3]), grad_l_q, **close)
        sqp = nlp.functions("sqpmethod", hessian)
        f_j, gf_j, g_j, jac = sqp["nlp_jac_fg"](w, q)
        np.testing.assert_allclose(np.array(f_j), f, **close)
        np.testing.assert_allclose(np.array(gf_j), grad_f, **close)
        np.testing.assert_allclose(np.array(ca.DM(jac)), jac_g, **close)
        np.testing.assert_allclose(np.array(ca.DM(sqp["nlp_hess_l"](w, q, 0.7, lam))), expected, **close)
    # the exact Hessian is not the Gauss-Newton one here (away from a zero residual)
    assert np.max(np.abs(hess_exact - hess_gn)) > 1e-3 * np.max(np.abs(hess_gn))
    # the structure the OCP solvers detect: blocks of (u_0), (x_k, u_k), (x_N); gaps x_{k+1} - F
    nx, nu = agent.problem.nx, agent.problem.nu
    assert np.count_nonzero(hess_gn[:nu, nu + nx:]) == 0
    np.testing.assert_array_equal(jac_g[:nx, nu:nu + nx], np.eye(nx))


def test_packing_round_trips_and_names_bad_shapes(toy):
    agent, solves = toy
    nlp = co.MultipleShootingNLP(agent.problem)
    r = solves[2]
    xs, us = nlp.unpack(nlp.pack(r.xs, r.us), r.x0)
    np.testing.assert_array_equal(us, r.us)
    np.testing.assert_array_equal(xs[1:], r.xs[1:])
    np.testing.assert_array_equal(xs[0], r.x0)
    with pytest.raises(ValueError, match=r"xs must have shape \(6, 4\)"):
        nlp.pack(r.xs[:-1], r.us)
    with pytest.raises(ValueError, match="params must be finite"):
        nlp.parameters(r.x0, np.full_like(r.params, np.nan))
    with pytest.raises(ValueError, match="w must have 30 entries"):
        nlp.unpack(np.zeros(3), r.x0)
    with pytest.raises(TypeError, match="problem must be an OptimalControlProblem"):
        co.MultipleShootingNLP(agent.problem.model)


def test_oracles_reject_bad_arguments(toy):
    agent, solves = toy
    nlp = co.MultipleShootingNLP(agent.problem)
    with pytest.raises(ValueError, match=r"spec must be one of \['fatrop', 'fatrop_gn', 'sqp_hpipm'"):
        co.CasadiOracle(nlp, "ipopt", tolerance=1e-6, max_iterations=10)
    with pytest.raises(ValueError, match="tolerance must be a finite float > 0, got 0"):
        co.CasadiOracle(nlp, "fatrop", tolerance=0, max_iterations=10)
    with pytest.raises(ValueError, match="max_iterations must be an int >= 1, got 0"):
        co.CasadiOracle(nlp, "fatrop", tolerance=1e-6, max_iterations=0)
    with pytest.raises(ValueError, match="plugin must be one of"):
        nlp.functions("ipopt", "exact")
    with pytest.raises(ValueError, match="hessian must be 'gauss_newton' or 'exact', got 'bfgs'"):
        nlp.functions("fatrop", "bfgs")
    with pytest.raises(ValueError, match="oracle_names: 'qrqp' is not one of"):
        co.replay(agent, solves, ["qrqp"], tolerance=1e-6, max_iterations=10)
    with pytest.raises(ValueError, match="probe must be an int >= 1, got 0"):
        co.replay(agent, solves, ["sqp_hpipm"], tolerance=1e-6, max_iterations=10, probe=0)
    with pytest.raises(ValueError, match="solves is empty"):
        co.replay(agent, [], ["sqp_hpipm"], tolerance=1e-6, max_iterations=10)
    with pytest.raises(ValueError, match="agreement_stride must be an int >= 1, got 0"):
        co.run_comparison(agent, solves, ["sqp_hpipm"], agreement_stride=0)


def test_every_oracle_solves_the_toy_sequence_as_ours_or_is_reported(toy):
    agent, solves = toy
    result = co.run_comparison(agent, solves, list(co.ORACLES), agreement_stride=1, warmup=2,
                               compile_options=QUICK_BUILD)
    assert result["n_solves"] == len(solves) == 12
    oracles = result["oracles"]
    assert set(oracles) == set(co.ORACLES)
    for name in ("fatrop", "fatrop_gn", "sqp_hpipm"):
        a, t = oracles[name]["agreement"], oracles[name]["timing"]
        assert a["both_converged"] == a["n_solves"] == 12, (name, a)
        assert a["within_goal"] == 12 and a["u0_relative_max"] <= co.AGREEMENT_GOAL, (name, a)
        assert a["cost_relative_max"] <= co.AGREEMENT_GOAL and a["our_kkt_at_oracle_max"] < 1e-7, (name, a)
        assert t["both_converged"] == 12 and 0.0 < t["ratio_median"] and t["oracle_iterations_median"] >= 1
        # the time split: the solver inside CasADi is a part of the call, the functions and the
        # linear algebra parts of the solver
        assert 0.0 < t["oracle_solver_median_s"] < t["oracle_median_s"]
        assert 0.0 < t["oracle_function_median_s"] < t["oracle_solver_median_s"]
        assert 0.0 < t["oracle_linear_algebra_median_s"] < t["oracle_solver_median_s"]
    # sqpmethod with FATROP's QP: every outcome is reported, converged or not
    t = oracles["sqp_fatrop"]["timing"]
    assert sum(t["statuses"].values()) == t["run"] >= 1
    rows = co.table_rows({"toy": result})
    assert len(rows) == 2 + len(co.ORACLES) and rows[2].startswith("| toy | fatrop | 12 / 12 | ")


def test_oracle_solve_reports_the_budget_and_the_first_iterate_matters(toy):
    agent, solves = toy
    nlp = co.MultipleShootingNLP(agent.problem)
    r = solves[0]
    capped = co.CasadiOracle(nlp, "sqp_hpipm", tolerance=1e-12, max_iterations=1, **QUICK_BUILD)
    out = capped.solve(r.x0, r.params, r.xs_init, r.us_init)
    assert out.status == "max_iterations" and out.return_status == "Maximum_Iterations_Exceeded"
    assert out.iterations == 2  # linearisations: the start and the one step
    fatrop = co.CasadiOracle(nlp, "fatrop_gn", tolerance=1e-9, max_iterations=100, **QUICK_BUILD)
    cold = fatrop.solve(r.x0, r.params, r.xs_init, r.us_init)
    warm = fatrop.solve(r.x0, r.params, solves[0].xs, solves[0].us)
    assert cold.status == warm.status == "converged"
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.us[0], cold.us[0], rtol=1e-6)


def test_first_iterate_applies_the_state_guess(toy):
    agent, solves = toy
    r = solves[3]
    xs, us = co.first_iterate(agent, r)
    np.testing.assert_array_equal(xs[0], r.x0)
    np.testing.assert_array_equal(xs[1:], r.xs_init[1:])
    rollout = types.SimpleNamespace(problem=agent.problem, solver=types.SimpleNamespace(
        options=dataclasses.replace(agent.solver.options, state_guess="rollout")))
    xs, _ = co.first_iterate(rollout, r)
    dynamics = agent.problem.stage_functions().dynamics
    np.testing.assert_allclose(xs[1], np.asarray(dynamics(r.x0, r.us_init[0], r.params[0])).ravel(), rtol=1e-12)


def test_compare_takes_ratios_on_solves_both_converged():
    n = 4
    ours = {"wall_s": np.array([1.0, 2.0, 1.0, 1.0]), "iterations": np.array([2, 4, 2, 2]),
            "converged": np.array([True, True, True, False]), "cost": np.ones(n), "u0": np.ones((n, 2)),
            "return_status": np.array(["converged"] * n)}
    theirs = {"wall_s": np.array([4.0, 4.0, 100.0, 1.0]), "solver_s": np.array([2.0, 2.0, 50.0, 0.5]),
              "function_s": np.ones(n), "linear_algebra_s": np.ones(n) * 0.5, "iterations": np.array([4, 4, 1, 1]),
              "converged": np.array([True, True, False, True]), "cost": np.ones(n) * (1 + 1e-9),
              "u0": np.ones((n, 2)) * (1 + np.array([[0.0], [1e-3], [0.0], [0.0]])),
              "return_status": np.array(["Success", "Success", "MaxIterExceeded", "Success"]), "stopped_after": None}
    cmp = co.compare({"ours": ours, "sqp_hpipm": theirs}, {"ours": ours, "sqp_hpipm": theirs})["sqp_hpipm"]
    t, a = cmp["timing"], cmp["agreement"]
    assert t["both_converged"] == 2 and t["statuses"] == {"MaxIterExceeded": 1, "Success": 3}
    assert t["ratio_median"] == pytest.approx(0.375)  # 1/4 and 2/4
    assert t["solver_ratio_median"] == pytest.approx(0.75)
    assert t["per_iteration_ratio_median"] == pytest.approx(0.5)  # (1/2)/(4/4) and (2/4)/(4/4)
    assert a["both_converged"] == 2 and a["within_goal"] == 1  # the 1e-3 difference of u0 is out
    assert a["u0_relative_max"] == pytest.approx(1e-3)


def test_mpc_solve_runs_the_oracles_on_its_recorded_classical_sequence(tmp_path, monkeypatch, capsys):
    """The robot OCP: the 30 solves of a recorded classical episode (reach phase) that
    ``mpc_solve.py --casadi`` hands to the two Gauss-Newton oracles; first controls and optimal
    costs against ours at 1e-9 (every 3rd solve), time ratios on all 30."""
    real, seen = co.run_comparison, {}

    def quick(agent, solves, oracle_names, **kwargs):
        seen[agent.formulation] = (len(solves), tuple(oracle_names), solves[0].t)
        return real(agent, solves, oracle_names, agreement_stride=3, warmup=2, compile_options=QUICK_BUILD)

    monkeypatch.setattr(co, "run_comparison", quick)
    assert mpc_solve.main(["--duration", "0.06", "--formulations", "classical", "--no-crocoddyl", "--casadi",
                           "--casadi-oracles", "fatrop_gn", "sqp_hpipm", "--out-dir", str(tmp_path)]) == 0
    assert seen == {"classical": (30, ("fatrop_gn", "sqp_hpipm"), 0.0)}
    out = capsys.readouterr().out
    assert "ours against the CasADi oracles" in out and "| classical | sqp_hpipm | 30 / 30 | " in out
    report = json.loads((tmp_path / "mpc_solve.json").read_text())
    oracles = report["casadi_oracles"]["classical"]["oracles"]
    assert set(oracles) == {"fatrop_gn", "sqp_hpipm"}
    for name, entry in oracles.items():
        a, t = entry["agreement"], entry["timing"]
        assert a["n_solves"] == 10 and a["both_converged"] == 10 and a["within_goal"] == 10, (name, a)
        assert a["u0_relative_max"] <= co.AGREEMENT_GOAL and a["cost_relative_max"] <= co.AGREEMENT_GOAL
        assert a["our_kkt_at_oracle_max"] < 1e-7, (name, a)
        assert t["both_converged"] == 30 and t["ratio_median"] > 0.0, (name, t)
    with pytest.raises(SystemExit):
        mpc_solve.main(["--casadi-oracles", "ipopt"])
    assert "invalid choice: 'ipopt'" in capsys.readouterr().err


def test_casadi_oracles_main_rejects_bad_arguments(capsys):
    for argv, message in ((["--duration", "0"], "--duration must be > 0 s"),
                          (["--agreement-stride", "0"], "--agreement-stride must be >= 1"),
                          (["--probe", "0"], "--probe must be >= 1"),
                          (["--robot", "ur4"], "--robot must be one of")):
        with pytest.raises(SystemExit):
            co.main(argv)
        assert message in capsys.readouterr().err


def test_plugins_are_available():
    co.check_available()
    assert sys.modules["casadi"].has_conic("hpipm") and ca.has_nlpsol("fatrop")
