"""Run independent jobs (one per scan, one per sequence) on local processes or a Dask cluster.

Pipelines take a *mapper*: ``mapper(fn, items)`` yields ``(index, result)`` pairs as jobs finish, where
``result`` is the job's return value or the exception it raised (so one bad input never stops the rest).
``make_mapper(workers, scheduler)`` builds one from the command-line options:

- ``scheduler`` given: the jobs run on that Dask distributed cluster (``tcp://HOST:PORT``); a scheduler
  that does not answer within ``connect_timeout_s`` is a clear error.
- otherwise ``workers`` local processes (``workers <= 1``: in this process, in order).

A job whose worker process dies is retried up to ``retries`` times before it is reported as failed.
Local workers never outlive the command: each one exits when its parent process dies (``PR_SET_PDEATHSIG``
on Linux, else a watchdog thread that polls the parent's id), ignores Ctrl-C from its start (the parent
handles it; ``ctrl_c_held``), and an interrupted or abandoned map terminates its workers instead of
waiting for their jobs to end.
"""

from __future__ import annotations

import contextlib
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
    if hasattr(signal, "pthread_sigmask"):  # started with it held back (``ctrl_c_held``): now ignored, let go
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    exit_with_parent(parent_pid)


@contextlib.contextmanager
def ctrl_c_held() -> Iterator[None]:
    """Ctrl-C held back while local workers are started, handed to the previous handler when the block ends
    (by default a KeyboardInterrupt there).

    Two holds, for the two races of a Ctrl-C that reaches the whole process group as workers start: the
    signal is blocked in this thread, and a process started meanwhile inherits the block through fork and
    exec, so a worker whose interpreter is still starting (before ``_worker_init`` makes it ignore the
    signal) cannot die of it with a "Fatal Python error" traceback; and (in the main thread) the Python
    handler only notes it, since another thread of this process (a BLAS pool) can take the signal and an
    interrupt in the middle of a start would cut the data sent to the new worker (its "EOFError: Ran out
    of input" traceback). multiprocessing's resource tracker, when it starts, *unblocks* the signal in
    the calling thread: create the pool (whose queues start it) before, submit (which starts the workers)
    inside. The mask part is a no-op where signal masks do not exist (Windows)."""
    noted: list[int] = []
    installed = threading.current_thread() is threading.main_thread()  # only it may set handlers
    handler = signal.signal(signal.SIGINT, lambda signum, frame: noted.append(signum)) if installed else None
    masked = hasattr(signal, "pthread_sigmask")
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if masked else None
    try:
        yield
    finally:
        if masked:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        if installed:  # None: a handler set outside Python, which cannot be put back; the default then
            signal.signal(signal.SIGINT, signal.SIG_DFL if handler is None else handler)
    if noted and callable(handler):
        handler(signal.SIGINT, None)
    elif noted and handler == signal.SIG_DFL:
        signal.raise_signal(signal.SIGINT)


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
    for proc in processes:  # first: a worker still starting must not see its pipes closed (an EOFError traceback)
        if proc.is_alive():
            proc.kill()
    pool.shutdown(wait=False, cancel_futures=True)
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
                with ctrl_c_held():  # the submits start the workers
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
