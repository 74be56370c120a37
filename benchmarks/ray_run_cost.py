"""What a run costs inside a Ray worker against a process-pool worker, measured side by side.

One Ray worker (a local runtime with 2 CPUs) and one spawned pool process build the same
controller, wait for each other, then run the same episodes at the same time, so that both
share whatever else loads the machine (other jobs, Ray's own processes). Per episode each
reports its wall time, its thread CPU time and its involuntary context switches
(``EpisodeResult.wall_time_s``, ``cpu_time_s``, ``involuntary_context_switches``); the first
episode of each process is reported apart from the rest (a fresh process). Every round starts
a fresh Ray runtime and a fresh pool process.

Then, over ``--census-s`` seconds with two CPU-bound Ray tasks running, the wake-ups of every
thread of the local runtime (voluntary context switches, read from /proc), by process and
thread name: each is a chance to preempt a run.

    python benchmarks/ray_run_cost.py --rounds 3 --episodes 5    # about 3 min here

Linux only (per-thread usage, /proc).
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures as futures
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from fbmpc_gym.evaluation.backends import RaySession


def side(name: str, barrier_dir: str, controller: str, episodes: int, max_steps: int) -> dict:
    """Build ``controller`` (PID on, paper preset), wait for the other side, run ``episodes``
    episodes (tilt 4°, seeds 0..) and return their figures."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from fbmpc_gym import ENV_ID  # noqa: PLC0415
    from fbmpc_gym.evaluation.episodes import run_episode  # noqa: PLC0415
    from fbmpc_gym.evaluation.registry import make_study_env, resolve_controller  # noqa: PLC0415

    spec = resolve_controller(controller)
    env = make_study_env(spec, True, "paper", ENV_ID)
    policy = spec.build(env)
    Path(barrier_dir, name).touch()
    while len(list(Path(barrier_dir).iterdir())) < 2:
        time.sleep(0.01)
    rows = []
    for seed in range(episodes):
        r = run_episode(env, policy, seed=seed, options={"tilt_deg": 4.0}, max_steps=max_steps)
        rows.append({"wall": r.wall_time_s, "cpu": r.cpu_time_s,
                     "switches": r.involuntary_context_switches, "ok": r.ok})
    env.close()
    return {"pid": os.getpid(), "threads": len(os.listdir("/proc/self/task")), "rows": rows}


def one_round(args: argparse.Namespace) -> dict[str, dict]:
    """A fresh Ray runtime and a fresh pool process, running side by side."""
    barrier = tempfile.mkdtemp(prefix="fbmpc-barrier-")
    context = multiprocessing.get_context("spawn")
    with RaySession(num_cpus=2) as session, \
            futures.ProcessPoolExecutor(1, mp_context=context) as pool:
        ray = session.ray
        task = ray.remote(num_cpus=1)(side).remote("ray", barrier, args.controller, args.episodes,
                                                   args.max_steps)
        pooled = pool.submit(side, "pool", barrier, args.controller, args.episodes, args.max_steps)
        return {"ray": ray.get(task), "pool": pooled.result()}


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _threads(pids: list[int]) -> dict[tuple[int, int], tuple[str, str, int]]:
    """(pid, tid) -> (process kind, thread name, voluntary switches) of ``pids``' threads."""
    out = {}
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
            kind = next((k for k in ("gcs_server", "raylet", "log_monitor", "dashboard",
                                     "runtime_env", "ray::") if k in cmd), "driver" if pid == os.getpid()
                        else cmd.split(" ")[0].rsplit("/", 1)[-1])
            for tid in os.listdir(f"/proc/{pid}/task"):
                status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
                voluntary = int(status.split("\nvoluntary_ctxt_switches:")[1].split()[0])
                name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
                out[(pid, int(tid))] = (kind, name, voluntary)
        except (OSError, IndexError):
            continue
    return out


