"""Benchmark missions as tasks: in this process, on a local pool of worker processes, or on a Dask
cluster (``--cluster tcp://HOST:8786``).

A task is one mission (one simulator process and one daemon process over loopback on the machine
that runs it) and reserves the cores it keeps busy through the Dask worker resource ``cores``
(:data:`MISSION_CORES` per unit of speedup; docs/cluster.md gives the measurement). A task whose
worker is lost (its process died) or that raises is submitted once more; its row says how many
attempts it took (``attempts``) and why the first failed (``first_error``), and a task that fails
twice becomes its bench's error row (``error``) instead of ending the sweep. Rows come back in the
order of the tasks, whatever order they finished in, with ``worker`` (``host:pid`` of the process
that ran the mission: its report directory is on that host's disk).

Dask is optional (the ``cluster`` extra): without ``--cluster`` and with one worker the missions run
one after another in this process, as they always did, and Dask is not imported.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

log = logging.getLogger(__name__)

# Cores one mission keeps busy at real time: 1.13 measured for a medium rover mission (simulator
# 0.68, daemon 0.45, docs/clock.md), with headroom for a start-up's compile and a copter's renderer.
# At a speedup K the simulator and the daemon do K times the work per wall second.
MISSION_CORES = 1.25
CONNECT_TIMEOUT_S = 10.0  # reaching the scheduler
WORKERS_TIMEOUT_S = 60.0  # a scheduler without a worker that can take a mission
ATTEMPTS = 2  # a failed or lost task is run once more


class ClusterError(Exception):
    """The cluster cannot run the tasks (no scheduler at the address, no worker with the cores)."""


@dataclass(frozen=True)
class Task:
    """``fn(*args)`` returns the task's row (a dict); ``failed`` is the row it gets after failing
    every attempt (with ``error`` added); ``label`` names it in messages."""

    fn: Callable[..., dict[str, Any]]
    args: tuple[Any, ...]
    label: str
    failed: dict[str, Any] = field(default_factory=dict)
    cores: float = MISSION_CORES


def mission_cores(speedup: float) -> float:
    """The cores a mission at ``speedup`` times real time keeps busy."""
    return round(MISSION_CORES * max(float(speedup), 1.0), 2)


def cluster_address(text: str) -> str:
    """``tcp://HOST:PORT`` or ``HOST:PORT`` (argparse type of ``--cluster``)."""
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    host, _, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT (a Dask scheduler), got {text!r}")
    return f"{scheme}://{host}:{port}"


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return n


def add_cluster_args(ap: argparse.ArgumentParser) -> None:
    """``--cluster ADDRESS`` and ``--workers N`` (the mission benchmarks)."""
    ap.add_argument("--cluster", type=cluster_address, default=None, metavar="ADDRESS",
                    help="run the missions on this Dask scheduler's workers (tcp://HOST:8786; each mission reserves "
                         "its cores through the worker resource 'cores', docs/cluster.md)")
    ap.add_argument("--workers", type=positive_int, default=1, metavar="N",
                    help="without --cluster: run N missions at a time on a local pool of worker processes "
                         "(default 1: one after another in this process; each mission keeps about "
                         f"{MISSION_CORES} cores busy at real time)")


