"""κ_reg by the package's own procedure (``dj.train``), with the study's retrain or with the
retrain at its own step size; prints the validation ratio (a script, not a test).

    python benchmarks/reg_retrain.py --retrain earlier [--seed 0] [--save PATH] [--test]
    python benchmarks/reg_retrain.py --retrain fast    [--seed 0] [--save PATH] [--test]

Both run ``distil_jax.reproduce.training_config("reg", PRESETS["full"])``'s penalised phase and
selection. ``fast``: then its retrain, 3000 + 1000 iterations (n_s = 4, 8) at 1e-2 decaying to
1e-4 (``TrainingConfig.retrain_learning_rate``; the study's since it was adopted).
``earlier``: the retrain the study used before, 10000 + 2000 iterations at the penalised phase's
1e-3 decaying to 1e-4. Both train on the
committed region (``results/paper/region/region.npz``). The ratio is the cumulative objective
(no noise, from the equimolar start, from t = 15 min) over κ_mpc's on the validation sequence
(0.009316; docs/training.md, Tuning on the validation sequence); ``--test`` also prints it on the
committed test sequence against ``results/paper/results.json``'s κ_mpc, for reporting a frozen
choice only. The process's CPU time of the training is printed too: pin the run to one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax.numpy as jnp

import distil_jax as dj
from distil_jax.policy_io import save_training_result
from distil_jax.reproduce import PRESETS, training_config
from distil_jax.studies import _save_times

MPC_VALIDATION = 0.009316
RETRAINS = {
    "fast": {
        "retrain_schedule": ((3000, 4), (1000, 8)),
        "retrain_learning_rate": 1e-2,
        "retrain_final_learning_rate": 1e-4,
    },
    "earlier": {
        "retrain_schedule": ((10000, 4), (2000, 8)),
        "retrain_learning_rate": None,
        "retrain_final_learning_rate": None,
    },
}


def ratio(col, policy, sequence, reference: float) -> float:
    ts = jnp.asarray(_save_times(sequence, 0.5))
    sol = dj.simulate(col, policy, col.initial_state(), sequence, ts)
    return float(sol.cumulative_objective) / reference


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--retrain", choices=tuple(RETRAINS), required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default=None, help="save the trained policy at this path")
    p.add_argument("--test", action="store_true", help="also the test ratio (reporting only)")
    args = p.parse_args(argv)
    col = dj.Column()
    # The retrains compared as they were screened, before the study's polish existed.
    unpolished = {"polish_iterations": 0, "polish_horizon": None}
    config = dataclasses.replace(
        training_config("reg", PRESETS["full"]), **unpolished, **RETRAINS[args.retrain]
    )
    region = dj.load_region("results/paper/region/region.npz", col)
    tic = time.process_time()
    result = dj.train(
        col, config, region.initial_states, noise_set=region.noise, seed=args.seed, progress=False
    )
    cpu = time.process_time() - tic
    if args.save:
        save_training_result(args.save, result, plant=col, force=False)
    validation = dj.generate_sequence(dj.VALIDATION_SEED, col)
    out = {
        "retrain": args.retrain,
        "seed": args.seed,
        "cpu_seconds": round(cpu, 1),
        "kept": list(result.policy.measurement_names),
        "validation": round(ratio(col, result.policy, validation, MPC_VALIDATION), 4),
    }
    if args.test:
        with open("results/paper/results.json") as f:
            mpc = json.load(f)["controllers"]["mpc"]["no_noise"]
        test = dj.read_disturbances("results/paper/sequences/test.csv")
        out["test"] = round(ratio(col, result.policy, test, mpc), 4)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
