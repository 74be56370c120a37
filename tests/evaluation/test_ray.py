"""Studies on Ray: a local runtime on loopback, bit-identical to the pool, the store probe,
worker deaths (killed by pid) and Ctrl-C, each ending with every run saved or failed with a
reason, and a re-run that completes the study."""

import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from processes import default_sigint

ray = pytest.importorskip("ray")

from fbmpc_gym import cli  # noqa: E402
from fbmpc_gym.evaluation import backends  # noqa: E402
from fbmpc_gym.evaluation.registry import ControllerSpec  # noqa: E402
from fbmpc_gym.evaluation.store import RunKey  # noqa: E402
from fbmpc_gym.evaluation.studies import StudyConfig, run_study  # noqa: E402
from fbmpc_gym.agents.baselines import JointPDPolicy  # noqa: E402

SHORT = 1600  # steps: 3.2 s, the shortest episode with circle-phase metrics
REPO = Path(__file__).resolve().parents[2]

# Ray workers cannot import this test module: its helpers travel by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class VictimPolicy(JointPDPolicy):
    """The hold policy; the first episode to start anywhere writes its process id to
    ``marker_dir/victim.pid`` and then sleeps until it is killed (at most 60 s)."""

    def __init__(self, env, marker_dir):
        super().__init__(env)
        self.marker = Path(marker_dir) / "victim.pid"
        self.checked = False

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if not self.checked:
            self.checked = True
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.write(fd, str(os.getpid()).encode())
                os.close(fd)
                time.sleep(60)
        return super().predict(observation, state, episode_start, deterministic)


def victim_factory(marker_dir, env):
    return VictimPolicy(env, marker_dir)


def kill_victim(marker_dir, timeout=60.0):
    """Kill (SIGKILL) the process named in ``victim.pid`` once it appears; return its pid."""
    path = Path(marker_dir) / "victim.pid"
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.is_file() and path.read_text():
            pid = int(path.read_text())
            os.kill(pid, signal.SIGKILL)
            return pid
        time.sleep(0.05)
    return None


@pytest.fixture(scope="module")
def ray_session():
    # A local runtime is new even where RAY_ADDRESS (or a `ray start`) names a cluster: with
    # ray.init's default address this one would be joined (and num_cpus refused).
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_ADDRESS", "127.0.0.1:9")
        session = backends.RaySession(num_cpus=2).__enter__()
    try:
        yield session
    finally:
        session.__exit__(None, None, None)
    assert not ray.is_initialized()


def test_local_ray_listens_on_loopback_only(ray_session):
    assert [n["address"] for n in ray_session.nodes()] == ["127.0.0.1"]
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    assert ray_session.cpus() == 2


def _niceness():
    return os.nice(0)


def test_local_ray_workers_run_at_the_pools_priority_and_the_variable_is_restored(ray_session):
    # Ray's default nice 15 would let any other job on the machine slow a Ray study
    assert ray.get(ray.remote(_niceness).remote()) == os.nice(0)
    assert backends.WORKER_NICENESS_ENV not in os.environ


def test_ray_study_is_bit_identical_to_the_pool_and_resumes(tmp_path, ray_session, capsys):
    grid = dict(controllers=("hold", "force"), pid=(True,), tilts=(4.0, -4.0), seeds=(0,),
                max_steps=SHORT)
    on_ray = run_study(StudyConfig(out_dir=str(tmp_path / "ray"), backend="ray", workers=2, **grid),
                       progress=False)
    pooled = run_study(StudyConfig(out_dir=str(tmp_path / "pool"), workers=2, **grid), progress=False)
    assert (on_ray.n_new, on_ray.n_failed, pooled.n_failed) == (4, 0, 0)
    tasks = on_ray.backend_info["tasks"]
    assert (tasks["tasks"], tasks["lost"], tasks["per_node"]) == (4, 0, {"127.0.0.1": 4})
    (node,) = on_ray.backend_info["nodes"]  # one warm-up per node, before the runs
    assert node["address"] == "127.0.0.1" and node["error"] is None and node["value"]["errors"] == []
    for a, b in zip(on_ray.records, pooled.records, strict=True):
        assert (a["controller"], a["tilt_deg"]) == (b["controller"], b["tilt_deg"])
        assert a["metrics"] == b["metrics"] and a["n_steps"] == b["n_steps"] == SHORT
        key = RunKey.from_record(a)
        with np.load(key.record_path(tmp_path / "ray").with_suffix(".npz")) as x, \
                np.load(key.record_path(tmp_path / "pool").with_suffix(".npz")) as y:
            assert sorted(x.files) == sorted(y.files)
            for name in set(x.files) - {"solver/solve_time_s"}:  # wall clock, not a result
                assert (x[name].dtype, x[name].tobytes()) == (y[name].dtype, y[name].tobytes()), name
    assert (tmp_path / "ray/table.md").read_text().split("\n", 1)[1] == \
        (tmp_path / "pool/table.md").read_text().split("\n", 1)[1]
    # The CLI resumes the Ray study: nothing left to run.
    argv = ["study", "--controllers", "hold,force", "--pid", "on", "--tilts", "4,-4", "--seeds", "1",
            "--max-steps", str(SHORT), "--backend", "ray", "--out", str(tmp_path / "ray"),
            "--no-progress"]
    assert cli.main(argv) == 0
    assert "new runs: 0, skipped (already saved): 4, failed: 0" in capsys.readouterr().out


