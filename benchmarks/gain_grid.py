"""Saved policies on the validation sequence under the input-gain errors of the mismatch study's
grid (a script, not a test): a check of a training choice beyond the nominal plant.

Run from the repository root::

    python benchmarks/gain_grid.py POLICY [POLICY ...]

``POLICY``: a saved policy path (without ``.eqx``/``.json``). For each, the cumulative objective
(no noise, from the equimolar start, from t = 15 min) on the validation sequence (seed
``dj.VALIDATION_SEED``, the full study's ``SequenceSettings``) with the plant receiving g ∘ u,
for g on the 3 × 3 grid over [0.9, 1.1]², divided by κ_mpc's nominal objective there (0.009316,
``benchmarks/tune_training.py mpc``). The validation sequence, never the test sequence: this is
for choosing.
"""

from __future__ import annotations

import argparse
import sys

MPC_VALIDATION = 0.009316  # κ_mpc on the validation sequence, no noise (docs/training.md)
GRID = [(a, b) for a in (0.9, 1.0, 1.1) for b in (0.9, 1.0, 1.1)]


def ratios(path: str) -> list[float]:
    """``path``'s policy on the validation sequence at each gain of :data:`GRID`."""
    import jax.numpy as jnp

    import distil_jax as dj
    from distil_jax.closed_loop import simulate
    from distil_jax.disturbances import SequenceSettings, generate_sequence
    from distil_jax.studies import _save_times

    col = dj.Column()
    seq = generate_sequence(dj.VALIDATION_SEED, col, SequenceSettings(100))
    ts = jnp.asarray(_save_times(seq, 0.5))
    policy, _ = dj.load_policy(path, col)
    out = []
    for g in GRID:
        sol = simulate(col, policy, col.initial_state(), seq, ts, gain_error=jnp.asarray(g))
        out.append(float(sol.cumulative_objective) / MPC_VALIDATION)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policies", nargs="+", metavar="POLICY")
    args = p.parse_args(argv)
    print("| policy | " + " | ".join(f"[{a:g}, {b:g}]" for a, b in GRID) + " |")
    print("|---|" + "---|" * len(GRID))
    for path in args.policies:
        print(f"| {path} | " + " | ".join(f"{r:.2f}" for r in ratios(path)) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
