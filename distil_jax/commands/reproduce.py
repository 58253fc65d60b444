"""``distil-jax reproduce --out DIR [--quick] [--seed N] [--force | --update] [--workers N]``:
the paper's study (docs/cli.md)."""

from __future__ import annotations

__all__ = ["register", "run"]


def register(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the whole case study: sequences, region, four policies, studies, figures",
        description=(
            "Reproduce Turan & Jäschke end to end into DIR (results.json, results.md, figures/, "
            "policies/, sequences/). An interrupted run resumes; a finished one is never "
            "overwritten without --force (earlier results are moved to DIR/previous/); "
            "--update brings a study up to date after the preset's training settings changed, "
            "retraining and re-evaluating only the policies they touch."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--quick",
        action="store_true",
        help="small preset for CI and a first look (short sequences, few iterations)",
    )
    add_study_options(p, seed_help="seed of region sampling and training")
    p.add_argument(
        "--update",
        action="store_true",
        help="bring the study in DIR, finished or not, up to date with this version's preset: "
        "keep every policy still of its training settings and its evaluations, retrain and "
        "re-evaluate the rest (the earlier report is moved to DIR/previous/)",
    )
    p.set_defaults(func=run)


def add_study_options(p, *, seed_help: str) -> None:
    """``--seed``, ``--force``, ``--workers``, ``--no-progress``: the options every study has."""
    p.add_argument("--seed", type=int, default=0, help=seed_help)
    p.add_argument("--force", action="store_true", help="start afresh in a finished DIR")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="jobs run at a time, each in a one-core process (default: the cores, at most 2)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_study_args(args) -> None:
    """The study options' checks, in the command line's words (the library checks them too)."""
    from .._io import check_output_dir
    from ..errors import UserInputError, check_seed

    check_seed(args.seed, "--seed")
    if not args.out.strip():
        raise UserInputError("--out must name the study's directory; got an empty path.")
    if args.workers is not None and args.workers < 1:
        raise UserInputError(f"--workers must be a positive integer; got {args.workers}.")
    check_output_dir(args.out, what="--out")


def run(args) -> int:
    import json

    from ..reproduce import reproduce

    check_study_args(args)
    results = reproduce(
        args.out,
        quick=args.quick,
        force=args.force,
        update=args.update,
        seed=args.seed,
        progress=not args.no_progress,
        workers=args.workers,
    )
    ctrl = results["controllers"]
    print(
        json.dumps(
            {
                "out": args.out,
                "preset": results["preset"],
                "ratio_to_mpc_no_noise": {
                    k: v["ratio_to_mpc"]["no_noise"] for k, v in ctrl.items()
                },
                "selected_measurements": results["selected_measurements"]["reg"],
                "wall_seconds": results["run"]["wall_seconds"],
            }
        )
    )
    return 0