def run_tasks(tasks: list[Task], cluster: str | None = None, workers: int = 1,
              on_row: Callable[[int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run every task, each failed one once more, and return their rows in the order of ``tasks``.
    ``on_row(index, row)`` is called as each task settles. Raises :class:`ClusterError` when the
    cluster cannot run them at all."""
    if cluster is not None and workers != 1:
        raise ClusterError("--workers N sizes the local pool; with --cluster the scheduler's workers run the missions")
    rows: list[dict[str, Any] | None] = [None] * len(tasks)

    def settle(i: int, row: dict[str, Any]) -> None:
        rows[i] = row
        if on_row is not None:
            on_row(i, row)

    if cluster is None and workers == 1:
        for i, task in enumerate(tasks):
            errors: list[str] = []
            done = None
            while done is None and len(errors) < ATTEMPTS:
                try:
                    done = _call(task.fn, task.args)
                except Exception as e:  # a mission's crash is its row, not the sweep's end
                    log.exception("task %s failed (attempt %d)", task.label, len(errors) + 1)
                    errors.append(_short(e))
            settle(i, _row(task, done, errors))
    else:
        _run_on_dask(tasks, cluster, workers, settle)
    return [r for r in rows if r is not None]


def _call(fn: Callable[..., dict[str, Any]], args: tuple[Any, ...]) -> tuple[dict[str, Any], str]:
    """What a worker runs: the task and where it ran."""
    return fn(*args), f"{socket.gethostname()}:{os.getpid()}"


def _row(task: Task, done: tuple[dict[str, Any], str] | None, errors: list[str]) -> dict[str, Any]:
    extra: dict[str, Any] = {"attempts": len(errors) + (done is not None)}
    if errors:
        extra["first_error"] = errors[0]
    if done is None:
        return {**task.failed, "error": errors[-1], **extra, "worker": None}
    return {**done[0], **extra, "worker": done[1]}


def _short(e: BaseException) -> str:
    from_worker = getattr(e, "last_worker", None)  # distributed.KilledWorker
    if from_worker is not None:
        return f"worker {getattr(from_worker, 'address', from_worker)} lost (its process died while running the task)"
    return f"{type(e).__name__}: {e}"[:300]


def _run_on_dask(tasks: list[Task], cluster: str | None, workers: int,
                 settle: Callable[[int, dict[str, Any]], None]) -> None:
    try:
        import dask
        from distributed import Client, LocalCluster, as_completed
    except ImportError as e:
        raise ClusterError(f"--cluster and --workers need Dask ({e}): pip install 'companion-nav[cluster]'") from e
    logging.getLogger("distributed").setLevel(logging.WARNING)  # its start and stop chatter; deaths are warnings
    cores = max((t.cores for t in tasks), default=MISSION_CORES)
    # the scheduler must not retry a task whose worker died by itself: we count and resubmit it
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        local = None
        try:
            if cluster is None:
                local = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                     scheduler_port=0, dashboard_address=None, memory_limit=0,
                                     resources={"cores": cores}, silence_logs=logging.ERROR)
                address = local.scheduler_address
            else:
                address = cluster
                _probe(address)
            try:
                client = Client(address, timeout=CONNECT_TIMEOUT_S)
            except OSError as e:  # it listens but does not speak Dask, or the handshake timed out
                raise ClusterError(f"no Dask scheduler answers at {address} (--cluster): {e}") from e
            with client:
                client.run_on_scheduler(_no_scheduler_retries)
                _gather(client, as_completed, tasks, address, cores, settle)
        finally:
            if local is not None:
                local.close()


def _probe(address: str) -> None:
    """A refused or unreachable address fails at once with the system's reason (Dask's client
    would retry until its timeout and then only say it timed out)."""
    host, _, port = address.partition("://")[2].rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ClusterError(f"cannot reach the Dask scheduler at {address} (--cluster): "
                           f"{e.strerror or type(e).__name__}") from e


def _no_scheduler_retries(dask_scheduler: Any) -> None:
    dask_scheduler.allowed_failures = 0


def _slots(client: Any, cores: float) -> int:
    """How many missions of ``cores`` the cluster's workers can run at once."""
    info = client.scheduler_info()["workers"]  # every worker (a synchronous client fetches them)
    return sum(int(w.get("resources", {}).get("cores", 0.0) // cores) for w in info.values())


def _gather(client: Any, as_completed: Any, tasks: list[Task], address: str, cores: float,
            settle: Callable[[int, dict[str, Any]], None]) -> None:
    try:
        client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
    except TimeoutError as e:
        raise ClusterError(f"the Dask scheduler at {address} has no worker (waited {WORKERS_TIMEOUT_S:.0f} s)") from e
    slots = _slots(client, cores)
    if slots == 0:
        raise ClusterError(f"no worker of the Dask scheduler at {address} offers {cores} cores for a mission: "
                           f"start workers with --resources cores=K, K >= {cores} (docs/cluster.md)")
    errors: dict[int, list[str]] = {i: [] for i in range(len(tasks))}
    queue = list(range(len(tasks)))
    running = as_completed()
    index: dict[str, int] = {}

    def submit(i: int) -> None:
        t = tasks[i]
        key = f"{t.label}-attempt{len(errors[i]) + 1}-{uuid.uuid4().hex[:8]}"
        fut = client.submit(_call, t.fn, t.args, key=key, pure=False, resources={"cores": t.cores})
        index[fut.key] = i
        running.add(fut)

    # no more in flight than the workers' cores take: a task waiting at a worker that dies would
    # count as lost without having run
    while queue and running.count() < slots:
        submit(queue.pop(0))
    for fut in running:
        i = index.pop(fut.key)
        if fut.status == "finished":
            settle(i, _row(tasks[i], fut.result(), errors[i]))
        else:
            try:
                exc: BaseException = fut.exception()
            except BaseException as e:  # cancelled: its worker's scheduler forgot it
                exc = e
            errors[i].append(_short(exc))
            log.warning("task %s failed (attempt %d): %s", tasks[i].label, len(errors[i]), errors[i][-1])
            if len(errors[i]) < ATTEMPTS:
                queue.insert(0, i)
            else:
                settle(i, _row(tasks[i], None, errors[i]))
        fut.release()
        slots = max(_slots(client, cores), 1)  # workers may have joined or left
        while queue and running.count() < slots:
            submit(queue.pop(0))
