"""Item 4 — scaling with column size: training-step time for 25, 41 and 81 stages.

The same column family at three sizes — ``Column(n_stages=n, feed_stage=(n + 1) // 2)`` with every
other parameter at its SPEC §1 default — and the same policy shape (all n + 5 candidate
measurements → 30 → 2). Each size runs the project's training step
(:func:`distil_jax.training.make_step`, minibatch 1, 20-minute horizon, default Bosh3 + PID
1e-6/1e-8) from the SPEC §7 start-up state (equimolar; no steady state is needed, so every size
uses the same initial condition) with one fixed sample of noise and disturbances per size. The
fitted exponent is the least-squares slope of log(time) against log(number of states); the
per-step exponent (time / solver steps) separates the cost of one step from the number of steps.
"""

from __future__ import annotations

import jax
import numpy as np

from benchmarks import Figure, Result, fit_exponent, time_calls, training_setup

ITEM = 4
TITLE = "Scaling with column size: training-step time vs number of stages"


def run(quick: bool = False) -> Result:
    import distil_jax as dj

    sizes = (9, 13) if quick else (25, 41, 81)
    horizon = 2.0 if quick else 20.0
    repeats = 2 if quick else 5
    rows, times, steps, n_states, data = [], [], [], [], {}
    key = jax.random.PRNGKey(7)
    for n in sizes:
        col = dj.Column(n_stages=n, feed_stage=(n + 1) // 2)
        setup = training_setup(col, initial_states="equimolar", n_states=4, horizon=horizon)
        timing = time_calls(lambda s=setup: s.step(key, 1), repeats)
        z0s, noises, ds = setup.samples(key, 1)
        sol = setup.forward(z0s, noises, ds)
        n_steps = int(np.asarray(sol.num_steps)[0])
        times.append(timing.median)
        steps.append(n_steps)
        n_states.append(col.n_states)
        rows.append(
            [
                n,
                col.n_states,
                f"{timing.median * 1e3:.1f}",
                f"{timing.compile:.1f}",
                n_steps,
                f"{timing.median / n_steps * 1e6:.1f}",
            ]
        )
        data[f"n{n}"] = {**timing.as_dict(), "steps": n_steps, "n_states": col.n_states}
    exponent = fit_exponent(n_states, times)
    per_step = fit_exponent(n_states, [t / s for t, s in zip(times, steps, strict=True)])
    data.update({"exponent": exponent, "per_step_exponent": per_step})
    notes = [
        f"Horizon {horizon} min; median of {repeats} steps after the first (compile) call; "
        "steps = accepted + rejected solver steps of the forward solve of the same sample.",
        f"Fitted exponent of time ∝ n_states^p: p = {exponent:.2f} (per solver step "
        f"{per_step:.2f}).",
    ]
    return Result(
        name="scaling",
        title=TITLE,
        figures=[
            Figure("time exponent in n_states", exponent, "<= 1.2", ""),
            Figure("per-step time exponent", per_step, "", ""),
        ],
        columns=["stages", "states", "step (ms)", "compile (s)", "solver steps", "µs / step"],
        rows=rows,
        notes=notes,
        data=data,
    )
