"""κ_reg by the package's own procedure (``dj.train``), with the study's retrain or with the
retrain at its own step size; prints the validation ratio (a script, not a test).

    python benchmarks/reg_retrain.py --retrain study [--seed 0] [--save PATH] [--test]
    python benchmarks/reg_retrain.py --retrain fast  [--seed 0] [--save PATH] [--test]

``study``: ``distil_jax.reproduce.training_config("reg", PRESETS["full"])`` as it is (the
retrain on 10000 + 2000 iterations at 1e-3 decaying to 1e-4). ``fast``: the same penalised
phase and selection, then the retrain on 3000 + 1000 iterations (n_s = 4, 8) at 1e-2 decaying
to 1e-4 (``TrainingConfig.retrain_learning_rate``), κ_sel's settings. Both train on the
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
import numpy as np

import distil_jax as dj
from distil_jax.policy_io import save_training_result
from distil_jax.reproduce import PRESETS, training_config

MPC_VALIDATION = 0.009316
FAST = {
    "retrain_schedule": ((3000, 4), (1000, 8)),
    "retrain_learning_rate": 1e-2,
    "retrain_final_learning_rate": 1e-4,
}


def ratio(col, policy, sequence, reference: float) -> float:
    ts = jnp.asarray(np.append(np.arange(0.0, float(sequence.t_end), 0.5), sequence.t_end))
    sol = dj.simulate(col, policy, col.initial_state(), sequence, ts)
    return float(sol.cumulative_objective) / reference


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--retrain", choices=("study", "fast"), required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default=None, help="save the trained policy at this path")
    p.add_argument("--test", action="store_true", help="also the test ratio (reporting only)")
    args = p.parse_args(argv)
    col = dj.Column()
    config = training_config("reg", PRESETS["full"])
    if args.retrain == "fast":
        config = dataclasses.replace(config, **FAST)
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
