"""The job-mapper protocol every statbody pipeline takes (one job per scan, per sequence, per shape).

``mapper(fn, items)`` yields ``(index, result)`` pairs as jobs finish, where ``result`` is ``fn(items[index])``
or the exception it raised, so one bad input never stops the rest. ``serial_map`` is the default: the jobs
one after the other in this process. The local-process and Dask mappers live in ``statbody.jobs``; they live
there because the application picks the executor, while the pipelines (shapemodel, tracking) only call one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

Mapper = Callable[[Callable, Sequence], Iterator[tuple[int, object]]]


def serial_map(fn: Callable, items: Sequence) -> Iterator[tuple[int, object]]:
    """Run the jobs one after the other in this process; a job's exception is its result."""
    for i, item in enumerate(items):
        try:
            yield i, fn(item)
        except Exception as exc:  # reported per job, like the parallel mappers do
            yield i, exc
