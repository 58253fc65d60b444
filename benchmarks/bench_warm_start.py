"""The NMPC's default settings against other ones, on the paper study's test sequence: the same
closed loops, the solve time and the IPOPT iterations.

Run ``python benchmarks/bench_warm_start.py [--quick] [--sequence CSV] [--against KEY=VALUE …]``
from the repository root (``--quick``: the first 120 simulated minutes). Each case runs the closed
loop twice, with ``NMPC(**against)`` and with the defaults, in the same process; it prints the
summed IPOPT wall time of each, their ratio (default / against), the iterations, the largest
difference of the applied inputs and of the cumulative objective. ``--against`` takes keywords of
:class:`distil_jax.NMPC` (default: ``dual_warm_start=False``, the primal-only warm start; e.g.
``--against mu_init=1e-4`` for the initial barrier parameter of the studies before). Cases:
κ_mpc on the nominal plant and under the gain error [1.1, 0.9] (exact state), and κ_mpc^EKF-OF
with the first noise realisation of seed 0.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _keyword(text: str) -> tuple[str, object]:
    """KEY=VALUE → (KEY, the value as a Python literal: a number, True/False)."""
    import ast

    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (an NMPC keyword); got {text!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        raise argparse.ArgumentTypeError(
            f"{key}: expected a number or True/False; got {value!r}"
        ) from None


def _run(col, seq, case: str, options: dict, t_end):
    import jax.numpy as jnp

    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC
    from distil_jax.studies import GAIN_ERROR, NoiseModel, mpc_ekf_controller, noise_realisations

    noise, gain = None, None
    if case == "gain error":
        gain = jnp.asarray(GAIN_ERROR, jnp.float64)
    if case.startswith("EKF-OF"):
        ctrl = mpc_ekf_controller(col, offset_free=True, **options)
        nmpc = ctrl.nmpc
        noise = jnp.asarray(noise_realisations(NoiseModel(col), 0, 1)[0])
    else:
        ctrl = nmpc = NMPC(col, **options)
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
    ap.add_argument(
        "--against",
        type=_keyword,
        action="append",
        metavar="KEY=VALUE",
        help="an NMPC keyword of the settings compared with the defaults (repeatable; default "
        "dual_warm_start=False)",
    )
    args = ap.parse_args()
    against = dict(args.against or [("dual_warm_start", False)])
    from distil_jax.nmpc import NMPC

    try:  # a bad keyword fails here, before any closed loop runs
        NMPC(**against)
    except (TypeError, ValueError) as err:
        ap.error(f"--against: {err}")
    from distil_jax.column import Column
    from distil_jax.disturbances import read_disturbances

    col = Column()
    seq = read_disturbances(args.sequence)
    t_end = 120.0 if args.quick else None
    print(
        f"against {against}\n"
        f"{'case':<14} {'solve s against':>15} {'default':>8} {'ratio':>6} {'iter against':>12} "
        f"{'default':>8} {'max |du|':>9} {'rel dJ':>8} {'fail':>5}"
    )
    for case in ("nominal", "gain error", "EKF-OF noise"):
        a, b = (_run(col, seq, case, options, t_end) for options in (against, {}))
        du = float(np.abs(a["u"] - b["u"]).max())
        dJ = abs(a["J"] - b["J"]) / abs(a["J"])
        print(
            f"{case:<14} {a['solve_s']:>15.1f} {b['solve_s']:>8.1f} "
            f"{b['solve_s'] / a['solve_s']:>6.3f} {a['iterations']:>12} {b['iterations']:>8} "
            f"{du:>9.1e} {dJ:>8.1e} {a['failures'] + b['failures']:>5}",
            flush=True,
        )


if __name__ == "__main__":
    main()
