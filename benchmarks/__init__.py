"""CPU benchmarks of distil_jax against what a user would pick instead (issue 6).

Run ``python -m benchmarks [--quick] [--only NAME]`` from the repository root. Each
``bench_<name>.py`` module provides ``run(quick: bool) -> Result``; the runner prints one table
and writes ``benchmarks/RESULTS.md``. The baselines (PyTorch + torchdiffeq, SciPy) live in the
private modules here and need the ``bench`` extra; the package itself never imports torch.

Timing conventions (shared by every benchmark): wall-clock ``time.perf_counter`` around a call that
blocks until its result is ready; the first call of a jitted function is reported apart as
"compile" (first call minus the median of the following ones); figures are medians over repeats;
two competitors are timed alternately (A, B, A, B, …) so that background load hits both alike.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Figure",
    "Result",
    "Timing",
    "TrainingSetup",
    "fit_exponent",
    "process_info",
    "run_in_child",
    "time_alternating",
    "time_calls",
    "training_setup",
]


@dataclass
class Timing:
    """Wall times (s) of repeated calls: ``first`` (includes compilation for jitted code) and the
    ``times`` of the calls after it."""

    first: float
    times: list[float]

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def p95(self) -> float:
        s = sorted(self.times)
        return s[min(len(s) - 1, math.ceil(0.95 * len(s)) - 1)]

    @property
    def compile(self) -> float:
        """First call minus a typical call: the one-off tracing + compilation cost."""
        return max(self.first - self.median, 0.0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "first_s": self.first,
            "median_s": self.median,
            "p95_s": self.p95,
            "compile_s": self.compile,
            "repeats": len(self.times),
        }


def time_calls(fn: Callable[[], Any], repeats: int) -> Timing:
    """Call ``fn`` once (timed as ``first``) and then ``repeats`` times. ``fn`` must block."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return Timing(first, times)


def time_alternating(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, Timing]:
    """Time several competitors side by side: one warm-up call each, then ``repeats`` rounds
    calling each once in turn (so that a load burst on the machine does not favour one)."""
    firsts: dict[str, float] = {}
    for name, fn in fns.items():
        start = time.perf_counter()
        fn()
        firsts[name] = time.perf_counter() - start
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: Timing(firsts[name], times[name]) for name in fns}


def fit_exponent(sizes, times) -> float:
    """Least-squares slope of log(time) against log(size): time ∝ size^exponent."""
    lx = [math.log(s) for s in sizes]
    ly = [math.log(t) for t in times]
    mx, my = statistics.fmean(lx), statistics.fmean(ly)
    sxx = sum((x - mx) ** 2 for x in lx)
    sxy = sum((x - mx) * (y - my) for x, y in zip(lx, ly, strict=True))
    return sxy / sxx


