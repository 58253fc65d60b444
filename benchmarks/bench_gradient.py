"""Item 1 — one closed-loop training step: distil_jax vs PyTorch + torchdiffeq.

distil_jax: :func:`distil_jax.training.make_step` as training runs it (κ_all: 30→30→2 policy,
noise, disturbance levels; 20-minute horizon; Tsit5 + PID rtol 1e-6 / atol 1e-8;
``RecursiveCheckpointAdjoint``; sampling, loss, gradient and guarded RMSProp update in one jitted
call), minibatch 1 and 64.

Baseline: :mod:`benchmarks._torch_baseline` — the same closed loop (same equations through a torch
ops adapter, same policy and initial weights, same noise, same stage cost) integrated with
torchdiffeq's ``dopri5`` at the same tolerances, backpropagation through the solver, RMSProp with
the same hyper-parameters, on *the very samples* the distil_jax step draws. The two are run
alternately, step for step from the same initial policy, so the per-step losses can be compared
(they agree to the solvers' tolerance).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from benchmarks import Figure, Result, Timing, training_setup

ITEM = 1
TITLE = "Closed-loop gradient step (20-min horizon): distil_jax vs PyTorch + torchdiffeq"

TARGETS = {1: ">= 100", 64: ">= 20"}


def run(quick: bool = False) -> Result:
    from benchmarks import _torch_baseline as tb

    horizon = 2.0 if quick else 20.0
    batches = (2,) if quick else (1, 64)
    repeats = 1 if quick else 3
    rows, figures, data = [], [], {}
    for batch in batches:
        setup = training_setup(
            horizon=horizon,
            n_states=8 if quick else 64,
            initial_states="equimolar" if quick else "open_loop",
        )
        loop = tb.TorchClosedLoop(setup.column, setup.policy)
        step_torch = tb.make_step(
            loop, learning_rate=setup.config.learning_rate, decay=0.9, eps=1e-8
        )
        rtol, atol = setup.config.rtol, setup.config.atol
        jax_times, torch_times, diffs, evals = [], [], [], []
        for i in range(repeats + 1):
            key = jax.random.fold_in(jax.random.PRNGKey(100 + batch), i)
            z0s, noises, ds = (np.asarray(a) for a in setup.samples(key, batch))
            start = time.perf_counter()
            loss_jax, info = setup.step(key, batch)
            jax_times.append(time.perf_counter() - start)
            loop.n_evals = 0
            start = time.perf_counter()
            loss_torch = step_torch(z0s.T, ds.T, noises.T, horizon, rtol=rtol, atol=atol)
            torch_times.append(time.perf_counter() - start)
            evals.append(loop.n_evals)
            diffs.append(abs(loss_torch - loss_jax) / abs(loss_jax))
            if bool(info["skipped"]):
                raise RuntimeError(f"distil_jax training step {i} at batch {batch} was skipped")
        tj, tt = Timing(jax_times[0], jax_times[1:]), Timing(torch_times[0], torch_times[1:])
        ratio = tt.median / tj.median
        rows.append(
            [
                f"batch {batch}",
                f"{tj.median * 1e3:.1f}",
                f"{tj.compile:.1f}",
                f"{tt.median * 1e3:.0f}",
                f"{np.median(evals[1:]) / 6:.0f}",
                f"{ratio:.1f}",
                TARGETS.get(batch, ""),
                f"{max(diffs):.1e}",
            ]
        )
        figures.append(
            Figure(f"torchdiffeq / distil_jax, batch {batch}", ratio, TARGETS.get(batch, ""))
        )
        data[f"batch_{batch}"] = {
            "distil_jax": tj.as_dict(),
            "torch": tt.as_dict(),
            "ratio": ratio,
            "loss_rel_diff": diffs,
            "torch_rhs_evals": evals,
        }
    notes = [
        f"Horizon {horizon} min, rtol {rtol}, atol {atol}; medians of {repeats} steps after a "
        "first (compile / warm-up) step; each step draws new samples, the same for both sides.",
        "Both integrate the batch as one ODE (one step size for all members; distil_jax's default "
        "batching='joint' accepts a step only if every member meets the tolerances). "
        "'torch steps' = rhs evaluations / 6.",
        f"torch threads: {__import__('torch').get_num_threads()}.",
    ]
    return Result(
        name="gradient",
        title=TITLE,
        figures=figures,
        columns=[
            "minibatch",
            "distil_jax (ms)",
            "distil_jax compile (s)",
            "torch (ms)",
            "torch steps",
            "ratio",
            "target",
            "loss rel. diff",
        ],
        rows=rows,
        notes=notes,
        data=data,
    )
