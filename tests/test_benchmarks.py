"""The benchmark tools: the solve recorder, the equal-problem Crocoddyl comparison, the
convergence diagnosis.

The oracle tests need ``.venv-bench`` (``make bench`` creates it) and skip without it.
"""

from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import fbmpc_gym  # noqa: F401  (registers the env ids)
from fbmpc_gym.agents.mpc import ClassicalMPC
from fbmpc_gym.agents.solver import GaussNewtonSQP, shift_trajectory

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
BENCH_PYTHON = REPO / ".venv-bench" / "bin" / "python"
sys.path.insert(0, str(BENCH))

import convergence  # noqa: E402
import mpc_solve  # noqa: E402
from recording import run_recorded_episode  # noqa: E402

needs_oracle = pytest.mark.skipif(not BENCH_PYTHON.exists(), reason=".venv-bench missing (make bench)")


@pytest.fixture(scope="module")
def classical_run():
    """A 0.6 s closed-loop episode of the default classical agent (reach, then approach)."""
    env = gym.make("fbmpc_gym/IiwaPolishing-v0", state_variant="classical", torque_pid=True, tilt_deg=0.0)
    agent = ClassicalMPC(env)
    episode = run_recorded_episode(agent, env, 0.6, 0)
    env.close()
    return agent, episode


def test_recorder_records_what_the_solver_solved(classical_run):
    agent, episode = classical_run
    solves = episode["solves"]
    assert len(solves) == episode["steps"] == 300
    assert "solve" not in agent.solver.__dict__  # detached: the solver's own method again
    assert agent.delay_compensation == pytest.approx(0.005)
    # the parameters of t + delay: node_parameters(t), which the benchmark recorded before,
    # is another problem around the phase change at 0.5 s
    assert all(np.array_equal(r.params, agent.solve_parameters(r.t + agent.delay_compensation)) for r in solves)
    assert sum(not np.array_equal(r.params, agent.node_parameters(r.t)) for r in solves) >= 2
    # the warm start is the previous solution shifted
    for before, r in zip(solves[100:110], solves[101:111]):
        xs, us = shift_trajectory(before.xs, before.us)
        np.testing.assert_array_equal(r.xs_init[1:], xs[1:])
        np.testing.assert_array_equal(r.us_init, us)
    # replaying the recorded inputs gives the closed loop's solutions bit for bit
    solver = GaussNewtonSQP(agent.problem, agent.solver.options)
    for r in solves[140:150]:
        stats = solver.solve(r.x0, r.params, r.xs_init, r.us_init)
        np.testing.assert_array_equal(solver.us, r.us)
        assert stats.iterations == r.stats.iterations


def test_equal_replay_converges_every_recorded_problem(classical_run):
    agent, episode = classical_run
    every = episode["solves"]
    solves = mpc_solve.oracle_comparable(agent, every)[::10]
    # the reach phase (moving orientation reference) is left out, the approach kept
    assert 0 < len(solves) and all(r.t >= agent.task.reach_end - 0.03 for r in solves)
    with_reach = mpc_solve.oracle_inputs(agent, every[::25])[2]
    assert any("R_ref" in problem for problem in with_reach)
    out = mpc_solve.replay_equal(agent, solves, 1e-9, 200)
    assert out["converged"].all() and np.max(out["kkt"]) <= 1e-9
    assert out["xs"].shape == (len(solves), agent.horizon + 1, 12) and out["u0"].shape == (len(solves), 6)
    arrays, weights, problems = mpc_solve.oracle_inputs(agent, solves, out)
    assert problems == []
    assert weights["rotation_rpy"] == pytest.approx([np.pi, 0.0, np.pi])
    assert weights["damping"] == pytest.approx(list(agent.pin_model.damping))
    np.testing.assert_array_equal(arrays["xs_init"][3], solves[3].xs_init)
    np.testing.assert_array_equal(arrays["ours_us"], out["us"])