def run_in_child(
    target: str,
    kwargs: dict[str, Any],
    *,
    env: dict[str, str] | None = None,
    cores: int | None = None,
) -> Any:
    """``target(**kwargs)`` in a fresh interpreter; returns its JSON-able result.

    ``target`` is ``"module:function"`` (e.g. ``"benchmarks.bench_online:_jit_child"``). For what
    must hold before JAX starts: ``env`` is added to the environment (e.g. ``XLA_FLAGS``);
    ``cores=k`` restricts the process to its first k allowed CPU cores (Linux
    ``sched_setaffinity``, as ``taskset`` does: XLA then sizes its thread pool to k). A failing
    child raises with the tail of its stderr.
    """
    module, func = target.split(":")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    child_env = dict(os.environ)
    child_env.update(env or {})
    child_env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, child_env.get("PYTHONPATH")]))
    lines = ["import json, os"]
    if cores is not None:
        lines.append(f"os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:{int(cores)}])")
    lines += [
        f"from {module} import {func}",
        f"print('RESULT ' + json.dumps({func}(**json.loads({json.dumps(json.dumps(kwargs))}))))",
    ]
    proc = subprocess.run(
        [sys.executable, "-c", "\n".join(lines)],
        env=child_env,
        cwd=root,
        capture_output=True,
        text=True,
    )
    found = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not found:
        raise RuntimeError(
            f"benchmark child {target} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    return json.loads(found[-1][len("RESULT ") :])


def process_info() -> dict[str, Any]:
    """What this process runs with: usable CPU cores and ``XLA_FLAGS`` (reported by
    :func:`run_in_child`'s children, and checked by the tests)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cores": cores, "xla_flags": os.environ.get("XLA_FLAGS", "")}


@dataclass
class Figure:
    """One headline number of the suite: ``value`` against ``target`` (a comparison string such
    as ``">= 100"``; empty when the issue sets none)."""

    name: str
    value: float
    target: str = ""
    unit: str = "×"

    @property
    def met(self) -> bool | None:
        if not self.target:
            return None
        op, bound = self.target.split()
        bound = float(bound)
        return {">=": self.value >= bound, "<=": self.value <= bound}[op]


@dataclass
class Result:
    """What one benchmark returns: headline figures, a detail table and notes."""

    name: str
    title: str
    figures: list[Figure]
    columns: list[str]
    rows: list[list[Any]]
    notes: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainingSetup:
    """The project's training step and its inputs for one column (shared by several benchmarks).

    ``step(key, batch)`` calls :func:`distil_jax.training.make_step` exactly as
    :func:`distil_jax.training.train` does and blocks until the new state and loss are ready;
    ``samples(key, batch)`` returns the ``(z0s, noises, ds)`` that the step with the same key
    draws (the same :func:`distil_jax.training.sample_batch` call).
    """

    column: Any
    config: Any
    data: Any
    policy: Any
    static: Any
    optim: Any
    options: Any
    state: Any

    def step(self, key, batch: int):
        import jax

        from distil_jax import training

        spec = training.LossSpec(
            self.config.horizon, self.config.l1, self.config.l2_mix, self.options
        )
        new_state, loss, info = training.make_step(
            self.state, self.column, self.data, key, batch, spec
        )
        jax.block_until_ready((new_state, loss))
        self.state = new_state
        return float(loss), info

    def forward(self, z0s, noises, ds):
        """The closed loop of members ``z0s``/``noises``/``ds`` over the training horizon as
        :func:`distil_jax.simulate_batch` solves it (objective from the start, saved at the
        end), for its solver statistics."""
        import numpy as np

        from distil_jax.closed_loop import simulate_batch

        return simulate_batch(
            self.column,
            self.policy,
            z0s,
            ds,
            np.array([float(self.config.horizon)]),
            noise=noises,
            cost_start=None,
            options=self.options,
        )

    def samples(self, key, batch: int):
        from distil_jax import training

        return training.sample_batch(key, self.data, batch)


def training_setup(
    column=None,
    *,
    initial_states: str = "open_loop",
    n_states: int = 64,
    seed: int = 0,
    horizon: float = 20.0,
    options=None,
) -> TrainingSetup:
    """κ_all's training set-up (SPEC §4–§5: 30→30→2 policy, noise, disturbance levels).

    ``initial_states``: ``"open_loop"`` — :func:`distil_jax.training.open_loop_states` (short
    open-loop runs around the steady state, the stand-in for the operating region) — or
    ``"equimolar"`` — the SPEC §7 start-up state (used where no steady state is computed, e.g.
    columns of other sizes).
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import distil_jax as dj
    from distil_jax import training

    column = dj.Column() if column is None else column
    solver = {} if options is None else {"solver": options}
    config = training.preset("all", horizon=float(horizon), **solver)
    if initial_states == "open_loop":
        states = training.open_loop_states(column, jax.random.PRNGKey(seed + 1), n_states)
    elif initial_states == "equimolar":
        states = jnp.tile(column.equimolar_state(), (n_states, 1))
    else:
        raise ValueError(
            f"initial_states must be 'open_loop' or 'equimolar'; got {initial_states!r}"
        )
    data = training.make_training_data(column, config, states)
    policy = training.initial_policy(column, config, seed)
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    optim = training.make_optimizer(config)
    state = training.TrainState.initial(policy, optim)
    opts = config.solver
    return TrainingSetup(column, config, data, policy, static, optim, opts, state)
