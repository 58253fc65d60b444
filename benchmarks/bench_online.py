"""Item 3 — online cost: one NN policy evaluation vs one warm-started NMPC solve.

The NN side is :class:`distil_jax.policy.MLPPolicy` (κ_all's architecture: 30 inputs, width 30)
evaluated on one measurement vector, jitted, result ready on the host. Three ways of calling it
are timed: ``jax.jit`` with the weights as constants of the compiled function (a deployed,
trained controller: one input buffer), ``jax.jit`` with the weights as arguments (six buffers to
dispatch) and the ahead-of-time compiled executable of the latter
(``jit(...).lower(...).compile()``); a NumPy copy of the network is timed for context.
The NMPC side is :class:`distil_jax.nmpc.controller.NMPC` (CasADi + IPOPT, SPEC §6) driven by the
project's sampled-data closed loop (:func:`distil_jax.closed_loop.simulate_sampled`) from the
nominal steady state through a feed-flow step, so every solve after the first is warm-started from
the previous plan, as in operation. Its wall times are IPOPT's own (measured around the solver
call); the first (cold) solve is excluded.
"""

from __future__ import annotations

import statistics
import time

import jax
import numpy as np

from benchmarks import Figure, Result

ITEM = 3
TITLE = "Online cost: policy evaluation vs warm-started NMPC solve"


def _policy_timings(policy, y, repeats: int) -> dict[str, float]:
    f = jax.jit(lambda p, v: p(v))
    jax.block_until_ready(f(policy, y))
    compiled = jax.jit(lambda p, v: p(v)).lower(policy, y).compile()
    jax.block_until_ready(compiled(policy, y))
    # A deployed (trained, fixed) policy: the weights are constants of the compiled function, so
    # a call passes one buffer (the measurements) instead of six.
    baked = jax.jit(lambda v: policy(v))
    jax.block_until_ready(baked(y))

    def per_call(fn, n_inner: int = 200) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(n_inner):
                out = fn(policy, y)
            jax.block_until_ready(out)
            times.append((time.perf_counter() - start) / n_inner)
        return statistics.median(times)

    from benchmarks._numpy_baseline import NumpyPolicy

    np_policy = NumpyPolicy(policy)
    y_np = np.asarray(y)
    return {
        "jit": per_call(f),
        "baked": per_call(lambda _p, v: baked(v)),
        "aot": per_call(compiled),
        "numpy": per_call(lambda _p, _v: np_policy(y_np)),
    }


def run(quick: bool = False) -> Result:
    import distil_jax as dj
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.disturbances import DisturbanceSequence
    from distil_jax.nmpc.controller import NMPC
    from distil_jax.policy import MLPPolicy

    col = dj.Column()
    policy = MLPPolicy(col, jax.random.PRNGKey(0))
    z_ss = col.steady_state()
    y = col.measurements(z_ss, col.d_nominal)
    pol = _policy_timings(policy, y, repeats=5 if quick else 20)

    # NMPC in closed loop: nominal steady state, F steps 1.0 → 1.2 at t = 1 min.
    n_solves = 4 if quick else 25
    dt = 0.5
    t_end = dt * n_solves
    d0 = np.asarray(col.d_nominal)
    d1 = d0 * np.array([1.2, 1.0, 1.0])
    seq = DisturbanceSequence(np.array([0.0, 1.0, t_end]), np.stack([d0, d1, d1]))
    nmpc = NMPC(col)
    build_start = time.perf_counter()
    simulate_sampled(col, nmpc, seq, z_ss, t_end, dt=dt, cost_start=None)
    loop_s = time.perf_counter() - build_start
    records = nmpc.stats
    warm = [r for r in records[1:] if r.success]
    walls = np.array([r.wall_time for r in warm])
    iters = np.array([r.iterations for r in warm])
    cold = records[0].wall_time
    median, p95 = float(np.median(walls)), float(np.percentile(walls, 95))

    ratio_jit = median / pol["jit"]
    ratio_aot = median / pol["aot"]
    ratio_baked = median / pol["baked"]
    rows = [
        ["NN policy, jax.jit, weights as constants", f"{pol['baked'] * 1e6:.1f} µs", "", ""],
        ["NN policy, jax.jit, weights as arguments", f"{pol['jit'] * 1e6:.1f} µs", "", ""],
        ["NN policy, AOT-compiled call", f"{pol['aot'] * 1e6:.1f} µs", "", ""],
        ["NN policy, NumPy copy (context)", f"{pol['numpy'] * 1e6:.1f} µs", "", ""],
        ["NMPC solve, warm (median)", f"{median * 1e3:.1f} ms", f"{np.median(iters):.0f}", ""],
        ["NMPC solve, warm (p95)", f"{p95 * 1e3:.1f} ms", f"{iters.max()}", ""],
        ["NMPC solve, cold (first)", f"{cold * 1e3:.1f} ms", f"{records[0].iterations}", ""],
        ["ratio NMPC median / NN (jit, constants)", f"{ratio_baked:.3g}", "", ">= 1e4"],
        ["ratio NMPC median / NN (jit, arguments)", f"{ratio_jit:.3g}", "", ">= 1e4"],
        ["ratio NMPC median / NN (AOT)", f"{ratio_aot:.3g}", "", ">= 1e4"],
    ]
    notes = [
        f"{len(warm)} warm-started NMPC solves ({len(records) - 1 - len(warm)} failed) in a "
        f"sampled closed loop (dt = {dt} min, F step 1.0 → 1.2 at t = 1 min); "
        f"loop wall time {loop_s:.1f} s.",
        "NN per-call time is the median over repeats of the mean of 200 back-to-back calls; the "
        "policy's arithmetic is ≈ 2 kflop, so the jitted call is JAX's per-call dispatch cost.",
    ]
    return Result(
        name="online",
        title=TITLE,
        figures=[
            Figure("NMPC solve / NN eval (jit, weights constant)", ratio_baked, ">= 1e4"),
            Figure("NMPC solve / NN eval (jit, weights as args)", ratio_jit, ">= 1e4"),
            Figure("NMPC solve median", median * 1e3, "", "ms"),
            Figure("NMPC solve p95", p95 * 1e3, "", "ms"),
        ],
        columns=["quantity", "time", "IPOPT iterations", "target"],
        rows=rows,
        notes=notes,
        data={
            "policy_jit_s": pol["jit"],
            "policy_aot_s": pol["aot"],
            "policy_numpy_s": pol["numpy"],
            "nmpc_median_s": median,
            "nmpc_p95_s": p95,
            "nmpc_cold_s": cold,
            "n_warm_solves": len(warm),
            "ratio_jit": ratio_jit,
            "ratio_baked": ratio_baked,
            "policy_baked_s": pol["baked"],
            "ratio_aot": ratio_aot,
        },
    )
