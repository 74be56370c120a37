"""Running study tasks on Ray: a local Ray runtime or a cluster (the ``distributed`` extra).

This module knows nothing about studies (:func:`stop_pool` and :func:`exclusive_lock` serve
the process pool too): it connects to Ray (:class:`RaySession`), checks
that every node writes to a directory the driver reads (:meth:`RaySession.check_store`), runs
a function once on every node (:meth:`RaySession.on_each_node`, e.g. to build the compiled
libraries there before any run starts) and runs one task per item, reporting each result or
the reason it was lost (:meth:`RaySession.map_unordered`). :mod:`fbmpc_gym.evaluation.studies`
uses it for ``run_study(..., backend="ray")``.

A local Ray runtime started here listens on the loopback interface only: Ray would otherwise
advertise and bind the machine's network address even for a one-machine runtime.
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import dataclasses
import multiprocessing
import os
import socket
import time
import uuid
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

__all__ = [
    "DISTRIBUTED_EXTRA",
    "LOOPBACK_ENV",
    "StoreNotShared",
    "NodeResult",
    "RaySession",
    "exclusive_lock",
    "import_ray",
    "map_on_pool",
    "stop_pool",
    "summarise_nodes",
]

DISTRIBUTED_EXTRA = "distributed"
"""The optional-dependency extra of fbmpc-gym that installs Ray."""

LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch (read when ``ray`` is imported) that keeps a runtime on 127.0.0.1: set to
"0", Ray advertises and binds the loopback address only, and refuses worker nodes (as on
macOS and Windows). Set while :class:`RaySession` starts a local runtime, never for a
cluster."""

_PROBE_PREFIX = ".fbmpc-store-probe-"


class StoreNotShared(ValueError):
    """A Ray node cannot write to the study directory, or writes where the driver does not
    read (the store is not on storage that every node sees)."""


def import_ray() -> Any:
    """Import ``ray``.

    :raises ImportError: naming the extra to install if ``ray`` is missing.
    """
    try:
        import ray  # noqa: PLC0415 - optional dependency
    except ImportError as exc:
        raise ImportError(
            f"--backend ray needs the ray package: pip install 'fbmpc-gym[{DISTRIBUTED_EXTRA}]' "
            f"({exc})"
        ) from None
    return ray


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created) for the ``with`` block: processes on
    one machine, or on machines sharing the file over NFSv4, take turns. Without ``fcntl``
    (Windows) the block runs unlocked."""
    try:
        import fcntl  # noqa: PLC0415 - POSIX only
    except ImportError:  # pragma: no cover
        yield
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def stop_pool(pool: futures.ProcessPoolExecutor) -> None:
    """Cancel the calls still queued in ``pool`` and end its worker processes now (SIGTERM),
    for a driver that stops on Ctrl-C.

    Left to itself the pool would not stop: leaving its ``with`` block first runs every call
    already submitted, and a worker whose call ended with the KeyboardInterrupt of a terminal's
    Ctrl-C goes on with the next call (up to one per worker is handed over in advance, where
    it cannot be cancelled)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14 (shuts down too)
    if terminate is not None:
        terminate()
        return
    # older Pythons have no public way to end the workers of a running pool; shutdown()
    # forgets them, so they are looked up first
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        with contextlib.suppress(Exception):
            process.terminate()


def map_on_pool(
    fn: Callable[..., Any],
    items: Sequence[Any],
    args: Callable[[Any], tuple],
    on_done: Callable[[Any, Any], None],
    on_lost: Callable[[Any, str], None],
    *,
    workers: int,
    initializer: Callable[[], None] | None = None,
    max_retries: int = 1,
) -> None:
    """Run ``fn(*args(item))`` for every item in spawned worker processes, ``workers`` at a
    time, and report each item as it ends: the process pool's counterpart of
    :meth:`RaySession.map_unordered`.

    A worker process that dies breaks its pool; the items it took are run again in a new pool,
    up to ``max_retries`` times each, then reported lost. Ctrl-C (or any other exception in
    the driver) stops the pool at once (:func:`stop_pool`) and propagates.

    :param on_done: ``on_done(item, result)`` for a call that returned.
    :param on_lost: ``on_lost(item, reason)`` for an item whose worker died ``max_retries + 1``
        times, or whose call raised (or could not be sent: an unpicklable argument); the
        reason says which.
    :param initializer: run once in each worker process before its first call.
    """
    attempts: dict[int, int] = {}
    queue = list(enumerate(items))
    context = multiprocessing.get_context("spawn")
    while queue:
        batch, queue = queue, []
        with futures.ProcessPoolExecutor(max_workers=min(workers, len(batch)), mp_context=context,
                                         initializer=initializer) as pool:
            submitted = {pool.submit(fn, *args(item)): (index, item) for index, item in batch}
            try:
                for future in futures.as_completed(submitted):
                    index, item = submitted[future]
                    try:
                        on_done(item, future.result())
                    except BrokenProcessPool:
                        attempts[index] = attempts.get(index, 0) + 1
                        if attempts[index] <= max_retries:
                            queue.append((index, item))
                        else:
                            on_lost(item, f"worker process died {attempts[index]} time(s)")
                    except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable argument
                        on_lost(item, f"worker error: {type(exc).__name__}: {exc}")
            except BaseException:  # Ctrl-C: stop the pool now, not after the queued calls
                stop_pool(pool)
                raise