def test_kkt_decomposition_is_the_solvers_kkt(classical_run):
    agent, episode = classical_run
    decompose = convergence.KKTDecomposition(agent)
    for r in episode["solves"][::50]:
        for xs, us in ((r.xs, r.us), (r.xs_init, r.us_init)):
            d = decompose(xs, us, r.params)
            # the solver computes it in compiled code (fused multiply-adds): equal to rounding
            assert d["max_entry"] == pytest.approx(d["kkt"], rel=1e-6, abs=1e-12)
            if "contributions" in d:  # a stationarity entry is the sum of its terms
                assert abs(sum(d["contributions"].values())) == pytest.approx(d["max_entry"], rel=1e-6, abs=1e-12)


def test_cap_table_counts_every_solve_once(classical_run):
    agent, episode = classical_run
    solves = episode["solves"]
    table = convergence.cap_table(agent, solves)
    assert set(table) == {"reach", "approach", "all"}
    assert table["reach"]["solves"] + table["approach"]["solves"] == table["all"]["solves"] == len(solves)
    capped = sum(r.stats.status == "max_iterations" for r in solves)
    assert table["all"]["capped"] == capped


def test_mpc_solve_rejects_a_non_positive_duration(capsys):
    with pytest.raises(SystemExit):
        mpc_solve.main(["--duration", "0"])
    assert "--duration must be > 0 s" in capsys.readouterr().err


