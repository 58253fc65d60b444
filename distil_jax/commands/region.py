"""``distil-jax region``: build the operating region end to end from a seed (paper §5.2.2 1–3).

Writes into ``--out DIR``:

* ``region.npz`` — the one file training loads (:func:`distil_jax.region.load_region`): the 1000
  initial states and noise vectors, the fitted normals, the NMPC trajectory, seeds and settings;
* ``region.json`` — the same metadata, human-readable (seeds, settings, NMPC solve statistics);
* ``train_sequence.csv`` — the training disturbance sequence (docs/cli.md, File formats);
* ``disturbances.png`` (paper Fig. 2) and ``violin.png`` (paper Fig. 3).

``--quick`` uses a training sequence of 10 changes instead of 100, for CI and smoke tests;
everything else is the same.
"""

from __future__ import annotations

import json

from ..errors import check_seed

__all__ = ["register", "QUICK_CHANGES", "OUTPUT_FILES"]

QUICK_CHANGES = 10
OUTPUT_FILES = ("region.npz", "region.json", "train_sequence.csv", "disturbances.png", "violin.png")


def register(sub) -> None:
    p = sub.add_parser(
        "region",
        help="build the operating region under the NMPC and its quasi-random discretisation",
        description=(
            "Simulate the column under the NMPC through a generated training disturbance "
            "sequence, fit the temperature and holdup normals (±3σ), draw the 1000 "
            "Sobol/Iman–Conover initial states and noise vectors, and save them with plots."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the training sequence and of the sampling (default: TRAINING_SEED = 1)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"short training sequence ({QUICK_CHANGES} changes) for CI/tests",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from .._io import atomic_write, check_output_dir
    from ..column import Column
    from ..disturbances import (
        TRAINING_SEED,
        SequenceSettings,
        generate_sequence,
        plot_disturbances,
        write_disturbances,
    )
    from ..region import build_region, plot_region_violin, save_region

    seed = check_seed(TRAINING_SEED if args.seed is None else args.seed, "--seed")
    out = Path(args.out)
    check_output_dir(out, what="--out")
    existing = [name for name in OUTPUT_FILES if (out / name).exists()]
    if existing and not args.force:
        raise FileExistsError(
            f"{out} already holds {', '.join(existing)}; pass --force to overwrite."
        )

    column = Column()
    seq_settings = SequenceSettings(n_changes=QUICK_CHANGES) if args.quick else SequenceSettings()
    sequence = generate_sequence(seed, column, seq_settings)
    region = build_region(
        column,
        seed=seed,
        sequence=sequence,
        sequence_settings=seq_settings,
        progress=not args.no_progress,
    )
    region.metadata["quick"] = bool(args.quick)
    out.mkdir(parents=True, exist_ok=True)
    save_region(out / "region.npz", region, force=True)
    atomic_write(out / "region.json", json.dumps(region.metadata, indent=2) + "\n")
    write_disturbances(out / "train_sequence.csv", sequence)
    plot_disturbances(
        sequence,
        out / "disturbances.png",
        plant=column,
        title=f"Training disturbance sequence (seed {seed})",
    )
    plot_region_violin(region, out / "violin.png", plant=column)
    s = region.metadata["nmpc"]["summary"]
    print(
        json.dumps(
            {
                "region": str(out / "region.npz"),
                "n_points": region.n_points,
                "simulated_minutes": float(region.sequence.t_end),
                "n_solves": s["n_solves"],
                "n_failures": s["n_failures"],
                "solve_median_s": s["wall_time_median"],
                "solve_p95_s": s["wall_time_p95"],
                "run_seconds": region.metadata["run_seconds"],
            }
        )
    )
    return 0