@pytest.mark.parametrize("max_retries", [0, 1])
def test_killed_worker_ends_failed_with_reason_or_retried_and_a_rerun_completes(
        tmp_path, ray_session, max_retries):
    specs = {"victim": ControllerSpec("victim", "classical",
                                      functools.partial(victim_factory, str(tmp_path)),
                                      observation_keys=("q", "dq"))}
    config = StudyConfig(out_dir=str(tmp_path / "study"), controllers=("victim",), pid=(True,),
                         tilts=(4.0, -4.0), seeds=(0, 1), max_steps=SHORT, backend="ray",
                         workers=2, max_retries=max_retries)
    killed = []
    killer = threading.Thread(target=lambda: killed.append(kill_victim(tmp_path)))
    killer.start()
    outcome = run_study(config, specs=specs, progress=False)
    killer.join()
    assert killed[0] is not None and killed[0] not in (os.getpid(),)
    assert len(outcome.records) == 4  # no run lost
    assert outcome.backend_info["tasks"]["lost"] == outcome.n_failed
    if max_retries == 0:
        (failed,) = [r for r in outcome.records if r["status"] != "ok"]
        assert failed["reason"].startswith("worker process died 1 time(s) (max_retries=0): ")
        assert "Worker" in failed["reason"] or "worker" in failed["reason"].split(": ", 1)[1]
        saved = json.loads(RunKey.from_record(failed).record_path(config.out_dir).read_text())
        assert saved["status"] == "failed" and saved["reason"] == failed["reason"]
        again = run_study(StudyConfig(**{**config.__dict__, "retry_failed": True}), specs=specs,
                          progress=False)
        assert (again.n_new, again.n_skipped, again.n_failed) == (1, 3, 0)
    else:  # the killed run was started again, and the retry found the victim marked
        assert outcome.n_failed == 0 and all(r["status"] == "ok" for r in outcome.records)


def test_store_probe_names_the_node_and_the_problem(tmp_path, ray_session):
    ray_session.check_store(tmp_path)  # a shared, writable directory passes
    assert not [p for p in tmp_path.iterdir()]  # and the probe files are gone
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(backends.StoreNotShared,
                       match=r"--out: '.*a-file/runs' is not a store every Ray node shares: node "
                             r"127\.0\.0\.1 \(\w{8}\) \(host .+\) cannot write there: "
                             r"(NotADirectoryError|FileNotFoundError)"):
        ray_session.check_store(blocker / "runs")


