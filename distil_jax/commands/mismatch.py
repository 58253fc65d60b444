"""``distil-jax mismatch --out DIR [--quick] [--seed N] [--force | --update]``: every controller
under plant–model mismatch (docs/mismatch_study.md, docs/cli.md)."""

from __future__ import annotations

from .reproduce import add_study_options, check_study_args

__all__ = ["register", "run"]


def register(sub) -> None:
    p = sub.add_parser(
        "mismatch",
        help="the mismatch study: robust and offset-free policies, NMPCs, a λ1 sweep",
        description=(
            "Train κ_sel and κ_reg over sampled input-gain errors, the offset-free κ_of and a λ1 "
            "sweep, and compare every controller with the mismatch-aware NMPC on the test "
            "sequence under gain errors and parameter mismatches, into DIR (results.json, "
            "results.md, figures/, policies/). An interrupted run resumes; a finished one is "
            "never overwritten without --force (earlier results are moved to DIR/previous/); "
            "--update brings a study up to date after its source or the preset's training "
            "settings changed, redoing only what they touch."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--quick", action="store_true", help="small preset for CI and a first look")
    p.add_argument(
        "--source",
        default="results/paper",
        metavar="DIR",
        help="a finished `distil-jax reproduce` directory: its κ_all, κ_sel, κ_reg and region "
        "(default: results/paper)",
    )
    add_study_options(p, seed_help="seed of the trainings and the noise")
    p.add_argument(
        "--update",
        action="store_true",
        help="bring the study in DIR, finished or not, up to date with --source and this "
        "version's preset: keep every output still valid, retrain and re-evaluate the rest "
        "(the earlier report is moved to DIR/previous/)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from ..mismatch_study import mismatch_study

    check_study_args(args)
    results = mismatch_study(
        args.out,
        quick=args.quick,
        force=args.force,
        update=args.update,
        seed=args.seed,
        source=args.source,
        progress=not args.no_progress,
        workers=args.workers,
    )
    print(
        json.dumps(
            {
                "out": args.out,
                "preset": results["preset"],
                "goals": {g["goal"]: g["reached"] for g in results["goals"]},
                "wall_seconds": results["run"]["wall_seconds"],
            },
            ensure_ascii=False,
        )
    )
    return 0
