"""κ_sel robust trained over gain errors drawn from narrower boxes than the mismatch study's
[0.9, 1.1]², judged on the validation sequence (a script, not a test): the trade between the
nominal ratio and the ratio under [1.1, 0.9].

Run from the repository root::

    python benchmarks/robust_range.py --half-width 0.05 --out DIR [--source results/paper]

trains ``sel_robust`` exactly as ``distil-jax mismatch`` does (κ_sel's settings of the full
study, seed 0, the source study's region and noise) except that each input's gain is drawn from
[1 − w, 1 + w], saves it as ``DIR/sel_robust_w<w>``, and prints its validation ratios over the
3 × 3 gain grid of ``benchmarks/gain_grid.py`` beside κ_sel's (``SOURCE/policies/sel``). The
goals of the mismatch issue, checked here on the validation sequence: nominal ratio ≤ κ_sel's +
0.1, objective under [1.1, 0.9] ≤ 0.5 × κ_sel's.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.gain_grid import GRID, ratios  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--half-width", type=float, required=True, help="w: gains in [1-w, 1+w]")
    p.add_argument("--out", required=True)
    p.add_argument("--source", default="results/paper")
    args = p.parse_args(argv)
    if not 0 < args.half_width < 1:
        p.error(f"--half-width must lie in (0, 1); got {args.half_width}.")

    import distil_jax as dj
    from distil_jax._study_jobs import train_and_save, training_config
    from distil_jax.mismatch import MismatchDistribution
    from distil_jax.region.io import load_region
    from distil_jax.reproduce import PRESETS

    col = dj.Column()
    w = args.half_width
    path = os.path.join(args.out, f"sel_robust_w{w:g}")
    if not os.path.exists(path + ".eqx"):
        os.makedirs(args.out, exist_ok=True)
        region = load_region(os.path.join(args.source, "region", "region.npz"), col)
        config = dataclasses.replace(
            training_config("sel", PRESETS["full"]),
            preset="sel_robust",
            polish_iterations=0,  # as the mismatch study trains it: without the polish
            polish_horizon=None,
            mismatch=MismatchDistribution(gain_low=(1 - w, 1 - w), gain_high=(1 + w, 1 + w)),
        )
        seconds = train_and_save(
            col, config, region, path, seed=0, progress=False, extra={"half_width": w}
        )
        print(f"trained {path} in {seconds:.0f} s", flush=True)
    i_nom, i_err = GRID.index((1.0, 1.0)), GRID.index((1.1, 0.9))
    sel = ratios(os.path.join(args.source, "policies", "sel"))
    rob = ratios(path)
    print("gain        " + " ".join(f"{a:g},{b:g}".rjust(9) for a, b in GRID))
    for label, r in (("κ_sel", sel), (f"w={w:g}", rob)):
        print(f"{label:<11} " + " ".join(f"{v:9.3f}" for v in r))
    print(
        f"validation: nominal {rob[i_nom]:.3f} (limit κ_sel + 0.1 = {sel[i_nom] + 0.1:.3f}); "
        f"[1.1, 0.9] {rob[i_err] / sel[i_err]:.3f} × κ_sel's (limit 0.5)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
