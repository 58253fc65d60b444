"""The NMPC's primal-dual warm start against a primal-only one, on the paper study's test
sequence: the same closed loops, the solve time and the IPOPT iterations.

Run ``python benchmarks/bench_warm_start.py [--quick] [--sequence CSV]`` from the repository
root (``--quick``: the first 120 simulated minutes). Each case runs the closed loop twice, with
``NMPC(dual_warm_start=False)`` and with the default (True), in the same process; it prints the
summed IPOPT wall time of each, their ratio, the iterations, the largest difference of the applied
inputs and of the cumulative objective. Cases: κ_mpc on the nominal plant and under the gain error
[1.1, 0.9] (exact state), and κ_mpc^EKF-OF with the first noise realisation of seed 0.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _run(col, seq, case: str, dual: bool, t_end):
    import jax.numpy as jnp

    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC
    from distil_jax.studies import GAIN_ERROR, NoiseModel, mpc_ekf_controller, noise_realisations

    noise, gain = None, None
    if case == "gain error":
        gain = jnp.asarray(GAIN_ERROR, jnp.float64)
    if case.startswith("EKF-OF"):
        ctrl = mpc_ekf_controller(col, offset_free=True, dual_warm_start=dual)
        nmpc = ctrl.nmpc
        noise = jnp.asarray(noise_realisations(NoiseModel(col), 0, 1)[0])
    else:
        ctrl = nmpc = NMPC(col, dual_warm_start=dual)
    tic = time.perf_counter()
    res = simulate_sampled(col, ctrl, seq, col.initial_state(), t_end, noise=noise, gain_error=gain)
    wall = time.perf_counter() - tic
    iters = sum(r.iterations for r in nmpc.stats if r.iterations >= 0)
    return {
        "u": np.asarray(res.u),
        "J": float(res.cumulative_objective),
        "solve_s": float(sum(r.wall_time for r in nmpc.stats)),
        "loop_s": wall,
        "iterations": iters,
        "solves": len(nmpc.stats),
        "failures": nmpc.n_failures,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the first 120 simulated minutes")
    ap.add_argument("--sequence", default="results/paper/sequences/test.csv")
    args = ap.parse_args()
    from distil_jax.column import Column
    from distil_jax.disturbances import read_disturbances

    col = Column()
    seq = read_disturbances(args.sequence)
    t_end = 120.0 if args.quick else None
    print(
        f"{'case':<14} {'solve s primal':>14} {'dual':>8} {'ratio':>6} {'iter primal':>11} "
        f"{'dual':>6} {'max |du|':>9} {'rel dJ':>8} {'fail':>5}"
    )
    for case in ("nominal", "gain error", "EKF-OF noise"):
        a, b = (_run(col, seq, case, dual, t_end) for dual in (False, True))
        du = float(np.abs(a["u"] - b["u"]).max())
        dJ = abs(a["J"] - b["J"]) / abs(a["J"])
        print(
            f"{case:<14} {a['solve_s']:>14.1f} {b['solve_s']:>8.1f} "
            f"{b['solve_s'] / a['solve_s']:>6.3f} {a['iterations']:>11} {b['iterations']:>6} "
            f"{du:>9.1e} {dJ:>8.1e} {a['failures'] + b['failures']:>5}",
            flush=True,
        )


if __name__ == "__main__":
    main()
