"""The study's policies on disturbance sequences no part of the project has seen (issue 20; a
script, not a test).

Run from the repository root::

    python benchmarks/unseen_sequences.py [--study results/paper ...] [--seeds 100,101,102]
        [--workers 2]

For each seed, a sequence with the full study's ``SequenceSettings`` (100 changes); on it κ_mpc
(the study's NMPC, sampled every 30 s, exact state) and every policy of ``--study``, all without
noise, from the equimolar start, the objective from t = 15 min as in every study. ``--study``
may be given more than once (a directory holding ``policies/``), κ_mpc then runs once. Prints each
policy's ratio of the cumulative objective to κ_mpc's per seed, and the worst over the seeds.
The seeds must not be the training (1), test (2) or validation (3) seed: the point is sequences
nothing was trained, chosen or tested on. κ_mpc's runs (about 1.5 min of a core each) run
``--workers`` at a time in one-core processes.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import sys
import time

import numpy as np

DT = 0.5  # the studies' sample/save interval (distil_jax.studies)
USED_SEEDS = {1, 2, 3}  # dj.TRAINING_SEED, dj.TEST_SEED, dj.VALIDATION_SEED


def _sequence(seed: int):
    import distil_jax as dj
    from distil_jax.disturbances import SequenceSettings, generate_sequence
    from distil_jax.reproduce import PRESETS

    col = dj.Column()
    return col, generate_sequence(seed, col, SequenceSettings(PRESETS["full"].n_changes))


def mpc_objective(seed: int) -> tuple[int, float, float]:
    """(seed, κ_mpc's cumulative objective on the sequence of ``seed``, wall seconds)."""
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC

    col, seq = _sequence(seed)
    tic = time.perf_counter()
    res = simulate_sampled(col, NMPC(col, sample_time=DT), seq, col.initial_state(), dt=DT)
    return seed, float(res.cumulative_objective), time.perf_counter() - tic


def policy_objectives(study: str, seed: int) -> dict[str, float]:
    """Every policy of ``study`` on the sequence of ``seed``: its cumulative objective."""
    import jax.numpy as jnp

    from distil_jax.closed_loop import simulate
    from distil_jax.policy_io import load_policy
    from distil_jax.reproduce import POLICY_NAMES
    from distil_jax.studies import _save_times

    col, seq = _sequence(seed)
    ts = jnp.asarray(_save_times(seq, DT))
    out = {}
    for name in POLICY_NAMES:
        policy, _ = load_policy(os.path.join(study, "policies", name), col)
        out[name] = float(simulate(col, policy, col.initial_state(), seq, ts).cumulative_objective)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", action="append", help="default: results/paper")
    p.add_argument("--seeds", default="100,101,102")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds must be comma-separated integers; got {args.seeds!r}.")
    if not seeds or any(s < 0 for s in seeds) or USED_SEEDS & set(seeds):
        p.error(f"--seeds must be non-negative and none of {sorted(USED_SEEDS)}; got {seeds}.")
    if args.workers < 1:
        p.error(f"--workers must be >= 1; got {args.workers}.")
    studies = args.study or [os.path.join("results", "paper")]
    for study in studies:
        if not os.path.isdir(os.path.join(study, "policies")):
            p.error(f"--study {study} has no policies/: give a finished reproduce directory.")

    from distil_jax.studies import _one_core_worker

    ctx = multiprocessing.get_context("spawn")
    cores = ctx.Queue()
    available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    for i in range(args.workers):
        cores.put(available[i % len(available)])
    with concurrent.futures.ProcessPoolExecutor(
        args.workers, mp_context=ctx, initializer=_one_core_worker, initargs=(cores,)
    ) as pool:
        mpc = {s: (J, wall) for s, J, wall in pool.map(mpc_objective, seeds)}
    for study in studies:
        ratios = {}
        for s in seeds:
            J = policy_objectives(study, s)
            ratios[s] = {name: v / mpc[s][0] for name, v in J.items()}
        names = list(ratios[seeds[0]])
        print(f"\npolicies of {study}; ratio to κ_mpc, no noise, 100-change sequences")
        print("| seed | κ_mpc | " + " | ".join(names) + " |")
        print("|---|---|" + "---|" * len(names))
        for s in seeds:
            row = " | ".join(f"{ratios[s][n]:.3f}" for n in names)
            print(f"| {s} | {mpc[s][0]:.5f} ({mpc[s][1]:.0f} s) | {row} |")
        worst = " | ".join(f"{max(ratios[s][n] for s in seeds):.3f}" for n in names)
        mean = " | ".join(f"{np.mean([ratios[s][n] for s in seeds]):.3f}" for n in names)
        print(f"| worst | – | {worst} |")
        print(f"| mean | – | {mean} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
