"""Timing of the training step and the closed-loop forward solve (issue 3; a script, not a test).

Run from the repository root::

    python benchmarks/bench_training.py [--horizon 20] [--repeats 3] [--compare-solvers]

Prints: the compile time of :func:`distil_jax.training.make_step` (first call minus a warm call);
the time of one training step (sampling, loss, reverse-mode gradient through the solver, guarded
RMSProp update) at minibatch 1 and 64 on a ``--horizon``-minute horizon; the forward time per
trajectory in one batched solve of 64 (:func:`distil_jax.closed_loop.simulate_batch`); and with
``--compare-solvers`` the gradient step at minibatch 8 for Bosh3 / Tsit5 / Dopri5 / Kvaerno5 on this
horizon and on a 10× longer one (the explicit-vs-implicit comparison the issue asks for).

Set-up as training runs it: κ_all (30→30→2, untrained Glorot initial policy, seed 0), SPEC noise,
disturbance levels, initial states from short open-loop runs around the steady state, the default
:class:`~distil_jax.closed_loop.SolverOptions` (Bosh3, PI control at rtol 1e-6 / atol 1e-8, joint
batching, ``RecursiveCheckpointAdjoint`` with a checkpoint at every step). Wall-clock medians over
``--repeats`` calls after a warm-up; every call blocks until its result is ready.
"""

from __future__ import annotations

import argparse
import statistics
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

import distil_jax  # noqa: F401  (float64)
from distil_jax.closed_loop import SolverOptions, simulate_batch
from distil_jax.column import Column
from distil_jax.measurements import NoiseModel
from distil_jax.training import (
    LossSpec,
    TrainState,
    initial_policy,
    make_optimizer,
    make_step,
    make_training_data,
    open_loop_states,
    preset,
)
from distil_jax.training.step import _make_step


def _block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if eqx.is_array(a) else a, x)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        _block(fn())
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def _step_timer(column, config, data, batch, opts):
    state = TrainState.initial(initial_policy(column, config, 0), make_optimizer(config))
    spec = LossSpec(config.horizon, 0.0, config.l2_mix, opts)
    counter = iter(range(10**9))

    def call():
        key = jax.random.PRNGKey(next(counter))
        # The same state each call: every call is one step from the initial policy.
        return make_step(state, column, data, key, batch, spec)

    return call


def time_step(column, config, data, batch, opts, repeats):
    """(first call s, median warm call s) of one training step at ``batch``."""
    call = _step_timer(column, config, data, batch, opts)
    tic = time.perf_counter()
    _block(call())
    first = time.perf_counter() - tic
    return first, _median_time(call, repeats)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare-solvers", action="store_true")
    args = ap.parse_args(argv)

    column = Column()
    config = preset("all", horizon=args.horizon)
    states = open_loop_states(column, jax.random.PRNGKey(0), 64)
    data = make_training_data(column, config, states)
    opts = SolverOptions()
    print(f"jax {jax.__version__}, diffrax {diffrax.__version__}, devices {jax.devices()}")
    print(f"horizon {args.horizon:g} min, default SolverOptions: {opts}")

    # Compile alone (ahead of time: trace + lower, then XLA compile) of the batch-1 step.
    state = TrainState.initial(initial_policy(column, config, 0), make_optimizer(config))
    spec = LossSpec(config.horizon, 0.0, config.l2_mix, opts)
    step_args = (state, column, data, jax.random.PRNGKey(0), 1, spec)
    tic = time.perf_counter()
    lowered = _make_step.lower(*step_args)
    traced = time.perf_counter() - tic
    lowered.compile()
    compiled = time.perf_counter() - tic - traced
    print(
        f"compile of the training step (batch 1), ahead of time: {traced + compiled:.2f} s "
        f"(trace + lower {traced:.2f} s, XLA {compiled:.2f} s)"
    )
    for batch in (1, 64):
        first, warm = time_step(column, config, data, batch, opts, args.repeats)
        if batch == 1:
            print(
                f"first call minus warm call of the training step (batch 1): {first - warm:.2f} s"
            )
        print(f"training step, minibatch {batch:3d}: {warm * 1e3:9.1f} ms per step")

    policy = initial_policy(column, config, 0)
    noise = NoiseModel(column).sample(jax.random.PRNGKey(1), (64,))
    ts = jnp.array([0.0, args.horizon])
    d = column.d_nominal

    def forward():
        return simulate_batch(column, policy, states, d, ts, noise=noise, cost_start=None)

    _block(forward())
    fwd = _median_time(forward, args.repeats)
    steps = simulate_batch(column, policy, states, d, ts, noise=noise).num_steps
    print(
        f"forward, one batched solve of 64 (batching='joint'): {fwd * 1e3:.1f} ms total, "
        f"{fwd / 64 * 1e3:.2f} ms per trajectory; solver steps per trajectory median "
        f"{int(jnp.median(steps))}, max {int(steps.max())}"
    )

    if args.compare_solvers:
        solvers = {
            "Bosh3": diffrax.Bosh3(),
            "Tsit5": diffrax.Tsit5(),
            "Dopri5": diffrax.Dopri5(),
            "Kvaerno5": diffrax.Kvaerno5(),
        }
        for horizon in (args.horizon, 10 * args.horizon):
            cfg = preset("all", horizon=horizon)
            for name, solver in solvers.items():
                o = SolverOptions(solver=solver)
                first, warm = time_step(column, cfg, data, 8, o, args.repeats)
                sol = simulate_batch(
                    column,
                    policy,
                    states[:8],
                    d,
                    jnp.array([0.0, horizon]),
                    noise=noise[:8],
                    options=o,
                )
                print(
                    f"solver {name:9s} horizon {horizon:6g} min: gradient step batch 8 "
                    f"{warm * 1e3:9.1f} ms, compile {first - warm:6.1f} s, steps/trajectory "
                    f"{int(jnp.median(sol.num_steps))}"
                )


if __name__ == "__main__":
    main()
