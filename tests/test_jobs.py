"""Local workers and Ctrl-C (statbody/jobs.py): a worker ignores Ctrl-C from the moment its interpreter
starts, so a Ctrl-C that reaches the process group while workers start cannot kill one with a traceback
(seen as a flaky ``build --workers 2`` interrupt test: "Fatal Python error: init_import_site")."""

from __future__ import annotations

import functools
import multiprocessing
import signal
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor

import pytest

from statbody.jobs import ctrl_c_held, process_map

pytestmark = pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="no signal masks on this platform")

STARTS_BLOCKED = "import signal; print(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))"


def _blocked_at_start() -> str:
    return subprocess.run([sys.executable, "-c", STARTS_BLOCKED], capture_output=True, text=True, check=True).stdout.strip()


def test_an_interpreter_started_while_ctrl_c_is_held_starts_with_it_blocked():
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert _blocked_at_start() == "False"
    with ctrl_c_held():
        assert signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
        assert _blocked_at_start() == "True"  # through fork and exec, as multiprocessing's spawned workers
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before  # the caller's mask is back


def _blocked() -> bool:
    return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])


def test_pool_workers_submitted_while_ctrl_c_is_held_start_with_it_blocked():
    """``process_map``'s order: the pool made before the block (its queues start multiprocessing's resource
    tracker, whose start unblocks Ctrl-C in the calling thread), the workers started by submits inside it."""
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        with ctrl_c_held():
            futures = [pool.submit(_blocked) for _ in range(2)]
        assert [f.result() for f in futures] == [True, True]


def test_local_workers_ignore_ctrl_c_and_no_longer_hold_it_back():
    mapper = process_map(2)
    handlers = [h for _, h in mapper(signal.getsignal, [signal.SIGINT, signal.SIGINT])]
    masks = [m for _, m in mapper(functools.partial(signal.pthread_sigmask, signal.SIG_BLOCK), [[], []])]
    assert handlers == [signal.SIG_IGN, signal.SIG_IGN]
    assert all(signal.SIGINT not in m for m in masks), masks


def test_a_ctrl_c_while_held_is_raised_when_the_hold_ends():
    reached = False
    with pytest.raises(KeyboardInterrupt):
        with ctrl_c_held():
            signal.raise_signal(signal.SIGINT)  # held: the block goes on
            reached = True
    assert reached
