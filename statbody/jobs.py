"""Run independent jobs (one per scan, one per sequence) on local processes or a Dask cluster.

Pipelines take a *mapper*: ``mapper(fn, items)`` yields ``(index, result)`` pairs as jobs finish, where
``result`` is the job's return value or the exception it raised (so one bad input never stops the rest).
``make_mapper(workers, scheduler)`` builds one from the command-line options:

- ``scheduler`` given: the jobs run on that Dask distributed cluster (``tcp://HOST:PORT``); a scheduler
  that does not answer within ``connect_timeout_s`` is a clear error.
- otherwise ``workers`` local processes (``workers <= 1``: in this process, in order).

A job whose worker process dies is retried up to ``retries`` times before it is reported as failed.
Local workers never outlive the command: each one exits when its parent process dies (``PR_SET_PDEATHSIG``
on Linux, else a watchdog thread that polls the parent's id), ignores Ctrl-C (the parent handles it), and
an interrupted or abandoned map terminates its workers instead of waiting for their jobs to end.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from formats.jobs import Mapper, serial_map


class WorkerDied(RuntimeError):
    """A job's worker process died more often than the retry budget allows."""


class SchedulerUnreachable(ConnectionError):
    """The Dask scheduler address did not answer."""


PR_SET_PDEATHSIG = 1  # linux/prctl.h
WATCHDOG_PERIOD_S = 1.0


def _worker_init(parent_pid: int) -> None:
    """Initialiser of every local worker: single-threaded, deaf to Ctrl-C, and gone with its parent."""
    # Each worker gets one core's worth of threads; N workers then use N cores, not N x cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the whole group; the parent acts
    exit_with_parent(parent_pid)


def exit_with_parent(parent_pid: int) -> None:
    """Make this process exit when the process ``parent_pid`` (its parent) dies, however it dies."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent_pid:  # the parent died before prctl took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WATCHDOG_PERIOD_S)
        os._exit(1)

    threading.Thread(target=watch, name="statbody-parent-watchdog", daemon=True).start()


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop ``pool`` now: cancel the queued jobs and kill the running ones' workers."""
    processes = list(getattr(pool, "_processes", {}).values())  # no public API for this before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.kill()
    for proc in processes:
        proc.join(timeout=5)


def process_map(workers: int, retries: int = 2) -> Mapper:
    """A mapper over ``workers`` local processes (spawned, single-threaded each)."""

    def mapper(fn: Callable, items: Sequence) -> Iterator[tuple[int, object]]:
        pending = list(range(len(items)))
        attempts = dict.fromkeys(pending, 0)
        while pending:
            pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), initializer=_worker_init,
                                       initargs=(os.getpid(),), mp_context=_spawn_context())
            try:
                futures = {pool.submit(fn, items[i]): i for i in pending}
                pending = []
                waiting = set(futures)
                while waiting:
                    done, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                    for fut in done:
                        i = futures[fut]
                        try:
                            result = fut.result()
                        except BrokenProcessPool:
                            attempts[i] += 1
                            if attempts[i] > retries:
                                result = WorkerDied(f"the worker process died {attempts[i]} times on job {i}")
                            else:
                                pending.append(i)
                                continue
                        except Exception as exc:
                            result = exc
                        yield i, result
            except BaseException:  # Ctrl-C, an error in the caller, or the caller stopped iterating
                _terminate(pool)
                raise
            pool.shutdown(wait=True)

    return mapper


def _spawn_context():
    import multiprocessing

    return multiprocessing.get_context("spawn")


def dask_map(scheduler: str, retries: int = 2, connect_timeout_s: float = 5.0) -> Mapper:
    """A mapper over a Dask distributed cluster at ``scheduler`` (e.g. ``tcp://10.0.0.5:8786``)."""
    from distributed import Client

    try:
        client = Client(scheduler, timeout=connect_timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise SchedulerUnreachable(
            f"no Dask scheduler answered at {scheduler} within {connect_timeout_s:g} s ({exc.__class__.__name__}); "
            "start one with `dask scheduler` and workers with `dask worker ADDRESS`, or drop --scheduler to run locally"
        ) from None

    def mapper(fn: Callable, items: Sequence) -> Iterator[tuple[int, object]]:
        from distributed import as_completed

        futures = {client.submit(fn, item, retries=retries, pure=False): i for i, item in enumerate(items)}
        for fut in as_completed(futures, loop=client.loop):  # this client need not be the default one
            i = futures[fut]
            try:
                yield i, fut.result()
            except Exception as exc:
                yield i, exc

    mapper.client = client  # callers may close it when done
    return mapper


def make_mapper(workers: int | None = None, scheduler: str | None = None, retries: int = 2) -> Mapper:
    """The mapper for ``--workers N`` / ``--scheduler ADDRESS`` (default: one process per core)."""
    if scheduler:
        return dask_map(scheduler, retries=retries)
    n = (os.cpu_count() or 1) if workers is None else workers
    return serial_map if n <= 1 else process_map(n, retries=retries)
