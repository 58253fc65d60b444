"""Item 5 — solver comparison behind the defaults: explicit vs implicit, tolerances, adjoints.

Every configuration is a :class:`distil_jax.closed_loop.SolverOptions` handed to the project's
closed loop, on one training sample (an open-loop state, κ_all-shaped untrained policy, noise and
disturbances drawn as training draws them):

* forward — :func:`distil_jax.closed_loop.simulate_batch` of the one trajectory (it also reports
  the solver's steps, accepted + rejected);
* gradient — reverse mode through :func:`distil_jax.closed_loop.trajectory_objective` (the
  training loss of one sample) with respect to the policy parameters, jitted.

The gradient error is relative (2-norm over all parameters) to the reference run of the same
horizon (Tsit5 at 1e-8/1e-10 for the training horizon; the default for the long one). Two
horizons: the training horizon (20 min) and a long one (200 min), where the fast liquid mode holds
explicit solvers to small steps and implicit ones may win.

A second part compares, on one minibatch of 64 at the training horizon, the two ways of solving a
batch (``SolverOptions.batching``: one joint ODE or ``jax.vmap`` over solves) and the number of
checkpoints of ``RecursiveCheckpointAdjoint``: forward = :func:`~distil_jax.closed_loop.
simulate_batch` of the 64, gradient = the mean of :func:`~distil_jax.closed_loop.batch_objective`
(the training loss), its error relative to vmap at 1e-8/1e-10.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import Figure, Result, time_calls, training_setup

ITEM = 5
TITLE = "Solver comparison (forward and gradient of one closed-loop trajectory)"


def _configs(quick: bool, horizon_long: float):
    from distil_jax.closed_loop import SolverOptions

    short = 2.0 if quick else 20.0
    # The reference is a 5th-order pair at tight tolerances (the default 3rd-order one would need
    # thousands of steps there).
    ref = ("Tsit5 1e-8/1e-10", SolverOptions(solver=diffrax.Tsit5(), rtol=1e-8, atol=1e-10))
    if quick:  # a tight reference and the default: checks the machinery, not the figures
        return [
            (short, ref[0], ref[1], True),
            (short, "Bosh3 1e-6/1e-8 (default)", SolverOptions(), False),
        ]
    ckpt256 = diffrax.RecursiveCheckpointAdjoint(checkpoints=256)
    tsit5 = diffrax.Tsit5()
    return [
        (short, ref[0], ref[1], True),
        (short, "Bosh3 1e-6/1e-8 (default)", SolverOptions(), False),
        (short, "Tsit5 1e-6/1e-8", SolverOptions(solver=tsit5), False),
        (short, "Dopri5 1e-6/1e-8", SolverOptions(solver=diffrax.Dopri5()), False),
        (short, "Bosh3 1e-4/1e-6", SolverOptions(rtol=1e-4, atol=1e-6), False),
        (short, "Kvaerno3 1e-6/1e-8", SolverOptions(solver=diffrax.Kvaerno3()), False),
        (short, "Kvaerno5 1e-6/1e-8", SolverOptions(solver=diffrax.Kvaerno5()), False),
        (
            short,
            "Bosh3 default, 256 checkpoints",
            SolverOptions(adjoint=ckpt256),
            False,
        ),
        (
            short,
            "Bosh3 default, BacksolveAdjoint",
            SolverOptions(adjoint=diffrax.BacksolveAdjoint()),
            False,
        ),
        (horizon_long, "Bosh3 1e-6/1e-8 (default)", SolverOptions(), True),
        (horizon_long, "Tsit5 1e-6/1e-8", SolverOptions(solver=tsit5), False),
        (horizon_long, "Kvaerno3 1e-6/1e-8", SolverOptions(solver=diffrax.Kvaerno3()), False),
    ]


def _batch_configs(quick: bool):
    from distil_jax.closed_loop import SolverOptions

    short = 2.0 if quick else 20.0
    ckpt = lambda k: diffrax.RecursiveCheckpointAdjoint(checkpoints=k)
    ref = (
        "vmap, Tsit5 1e-8/1e-10",
        SolverOptions(solver=diffrax.Tsit5(), rtol=1e-8, atol=1e-10, batching="vmap"),
    )
    if quick:
        return short, [(ref[0], ref[1], True), ("joint (default)", SolverOptions(), False)]
    return short, [
        (ref[0], ref[1], True),
        ("joint (default)", SolverOptions(), False),
        ("joint, Tsit5", SolverOptions(solver=diffrax.Tsit5()), False),
        ("vmap", SolverOptions(batching="vmap"), False),
        ("joint, checkpoints √(2·max_steps) (diffrax's)", SolverOptions(adjoint=ckpt(None)), False),
        ("joint, checkpoints 64", SolverOptions(adjoint=ckpt(64)), False),
        ("joint, checkpoints 256", SolverOptions(adjoint=ckpt(256)), False),
        (
            "vmap, checkpoints √(2·max_steps)",
            SolverOptions(batching="vmap", adjoint=ckpt(None)),
            False,
        ),
    ]


def _measure(horizon, label, forward, gradient, out, repeats, ref):
    """Time ``forward`` and ``gradient`` (which leave their results in ``out``), compare the
    gradient with ``ref`` (None: this row is the reference) and build the table row and its
    RESULTS.json entry — for both parts of the comparison. Returns (row, entry, gradient)."""
    tf = time_calls(forward, repeats)
    tg = time_calls(gradient, repeats)
    sol = out["fwd"]
    J, g = out["grad"]
    flat = jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(g)])
    err = 0.0 if ref is None else float(jnp.linalg.norm(flat - ref) / jnp.linalg.norm(ref))
    ok = bool(np.all(np.asarray(sol.ok))) and bool(jnp.all(jnp.isfinite(flat)))
    steps = int(np.asarray(sol.num_steps).max())
    row = [
        f"{horizon:g}",
        label,
        steps,
        f"{tf.median * 1e3:.1f}",
        f"{tg.median * 1e3:.1f}",
        f"{tf.compile + tg.compile:.1f}",
        "reference" if ref is None else f"{err:.1e}",
        "yes" if ok else "NO",
    ]
    entry = {
        "steps": steps,
        "forward": tf.as_dict(),
        "gradient": tg.as_dict(),
        "grad_rel_err": err,
        "J": float(J),
        "ok": ok,
    }
    return row, entry, flat


def _run_batch(quick: bool, repeats: int):
    from distil_jax.closed_loop import batch_objective, simulate_batch

    batch = 4 if quick else 64
    horizon, configs = _batch_configs(quick)
    setup = training_setup(n_states=batch)
    col, policy = setup.column, setup.policy
    z0s, noises, ds = setup.samples(jax.random.PRNGKey(12), batch)
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    rows, data, ref = [], {}, None
    for label, opts, is_ref in configs:
        out = {}

        def forward(o=opts, out=out):
            sol = simulate_batch(
                col, policy, z0s, ds, np.array([horizon]), noise=noises, cost_start=None, options=o
            )
            out["fwd"] = jax.block_until_ready(sol)

        grad_fn = eqx.filter_jit(
            eqx.filter_value_and_grad(
                lambda p, o: jnp.mean(
                    batch_objective(
                        col, eqx.combine(p, static), z0s, noises, ds, horizon, options=o
                    )[0]
                )
            )
        )

        def gradient(o=opts, out=out, grad_fn=grad_fn):
            out["grad"] = jax.block_until_ready(grad_fn(params, o))

        row, entry, flat = _measure(
            horizon,
            f"batch {batch}: {label}",
            forward,
            gradient,
            out,
            repeats,
            None if is_ref else ref,
        )
        ref = flat if is_ref else ref
        rows.append(row)
        data[f"batch {batch} {label}"] = entry
    return rows, data


def run(quick: bool = False) -> Result:
    from distil_jax.closed_loop import simulate_batch, trajectory_objective

    horizon_long = 200.0
    setup = training_setup(n_states=8)
    col, policy = setup.column, setup.policy
    z0s, noises, ds = setup.samples(jax.random.PRNGKey(11), 1)
    z0, eta, d = z0s[0], noises[0], ds[0]
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    repeats = 1 if quick else 3

    rows, data, refs, figures = [], {}, {}, []
    for horizon, label, opts, is_ref in _configs(quick, horizon_long):
        out = {}

        def forward(o=opts, h=horizon, out=out):
            sol = simulate_batch(
                col, policy, z0s, ds, np.array([h]), noise=noises, cost_start=None, options=o
            )
            out["fwd"] = jax.block_until_ready(sol)

        grad_fn = eqx.filter_jit(
            eqx.filter_value_and_grad(
                lambda p, o, h: trajectory_objective(
                    col, eqx.combine(p, static), z0, eta, d, h, options=o
                )[0]
            )
        )

        def gradient(o=opts, h=horizon, out=out, grad_fn=grad_fn):
            out["grad"] = jax.block_until_ready(grad_fn(params, o, h))

        row, entry, flat = _measure(
            horizon, label, forward, gradient, out, repeats, None if is_ref else refs[horizon]
        )
        if is_ref:
            refs[horizon] = flat
        rows.append(row)
        data[f"{horizon:g} {label}"] = entry
    batch_rows, batch_data = _run_batch(quick, repeats)
    rows += batch_rows
    data.update(batch_data)
    default = {k: v for k, v in data.items() if "(default)" in k and not k.startswith("batch")}
    for key, v in default.items():
        figures.append(
            Figure(
                f"default gradient @ {key.split()[0]} min",
                v["gradient"]["median_s"] * 1e3,
                "",
                "ms",
            )
        )
    notes = [
        "Forward = simulate_batch of the single trajectory; gradient = jitted value_and_grad of "
        "trajectory_objective w.r.t. the policy parameters; medians of "
        f"{repeats} calls after the first; compile = both first calls minus their medians.",
        "grad. rel. error: ‖g − g_ref‖ / ‖g_ref‖ with g_ref the 'reference' row of the same "
        "horizon (Tsit5 1e-8/1e-10 at the short one, the default at the long one). "
        "BacksolveAdjoint solves the adjoint ODE backwards (approximate gradient).",
        "batch rows: 'steps' is the largest member's (joint: the shared count); forward = "
        "simulate_batch of the whole minibatch, gradient = of the mean of batch_objective; "
        "error relative to the batch reference row.",
        "Second-order explicit methods (diffrax Heun, Midpoint, Ralston) are not listed: at "
        "1e-6/1e-8 they are accuracy-limited and reached max_steps on this problem.",
    ]
    return Result(
        name="solvers",
        title=TITLE,
        figures=figures,
        columns=[
            "horizon (min)",
            "solver",
            "steps",
            "forward (ms)",
            "gradient (ms)",
            "compile (s)",
            "grad. rel. error",
            "ok",
        ],
        rows=rows,
        notes=notes,
        data=data,
    )
