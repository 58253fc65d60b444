"""κ_mpc^EKF-OF under input-gain errors against the mismatch-aware full-state NMPC (issue 19 goal).

Run ``python benchmarks/ekf_mismatch.py [--t-end 100] [--grid 3] [--out FILE.json]`` from the
repository root. For every gain error g on a ``grid`` × ``grid`` grid covering [0.9, 1.1]² (the
corners and the centre included for any odd grid), without noise, through the first ``t-end``
minutes of the committed test sequence (``results/paper/sequences/test.csv``) from the equimolar
start, objective from t = 15 min as in the studies:

* κ_mpc^EKF-OF: the NMPC on the estimate of the offset-free EKF (four temperatures,
  :func:`distil_jax.studies.mpc_ekf_controller`), which knows nothing of g;
* the mismatch-aware NMPC: the full-state NMPC whose model has g folded in
  (``dj.Mismatch(gain=g).model(col)``, a :class:`distil_jax.InputGainPlant`:
  dz/dt = f(z, g ∘ u, d), stage cost at g ∘ u), i.e. given the true plant;
* the plain full-state NMPC (the paper's κ_mpc), for scale.

It prints one line per g and the ratio J(κ_mpc^EKF-OF) / J(mismatch-aware NMPC) (the goal:
≤ 1.3 everywhere); ``--out`` saves them as JSON. ``--corners``: only the four corners and the
centre; ``--gain GL,GV`` (repeatable): these gains; ``--no-full-state``: skip the plain NMPC.
docs/estimation.md reports a run.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax.numpy as jnp
import numpy as np

import distil_jax as dj
from distil_jax.studies import mpc_ekf_controller


def _stretch(t_end: float) -> dj.DisturbanceSequence:
    seq = dj.read_disturbances("results/paper/sequences/test.csv")
    t, v = np.asarray(seq.times), np.asarray(seq.values)
    keep = t < t_end
    return dj.DisturbanceSequence(np.r_[t[keep], t_end], np.vstack([v[keep], v[keep][-1]]))


def _run(col, ctrl, seq, gain) -> tuple[float, float]:
    tic = time.perf_counter()
    res = dj.simulate_sampled(
        col, ctrl, seq, col.initial_state(), gain_error=jnp.asarray(gain, jnp.float64)
    )
    return float(res.cumulative_objective), time.perf_counter() - tic


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=100.0, metavar="MIN")
    ap.add_argument("--grid", type=int, default=3, help="points per axis (odd: centre included)")
    ap.add_argument(
        "--corners", action="store_true", help="only the 4 corners and the centre of the grid"
    )
    ap.add_argument(
        "--gain", action="append", default=None, metavar="GL,GV", help="these gains (repeatable)"
    )
    ap.add_argument(
        "--no-full-state", action="store_true", help="skip the plain full-state NMPC runs"
    )
    ap.add_argument("--out", default=None, metavar="FILE.json")
    args = ap.parse_args(argv)
    col, seq = dj.Column(), _stretch(args.t_end)
    ekf_of = mpc_ekf_controller(col, offset_free=True)
    plain = dj.NMPC(col)
    rows = []
    levels = np.linspace(0.9, 1.1, args.grid)
    grid = [(float(a), float(b)) for a in levels for b in levels]
    if args.corners:
        grid = [(0.9, 0.9), (0.9, 1.1), (1.1, 0.9), (1.1, 1.1), (1.0, 1.0)]
    if args.gain:
        grid = [tuple(float(v) for v in g.split(",")) for g in args.gain]
    for g in grid:
        model = dj.Mismatch(gain=g).model(col)
        aware = dj.NMPC(model, **model.state_bounds)
        J_of, s_of = _run(col, ekf_of, seq, g)
        J_aware, s_aware = _run(col, aware, seq, g)
        J_plain = math.nan if args.no_full_state else _run(col, plain, seq, g)[0]
        row = {
            "gain": g,
            "J_ekf_of": J_of,
            "J_aware": J_aware,
            "J_full_state": J_plain,
            "ratio_ekf_of_to_aware": J_of / J_aware,
            "ratio_full_state_to_aware": J_plain / J_aware,
            "w_hat_end": np.asarray(ekf_of.records["w_hat"][-1]).tolist(),
            "seconds": {"ekf_of": s_of, "aware": s_aware},
        }
        rows.append(row)
        print(
            f"g = [{g[0]:.2f}, {g[1]:.2f}]: J EKF-OF {J_of:.4e}, aware {J_aware:.4e}, "
            f"full-state {J_plain:.4e}; EKF-OF/aware {row['ratio_ekf_of_to_aware']:.3f}, "
            f"full-state/aware {row['ratio_full_state_to_aware']:.3f}",
            flush=True,
        )
    worst = max(rows, key=lambda r: r["ratio_ekf_of_to_aware"])
    print(
        f"worst EKF-OF/aware ratio {worst['ratio_ekf_of_to_aware']:.3f} at {worst['gain']} "
        f"(goal ≤ 1.3); t_end {args.t_end:g} min"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"t_end": args.t_end, "rows": rows}, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