def test_cli_study_backend_arguments_are_checked(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert cli.main(["study", "--address", "auto", "--out", out]) == 2
    assert "address (--address) needs backend 'ray' (--backend ray), got backend 'pool'" in \
        capsys.readouterr().err
    assert cli.main(["study", "--backend", "ray", "--max-retries", "-1", "--out", out]) == 2
    assert "max_retries must be an int >= 0, got -1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["study", "--backend", "dask", "--out", out])
    assert "invalid choice: 'dask' (choose from 'pool', 'ray')" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--address must be auto or HOST:PORT"):
        backends.RaySession(address="localhost")


_INTERRUPTED_STUDY = textwrap.dedent("""
    import functools, sys, time
    from pathlib import Path
    sys.path.insert(0, {here!r})
    import test_ray as t
    from fbmpc_gym.evaluation.registry import ControllerSpec
    from fbmpc_gym.evaluation.studies import StudyConfig, run_study
    specs = {{"victim": ControllerSpec("victim", "classical",
                                     functools.partial(t.victim_factory, {marker!r}),
                                     observation_keys=("q", "dq"))}}
    config = StudyConfig(out_dir={out!r}, controllers=("victim",), pid=(True,), tilts=(4.0, -4.0),
                         seeds=(0, 1), max_steps={short}, backend="ray", workers=2)
    try:
        run_study(config, specs=specs, progress=False)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(130)
""")


@pytest.mark.slow
def test_ctrl_c_cancels_the_tasks_keeps_the_store_and_a_rerun_resumes(tmp_path, ray_session):
    out, marker = tmp_path / "study", tmp_path / "marker"
    marker.mkdir()
    script = _INTERRUPTED_STUDY.format(here=str(Path(__file__).parent), marker=str(marker),
                                       out=str(out), short=SHORT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)
    victim = marker / "victim.pid"
    end = time.monotonic() + 90
    # interrupt once the other three runs are saved and one sleeps in a Ray worker
    while time.monotonic() < end and not (victim.is_file() and len(list(out.glob("runs/*.json"))) == 3):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    worker = int(victim.read_text())
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in stdout, stderr[-2000:]
    with pytest.raises(ProcessLookupError):  # the sleeping worker was killed, not left behind
        os.kill(worker, 0)
    records = [json.loads(p.read_text()) for p in out.glob("runs/*.json")]
    assert len(records) == 3 and all(r["status"] == "ok" for r in records)
    assert not list(out.glob("runs/.*.tmp"))
    # The victim marker stays: the re-run's policy holds without sleeping.
    specs = {"victim": ControllerSpec("victim", "classical",
                                      functools.partial(victim_factory, str(marker)),
                                      observation_keys=("q", "dq"))}
    config = StudyConfig(out_dir=str(out), controllers=("victim",), pid=(True,), tilts=(4.0, -4.0),
                         seeds=(0, 1), max_steps=SHORT, backend="ray", workers=2)
    again = run_study(config, specs=specs, progress=False)
    assert (again.n_new, again.n_skipped, again.n_failed) == (1, 3, 0)


def test_warm_up_lock_makes_builders_take_turns(tmp_path):
    lock = tmp_path / "cache" / "warm-up.lock"
    child = textwrap.dedent("""
        import importlib.util, sys, time
        spec = importlib.util.spec_from_file_location("backends", sys.argv[2])  # stdlib only
        backends = sys.modules["backends"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(backends)
        print("waiting", flush=True)
        with backends.exclusive_lock(sys.argv[1]):
            print(time.time(), flush=True)
    """)
    with backends.exclusive_lock(lock):
        proc = subprocess.Popen([sys.executable, "-c", child, str(lock), backends.__file__],
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "waiting"
        time.sleep(1.0)
        released = time.time()
    acquired = float(proc.stdout.readline())
    proc.wait(timeout=30)
    assert acquired >= released


@pytest.mark.slow
def test_an_experiment_on_ray_equals_it_on_the_pool(tmp_path, ray_session, capsys):
    from fbmpc_gym.evaluation.experiments import Experiment, Grid, Variant, run_experiment

    experiment = Experiment(
        name="ray-check", paper_ref="-", controllers=("hold",),
        grid=Grid(seeds=(0,), tilts=(4.0,), max_steps=SHORT, variants=(
            Variant("soft", plant={"contact_stiffness": 3e3}), Variant("stiff"))))
    on_ray = run_experiment(experiment, tmp_path / "ray", backend="ray", workers=2, progress=False)
    pooled = run_experiment(experiment, tmp_path / "pool", workers=1, progress=False)
    assert on_ray.study.backend_info["tasks"]["tasks"] == 2 and on_ray.study.n_failed == 0
    assert [r["metrics"] for r in on_ray.study.records] == [r["metrics"] for r in pooled.study.records]
    assert (tmp_path / "ray/experiment.md").read_text() == (tmp_path / "pool/experiment.md").read_text()
    with pytest.raises(ValueError, match="address"):  # the study's checks, before any file
        run_experiment(experiment, tmp_path / "bad", address="auto", progress=False)
    assert not (tmp_path / "bad").exists()


def test_study_and_experiment_take_the_same_backend_options():
    parser = cli.build_parser()
    for argv in (["study", "--out", "x"], ["experiment", "horizon"]):
        args = parser.parse_args(argv + ["--backend", "ray", "--address", "auto", "--max-retries", "0"])
        assert (args.backend, args.address, args.max_retries) == ("ray", "auto", 0)
        assert parser.parse_args(argv).backend == "pool"


def _alone(marker_dir):
    """True if no other such task ran at the same time (an exclusive marker file)."""
    marker = Path(marker_dir) / "running"
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    time.sleep(0.05)
    os.close(fd)
    os.unlink(marker)
    return True


def test_map_unordered_keeps_at_most_max_in_flight_tasks(tmp_path, ray_session):
    done, lost = [], []
    info = ray_session.map_unordered(
        _alone, list(range(6)), lambda item: (str(tmp_path),),
        lambda item, alone: done.append((item, alone)), lambda item, why: lost.append(why),
        max_retries=0, max_in_flight=1)
    # one task at a time on 2 CPUs: none overlapped, and they ended in the items' order
    assert done == [(i, True) for i in range(6)] and lost == []
    assert (info["tasks"], info["lost"]) == (6, 0)
    with pytest.raises(ValueError, match=r"max_in_flight must be an int >= 1 or None, got 0"):
        ray_session.map_unordered(_alone, [0], lambda item: (str(tmp_path),), print, print,
                                  max_retries=0, max_in_flight=0)
