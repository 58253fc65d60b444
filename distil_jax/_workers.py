"""Independent jobs run side by side in one-core worker processes (docs/studies.md).

:func:`run_jobs` runs a list of :class:`Job` s, each once the jobs it needs have finished. With
``workers=1`` they run here, one after the other, in the order given. With more, up to
``workers`` of them run at a time in spawned processes (JAX is not fork-safe) of a
``concurrent.futures.ProcessPoolExecutor``; each worker is restricted to one core before it
touches JAX, so that XLA sizes its thread pools to one core, and dies with its parent, never
writing a file after it (:func:`distil_jax.parallel.die_with_launcher`). The first job that
fails, or Ctrl-C, ends the other workers; the error is raised here. Jobs communicate through
files: a job's function writes its output and returns a small result (it must be a
module-level function, pickled by reference).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["Job", "ONE_CORE_XLA_FLAGS", "default_workers", "run_jobs", "usable_cores"]

#: XLA flags every worker runs with: no multi-threaded Eigen, one intra-op thread.
ONE_CORE_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


@dataclasses.dataclass(frozen=True)
class Job:
    """One unit of independent work: ``fn(*args)`` once the jobs named in ``needs`` are done."""

    name: str
    fn: Callable[..., Any]
    args: tuple = ()
    needs: tuple[str, ...] = ()


def usable_cores() -> list[int]:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def default_workers(cap: int = 2) -> int:
    """The number of usable cores, at most ``cap``."""
    return max(1, min(cap, len(usable_cores())))


def _check_jobs(jobs: Sequence[Job]) -> None:
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"job names must be unique; got {names}.")
    for j in jobs:
        unknown = set(j.needs) - set(names)
        if unknown:
            raise ValueError(f"job {j.name!r} needs unknown job(s) {sorted(unknown)}.")


def run_jobs(
    jobs: Sequence[Job],
    workers: int = 1,
    *,
    log: Callable[[str], None] = lambda msg: None,
) -> dict[str, Any]:
    """Run ``jobs`` (module doc), each after those it ``needs``; ready jobs start in list order.

    **Arguments:** `jobs`; `workers`: how many run at a time (1: here, in order; more: in that
    many one-core worker processes); `log`: called with a line as each job starts and ends.

    **Returns** ``{name: fn's return value}``.

    **Raises** the first error of a job (the others are then ended), ``ValueError`` for
    duplicate names, unknown or circular ``needs``.
    """
    _check_jobs(jobs)
    if workers == 1:
        return _run_here(jobs, log)
    with _pool(workers) as (pool, end_workers):
        try:
            return _run_in(pool, workers, jobs, log)
        finally:
            end_workers()  # the idle ones too: one still starting up is not waited for


def _ready(jobs: Sequence[Job], done: dict, started: set) -> list[Job]:
    return [j for j in jobs if j.name not in started and all(n in done for n in j.needs)]


def _run_here(jobs: Sequence[Job], log) -> dict[str, Any]:
    done: dict[str, Any] = {}
    while len(done) < len(jobs):
        ready = _ready(jobs, done, set(done))
        if not ready:
            raise ValueError(f"circular needs among {sorted({j.name for j in jobs} - set(done))}.")
        job = ready[0]
        log(f"{job.name}: started")
        tic = time.perf_counter()
        done[job.name] = job.fn(*job.args)
        log(f"{job.name}: done in {time.perf_counter() - tic:.0f} s")
    return done


def _run_in(pool: cf.ProcessPoolExecutor, workers: int, jobs: Sequence[Job], log) -> dict[str, Any]:
    done: dict[str, Any] = {}
    running: dict[cf.Future, tuple[Job, float]] = {}
    started: set[str] = set()
    while len(done) < len(jobs):
        # No more than one job per worker is submitted, so that a job starts when it is logged
        # and the next to start is chosen among those ready then.
        for job in _ready(jobs, done, started)[: workers - len(running)]:
            log(f"{job.name}: started")
            running[pool.submit(job.fn, *job.args)] = (job, time.perf_counter())
            started.add(job.name)
        if not running:
            raise ValueError(f"circular needs among {sorted({j.name for j in jobs} - started)}.")
        finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
        for future in finished:
            job, tic = running.pop(future)
            done[job.name] = future.result()  # a job's error is raised here
            log(f"{job.name}: done in {time.perf_counter() - tic:.0f} s")
    return done


@contextlib.contextmanager
def _pool(workers: int) -> Iterator[tuple[cf.ProcessPoolExecutor, Callable[[], None]]]:
    """A spawn-context pool of ``workers`` one-core processes, and a function ending them."""
    ctx = multiprocessing.get_context("spawn")
    cores = usable_cores()
    cores = cores if len(cores) >= workers else []  # too few to give each worker its own
    counter = ctx.Value("i", 0)
    before = set(multiprocessing.active_children())
    pool = cf.ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(), cores, counter)
    )

    def end_workers() -> None:
        # ProcessPoolExecutor (before Python 3.14) cannot end running jobs: its shutdown waits
        # for them. Its workers are this process's multiprocessing children started since.
        # A worker is gone once it is reaped, not when it is signalled: each is joined again
        # after SIGKILL, which it cannot refuse.
        ours = [p for p in multiprocessing.active_children() if p not in before]
        for p in ours:
            p.terminate()
        deadline = time.monotonic() + 10
        for p in ours:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
        for p in ours:
            _reap(p)
        pool.shutdown(wait=False, cancel_futures=True)

    try:
        yield pool, end_workers
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _reap(p: multiprocessing.process.BaseProcess, timeout: float = 30.0) -> None:
    """Wait for the ended worker ``p`` to be reaped. The pool's own thread may reap it at the
    same time, in which case ``p.join`` can return before ``p`` records its exit code."""
    deadline = time.monotonic() + timeout
    while p.is_alive() and time.monotonic() < deadline:
        p.join(0.05)


def _init_worker(parent: int, cores: list[int], counter) -> None:
    """Each worker, before any JAX work: die with ``parent``, ignore Ctrl-C (the parent ends
    the workers), and run on one core."""
    from .parallel import die_with_launcher

    die_with_launcher(parent)  # Linux: PR_SET_PDEATHSIG; everywhere: no write after it ended
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    if cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cores[index % len(cores)]})
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} {ONE_CORE_XLA_FLAGS}".strip()
