"""Executors schedule a study's batches on worker processes and hand their outcomes to the driver.

The work itself is :func:`morphcomp.studies.workers.execute` (a batch of runs: one run for the ``evogym``
backend, a task and architecture's runs for ``fast``); an executor only decides where and when.

* :class:`LocalExecutor` starts one process per batch, at most ``workers`` at a time. A process per
  batch, rather than a long-lived pool, means a segfault or an out-of-memory kill takes down only
  that batch, and the driver knows which one it was.
* :class:`RayExecutor` submits each batch as a Ray task (``num_cpus=1``), retried by Ray when its
  worker dies; a batch that keeps killing its worker fails its runs with Ray's reason. The local
  instance it starts without an address listens on loopback only and dies with the driver.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from typing import Any, Protocol

from morphcomp.children import python_command, safe_path_environment, working_folder
from morphcomp.errors import MorphcompError, describe_exit, first_line
from morphcomp.fileio import process_alive
from morphcomp.studies.workers import PRELOAD_MODULES, BatchJob, BatchOutcome, Worker, execute


def _exit_with_driver(lifeline: multiprocessing.connection.Connection) -> None:
    """SIGKILLs this process as soon as the driver's end of ``lifeline`` closes, which the kernel
    does when the driver dies, however it dies, so that a killed driver leaves no orphaned batch
    burning the cores its restart needs or writing the checkpoint folder its retry resumes from.

    The parent-death signal cannot do this: a worker's parent is the forkserver, and the forkserver
    lives as long as any worker does, since each holds the write end of the forkserver's own
    lifeline."""

    def watch() -> None:
        with suppress(EOFError, OSError):
            lifeline.recv_bytes()  # the driver never writes: this returns only by raising
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="morphcomp-lifeline", daemon=True).start()


def _local_child(
    worker: Worker,
    task: BatchJob,
    conn: multiprocessing.connection.Connection,
    lifeline: multiprocessing.connection.Connection,
) -> None:
    _exit_with_driver(lifeline)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    conn.send(worker(task))
    conn.close()


class Executor(Protocol):
    """What the study driver needs of an executor: run every task, calling back in the driver."""

    def run(
        self,
        tasks: Iterable[BatchJob],
        *,
        on_start: Callable[[BatchJob], None],
        on_outcome: Callable[[BatchOutcome], None],
    ) -> None: ...


class LocalExecutor:
    """Runs each task in its own process, ``workers`` at a time.

    Args:
        workers: concurrent processes; default one per core.
        worker: the function run in each process (tests substitute one that crashes).
    """

    def __init__(self, *, workers: int | None = None, worker: Worker = execute) -> None:
        if workers is not None and workers < 1:
            raise MorphcompError(f"workers must be a positive integer, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.worker = worker
        # forkserver: no inherited locks or torch threads from the driver. The server imports the
        # heavy modules once, so each run's process starts in milliseconds instead of seconds.
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(
            ["morphcomp.studies.executors", "morphcomp.studies.workers", *PRELOAD_MODULES]
        )

    def run(
        self,
        tasks: Iterable[BatchJob],
        *,
        on_start: Callable[[BatchJob], None],
        on_outcome: Callable[[BatchOutcome], None],
    ) -> None:
        """Runs every task; calls ``on_start`` before and ``on_outcome`` after each, in the driver."""
        queue = list(tasks)
        queue.reverse()
        if queue:
            # The forkserver is a `python -c` child, and every batch's process is forked from it.
            with safe_path_environment():
                multiprocessing.forkserver.ensure_running()
        # Per process: the task, the process, its result pipe and the driver's end of its lifeline.
        active: dict[Any, tuple[BatchJob, Any, multiprocessing.connection.Connection, Any]] = {}
        try:
            while queue or active:
                while queue and len(active) < self.workers:
                    task = queue.pop()
                    on_start(task)
                    receiver, sender = self._context.Pipe(duplex=False)
                    lifeline, held = self._context.Pipe(duplex=False)
                    process = self._context.Process(
                        target=_local_child, args=(self.worker, task, sender, lifeline), daemon=True
                    )
                    process.start()
                    sender.close()
                    lifeline.close()
                    active[process.sentinel] = (task, process, receiver, held)
                ready = multiprocessing.connection.wait(
                    [r for _, _, r, _ in active.values()] + list(active.keys())
                )
                for sentinel in list(active):
                    task, process, receiver, held = active[sentinel]
                    if receiver not in ready and sentinel not in ready:
                        continue
                    outcome = self._collect(task, process, receiver)
                    if outcome is None:
                        continue
                    del active[sentinel]
                    held.close()  # the process has exited: its lifeline has served
                    on_outcome(outcome)
        finally:
            for _, process, _, held in active.values():
                process.kill()
                process.join()
                held.close()

    @staticmethod
    def _collect(
        task: BatchJob, process: Any, receiver: multiprocessing.connection.Connection
    ) -> BatchOutcome | None:
        """The outcome of a finished process, or None while it is still sending."""
        if receiver.poll():
            try:
                outcome = receiver.recv()
            except (EOFError, OSError):
                outcome = None
            else:
                process.join()
                receiver.close()
                return outcome
        if process.is_alive():
            return None
        process.join()
        receiver.close()
        return task.failed(describe_exit(process.exitcode))


class RayExecutor:
    """Runs each task as a Ray task with ``num_cpus=1``.

    Args:
        address: an existing cluster (``auto``, ``ray://host:10001``, or ``host:6379``); None starts
            a local instance bound to 127.0.0.1 with the dashboard off, which does not outlive the
            driver (see :func:`_local_ray`).
        workers: CPUs of the local instance (ignored with ``address``); default all cores.
        max_retries: how often Ray restarts a run whose worker process died.
        worker: the function each task runs.
    """

    def __init__(
        self,
        *,
        address: str | None = None,
        workers: int | None = None,
        max_retries: int = 2,
        worker: Worker = execute,
    ) -> None:
        self.address = address
        self.workers = workers
        self.max_retries = max_retries
        self.worker = worker

    @contextmanager
    def _connected(self) -> Iterator[Any]:
        """Ray, connected while inside: to the instance this process already has (left running), to
        ``address`` (disconnected on leaving), or to a local instance (stopped on leaving)."""
        try:
            import ray
        except ImportError:
            raise MorphcompError("the ray executor needs Ray: pip install 'ray==2.60.0'") from None
        if ray.is_initialized():
            yield ray
        elif self.address:
            check_ray_address(self.address)
            try:
                with _neutral_start(), safe_path_environment():
                    ray.init(address=self.address, **_RAY_INIT)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise MorphcompError(
                    f"cannot connect to the Ray cluster at {self.address!r}: {first_line(err)}"
                ) from None
            try:
                yield ray
            finally:
                ray.shutdown()
        else:
            with _local_ray(ray, num_cpus=self.workers or os.cpu_count() or 1):
                yield ray

    def run(
        self,
        tasks: Iterable[BatchJob],
        *,
        on_start: Callable[[BatchJob], None],
        on_outcome: Callable[[BatchOutcome], None],
    ) -> None:
        """Runs every task; calls ``on_start`` when a task is handed to Ray and ``on_outcome`` as
        each ends.

        At most as many tasks as the cluster has CPUs are in flight, so the store's ``running``
        runs are the ones Ray is running, and a driver killed mid-study has charged an
        interruption only to those.
        """
        with self._connected() as ray:
            remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_ray_entry)
            capacity = max(1, int(ray.cluster_resources().get("CPU", 1)))
            queue = list(tasks)
            queue.reverse()
            pending = {}
            try:
                while queue or pending:
                    while queue and len(pending) < capacity:
                        task = queue.pop()
                        on_start(task)
                        pending[remote.remote(self.worker, task)] = task
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        task = pending.pop(ref)
                        try:
                            outcome = ray.get(ref)
                        except ray.exceptions.RayError as err:
                            reason = (
                                str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                            )
                            outcome = task.failed(f"{type(err).__name__}: {reason}")
                        on_outcome(outcome)
            finally:
                for ref in pending:
                    ray.cancel(ref, force=True)


# How long a cluster's address may take to accept a connection before it is called unreachable.
_CONNECT_TIMEOUT_S = 10.0


def check_ray_address(address: str) -> None:
    """Raises MorphcompError, within :data:`_CONNECT_TIMEOUT_S`, unless ``address`` is ``auto`` or a
    ``[ray://]host:port`` that accepts a TCP connection: given an unreachable one, ``ray.init``
    waits minutes, and given a malformed one it raises deep inside Ray."""
    if address == "auto":
        return
    where = address.removeprefix("ray://")
    host, _, port_text = where.rpartition(":")
    host = host.strip("[]")
    fix = "give host:port (e.g. 127.0.0.1:6379), ray://host:10001 or auto"
    if not host or not port_text.isdigit() or not 0 < int(port_text) < 65536 or "://" in where:
        raise MorphcompError(f"the Ray address {address[:80]!r} is not host:port: {fix}")
    try:
        with socket.create_connection((host, int(port_text)), timeout=_CONNECT_TIMEOUT_S):
            pass
    except (OSError, UnicodeError) as err:
        raise MorphcompError(
            f"cannot reach the Ray cluster at {address[:80]!r} ({first_line(err)}): start it, or {fix}"
        ) from None


_RAY_INIT = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
# The watchdog process's program; its arguments are the instance's temp dir and the driver's PID.
_WATCHDOG = "import sys; from morphcomp.studies.executors import _watch_ray_instance as w; w(sys.argv[1], int(sys.argv[2]))"
# How long the processes of a Ray instance whose driver is gone get to exit after SIGTERM.
_RAY_SIGTERM_GRACE_S = 2.0


@contextmanager
def _local_ray(ray: Any, *, num_cpus: int) -> Iterator[None]:
    """Starts a Ray instance of this machine alone, with a watchdog, and stops both on leaving.

    What ``ray.init(_node_ip_address="127.0.0.1")`` alone does not give:

    * Loopback only. Ray's servers (GCS, raylet, object manager, the workers' and the driver's
      gRPC servers, the agents) bind to loopback when the node's address is loopback, and to every
      interface otherwise; but ``ray.init`` replaces 127.0.0.1 by the machine's LAN address
      (``ray._private.services.resolve_ip_for_localhost``), unless ``ENABLE_RAY_CLUSTER`` of
      ``ray._private.ray_constants``, Ray's switch for single-machine Ray, is off. Ray reads that
      switch from ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` once, when it is imported (perhaps before
      this call), so it is turned off here, for the call only: a later ``ray.init(address=...)``
      in this process must still find the LAN address.
    * Nothing outlives the driver. Ray kills its direct children when the driver dies (Linux's
      parent-death signal), but not the agents the raylet starts: after a SIGKILL of the driver
      they wait about a minute for the dead GCS before exiting. So a watchdog process (see
      :func:`_watch_ray_instance`) ends the instance's remaining processes when the driver exits
      or dies. The instance gets its own temp dir, known before ``ray.init`` starts anything, by
      which the watchdog tells its processes from others.
    """
    from ray._private import ray_constants

    # Where Ray would put its own on Linux (RAY_TMPDIR, else TMPDIR, else /tmp: spilled objects go
    # there too), with a short name: Ray's Unix socket paths inside must stay under 108 bytes.
    temp_dir = tempfile.mkdtemp(prefix="morphcomp-ray-", dir=os.environ.get("RAY_TMPDIR"))
    watchdog = subprocess.Popen(
        python_command("-c", _WATCHDOG, temp_dir, str(os.getpid())),
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        start_new_session=True,  # a Ctrl-C or hang-up of the driver's terminal must not stop it first
    )
    try:
        cluster_default = ray_constants.ENABLE_RAY_CLUSTER
        ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            # Ray adds the driver's working folder to its workers' import path; here it is the
            # instance's own temp dir, which holds no code.
            with working_folder(temp_dir), safe_path_environment():
                ray.init(num_cpus=num_cpus, _node_ip_address="127.0.0.1", _temp_dir=temp_dir, **_RAY_INIT)
        finally:
            ray_constants.ENABLE_RAY_CLUSTER = cluster_default
        try:
            yield
        finally:
            ray.shutdown()
    finally:
        watchdog.communicate()  # closes its stdin, which it waits for; it ends any straggler and exits
        shutil.rmtree(temp_dir, ignore_errors=True)


@contextmanager
def _neutral_start() -> Iterator[None]:
    """Runs the block in an empty temporary folder, removed after it: Ray adds the driver's working
    folder to its workers' import path."""
    with tempfile.TemporaryDirectory(prefix="morphcomp-ray-start-") as folder, working_folder(folder):
        yield


def _watch_ray_instance(temp_dir: str, driver: int) -> None:
    """The watchdog of a local Ray instance: ends the instance's processes once the driver is done.

    Runs in its own process, whose stdin is a pipe from the driver: reading it returns only when
    the driver closes it, after ``ray.shutdown()``, or dies, even by SIGKILL. Then every process of
    the instance other than the driver gets SIGTERM and, after :data:`_RAY_SIGTERM_GRACE_S`, SIGKILL.

    Args:
        temp_dir: the instance's temp dir.
        driver: the driver's PID (spared: after a normal stop it is still alive, with Ray's logs open).
    """
    sys.stdin.buffer.read()
    spare = {driver, os.getpid()}
    deadline = time.monotonic() + _RAY_SIGTERM_GRACE_S
    signalled: set[int] = set()
    while (pids := _ray_instance_processes(temp_dir, spare)) and time.monotonic() < deadline:
        _signal(pids - signalled, signal.SIGTERM)
        signalled |= pids
        time.sleep(0.1)
    _signal(_ray_instance_processes(temp_dir, spare), signal.SIGKILL)
    # A killed driver cannot remove its instance's temp dir (logs, sockets, spilled objects).
    if not process_alive(driver):
        shutil.rmtree(temp_dir, ignore_errors=True)


def _ray_instance_processes(temp_dir: str, spare: set[int]) -> set[int]:
    """PIDs of the processes of the Ray instance in ``temp_dir``, less ``spare``: those with the dir
    in their command line (GCS, raylet, monitors) or a file open in it (the agents and workers,
    which rename themselves, e.g. ``ray::IDLE``, but keep their logs there open)."""
    inside = temp_dir.rstrip(os.sep) + os.sep
    found = set()
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) in spare:
            continue
        try:
            with open(os.path.join(entry.path, "cmdline"), "rb") as cmdline:
                if inside.encode() in cmdline.read() or any(
                    os.readlink(fd.path).startswith(inside)
                    for fd in os.scandir(os.path.join(entry.path, "fd"))
                ):
                    found.add(int(entry.name))
        except OSError:  # the process ended meanwhile, or is another user's
            continue
    return found


def _signal(pids: set[int], signum: signal.Signals) -> None:
    for pid in pids:
        with suppress(OSError):  # it ended meanwhile
            os.kill(pid, signum)


def _ray_entry(worker: Worker, task: BatchJob) -> BatchOutcome:
    import torch

    torch.set_num_threads(1)
    return worker(task)
