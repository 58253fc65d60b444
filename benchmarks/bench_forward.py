"""Item 2 — batched closed-loop forward simulation vs ``scipy.integrate.solve_ivp``.

distil_jax: :func:`distil_jax.closed_loop.simulate_batch` — the whole test sequence
(:func:`distil_jax.disturbances.generate_sequence` with ``TEST_SEED``; SPEC §7: 100 disturbance
changes from t = 15 min) from the equimolar start, 64 noise realisations (SPEC §3, each
held along its trajectory) in ONE joint diffrax solve (the default Bosh3, PID rtol 1e-6 /
atol 1e-8, the changes as ``jump_ts``), saved every 30 s. Reported per trajectory (batch time / 64).

Baseline: the same closed loop (same equations, a NumPy copy of the same policy, the same noise
vectors) with ``solve_ivp`` (LSODA and RK45, same tolerances), one trajectory at a time, restarted
at every disturbance change and at the start of the cumulative objective, saved every 30 s too.
The cumulative objective of each baseline trajectory is compared with the JAX one of the same
noise realisation, so the two sides are checked to integrate the same system.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from benchmarks import Figure, Result, time_calls

ITEM = 2
TITLE = "Batched closed-loop forward simulation vs solve_ivp (per trajectory)"

RTOL, ATOL = 1e-6, 1e-8
SAVE_DT = 0.5


def run(quick: bool = False) -> Result:
    import distil_jax as dj
    from benchmarks._numpy_baseline import NumpyClosedLoop
    from distil_jax.closed_loop import simulate_batch
    from distil_jax.disturbances import TEST_SEED, SequenceSettings, generate_sequence
    from distil_jax.policy import MLPPolicy

    col = dj.Column()
    policy = MLPPolicy(col, jax.random.PRNGKey(0))
    n_changes = 8 if quick else 100
    batch = 4 if quick else 64
    n_scipy = 1 if quick else 2
    repeats = 1 if quick else 3
    seq = generate_sequence(TEST_SEED, col, SequenceSettings(n_changes=n_changes))
    times, values = np.asarray(seq.times), np.asarray(seq.values)
    t_end = float(times[-1])
    ts = np.append(np.arange(0.0, t_end, SAVE_DT), t_end)
    z0 = np.asarray(col.equimolar_state())
    noise = np.asarray(dj.NoiseModel(col).sample(jax.random.PRNGKey(1), (batch,)))
    z0s = np.tile(z0, (batch, 1))

    out = {}

    def jax_forward():
        sol = simulate_batch(col, policy, z0s, seq, ts, noise=noise, cost_start=15.0)
        out["sol"] = jax.block_until_ready(sol)

    timing = time_calls(jax_forward, repeats)
    sol = out["sol"]
    per_traj = timing.median / batch
    jax_cum = np.asarray(sol.cumulative_objective)
    jax_steps = np.asarray(sol.num_steps)

    loop = NumpyClosedLoop(col, policy)
    rows = [
        [
            f"distil_jax simulate_batch ({batch} in one solve)",
            f"{timing.median:.3f}",
            f"{per_traj * 1e3:.2f}",
            f"{np.median(jax_steps):.0f}",
            f"{timing.compile:.1f}",
            "",
            "",
        ]
    ]
    figures = []
    data = {"jax": timing.as_dict(), "jax_per_trajectory_s": per_traj, "t_end": t_end}
    for method in ("LSODA", "RK45"):
        walls, steps, errs = [], [], []
        for b in range(n_scipy):
            start = time.perf_counter()
            res = loop.simulate(
                z0,
                times,
                values,
                noise[b],
                method=method,
                rtol=RTOL,
                atol=ATOL,
                t_eval_dt=SAVE_DT,
                cost_start=15.0,
            )
            walls.append(time.perf_counter() - start)
            steps.append(res["steps"])
            errs.append(abs(res["cumulative"] - jax_cum[b]) / abs(jax_cum[b]))
        wall = float(np.median(walls))
        ratio = wall / per_traj
        rows.append(
            [
                f"solve_ivp {method} (one trajectory)",
                f"{wall:.3f}",
                f"{wall * 1e3:.2f}",
                f"{np.median(steps):.0f}",
                "",
                f"{ratio:.1f}",
                f"{max(errs):.1e}",
            ]
        )
        figures.append(Figure(f"solve_ivp {method} / distil_jax per trajectory", ratio, ">= 100"))
        data[method] = {"median_s": wall, "times_s": walls, "steps": steps, "rel_diff": errs}
    notes = [
        f"Test sequence (seed {TEST_SEED}): {n_changes} changes, {t_end:.0f} min, saved every "
        f"{SAVE_DT} min; rtol {RTOL}, atol {ATOL}; untrained κ_all-shaped policy (30→30→2).",
        f"{n_scipy} solve_ivp trajectories per method (distinct noise realisations); distil_jax "
        f"median of {repeats} batched solves after the first (compile) call.",
        "'rel. diff J_c' compares each solve_ivp cumulative objective with the distil_jax one of "
        "the same noise realisation.",
    ]
    return Result(
        name="forward",
        title=TITLE,
        figures=figures,
        columns=[
            "method",
            "wall (s)",
            "per trajectory (ms)",
            "steps",
            "compile (s)",
            "ratio",
            "rel. diff J_c",
        ],
        rows=rows,
        notes=notes,
        data=data,
    )