def test_mpc_solve_on_another_robot(tmp_path, capsys):
    with pytest.raises(SystemExit):
        mpc_solve.main(["--robot", "ur4"])
    assert "--robot must be one of ['iiwa14', 'panda'" in capsys.readouterr().err
    assert mpc_solve.median_goal(7) == 0.5e-3 and mpc_solve.median_goal(6) == 0.4e-3
    assert mpc_solve.main(["--robot", "ur5", "--formulations", "force", "--duration", "0.2",
                           "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "ur5       6 force           100" in out and "<= 0.4 ms" in out
    report = json.loads((tmp_path / "mpc_solve.json").read_text())
    result = report["formulations"]["force"]
    assert (report["robot"], result["robot"], result["nq"]) == ("ur5", "ur5", 6)
    assert result["goal_median_s"] == 0.4e-3 and result["failures"] == 0


@needs_oracle
def test_oracle_self_check_builds_exact_models():
    done = subprocess.run([str(BENCH_PYTHON), str(BENCH / "crocoddyl_reference.py"), "--self-check"],
                          capture_output=True, text=True, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    exact = re.search(r"exact: dynamics match Pinocchio to ([0-9.e+-]+), derivatives match finite differences "
                      r"to ([0-9.e+-]+)", done.stdout)
    native = re.search(r"native: [^;]*derivatives match finite differences to ([0-9.e+-]+) \(worst: (\S+)\)",
                       done.stdout)
    assert exact and float(exact.group(1)) < 1e-8 and float(exact.group(2)) < 1e-6
    # Crocoddyl's own world-aligned velocity derivative is the inexact one
    assert native and float(native.group(1)) > 0.1 and native.group(2) == "velocity.Lx"


@needs_oracle
def test_oracle_rejects_bad_tolerances(tmp_path):
    done = subprocess.run([str(BENCH_PYTHON), str(BENCH / "crocoddyl_reference.py"), "--npz", str(tmp_path / "x.npz"),
                           "--agreement-tolerance", "0"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 2 and "--agreement-tolerance must be > 0" in done.stderr


@needs_oracle
def test_equal_problems_agree_and_are_timed(tmp_path):
    # 1.1 s: reach, approach and the first contact nodes (the contact models of the oracle)
    assert mpc_solve.main(["--duration", "1.1", "--formulations", "classical", "--out-dir", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "mpc_solve.json").read_text())
    arrays = np.load(tmp_path / "classical_sequence.npz")
    assert arrays["contact_active"][-1].sum() >= 4  # the last solves have contact nodes
    eq = report["equal_problems"]
    a, t = eq["agreement"], eq["timing"]
    # the 1.1 s have 550 solves; the reach phase's (moving orientation reference) are left out
    n = a["n_solves"]
    assert 280 <= n < 550 and a["both_converged"] == n and a["within_goal"] == n
    assert a["u0_relative_max"] <= mpc_solve.AGREEMENT_GOAL
    assert a["cost_relative_max"] < 1e-9 and a["oracle_gap_of_ours_max"] < 1e-9
    assert a["our_kkt_at_oracle_max"] < 1e-6
    assert t["both_converged"] == n and 0.0 < t["ratio_median"] < 10.0
    assert t["ours_iterations_median"] >= 1 and t["oracle_iterations_median"] >= 1
    # each from its own warm start the two solvers' closed-loop controls agree too
    assert report["crocoddyl"]["sequence"]["u0_vs_ours"]["median_nm"] < 1e-6
    assert report["ratio"]["closed_loop"]["median"] > 0.0


_TORQUE_RESIDUAL_SCRIPT = r"""
import sys
import numpy as np
sys.argv = ["x"]
sys.path.insert(0, "benchmarks")
import crocoddyl_reference as cr
w = cr.default_weights()
w["damping"] = cr.load_model().damping.tolist()
rng = np.random.default_rng(1)
for native in (True, False):
    ocp = cr.ClassicalOCP(w, native=native)
    iam = ocp.contact_nodes[0].iam
    data = iam.createData()
    x = np.concatenate([cr.Q0 + rng.uniform(-0.2, 0.2, 6), rng.uniform(-1, 1, 6)])
    u = ocp.gravity(x[:6]) + rng.uniform(-5, 5, 6)
    iam.calc(data, x, u)
    r = np.array(data.differential.costs.costs["torque"].residual.r)
    lam = data.differential.multibody.contacts.contacts["contact_z"].f.linear[2]
    cr.pin.computeJointJacobians(ocp.model, ocp.pin_data, x[:6])
    cr.pin.updateFramePlacements(ocp.model, ocp.pin_data)
    jz = cr.pin.getFrameJacobian(ocp.model, ocp.pin_data, ocp.frame_id, cr.pin.LOCAL_WORLD_ALIGNED)[2]
    g = ocp.gravity(x[:6])
    print("native" if native else "exact", abs(lam), np.abs(r - (u - g)).max(), np.abs(r - (u - g + jz * lam)).max())
"""


@needs_oracle
def test_oracle_torque_residual_is_ours_and_crocoddyls_is_stale():
    done = subprocess.run([str(BENCH_PYTHON), "-c", _TORQUE_RESIDUAL_SCRIPT], capture_output=True, text=True,
                          cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in done.stdout.splitlines()
            if line.split() and line.split()[0] in ("native", "exact")}
    lam_native, to_free_native, to_ours_native = rows["native"]
    lam_exact, to_free_exact, to_ours_exact = rows["exact"]
    assert lam_native > 1.0 and lam_exact > 1.0  # a real contact force
    # Crocoddyl's ContactControlGrav: u - g(q), the contact force left out
    assert to_free_native < 1e-12 and to_ours_native > 0.1
    # ours: u - g(q) + Jz^T lambda
    assert to_ours_exact < 1e-10 and to_free_exact > 0.1


def test_curvature_analysis_assembles_the_lagrangian_hessian(classical_run):
    import casadi as ca

    agent, episode = classical_run
    r = episode["solves"][200]
    analysis = convergence.CurvatureAnalysis(agent)
    m = analysis.matrices(r.xs, r.us, r.params)
    # the same Lagrangian written out over the whole horizon, differentiated by CasADi
    n, nx, nu = agent.horizon, agent.problem.nx, agent.problem.nu
    fns = agent.problem.stage_functions()
    z = ca.SX.sym("z", n * nu + n * nx)
    u = [z[k * nu:(k + 1) * nu] for k in range(n)]
    x = [ca.DM(r.xs[0])] + [z[n * nu + (k - 1) * nx:n * nu + k * nx] for k in range(1, n + 1)]
    lagrangian = 0
    constraints = []
    for k in range(n):
        res = fns.running_residual(x[k], u[k], r.params[k])
        gap = fns.dynamics(x[k], u[k], r.params[k]) - x[k + 1]
        lagrangian += 0.5 * ca.dot(res, res) + ca.dot(ca.DM(m["lam"][k + 1]), gap)
        constraints.append(gap)
    res_n = fns.terminal_residual(x[n], r.params[n])
    lagrangian += 0.5 * ca.dot(res_n, res_n)
    z0 = np.concatenate([r.us.ravel(), r.xs[1:].ravel()])
    hessian = np.asarray(ca.Function("h", [z], [ca.hessian(lagrangian, z)[0]])(z0))
    jacobian = np.asarray(ca.Function("a", [z], [ca.jacobian(ca.vertcat(*constraints), z)])(z0))
    total = m["h_gn"] + m["dynamics"] + sum(m["blocks"].values())
    np.testing.assert_allclose(total, hessian, rtol=1e-7, atol=1e-9 * np.abs(hessian).max())
    np.testing.assert_allclose(m["a"], jacobian, rtol=1e-9, atol=1e-12)
    rates = analysis(r.xs, r.us, r.params)
    assert 0.0 <= rates["all"] < 1.0 and rates["residual posture"] < 1e-9  # the posture term is linear


def test_closed_loop_candidate_counts_its_solves():
    import argparse

    from fbmpc_gym.agents.solver import SQPOptions

    args = argparse.Namespace(tilt=4.0, preset="paper", seed=0, duration=0.2)
    row = convergence.closed_loop("classical", args, SQPOptions(state_guess="rollout"))
    assert row["solves"] == 100 and row["status"] == "ok" and row["failed"] == 0
    assert row["converged_share"] == 1.0  # reach phase: every solve converges
    assert 0.0 < row["median_time_s"] < 0.05


def test_compare_equal_problems_without_common_converged_solves_reports_counts(classical_run):
    agent, episode = classical_run
    solves = episode["solves"][:3]
    ours = mpc_solve.replay_equal(agent, solves, 1e-9, 200)
    theirs = {"ours_cost": np.array([agent.solver.evaluate_iteration(xs, us, r.params, 1e-9)["cost"]
                                     for xs, us, r in zip(ours["xs"], ours["us"], solves)]),
              "ours_gap": np.zeros(3), "agreement_xs": ours["xs"], "agreement_us": ours["us"],
              "agreement_converged": np.ones(3, bool), "agreement_u0": ours["u0"] * (1 + 1e-3),
              "replay_converged": np.zeros(3, bool), "replay_solve_times": np.ones(3),
              "replay_iterations": np.ones(3, int)}
    cmp = mpc_solve.compare_equal_problems(agent, solves, ours, ours, theirs)
    assert cmp["timing"] == {"n_solves": 3, "both_converged": 0, "ours_converged": 3, "oracle_converged": 0}
    # a 1e-3 relative difference of u0 is outside the 1e-6 goal
    assert cmp["agreement"]["within_goal"] == 0
    assert cmp["agreement"]["u0_relative_max"] == pytest.approx(1e-3, rel=1e-6)
    assert cmp["agreement"]["cost_relative_max"] < 1e-12


def test_closed_loop_splits_the_env_step(capsys):
    import closed_loop

    result = closed_loop.run("classical", 40, "paper", 2.0, 0, instrument=True)
    stages = result["stages_s"]
    env_c, env_mean = stages[closed_loop._ENV_C], float(np.mean(result["env_s"]))
    # the C call is a part of env.step, and holds its 4 mj_step (tens of microseconds)
    assert 0.0 < env_c < env_mean and result["steps"] == 40
    closed_loop.print_stages(result)
    out = capsys.readouterr().out
    c_row = re.search(r"C call \(fbmpc_env_step\)\s+([\d.]+)", out)
    py_row = re.search(r"Python and wrappers\s+([\d.]+)", out)
    assert c_row and py_row, out
    assert float(c_row.group(1)) == pytest.approx(1e6 * env_c, abs=0.06)
    assert float(py_row.group(1)) == pytest.approx(1e6 * (env_mean - env_c), abs=0.06)
    assert closed_loop._ENV_C not in out  # printed as the env step's split, not as an agent stage


def test_force_probe_blinds_only_what_the_network_sees():
    """``rl_force_use.py``: λ̂_z becomes λ̄(t) (0 before the contact phase), λ̂_x,y stay unless
    the tangential components are blinded too."""
    import rl_force_use  # noqa: PLC0415

    task = gym.make("fbmpc_gym/IiwaPolishing-v1").unwrapped.task

    class Network:
        def __init__(self):
            self.seen = []

        def _model_input(self, obs):
            self.seen.append(np.array(obs["force"]))
            return obs

    t_contact = 0.5 * (task.force_ramp_end + task.circle_start)
    for tangential, expected in ((False, [1.0, -2.0, task.force_reference(t_contact)]),
                                 (True, [0.0, 0.0, task.force_reference(t_contact)])):
        net = Network()
        rl_force_use._blind(net, task, tangential)
        observed = np.array([1.0, -2.0, 42.0])
        net._model_input({"time": np.array([t_contact]), "force": observed})
        np.testing.assert_array_equal(net.seen[-1], expected)
        np.testing.assert_array_equal(observed, [1.0, -2.0, 42.0])  # the env's obs is not changed
        net._model_input({"time": np.array([0.2]), "force": observed})
        assert net.seen[-1][2] == 0.0
    assert task.force_reference(t_contact) == 50.0


def _series(time, force, force_reference, phase, force_normal=None, nq=7):
    """An EpisodeSeries with these fields and zeros elsewhere (tilt_share, the figures)."""
    from fbmpc_gym.evaluation.episodes import EpisodeSeries

    n = time.size
    arrays = {name: np.zeros((n, width)) for name, width in (
        ("tool_position", 3), ("position_reference", 3), ("tangential_error", 2),
        ("desired_torque", nq), ("applied_torque", nq), ("joint_velocity_ratio", nq))}
    arrays.update(time=time, force=force, force_reference=force_reference, phase=phase,
                  force_normal=force[:, 2] if force_normal is None else force_normal,
                  in_contact=np.ones(n, bool))
    return EpisodeSeries.from_arrays(arrays)


def test_tilt_share_splits_the_normal_error_from_the_regulated_one(tmp_path):
    """A force exactly λ̄ along the tilted normal plus sliding friction that flips sign: along
    world z the friction's share μλ̄ sin θ (the tilt unknown to the controllers). A 10 N error
    along n in the circle's first 0.2 s counts in the circle-start error only, a 4 N one at
    0.32-0.36 s after the start counts after the settling time."""
    import tilt_share
    from fbmpc_gym.envs.scene import table_normal, table_tangents
    from fbmpc_gym.evaluation.episodes import EpisodeResult
    from fbmpc_gym.evaluation.store import RunKey

    theta = np.radians(6.0)
    time = np.arange(0.0, 5.0, 0.002)
    circle_start = 2.9  # not the task's 3 s: read from the phase series
    phase = np.where(time >= circle_start, 3, 2)
    sliding = np.sign(np.sin(3.0 * (time - circle_start)))[:, None] * (time >= circle_start)[:, None]
    force = 50.0 * table_normal(theta) + 25.0 * sliding * table_tangents(theta)[1]
    kick = (time >= circle_start) & (time < circle_start + 0.2)  # the start only
    force[kick] += 10.0 * table_normal(theta)
    late = (time >= circle_start + 0.32) & (time < circle_start + 0.36)  # after settling
    force[late] += 4.0 * table_normal(theta)
    runs = tmp_path / "runs"
    runs.mkdir()

    def write(seed, status, phases, force=force):
        key = RunKey("force", True, 6.0, seed)
        result = EpisodeResult(_series(time, force, np.full(time.shape, 50.0), phases), None,
                               status, seed=seed, options={"tilt_deg": 6.0})
        result.save(runs, key.stem, extra=key.as_dict())

    write(0, "ok", phase)
    write(1, "failed", phase)  # left out
    write(2, "ok", np.full(time.shape, 2))  # no circle: left out
    later = 50.0 * table_normal(theta) + 25.0 * sliding * table_tangents(theta)[1]
    later[(time >= circle_start + 1.5) & (time < circle_start + 1.52)] += 12.0 * table_normal(theta)
    write(3, "ok", phase, later)  # an error after the first second
    groups = tilt_share.collect(tmp_path, None, None)
    assert list(groups) == [("iiwa14", "force", True, 6.0)]
    shares, other = groups[("iiwa14", "force", True, 6.0)]
    assert other["start_normal"] == pytest.approx(0.0, abs=1e-9)
    assert other["max_normal"] == pytest.approx(12.0, rel=1e-9)
    after = time >= circle_start + tilt_share.SETTLE_S
    assert shares["max_normal"] == pytest.approx(4.0, rel=1e-9)
    assert shares["start_normal"] == pytest.approx(10.0, rel=1e-9)
    assert shares["mae_normal"] == pytest.approx(
        (10.0 * kick.sum() + 4.0 * late.sum()) / (time >= circle_start).sum(), rel=1e-9)
    assert shares["max_friction_z"] == pytest.approx(25.0 * np.sin(theta), rel=1e-9)
    expected_z = np.abs(force[:, 2] - 50.0)
    assert shares["mae_z"] == pytest.approx(expected_z[time >= circle_start].mean(), rel=1e-9)
    assert shares["max_z"] == pytest.approx(expected_z[after].max(), rel=1e-9)
    # the late error while sliding up, beyond the friction's share while sliding down
    assert shares["max_z"] == pytest.approx(54.0 * np.cos(theta) + 25.0 * np.sin(theta) - 50.0, rel=1e-9)
    first_second = (time >= circle_start) & (time < circle_start + 1.0)
    assert shares["start_z"] == pytest.approx(expected_z[first_second].max(), rel=1e-9)
    assert tilt_share.collect(tmp_path, {"classical"}, None) == {}
    assert tilt_share.collect(tmp_path, None, {False}) == {}
    assert tilt_share.main([str(tmp_path)]) == 0


def test_stiffness_margin_rejects_bad_cells_and_scales(capsys):
    import stiffness_margin

    assert stiffness_margin.parse_cells("100/1e4,1e3/1.4e4") == [(100.0, 1e4), (1e3, 1.4e4)]
    assert stiffness_margin.parse_cells("1e4/1e4") == [(1e4, 1e4)]  # a model as stiff as the plant
    for option, text in (("--cells", "100"), ("--cells", "nan/1e4"), ("--cells", "0/1e4"),
                         ("--scales", "0,1"), ("--scales", "inf"), ("--scales", "a"),
                         ("--seeds", "-1")):
        with pytest.raises(SystemExit):
            stiffness_margin.main([option, text])
        assert f"error: {option} must be" in capsys.readouterr().err


def test_known_normal_puts_the_force_along_the_true_normal_in_lambdas_slot():
    import known_normal
    from fbmpc_gym.envs.scene import table_normal

    env = known_normal.KnownNormal(gym.make("fbmpc_gym/IiwaPolishing-v1", state_variant="force"))
    env.reset(seed=0, options={"tilt_deg": 6.0})
    raw = {"q": np.zeros(7), "force": np.array([3.0, -32.0, 51.0])}
    seen = env.observation(raw)
    assert seen["force"][2] == pytest.approx(raw["force"] @ table_normal(np.radians(6.0)))
    assert seen["force"][2] != pytest.approx(51.0, abs=1.0)
    np.testing.assert_array_equal(seen["force"][:2], raw["force"][:2])
    np.testing.assert_array_equal(raw["force"], [3.0, -32.0, 51.0])  # the env's own is kept
    env.reset(seed=0, options={"tilt_deg": -6.0})  # the current episode's tilt
    assert env.observation(raw)["force"][2] == pytest.approx(raw["force"] @ table_normal(np.radians(-6.0)))
    env.close()


def test_known_normal_figure_draws_each_force_along_the_normal(tmp_path):
    import known_normal

    def series(offset):
        t = np.arange(0.0, 4.0, 0.002)
        return _series(t, np.column_stack([0 * t, 0 * t, 50.0 + 0 * t]), np.full(t.shape, 50.0),
                       np.where(t >= 3.0, 3, 2), force_normal=50.0 + offset * np.sin(t))

    unknown, known, estimated = series(5.0), series(1.0), series(2.0)
    figure = known_normal.force_figure({"unknown": unknown, "known": known, "estimated": estimated},
                                       6.0, 600, True)
    (ax,) = figure.axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    shown = unknown.time >= 2.5
    np.testing.assert_array_equal(lines["λ along the normal, tilt unknown (as shipped)"].get_ydata(),
                                  unknown.force_normal[shown])
    np.testing.assert_array_equal(lines["λ along the normal, normal known (oracle)"].get_ydata(),
                                  known.force_normal[shown])
    np.testing.assert_array_equal(lines["λ along the normal, normal estimated"].get_ydata(),
                                  estimated.force_normal[shown])
    np.testing.assert_array_equal(lines["world-z contact force, tilt unknown (regulated)"].get_ydata(),
                                  unknown.force[shown, 2])
    assert ax.get_title().endswith("PID on")
    figure.savefig(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0


def test_estimated_normal_fits_the_plane_the_tool_slides_on():
    """Samples on a plane tilted 6° about x, taken only in the circle phase and in contact,
    one per 2 mm of sliding, give its normal; standing still or before the circle they are
    left out."""
    import known_normal
    from fbmpc_gym.envs.scene import table_normal

    env = known_normal.EstimatedNormal(gym.make("fbmpc_gym/IiwaPolishing-v1", state_variant="force"))
    env.reset(seed=0)
    slope = np.tan(np.radians(6.0))  # z rises with y: the normal (0, −sin, cos)
    env.contact_position = lambda q: np.array([q[0], q[1], 0.02 + slope * q[1]])

    def seen(q, phase, force_z=50.0):
        return env.observation({"q": q, "phase": np.array([phase]), "force": np.array([0.0, 0.0, force_z])})

    seen(np.array([0.0, 0.0, 0, 0, 0, 0, 0]), phase=2)  # before the circle: left out
    assert env.origin is None
    angles = np.linspace(0.0, 2 * np.pi, 400)
    for a in angles:
        seen(np.array([0.07 * np.cos(a), 0.07 * np.sin(a), 0, 0, 0, 0, 0]), phase=3)
    # the prior (slope std 0.2) shrinks it by 5e-5 of itself
    np.testing.assert_allclose(env.normal, table_normal(np.radians(6.0)), atol=1e-4)
    # 2.0 mm of arc between the angles' points would count every one; they are 1.1 mm apart,
    # so every second one counts (spacing measured from the last that counted)
    samples = (env.information[2, 2] - env.prior[2, 2]) / env.weight
    assert samples == pytest.approx(200, abs=1)
    counted = env.information.copy()
    last = np.array(env.last)
    near = last + np.array([0.0, 0.0015])  # 1.5 mm from the last, 70 mm from the origin
    seen(np.array([*near, 0, 0, 0, 0, 0]), phase=3)  # left out
    seen(np.array([0.2, 0.2, 0, 0, 0, 0, 0]), phase=3, force_z=5.0)  # out of contact: left out
    np.testing.assert_array_equal(env.information, counted)
    observation = seen(np.array([0.0, 0.0, 0, 0, 0, 0, 0]), phase=3)
    assert observation["force"][2] == pytest.approx(50.0 * table_normal(np.radians(6.0))[2], rel=1e-5)
    env.reset(seed=0)  # a new episode starts over
    np.testing.assert_array_equal(env.normal, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(env.information, env.prior)
    assert env.origin is None and env.last is None and not env.moment.any()
    env.close()


def test_tool_tilt_measures_the_axis_from_vertical_and_checks_its_options(capsys):
    import tool_tilt

    def about_x(deg):
        a = np.radians(deg)
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def about_y(deg):
        a = np.radians(deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    assert tool_tilt.tool_axis_angle_deg(np.eye(3)) == 0.0
    assert tool_tilt.tool_axis_angle_deg(about_x(13.0)) == pytest.approx(13.0)
    assert tool_tilt.tool_axis_angle_deg(about_y(7.0)) == pytest.approx(7.0)
    # a turn about the axis itself does not lean it
    spin = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert tool_tilt.tool_axis_angle_deg(about_y(7.0) @ spin) == pytest.approx(7.0)
    assert tool_tilt.tool_axis_angle_deg(about_x(180.0 - 9.0)) == pytest.approx(9.0)  # axis down
    for argv, message in ((["--tilt", "30"], "--tilt must lie in"), (["--seed", "-1"], "--seed"),
                          (["--rotational-stiffness", "0"], "--rotational-stiffness must be"),
                          (["--controller", "force", "--rotational-stiffness", "50"], "impedance"),
                          (["--tilt", "5,6"], "one angle"), (["--controller", "nope"], "--controller")):
        with pytest.raises(SystemExit):
            tool_tilt.main(argv)
        assert message in capsys.readouterr().err