WORKER_NICENESS_ENV = "RAY_worker_niceness"
"""Ray's setting (read by the raylet when it starts) of its worker processes' nice value.
Ray's default is 15, which makes a study's workers yield to every other job on a shared
machine while the process pool runs at the user's priority. A local runtime that
:class:`RaySession` starts uses 0, the pool's priority, unless the user set it; on a cluster,
``ray start`` decides (``RAY_worker_niceness=0 ray start ...``)."""


@contextlib.contextmanager
def _environment_default(name: str, value: str) -> Iterator[None]:
    """Set the environment variable ``name`` to ``value`` for the ``with`` block, unless the
    user set it (then it is left alone)."""
    user_value = os.environ.get(name)
    if user_value is None:
        os.environ[name] = value
    try:
        yield
    finally:
        if user_value is None:
            os.environ.pop(name, None)


@contextlib.contextmanager
def _loopback_only() -> Iterator[None]:
    """Start a local runtime on 127.0.0.1: :data:`LOOPBACK_ENV` for the processes Ray starts
    (unless the user set it), and Ray's flag read from it, which ``import ray`` has already
    evaluated in this process."""
    from ray._private import ray_constants  # noqa: PLC0415 - no public switch exists

    flag = ray_constants.ENABLE_RAY_CLUSTER
    if os.environ.get(LOOPBACK_ENV) is None:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        with _environment_default(LOOPBACK_ENV, "0"):
            yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = flag


def _write_probe(directory: str, name: str, token: str) -> dict[str, Any]:
    """Task body of :meth:`RaySession.check_store`: write ``token`` to ``directory/name``."""
    path = Path(directory) / name
    try:
        tmp = path.with_name(name + ".tmp")
        tmp.write_text(token)
        os.replace(tmp, path)
    except OSError as exc:
        return {"host": socket.gethostname(), "error": f"{type(exc).__name__}: {exc}"}
    return {"host": socket.gethostname(), "error": None}


def _timed_call(fn: Callable[..., Any], args: tuple) -> dict[str, Any]:
    """Task body of :meth:`RaySession.on_each_node`: ``fn(*args)`` and its wall time, s."""
    start = time.perf_counter()
    value = fn(*args)
    return {"host": socket.gethostname(), "pid": os.getpid(), "value": value,
            "seconds": time.perf_counter() - start}


def _call_here(fn: Callable[..., Any], args: tuple) -> tuple[Any, str]:
    """Task body of :meth:`RaySession.map_unordered`: ``fn(*args)`` and the id of the node
    that ran it."""
    import ray  # noqa: PLC0415 - runs in a Ray worker

    return fn(*args), ray.get_runtime_context().get_node_id()


@dataclasses.dataclass(frozen=True)
class NodeResult:
    """What a function run by :meth:`RaySession.on_each_node` did on one node."""

    node_id: str
    """Ray's node id (hex)."""
    address: str
    """The node's IP address as Ray knows it."""
    value: Any
    """The function's return value (None if it raised)."""
    seconds: float
    """Wall time from submitting the task to its result, s (includes a worker's start)."""
    error: str | None
    """The exception, as ``Type: message``, if the function raised or its worker died."""


