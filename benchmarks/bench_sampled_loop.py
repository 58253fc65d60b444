"""What the sampled-data loop costs per sample beside its controller, on the paper study's test
sequence.

Run ``python benchmarks/bench_sampled_loop.py [--sequence CSV]`` from the repository root. It runs
:func:`distil_jax.closed_loop.simulate_sampled` with a constant controller (nominal inputs; a
controller that costs nothing, so the loop's own work is what is timed: the measurement, the
plant's solve over the interval and the bookkeeping) over the whole sequence, after a first run
that compiles. In the same process it times the eager per-sample disturbance lookup ``seq(t)``
that the loop made before it looked d up for every sample in one call, and prints both per
sample and the loop's time per sample with that lookup added back over without it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="results/paper/sequences/test.csv")
    args = ap.parse_args()

    import jax

    from distil_jax.closed_loop import sample_times, simulate_sampled
    from distil_jax.column import Column
    from distil_jax.controllers import ConstantController
    from distil_jax.disturbances import read_disturbances

    col = Column()
    seq = read_disturbances(args.sequence)
    ctrl = ConstantController(col.u_nominal)
    simulate_sampled(col, ctrl, seq, col.initial_state(), 5.0)  # compiles
    tic = time.perf_counter()
    res = simulate_sampled(col, ctrl, seq, col.initial_state())
    loop = (time.perf_counter() - tic) / res.t.size
    grid = sample_times(0.0, float(seq.t_end), 0.5)
    jax.block_until_ready(seq(grid[0]))
    tic = time.perf_counter()
    for t in grid:
        np.asarray(seq(t))
    lookup = (time.perf_counter() - tic) / grid.size
    print(f"samples {res.t.size}, plant steps per sample {np.mean(res.stats['num_steps']):.1f}")
    print(f"the loop, per sample:               {1e3 * loop:7.3f} ms")
    print(f"the eager lookup seq(t), per sample: {1e3 * lookup:7.3f} ms")
    print(f"the loop with that lookup / without: {(loop + lookup) / loop:7.2f}")


if __name__ == "__main__":
    main()
