"""Data-parallel training over several processes (``jax.distributed``), on one host or many.

A training step's minibatch members are independent closed loops, so N processes can each solve
and differentiate ``B / N`` of them and average the gradients
(:func:`distil_jax.training.make_step` does so whenever ``jax.process_count() > 1``, and
:func:`distil_jax.training.train` with it). Every process draws the same minibatch from the same key
and takes its contiguous share; one collective per step gathers the shares' losses, gradients and
per-member results; every process then applies the same update, so the policy and optimiser
state stay identical on all of them, and only process 0 shows progress and writes checkpoints.

**Why on a CPU.** XLA's CPU thread pool does not spread one small ODE step over several cores,
whereas one-core processes, each with its share of the members, run side by side
(``benchmarks/bench_gradient.py`` measures both). So on a multi-core CPU the cores are used by
processes, one per core.

**One host, from the command line**::

    distil-jax train --preset all --batch 64 --processes 2 --out runs/all

starts two worker processes of the same command (each pinned to its own core when there are
enough cores; the coordinator on a free local port), waits for them, and ends all of them if one
fails or on Ctrl-C. Process 0 writes the policy, the checkpoint and the summary. The workers die
with their launcher (even one killed with SIGKILL) and never write a file after it has ended:
on Linux the kernel kills them as it exits (``PR_SET_PDEATHSIG``); on every system a worker
checks before each write that its launcher is still its parent, and a watcher thread ends it
within :data:`WATCH_PERIOD` seconds otherwise (docs/reliability.md).

**From Python**, start the same script N times and call, before any other JAX work::

    from distil_jax import parallel
    parallel.initialize(num_processes=2, process_id=i, coordinator="127.0.0.1:8476")
    result = dj.train(plant, config, states, ...)   # identical result on every process

or let :func:`launch` start the N processes of a script. **Several hosts**: call
``jax.distributed.initialize(...)`` as on any JAX cluster (on SLURM/Open MPI without arguments)
and run the same script on every host; nothing else changes.

What to expect: the members are solved in N groups instead of one joint ODE, so a step equals
the single-process step to the solver tolerance, not to round-off (a resumed run still ends
bit-identical to an uninterrupted one with the same number of processes). Every minibatch size of
the schedule must be a multiple of N (checked before any work). The collective is a few
kilobytes per step (gloo over TCP on a CPU).
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

__all__ = [
    "ENV_COORDINATOR",
    "ENV_LAUNCHER",
    "ENV_NUM_PROCESSES",
    "ENV_PROCESS_ID",
    "check_split",
    "initialize",
    "launch",
]

#: Environment variables :func:`launch` gives each worker (read by :func:`initialize`).
ENV_COORDINATOR = "DISTIL_JAX_COORDINATOR"
ENV_NUM_PROCESSES = "DISTIL_JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "DISTIL_JAX_PROCESS_ID"
#: The launcher's pid, given by :func:`launch`: the worker dies with that process.
ENV_LAUNCHER = "DISTIL_JAX_LAUNCHER_PID"

#: Seconds between a worker's checks that its launcher is alive (where the kernel cannot tell it).
WATCH_PERIOD = 0.5

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _check_count(n, what: str) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"{what} must be a positive integer; got {n!r}.")
    return n


def check_split(batch_sizes, num_processes: int) -> None:
    """Raise ValueError unless every minibatch size splits equally between the processes."""
    bad = sorted({int(b) for b in batch_sizes if int(b) % num_processes})
    if bad:
        raise ValueError(
            f"minibatch size(s) {bad} are not multiples of the {num_processes} processes of this "
            "data-parallel run (each process takes an equal share)."
        )


def initialize(
    num_processes: int | None = None,
    process_id: int | None = None,
    coordinator: str | None = None,
    *,
    pin_core: bool = True,
) -> bool:
    """Join a data-parallel run of ``num_processes`` processes on this host (or several).

    Arguments default to the environment variables :func:`launch` sets; without them and without
    arguments nothing happens and ``False`` is returned (a plain single-process run). A worker
    of :func:`launch` first ties its life to the launcher's (:func:`die_with_launcher`). With
    ``pin_core`` and at least ``num_processes`` usable cores, process ``i`` is restricted to the
    ``i``-th of them, so that XLA sizes its thread pool to one core. Must be called before any
    JAX computation (``jax.distributed.initialize``'s rule). Returns ``True`` once joined.
    """
    env = os.environ
    if num_processes is None and process_id is None and coordinator is None:
        if ENV_NUM_PROCESSES not in env:
            return False
        if ENV_LAUNCHER in env:  # popped: a process this worker starts is not tied to it
            die_with_launcher(int(env.pop(ENV_LAUNCHER)))
        num_processes = int(env[ENV_NUM_PROCESSES])
        process_id = int(env[ENV_PROCESS_ID])
        coordinator = env[ENV_COORDINATOR]
    _check_count(num_processes, "num_processes")
    if not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id must be in [0, {num_processes}); got {process_id!r}.")
    if not isinstance(coordinator, str) or ":" not in coordinator:
        raise ValueError(f"coordinator must be 'host:port'; got {coordinator!r}.")
    if pin_core and hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) >= num_processes:
            os.sched_setaffinity(0, {cores[process_id]})
    import jax

    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
    return True


def die_with_launcher(launcher_pid: int, *, parent_death_signal: bool = True) -> None:
    """End this process when its parent ``launcher_pid`` ends, and never write after that.

    With ``parent_death_signal`` on Linux, the kernel sends this process SIGKILL as the launcher
    exits (``prctl(PR_SET_PDEATHSIG)``). On every system, every later atomic write of the
    package (:mod:`distil_jax._io`) first checks that the launcher is still the parent and
    otherwise raises RuntimeError (the file is not written), and a daemon thread kills this
    process within :data:`WATCH_PERIOD` seconds of the launcher's end. If the launcher has
    already ended, this process exits at once (code 1).
    """
    from . import _io

    if parent_death_signal:
        _set_parent_death_signal(signal.SIGKILL)

    def gone() -> bool:  # an orphan is adopted by another process: its parent changes
        return os.getppid() != launcher_pid

    if gone():  # ended before the death signal was set
        os._exit(1)

    def check(path: str) -> None:
        if gone():
            raise RuntimeError(
                f"the launcher (pid {launcher_pid}) of this data-parallel worker has ended; "
                f"{path} is not written."
            )

    def watch() -> None:
        while not gone():
            time.sleep(WATCH_PERIOD)
        os.kill(os.getpid(), signal.SIGKILL)

    _io.add_commit_check(check)
    threading.Thread(target=watch, name="distil_jax-launcher-watch", daemon=True).start()


def _set_parent_death_signal(sig: int) -> bool:
    """Linux: ask the kernel to send ``sig`` to this process when its parent ends. No public
    Python API exists for ``prctl``, so libc's is called through ctypes; elsewhere (or if it
    fails) returns False and the watcher thread of :func:`die_with_launcher` does the work."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, ctypes.c_ulong(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(python_args: Sequence[str], num_processes: int, *, poll: float = 0.2) -> int:
    """Run ``python *python_args`` (e.g. ``["script.py", ...]`` or ``["-m", "pkg", ...]``) as
    ``num_processes`` workers of one data-parallel run on this host, each calling
    :func:`initialize` without arguments, and wait for them; returns the first non-zero exit
    code (the other workers are then ended) or 0. Worker 0 keeps this process's stdout; the
    others' stdout is discarded (their stderr is kept, so that an error in any of them is
    seen). Ctrl-C is passed on to the workers and 130 returned. The workers die with this
    process however it ends (:func:`die_with_launcher`)."""
    _check_count(num_processes, "num_processes")
    coordinator = f"127.0.0.1:{_free_port()}"
    procs = []
    for i in range(num_processes):
        env = dict(
            os.environ,
            **{
                ENV_COORDINATOR: coordinator,
                ENV_NUM_PROCESSES: str(num_processes),
                ENV_PROCESS_ID: str(i),
                ENV_LAUNCHER: str(os.getpid()),
            },
        )
        procs.append(
            subprocess.Popen(
                [sys.executable, *python_args],
                env=env,
                stdout=None if i == 0 else subprocess.DEVNULL,
            )
        )
    try:
        while True:
            codes = [p.poll() for p in procs]
            failed = [c for c in codes if c not in (None, 0)]
            if failed:
                _end(procs)
                return failed[0]
            if all(c == 0 for c in codes):
                return 0
            time.sleep(poll)
    except KeyboardInterrupt:
        _end(procs, sig=signal.SIGINT, grace=10.0)
        return 130


def _end(procs, sig=signal.SIGTERM, grace: float = 5.0) -> None:
    """Signal the workers still running, give them ``grace`` seconds, then kill the rest."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(sig)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