class RaySession:
    """A connection to Ray for the duration of a ``with`` block.

    If Ray is already initialised in this process (a test's ``ray.init``, a user's script),
    the session uses that connection and leaves it open; otherwise it starts a local runtime
    with ``num_cpus`` CPUs (``address=None``) or connects to the cluster at ``address``
    (``"auto"`` or ``"HOST:PORT"`` of a ``ray start --head``), and shuts it down on exit.

    :param address: None (a local runtime), ``"auto"`` or ``"HOST:PORT"``.
    :param num_cpus: CPUs of a local runtime (>= 1); ignored for a cluster.
    :raises ValueError: on an ``address`` that is neither.
    :raises ImportError: if ``ray`` is not installed.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        if address is not None and address != "auto":
            host, sep, port = address.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"--address must be auto or HOST:PORT (a ray head's), got {address!r}")
        if num_cpus is not None and (not isinstance(num_cpus, int) or num_cpus < 1):
            raise ValueError(f"num_cpus must be an int >= 1, got {num_cpus!r}")
        self.address = address
        self.num_cpus = num_cpus
        self.ray = import_ray()
        self._owned = False

    def __enter__(self) -> "RaySession":
        ray = self.ray
        if not ray.is_initialized():
            if self.address is None:
                # "local": a new runtime, even if the machine runs a cluster that
                # RAY_ADDRESS or Ray's last-cluster file would point ray.init at
                with _loopback_only(), _environment_default(WORKER_NICENESS_ENV, "0"):
                    ray.init(address="local", num_cpus=self.num_cpus, include_dashboard=False,
                             _node_ip_address="127.0.0.1", log_to_driver=True,
                             configure_logging=False)
            else:
                try:
                    ray.init(address=self.address, log_to_driver=True, configure_logging=False)
                except ConnectionError as exc:
                    raise ConnectionError(
                        f"--address {self.address}: cannot connect to a Ray cluster there ({exc}); "
                        "start one with `ray start --head` (README, Study on a cluster)"
                    ) from None
            self._owned = True
        return self

    def __exit__(self, *exc_info: Any) -> None:
        if self._owned:
            self.ray.shutdown()
            self._owned = False

    # ------------------------------------------------------------------ cluster facts
    def nodes(self) -> list[dict[str, Any]]:
        """The alive nodes that have CPUs: ``{"node_id", "address", "cpus"}`` each."""
        return [
            {"node_id": n["NodeID"], "address": n["NodeManagerAddress"],
             "cpus": int(n["Resources"].get("CPU", 0))}
            for n in self.ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) >= 1
        ]

    def cpus(self) -> int:
        """CPUs of the alive nodes together."""
        return sum(n["cpus"] for n in self.nodes())

    def _on_node(self, node_id: str) -> Any:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy  # noqa: PLC0415

        return NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)

    # ------------------------------------------------------------------ per-node work
    def on_each_node(self, fn: Callable[..., Any], *args: Any) -> list[NodeResult]:
        """Run ``fn(*args)`` once on every alive node (all nodes at once) and wait for all.

        ``fn`` must be importable on the nodes (a module-level function of an installed
        package). Exceptions and dead workers are returned in :attr:`NodeResult.error`.
        """
        task = self.ray.remote(num_cpus=1, max_retries=0)(_timed_call)
        nodes = self.nodes()
        start = time.perf_counter()
        refs = [task.options(scheduling_strategy=self._on_node(n["node_id"])).remote(fn, args)
                for n in nodes]
        results = []
        pending = dict(zip(refs, nodes))
        while pending:
            ready, _ = self.ray.wait(list(pending), num_returns=1)
            node = pending.pop(ready[0])
            elapsed = time.perf_counter() - start
            try:
                out = self.ray.get(ready[0])
                results.append(NodeResult(node["node_id"], node["address"], out["value"], elapsed, None))
            except Exception as exc:  # noqa: BLE001 - reported per node
                results.append(NodeResult(node["node_id"], node["address"], None, elapsed,
                                          f"{type(exc).__name__}: {_first_line(exc)}"))
        return results

    def check_store(self, directory: str | os.PathLike) -> None:
        """Check that a task on every node can write to ``directory`` and that this process
        reads back what it wrote (the store is shared).

        :raises StoreNotShared: naming the node, the directory and what went wrong.
        """
        directory = str(Path(directory).resolve())
        task = self.ray.remote(num_cpus=0, max_retries=0)(_write_probe)
        probes = []
        for node in self.nodes():
            name, token = f"{_PROBE_PREFIX}{uuid.uuid4().hex}", uuid.uuid4().hex
            ref = task.options(scheduling_strategy=self._on_node(node["node_id"])).remote(
                directory, name, token)
            probes.append((node, name, token, ref))
        problems = []
        for node, name, token, ref in probes:
            where = f"node {node['address']} ({node['node_id'][:8]})"
            try:
                out = self.ray.get(ref)
            except Exception as exc:  # noqa: BLE001
                problems.append(f"{where}: the probe task failed: {type(exc).__name__}: {_first_line(exc)}")
                continue
            path = Path(directory) / name
            if out["error"] is not None:
                problems.append(f"{where} (host {out['host']}) cannot write there: {out['error']}")
            elif not path.is_file() or path.read_text() != token:
                problems.append(f"{where} (host {out['host']}) wrote a file this process does not see")
            with contextlib.suppress(OSError):
                path.unlink()
        if problems:
            raise StoreNotShared(
                f"--out: {directory!r} is not a store every Ray node shares: " + "; ".join(problems)
                + ". Put --out on storage mounted at the same path on every node (NFS, a "
                "cluster file system)"
            )

    # ------------------------------------------------------------------ tasks
    def map_unordered(
        self,
        fn: Callable[..., Any],
        items: Sequence[Any],
        args: Callable[[Any], tuple],
        on_done: Callable[[Any, Any], None],
        on_lost: Callable[[Any, str], None],
        *,
        max_retries: int,
        max_in_flight: int | None = None,
    ) -> dict[str, Any]:
        """Run ``fn(*args(item))`` as one Ray task (1 CPU) per item, in as many at a time as
        the cluster has CPUs, and report each item as it ends.

        Items are submitted in their order and at most ``max_in_flight`` tasks exist at a
        time (default: twice the cluster's CPUs, so that no CPU waits for the driver), not
        all at once: the driver and Ray then hold a few task specs, not one per item of a
        large study, and Ctrl-C has only those to cancel.

        :param on_done: ``on_done(item, result)`` for a task that returned.
        :param on_lost: ``on_lost(item, reason)`` for a task whose worker died ``max_retries
            + 1`` times (killed, out of memory, its node lost) or that raised (``fn`` should
            not); the reason names what Ray reported.
        :param max_retries: re-runs of a task after its worker died (Ray's ``max_retries``),
            >= 0; an exception raised by ``fn`` is never retried.
        :param max_in_flight: tasks submitted and not yet ended, >= 1; None = 2 x the CPUs.
        :return: ``{"tasks", "lost", "wall_time_s", "per_node"}``, ``per_node`` the number of
            tasks that returned, by node address.
        :raises KeyboardInterrupt: after cancelling (and killing) every task not yet ended.
        """
        if not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be an int >= 0, got {max_retries!r}")
        if max_in_flight is not None and (not isinstance(max_in_flight, int) or max_in_flight < 1):
            raise ValueError(f"max_in_flight must be an int >= 1 or None, got {max_in_flight!r}")
        ray = self.ray
        # SPREAD: without it Ray keeps feeding the workers it already leased (the local node)
        task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False,
                          scheduling_strategy="SPREAD")(_call_here)
        addresses = {n["node_id"]: n["address"] for n in self.nodes()}
        window = max_in_flight if max_in_flight is not None else max(1, 2 * self.cpus())
        start = time.perf_counter()
        queue = list(items)[::-1]  # popped from the end: in the items' order
        pending: dict[Any, Any] = {}
        lost = 0
        per_node: dict[str, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < window:
                    item = queue.pop()
                    pending[task.remote(fn, args(item))] = item
                ready, _ = ray.wait(list(pending), num_returns=1)
                item = pending.pop(ready[0])
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayTaskError as exc:
                    lost += 1
                    on_lost(item, f"worker error: {_first_line(exc.cause if exc.cause else exc)}")
                except ray.exceptions.RayError as exc:  # worker crashed, OOM, node died
                    lost += 1
                    on_lost(item, f"worker process died {max_retries + 1} time(s) (max_retries="
                                  f"{max_retries}): {type(exc).__name__}: {_first_line(exc)}")
                else:
                    value, node_id = result
                    where = addresses.get(node_id, node_id)
                    per_node[where] = per_node.get(where, 0) + 1
                    on_done(item, value)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
        return {"tasks": len(items), "lost": lost, "wall_time_s": time.perf_counter() - start,
                "per_node": per_node}


def _first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (Ray's carry whole tracebacks)."""
    if isinstance(exc, BaseException) and not str(exc).strip():
        return type(exc).__name__
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0][:300] if lines else type(exc).__name__


def summarise_nodes(results: Sequence[NodeResult]) -> list[Mapping[str, Any]]:
    """:class:`NodeResult` s as JSON-ready dicts (for ``last_invocation.json``)."""
    return [dataclasses.asdict(r) for r in results]