def _descendants(root: int) -> list[int]:
    children = collections.defaultdict(list)
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            children[ppid].append(int(entry))
    out, stack = [], [root]
    while stack:
        for child in children[stack.pop()]:
            out.append(child)
            stack.append(child)
    return out


def _spin(seconds: float) -> int:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass
    return os.getpid()


def census(seconds: float) -> None:
    """Print the wake-ups per second of the local runtime's threads while two tasks spin."""
    with RaySession(num_cpus=2) as session:
        ray = session.ray
        spin = ray.remote(num_cpus=1)(_spin)
        busy = set(ray.get([spin.remote(0.5) for _ in range(2)]))  # both workers up
        time.sleep(2.0)
        before = _threads([os.getpid(), *_descendants(os.getpid())])
        start = time.perf_counter()
        ray.get([spin.remote(seconds) for _ in range(2)])
        elapsed = time.perf_counter() - start
        after = _threads([os.getpid(), *_descendants(os.getpid())])
    by_kind: collections.Counter = collections.Counter()
    by_thread: collections.Counter = collections.Counter()
    for key, (kind, name, voluntary) in after.items():
        if key[0] in busy and key[0] == key[1]:
            continue  # the spinning main threads themselves
        woke = voluntary - before.get(key, (kind, name, 0))[2]
        by_kind[kind] += woke
        by_thread[(kind, name)] += woke
    total = sum(by_kind.values())
    print(f"\nwake-ups of the local Ray runtime's {len(after)} threads while 2 tasks spin: "
          f"{total / elapsed:.0f}/s")
    print("| process | wake-ups/s |\n|---|---|")
    for kind, n in by_kind.most_common():
        print(f"| {kind} | {n / elapsed:.0f} |")
    print("busiest threads: " + ", ".join(f"{k}/{t} {n / elapsed:.0f}/s"
                                          for (k, t), n in by_thread.most_common(6)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="classical")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per process and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=3000, help="steps per episode (2 ms each)")
    parser.add_argument("--census-s", type=float, default=10.0, help="0 skips the census")
    args = parser.parse_args()
    if not sys.platform.startswith("linux"):
        print("Linux only", file=sys.stderr)
        return 2
    figures: dict[str, dict[str, list[float]]] = {
        s: collections.defaultdict(list) for s in ("ray", "pool")}
    for n in range(args.rounds):
        result = one_round(args)
        for name, out in result.items():
            rows = out["rows"]
            assert all(r["ok"] for r in rows), f"a {name} episode failed"
            figures[name]["first_cpu"].append(rows[0]["cpu"])
            figures[name]["first_wall"].append(rows[0]["wall"])
            for r in rows[1:]:
                figures[name]["cpu"].append(r["cpu"])
                figures[name]["wall"].append(r["wall"])
                figures[name]["waited"].append(r["wall"] - r["cpu"])
                figures[name]["switches"].append(r["switches"])
            figures[name]["threads"].append(out["threads"])
        cpus = {name: ", ".join(f"{r['cpu']:.2f}" for r in out["rows"]) for name, out in result.items()}
        print(f"round {n + 1}: CPU per episode ray {cpus['ray']} s; pool {cpus['pool']} s", flush=True)
    print(f"\n{args.controller}, PID on, {args.max_steps} steps; {args.rounds} rounds x "
          f"{args.episodes} episodes, a Ray worker and a pool process side by side; medians:")
    print("| process | first episode CPU (s) | first episode wall (s) | later episodes CPU (s) "
          "| wall (s) | wall − CPU (s) | preemptions | OS threads |\n|---|---|---|---|---|---|---|---|")
    for name in ("ray", "pool"):
        f = figures[name]
        print(f"| {name} | {_median(f['first_cpu']):.3f} | {_median(f['first_wall']):.3f} | "
              f"{_median(f['cpu']):.3f} | {_median(f['wall']):.3f} | {_median(f['waited']):.3f} | "
              f"{_median(f['switches']):.0f} | {_median(f['threads']):.0f} |")
    if args.census_s > 0:
        census(args.census_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
