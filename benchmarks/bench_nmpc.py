"""NMPC per-step solve time and the full operating-region run (issue 4 speed targets).

Run ``python benchmarks/bench_nmpc.py [--quick] [--seed N]`` from the repository root (or
``run(quick)`` from the suite, which returns a :class:`benchmarks.Result`).

What is timed: :func:`distil_jax.region.build_region` end to end — the NMPC
(:class:`distil_jax.nmpc.NMPC`, SPEC §6: implicit Euler, N_H = 41, IPOPT with ``expand=True``,
exact Hessian, shifted primal warm start) in receding horizon through the training disturbance
sequence (≈ 540 simulated minutes, ≈ 1080 solves) with the project's plant simulator
(:func:`distil_jax.closed_loop.simulate_sampled`), then the fit and the 1000-point
Sobol/Iman–Conover discretisation. Per-solve wall times are measured around the IPOPT call
(``NMPC.stats``); they are reported for all solves, for the start-up (t < 15 min, from the
equimolar state) and for operation (t ≥ 15 min, through the disturbance changes). Targets: median
≤ 0.1 s per solve; the whole run "a few minutes".
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

TITLE = "NMPC: per-step solve (warm-started, receding horizon) and the operating-region run"


def _stats(seconds: np.ndarray, iters: np.ndarray) -> dict[str, float]:
    if seconds.size == 0:
        return {"n": 0}
    return {
        "n": int(seconds.size),
        "median_s": float(np.median(seconds)),
        "p95_s": float(np.percentile(seconds, 95)),
        "max_s": float(seconds.max()),
        "iter_median": float(np.median(iters)),
        "iter_p95": float(np.percentile(iters, 95)),
        "iter_max": int(iters.max()),
    }


def measure(quick: bool = False, seed: int | None = None) -> dict:
    from distil_jax.column import Column
    from distil_jax.disturbances import TRAINING_SEED, SequenceSettings
    from distil_jax.region import build_region

    seed = TRAINING_SEED if seed is None else seed
    col = Column()
    settings = SequenceSettings(n_changes=10) if quick else SequenceSettings()
    tic = time.perf_counter()
    region = build_region(col, seed=seed, sequence_settings=settings)
    total = time.perf_counter() - tic
    tr = region.trajectory
    sec, it = tr.solve_seconds, tr.solve_iterations
    startup = tr.t < 15.0
    meta = region.metadata
    return {
        "quick": quick,
        "seed": seed,
        "simulated_minutes": float(region.sequence.t_end),
        "n_solves": int(sec.size),
        "n_failures": int((~tr.solve_success).sum()),
        "all": _stats(sec, it),
        "startup": _stats(sec[startup], it[startup]),
        "operation": _stats(sec[~startup], it[~startup]),
        "solve_seconds_total": float(sec.sum()),
        "closed_loop_seconds": float(meta["run_seconds"]),
        "region_total_seconds": total,
        "cumulative_objective": float(meta["cumulative_objective"]),
    }


def _print(m: dict) -> None:
    print(
        f"NMPC receding horizon over {m['simulated_minutes']:.1f} simulated min (seed {m['seed']})"
    )
    print(f"  solves {m['n_solves']}, failures {m['n_failures']}")
    print(
        f"  {'phase':<10} {'n':>5} {'median s':>9} {'p95 s':>7} {'max s':>7} {'it med':>6} "
        f"{'it p95':>6} {'it max':>6}"
    )
    for phase in ("all", "startup", "operation"):
        s = m[phase]
        if s["n"] == 0:
            continue
        print(
            f"  {phase:<10} {s['n']:>5} {s['median_s']:>9.4f} {s['p95_s']:>7.4f} "
            f"{s['max_s']:>7.3f} {s['iter_median']:>6.1f} {s['iter_p95']:>6.1f} {s['iter_max']:>6}"
        )
    print(
        f"  IPOPT total {m['solve_seconds_total']:.1f} s; closed loop (NMPC + plant) "
        f"{m['closed_loop_seconds']:.1f} s; region end to end {m['region_total_seconds']:.1f} s"
    )
    print(f"  median per solve {m['all']['median_s']:.4f} s (target <= 0.1 s)")


def run(quick: bool = False):
    """Suite entry point (``benchmarks`` runner convention)."""
    from benchmarks import Figure, Result

    m = measure(quick)
    rows = [
        [
            p,
            m[p]["n"],
            m[p]["median_s"],
            m[p]["p95_s"],
            m[p]["max_s"],
            m[p]["iter_median"],
            m[p]["iter_max"],
        ]
        for p in ("all", "startup", "operation")
        if m[p]["n"]
    ]
    return Result(
        name="nmpc",
        title=TITLE,
        figures=[
            Figure("NMPC median solve", m["all"]["median_s"], "<= 0.1", "s"),
            Figure("operating-region run", m["region_total_seconds"], "", "s"),
        ],
        columns=["phase", "solves", "median s", "p95 s", "max s", "iter median", "iter max"],
        rows=rows,
        notes=[
            f"{m['simulated_minutes']:.0f} simulated min, {m['n_solves']} solves, "
            f"{m['n_failures']} failures; region end to end {m['region_total_seconds']:.1f} s."
        ],
        data=m,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10-change sequence (≈ 70 min)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--json", action="store_true", help="also print the numbers as JSON")
    args = ap.parse_args()
    m = measure(args.quick, args.seed)
    _print(m)
    if args.json:
        print(
            json.dumps(m, default=lambda v: None if isinstance(v, float) and math.isnan(v) else v)
        )


if __name__ == "__main__":
    main()
