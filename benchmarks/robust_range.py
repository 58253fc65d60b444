"""κ_sel robust or κ_reg robust trained over gain errors drawn from other boxes than the
mismatch study's, judged on the validation sequence (a script, not a test): the trade between the
nominal ratio and the ratio under [1.1, 0.9].

Run from the repository root::

    python benchmarks/robust_range.py --half-width 0.05 --out DIR [--policy reg_robust]
        [--source results/paper]

trains ``sel_robust`` (or ``reg_robust``) exactly as ``distil-jax mismatch`` does (the full
preset's settings, seed 0, the source study's region and noise) except that each input's gain is
drawn from [1 − w, 1 + w] and that the policy is not polished (``tune_training.py polish
--own-config`` polishes the saved policy over its own box), saves it as ``DIR/<policy>_w<w>``,
and prints its validation ratios over the 3 × 3 gain grid of ``benchmarks/gain_grid.py`` beside
those of its nominally trained counterpart (``SOURCE/policies/sel`` or ``reg``). The goals of the
mismatch issue, checked here on the validation sequence: nominal ratio ≤ the counterpart's +
0.1, objective under [1.1, 0.9] ≤ 0.5 × the counterpart's.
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
    p.add_argument("--policy", choices=("sel_robust", "reg_robust"), default="sel_robust")
    p.add_argument("--out", required=True)
    p.add_argument("--source", default="results/paper")
    args = p.parse_args(argv)
    if not 0 < args.half_width < 1:
        p.error(f"--half-width must lie in (0, 1); got {args.half_width}.")

    import distil_jax as dj
    from distil_jax._study_jobs import train_and_save
    from distil_jax.mismatch_study.plan import MISMATCH_PRESETS, MismatchRun
    from distil_jax.mismatch_study.training import training_config
    from distil_jax.region.io import load_region

    col = dj.Column()
    w = args.half_width
    name = args.policy
    path = os.path.join(args.out, f"{name}_w{w:g}")
    if not os.path.exists(path + ".eqx"):
        os.makedirs(args.out, exist_ok=True)
        region = load_region(os.path.join(args.source, "region", "region.npz"), col)
        # The study's own training of the policy, over the box asked for and without its
        # polish (tune_training.py polish --own-config adds that on the saved policy).
        preset = dataclasses.replace(
            MISMATCH_PRESETS["full"], **{f"{name}_gain_range": (1 - w, 1 + w)}, polish=()
        )
        run = MismatchRun(args.out, args.source, col, preset, 0, False)
        seconds = train_and_save(
            col,
            training_config(name, run),
            region,
            path,
            seed=0,
            progress=False,
            extra={"half_width": w},
        )
        print(f"trained {path} in {seconds:.0f} s", flush=True)
    i_nom, i_err = GRID.index((1.0, 1.0)), GRID.index((1.1, 0.9))
    plain = name.removesuffix("_robust")
    ref = ratios(os.path.join(args.source, "policies", plain))
    rob = ratios(path)
    print("gain        " + " ".join(f"{a:g},{b:g}".rjust(9) for a, b in GRID))
    for label, r in ((f"κ_{plain}", ref), (f"w={w:g}", rob)):
        print(f"{label:<11} " + " ".join(f"{v:9.3f}" for v in r))
    print(
        f"validation: nominal {rob[i_nom]:.3f} (limit κ_{plain} + 0.1 = {ref[i_nom] + 0.1:.3f}); "
        f"[1.1, 0.9] {rob[i_err] / ref[i_err]:.3f} × κ_{plain}'s (limit 0.5)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
