"""Where the per-seed jobs of the experiments run: local processes or a Ray cluster, behind one interface.

The experiments of the paper (Section 6: Table 1 over seeds, Table 2 over seeds, and sweeps over
settings × seeds) are made of independent tasks, each one a call ``job(args)`` of a module-level
function with plain-data arguments (the configuration as JSON, the seed, a models folder, the torch
thread count).  An :class:`Executor` runs a list of such calls and returns their results **in the
order of the arguments**, whatever order they finished in, so that what is computed from them does
not depend on where or when each task ran:

* :class:`LocalExecutor` (``--executor local``, the default): ``jobs = 1`` runs in this process;
  ``jobs > 1`` in that many *spawned* worker processes (:class:`concurrent.futures.ProcessPoolExecutor`).
* :class:`RayExecutor` (``--executor ray``, the optional extra ``flatres[ray]``): the tasks of an
  existing Ray cluster (``address``), or of a local Ray started with this machine's CPUs.  Each task
  reserves as many Ray CPUs as it uses torch threads.

Threads: every job sets its own torch thread count (``torch.set_num_threads``).  The default is
:data:`DEFAULT_THREADS` = 1 per job: on a shared two-core machine a two-thread training of quad2d took
458 s beside other work and a one-thread one 32 s (``benchmarks/threads.py`` measures it again).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from ..errors import UsageError
from ..progress import Progress

#: torch threads per job unless ``--threads`` says otherwise (module docstring)
DEFAULT_THREADS = 1

EXECUTORS = ("local", "ray")

__all__ = ["DEFAULT_THREADS", "EXECUTORS", "Executor", "LocalExecutor", "RayExecutor", "make_executor",
           "job_threads", "default_jobs", "check_executor_options", "projected_makespan", "timing_record",
           "stop_on_sigterm", "probe_ray_address", "EXIT_TERMINATED"]

#: the exit code of a run ended by SIGTERM (128 + 15, as a shell reports it)
EXIT_TERMINATED = 128 + signal.SIGTERM


def check_executor_options(executor: str, address: str | None = None, jobs: int | None = None) -> None:
    """Refuse an inconsistent choice of where the per-seed jobs of Section 6's experiments run, before any work:
    ``executor`` not one of :data:`EXECUTORS`, ``ray`` without Ray installed, an ``address`` without ``ray``, or an
    ``address`` together with ``jobs`` (a cluster's CPUs are its own), or an ``address`` at which nothing accepts a
    connection within :data:`RAY_CONNECT_TIMEOUT_S` (:func:`probe_ray_address`).  Raises :class:`UsageError`
    naming the option."""
    import importlib.util

    if executor not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "ray" and importlib.util.find_spec("ray") is None:
        raise UsageError("--executor ray needs Ray, which is not installed: pip install 'flatres[ray]' "
                         "(or pip install ray)")
    if address is not None and executor != "ray":
        raise UsageError("--address is the address of a Ray cluster; it needs --executor ray")
    if address is not None and jobs is not None:
        raise UsageError("--address connects to an existing Ray cluster, whose CPUs are its own; give --jobs only "
                         "for local processes or a local Ray")
    if address is not None:
        probe_ray_address(address)


#: seconds :func:`probe_ray_address` waits for a Ray cluster's address to accept a connection
RAY_CONNECT_TIMEOUT_S = 5.0


def probe_ray_address(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Refuse (:class:`UsageError`), within ``timeout`` seconds, a Ray cluster address (``HOST:PORT`` of its head,
    ``ray://HOST:PORT`` of its client server) at which nothing accepts a connection, before ``ray.init`` (which
    waits on such an address for minutes).  ``auto`` and ``local`` are left to Ray."""
    import socket

    if address in ("auto", "local"):
        return
    text = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError(f"--address {address}: expected HOST:PORT (a Ray head, as `ray start --head` prints it), "
                         "ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except TimeoutError:
        raise UsageError(f"--address {address}: {host}:{port} did not answer within {timeout:g} s; is a Ray head "
                         "running there and reachable from here?") from None
    except OSError as e:
        raise UsageError(f"--address {address}: nothing is listening at {host}:{port} ({e.strerror or e}); start "
                         "the cluster there (`ray start --head`) or give the address it printed") from None


def job_threads(threads: int | None = None) -> int:
    """The torch threads of one job: ``threads`` when given (at least 1), else :data:`DEFAULT_THREADS`."""
    if threads is None:
        return DEFAULT_THREADS
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise UsageError(f"--threads must be a whole number >= 1, got {threads!r}")
    return threads


def default_jobs() -> int:
    """Parallel local jobs when ``--jobs`` is not given: 2, or 1 on a one-core machine."""
    return min(2, os.cpu_count() or 1)


def _quiet_worker() -> None:
    """Worker processes do not repeat the parent's plugin-loading warnings, and hold the run's lock while they
    live (:func:`flatres.files.join_run_lock`: the folder is not taken over while they may still write)."""
    import warnings

    from ..files import join_run_lock
    from ..plugins import FlatresPluginWarning

    warnings.simplefilter("ignore", FlatresPluginWarning)
    join_run_lock()


def _worker_terminated(signum, frame) -> None:  # pragma: no cover - runs in a worker process
    """SIGTERM in a local worker: remove the temporary files of its unfinished writes and exit at once (143)."""
    from ..files import remove_pending_temps

    remove_pending_temps()
    os._exit(EXIT_TERMINATED)


def _local_worker() -> None:
    """A local worker process: :func:`_quiet_worker`; Ctrl-C is the parent's to handle (it ends the workers), and
    SIGTERM ends the worker at once without leaving a temporary file behind."""
    _quiet_worker()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_terminated)


@contextlib.contextmanager
def stop_on_sigterm(what: str = "flatres") -> Iterator[None]:
    """While the block runs (in the main thread), SIGTERM raises ``SystemExit(143)`` here, with one line on stderr,
    so that every ``with`` around the work unwinds: the executor ends its workers at once (an executor left by
    an exception terminates them, :meth:`LocalExecutor.terminate`) and the run's lock is released.  A second
    SIGTERM during that ends the process at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    got = []

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        got.append(signum)
        print(f"{what}: terminated (SIGTERM); ending the worker processes", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_TERMINATED)

    previous = signal.signal(signal.SIGTERM, handler)
    _SIGTERM_HANDLERS.append(handler)
    try:
        yield
    except BaseException:
        if got:  # Ray's wait turns the interrupt into SystemExit(1): the exit code stays SIGTERM's
            raise SystemExit(EXIT_TERMINATED) from None
        raise
    finally:
        _SIGTERM_HANDLERS.remove(handler)
        signal.signal(signal.SIGTERM, previous)


#: the handlers of the active :func:`stop_on_sigterm` blocks (a local Ray's ``ray.init`` replaces the handler)
_SIGTERM_HANDLERS: list = []


def _restore_sigterm() -> None:
    """Put the active :func:`stop_on_sigterm` handler back (``ray.init`` installs its own in the main thread)."""
    if _SIGTERM_HANDLERS and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _SIGTERM_HANDLERS[-1])


def _timed(job: Callable[[Any], Any], a: Any) -> tuple[Any, float]:
    """``(job(a), seconds it took)``, timed where the task runs (a worker process or a Ray worker)."""
    t0 = time.perf_counter()
    result = job(a)
    return result, time.perf_counter() - t0


def _in_process(job: Callable[[Any], Any], a: Any) -> tuple[Any, float]:
    """``_timed(job, a)`` in this process, leaving this process's torch thread count as it was."""
    import torch

    before = torch.get_num_threads()
    try:
        return _timed(job, a)
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def projected_makespan(task_s: Sequence[float], workers: int) -> float:
    """The wall time of tasks of the measured durations ``task_s`` on ``workers`` workers, each task started as
    soon as a worker is free, longest first (the LPT rule of list scheduling; within 4/3 of the best order)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    loads = [0.0] * workers
    for t in sorted(task_s, reverse=True):
        i = loads.index(min(loads))
        loads[i] += t
    return max(loads) if task_s else 0.0


class Executor:
    """Runs ``job(a)`` for every ``a`` of a list and returns the results in the list's order.

    ``name`` is ``"local"`` or ``"ray"``; ``workers`` how many tasks run at once (for the memory
    estimate and the messages).  Use it as a context manager, or call :meth:`close`.
    """

    name = ""
    workers = 1

    @property
    def phases(self) -> list[dict]:
        """One entry per :meth:`map` so far: its ``desc``, the seconds each task took where it ran (``task_s``, in
        the order of the arguments) and the seconds the whole map took here (``wall_s``)."""
        if "_phases" not in self.__dict__:
            self._phases = []
        return self._phases

    def _record(self, desc: str, task_s: list, wall_s: float) -> None:
        self.phases.append({"desc": desc, "tasks": len(task_s), "task_s": [float(t) for t in task_s],
                            "wall_s": float(wall_s)})

    def map(self, job: Callable[[Any], Any], args: Sequence[Any], desc: str = "", unit: str = "task",
            progress: bool | str | None = None) -> list:
        """The results ``[job(a) for a in args]``, computed by this executor, with a progress bar or lines
        (:class:`~flatres.progress.Progress`); the first exception a task raises is raised here."""
        raise NotImplementedError

    def describe(self) -> str:
        """One phrase naming where the tasks run, for messages and the results' JSON."""
        return self.name

    def close(self) -> None:
        """Release the workers (processes, or this process's connection to Ray)."""

    def terminate(self) -> None:
        """End the work at once: queued tasks are cancelled and running ones stopped (by default :meth:`close`)."""
        self.close()

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # an error, Ctrl-C or SIGTERM: nothing queued may start, nothing running may go on
            self.terminate()


class LocalExecutor(Executor):
    """``jobs`` spawned worker processes on this machine (``jobs = 1``: this process, no workers).

    The pool starts with the first :meth:`map` of more than one task and serves every later one (its
    workers import torch, CasADi and the plugins once), until :meth:`close`.  A job in this process
    leaves the process's torch thread count as it found it.
    """

    name = "local"

    def __init__(self, jobs: int = 1):
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise UsageError(f"--jobs must be a whole number >= 1, got {jobs!r}")
        self.workers = jobs
        self._pool = None

    def describe(self) -> str:
        return "this process" if self.workers == 1 else f"{self.workers} local processes"

    def _get_pool(self):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=_local_worker)
        return self._pool

    def map(self, job, args, desc="", unit="task", progress=None) -> list:
        from concurrent.futures import FIRST_COMPLETED, wait

        args = list(args)
        bar = Progress(len(args), desc, unit, Progress.mode_of(progress))
        results: list = [None] * len(args)
        times: list = [0.0] * len(args)
        t0 = time.perf_counter()
        try:
            if self.workers == 1 or len(args) <= 1 and self._pool is None:
                for i, a in enumerate(args):
                    results[i], times[i] = _in_process(job, a)
                    bar.update(1)
                self._record(desc, times, time.perf_counter() - t0)
                return results
            pool = self._get_pool()
            index = {pool.submit(_timed, job, a): i for i, a in enumerate(args)}
            pending = set(index)
            while pending:
                # each task as it finishes (the progress bar moves), the first failure raised when it happens
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    if f.exception() is not None:
                        for p in pending:
                            p.cancel()
                        raise f.exception()
                    results[index[f]], times[index[f]] = f.result()
                    bar.update(1)
            self._record(desc, times, time.perf_counter() - t0)
            return results
        finally:
            bar.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def terminate(self) -> None:
        """Cancel the queued tasks and end the worker processes at once (SIGTERM, then SIGKILL after 5 s): what an
        exception, Ctrl-C or SIGTERM in the parent does, so that no queued seed starts and no worker goes on
        training and writing after the command has stopped."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # the pool's worker processes (Python 3.14 has ProcessPoolExecutor.terminate_workers; before, _processes)
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        deadline = time.monotonic() + 5.0
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(max(0.0, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()
                    p.join(1.0)


#: seconds ``ray.init`` may take to connect to an existing cluster (``--address``) before the command gives up
RAY_INIT_TIMEOUT_S = 60.0


def _init_within(ray, kwargs: dict, timeout: float) -> None:
    """``ray.init(**kwargs)`` for an existing cluster, given up after ``timeout`` seconds: Ray retries a head that
    accepts the connection but does not answer as Ray for ever (a :class:`UsageError` naming the address)."""
    import logging

    box: dict[str, BaseException] = {}

    def run():
        try:
            ray.init(**kwargs)
        except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
            box["error"] = e

    class _Note(logging.Filter):  # Ray's note that it leaves SIGTERM alone here: stop_on_sigterm handles it
        def filter(self, record):
            return "SIGTERM handler is not set" not in record.getMessage()

    note, log = _Note(), logging.getLogger("ray._private.worker")
    log.addFilter(note)
    t = threading.Thread(target=run, name="flatres-ray-init", daemon=True)
    t.start()
    t.join(timeout)
    log.removeFilter(note)
    if t.is_alive():
        raise UsageError(f"--address {kwargs['address']}: something accepts connections there, but no Ray cluster "
                         f"answered within {timeout:g} s; give the address of a Ray head (`ray start --head` prints "
                         "it)")
    if "error" in box:
        raise box["error"]


def _ray_task(job, a, quiet: bool = True):
    """One task on a Ray worker: the job, timed, with the plugin warnings silenced as in a local worker."""
    if quiet:
        _quiet_worker()
    return _timed(job, a)


class RayExecutor(Executor):
    """The tasks of a Ray cluster: the one at ``address`` (``ray://HOST:PORT``, ``HOST:PORT`` or ``auto``), or,
    without it, a local Ray started here with ``num_cpus`` CPUs (default: this machine's).

    Each task reserves ``cpus_per_task`` Ray CPUs (the torch threads of the job).  A Ray that this
    process had already connected to (``ray.is_initialized()``) is used as it is and left running; a
    Ray that this executor started or connected to is shut down (or disconnected) by :meth:`close`.
    A cluster's workers need flatres and its plugins installed (the same version as here); the
    tasks read and write the models folder, so on several machines it must be a shared file system.
    Ray's usage-statistics report is turned off (``RAY_USAGE_STATS_ENABLED=0``) unless the environment
    sets it.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, cpus_per_task: int = 1):
        # Ray reports usage statistics over the network unless told not to; a sweep sends nothing anywhere
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise UsageError("--executor ray needs Ray, which is not installed: pip install 'flatres[ray]' "
                             "(or pip install ray)") from None
        if address is not None and num_cpus is not None:
            raise UsageError("--address connects to an existing Ray cluster, whose CPUs are its own; give --jobs "
                             "only for a local Ray")
        if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
            raise UsageError(f"--jobs must be a whole number >= 1, got {num_cpus!r}")
        self._ray = ray
        self.address = address
        self.cpus_per_task = max(1, int(cpus_per_task))
        self._owned = False
        if not ray.is_initialized():
            if address is not None:
                probe_ray_address(address)
            kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": "WARNING",
                                      "configure_logging": True}
            if address is not None:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
            try:
                if address is None:
                    ray.init(**kwargs)
                else:
                    _init_within(ray, kwargs, RAY_INIT_TIMEOUT_S)
            except UsageError:
                raise
            except Exception as e:  # noqa: BLE001 - Ray raises many kinds; each becomes one line
                where = f"the Ray cluster at {address}" if address else "a local Ray"
                text = str(e).splitlines()[0] if str(e) else ""
                hint = ""
                if address is not None and "token" in text.lower():
                    hint = ("; a cluster started with token authentication needs its token here (RAY_AUTH_TOKEN), "
                            "or start it with RAY_AUTH_MODE=disabled")
                raise UsageError(f"--executor ray: could not start or reach {where} "
                                 f"({type(e).__name__}: {text}){hint}") from None
            finally:
                _restore_sigterm()
            self._owned = True
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < self.cpus_per_task:
            self.close()
            raise UsageError(f"--threads {self.cpus_per_task}: each task would reserve {self.cpus_per_task} Ray CPUs, "
                             f"and the Ray cluster has {cpus}")
        self.workers = max(1, cpus // self.cpus_per_task)
        self._remote = ray.remote(num_cpus=self.cpus_per_task)(_ray_task)

    def describe(self) -> str:
        where = f"the Ray cluster at {self.address}" if self.address else "a local Ray"
        return f"{where} ({self.workers} tasks at once)"

    def map(self, job, args, desc="", unit="task", progress=None) -> list:
        ray = self._ray
        args = list(args)
        bar = Progress(len(args), desc, unit, Progress.mode_of(progress))
        t0 = time.perf_counter()
        refs = [self._remote.remote(job, a) for a in args]
        index = {r: i for i, r in enumerate(refs)}
        results: list = [None] * len(args)
        times: list = [0.0] * len(args)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for r in done:
                    try:
                        results[index[r]], times[index[r]] = ray.get(r)
                    except ray.exceptions.RayTaskError as e:
                        for p in pending:
                            ray.cancel(p)
                        cause = getattr(e, "cause", None)
                        if isinstance(cause, BaseException):
                            raise cause from None
                        raise
                    bar.update(1)
            self._record(desc, times, time.perf_counter() - t0)
            return results
        except BaseException:  # Ctrl-C, SIGTERM, a failed task: nothing queued may start, nothing running go on
            for p in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(p, force=True)
            raise
        finally:
            bar.close()

    def close(self) -> None:
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
        self._owned = False


def make_executor(kind: str = "local", *, jobs: int | None = None, address: str | None = None,
                  threads: int | None = None) -> Executor:
    """The executor ``kind`` (``"local"`` or ``"ray"``) for jobs of ``threads`` torch threads each.

    ``local``: ``jobs`` processes (default :func:`default_jobs`); ``address`` is refused.  ``ray``: the
    cluster at ``address``, or a local Ray with ``jobs`` CPUs (default: this machine's).
    """
    if kind == "local":
        if address is not None:
            raise UsageError("--address is the address of a Ray cluster; it needs --executor ray")
        return LocalExecutor(default_jobs() if jobs is None else jobs)
    if kind == "ray":
        return RayExecutor(address=address, num_cpus=jobs, cpus_per_task=job_threads(threads))
    raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")


#: worker counts of the projection in :func:`timing_record`
PROJECTED_WORKERS = (1, 2, 4, 8, 16, 32)


def timing_record(executor: Executor, wall_s: float, command: str = "") -> dict:
    """Where the time of a run went, from the per-task times its executor measured (:attr:`Executor.phases`):
    the tasks of every phase, their total, the run's wall time ``wall_s`` and what of it ran outside the tasks
    (``serial_s``: loading, the reports), and the wall time projected for 1, 2, 4 … 32 workers as ``serial_s`` plus
    each phase's :func:`projected_makespan`.  Task times measured on a shared machine include its contention, so
    the projection for more workers than there were is an estimate, and says so (``note``)."""
    phases = executor.phases
    in_phases = sum(p["wall_s"] for p in phases)
    serial = max(0.0, wall_s - in_phases)
    return {
        "command": command,
        "executor": executor.describe(),
        "workers": executor.workers,
        "wall_s": float(wall_s),
        "serial_s": serial,
        "task_s_total": float(sum(sum(p["task_s"]) for p in phases)),
        "phases": phases,
        "projected_wall_s": {str(n): serial + sum(projected_makespan(p["task_s"], n) for p in phases)
                             for n in PROJECTED_WORKERS},
        "note": "projection: the measured task times scheduled longest first on N workers, plus the serial part; "
                "it assumes tasks take as long on N workers as they took here",
    }
