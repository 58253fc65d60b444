"""Item 7 — scaling out: the training loss and gradient with the minibatch sharded over devices.

Runs in a child process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (the flag must
be set before JAX starts), so this CPU shows two JAX devices. There, side by side, the training
loss and its gradient (:func:`distil_jax.sharding.loss_and_grad`: the loss of
:mod:`distil_jax.training`, reverse mode through the closed loop) are computed for one minibatch
on one device and with the batch sharded over both devices, and the results compared.

On a 2-core CPU the forced devices share one process and its cores: expect little or no
speed-up — the point is that a user with GPUs or several hosts gets data parallelism by
configuration (see :mod:`distil_jax.sharding`). Splitting the minibatch over one-core
*processes* does pay on a CPU (:mod:`distil_jax.parallel`; measured by item 1,
``benchmarks/bench_gradient.py``).
"""

from __future__ import annotations

import os

from benchmarks import Figure, Result, run_in_child

ITEM = 7
TITLE = "Scaling out: minibatch sharded over 2 forced CPU devices (jax.sharding)"

FLAG = "--xla_force_host_platform_device_count=2"


def _child(quick: bool) -> dict:
    """Executed in the child process (2 forced devices): time and compare both variants."""
    import jax
    import numpy as np

    from benchmarks import time_calls, training_setup
    from distil_jax import sharding
    from distil_jax.closed_loop import SolverOptions
    from distil_jax.training import LossSpec

    if jax.device_count() < 2:
        raise RuntimeError(f"expected 2 forced CPU devices, got {jax.devices()}")
    horizon = 2.0 if quick else 20.0
    batch = 4 if quick else 64
    repeats = 1 if quick else 3
    setup = training_setup(
        n_states=8, horizon=horizon, initial_states="equimolar" if quick else "open_loop"
    )
    params = setup.policy  # the loss is differentiated with respect to its arrays
    samples = setup.samples(jax.random.PRNGKey(9), batch)
    one = jax.devices()[0]
    mesh = sharding.batch_mesh()
    try:  # an odd minibatch cannot be split over 2 devices: the helper must say so
        sharding.shard_batch(setup.samples(jax.random.PRNGKey(9), 3), mesh)
        indivisible_rejected = False
    except ValueError as err:
        indivisible_rejected = "multiple of the number of devices" in str(err)
    modes = {"joint": SolverOptions(), "vmap": SolverOptions(batching="vmap")}
    result = {
        "devices": [str(d) for d in jax.devices()],
        "batch": batch,
        "horizon": horizon,
        "indivisible_rejected": indivisible_rejected,
        "modes": {},
    }
    for mode, opts in modes.items():
        out, spec = {}, LossSpec(horizon, solver=opts)

        def single(spec=spec, out=out):
            b, p, c = jax.device_put((samples, params, setup.column), one)
            out["single"] = jax.block_until_ready(sharding._value_and_grad(p, c, b, spec))

        def sharded(spec=spec, out=out):
            out["sharded"] = jax.block_until_ready(
                sharding.loss_and_grad(params, setup.column, samples, spec, mesh=mesh)
            )

        t_single = time_calls(single, repeats)
        t_sharded = time_calls(sharded, repeats)
        (loss1, (J1, _)), g1 = out["single"]
        (loss2, (J2, _)), g2 = out["sharded"]
        # Compare on the host: the two results live on different device sets.
        leaves1 = [np.asarray(a) for a in jax.tree_util.tree_leaves(g1)]
        leaves2 = [np.asarray(a) for a in jax.tree_util.tree_leaves(g2)]
        grad_diff = max(float(np.max(np.abs(a - b))) for a, b in zip(leaves1, leaves2, strict=True))
        result["modes"][mode] = {
            "single": t_single.as_dict(),
            "sharded": t_sharded.as_dict(),
            "loss_single": float(loss1),
            "loss_sharded": float(loss2),
            "J_max_abs_diff": float(np.max(np.abs(np.asarray(J1) - np.asarray(J2)))),
            "grad_max_abs_diff": grad_diff,
            "grad_max_abs": max(float(np.max(np.abs(a))) for a in leaves1),
            "J_sharding": str(J2.sharding),
        }
    return result


def run_child(quick: bool) -> dict:
    """Run :func:`_child` in a fresh interpreter with 2 forced CPU devices; return its dict."""
    flags = (os.environ.get("XLA_FLAGS", "") + " " + FLAG).strip()
    return run_in_child(
        "benchmarks.bench_sharding:_child", {"quick": bool(quick)}, env={"XLA_FLAGS": flags}
    )


def run(quick: bool = False) -> Result:
    res = run_child(quick)
    rows, figures = [], []
    for mode, r in res["modes"].items():
        speedup = r["single"]["median_s"] / r["sharded"]["median_s"]
        r["speedup"] = speedup
        rows += [
            [
                f"batching={mode}, 1 device",
                f"{r['single']['median_s'] * 1e3:.1f}",
                f"{r['single']['compile_s']:.1f}",
                f"{r['loss_single']:.10g}",
                "",
            ],
            [
                f"batching={mode}, sharded over {len(res['devices'])} devices",
                f"{r['sharded']['median_s'] * 1e3:.1f}",
                f"{r['sharded']['compile_s']:.1f}",
                f"{r['loss_sharded']:.10g}",
                f"{r['grad_max_abs_diff']:.1e}",
            ],
        ]
        figures.append(
            Figure(f"speed-up, 2 forced CPU devices vs 1 (batching={mode})", speedup, "", "×")
        )
    joint = res["modes"]["joint"]
    notes = [
        f"Minibatch {res['batch']}, horizon {res['horizon']} min; loss + gradient "
        "(distil_jax.sharding.loss_and_grad); medians after the first (compile) call.",
        f"Largest gradient entry {joint['grad_max_abs']:.2e}; per-trajectory J stays sharded "
        f"({joint['J_sharding']}).",
        "Both variants in one child process with XLA_FLAGS=" + FLAG + " (2 forced devices on "
        "the same 2 cores). A sharded adaptive solve synchronises the devices at every step "
        "(the loop's stopping test; with batching='joint' also the shared error norm), which "
        "costs more than it saves when the 'devices' are threads on the same 2 cores.",
    ]
    return Result(
        name="sharding",
        title=TITLE,
        figures=figures,
        columns=["variant", "loss + gradient (ms)", "compile (s)", "loss", "max |Δ grad|"],
        rows=rows,
        notes=notes,
        data=res,
    )
