"""``distil-jax showcase``: the committed study's policies re-run now beside the NMPC (docs/cli.md).

Reads a finished study (``--results DIR``; default the repository's ``results/paper``, found
beside the package in an editable install or a clone) and prints, every line labelled with what
it is:

1. **The whole test sequence** (``DIR/sequences/test.csv``): the four committed policies
   re-evaluated now (continuous closed loop from the equimolar start, no measurement noise, as
   in the studies, docs/studies.md), each checked against ``results.json`` (relative difference
   ≤ :data:`MATCH_RTOL`), and their ratios to κ_mpc's committed objective — or to the NMPC run
   now, if ``--nmpc-minutes`` covers the whole sequence (about 1100 solves).
2. **The first ``--nmpc-minutes`` of the sequence** (default 60): the NMPC run now (sampled every
   30 s, exact state; docs/nmpc.md) and every policy on the same stretch, the cumulative
   objective from 15 min to the stretch's end (docs/model.md, Objective), ratios to that NMPC.
3. Beside them, a κ_sel trained now on the committed region with the full study's settings
   (:data:`distil_jax.reproduce.PRESETS`) shortened to :data:`QUICK_ITERATIONS` iterations
   (:func:`quick_schedule`; ``--train-iterations`` changes their number, 0 skips it): what a
   short training run reaches.

Progress goes to stderr; the last stdout line is JSON. The exit code is 1 if a re-evaluated
objective differs from ``results.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time

from ..errors import UserInputError, check_seed

__all__ = [
    "register",
    "run",
    "default_results_dir",
    "quick_config",
    "quick_schedule",
    "MATCH_RTOL",
    "QUICK_ITERATIONS",
]

#: The largest relative difference between an objective re-evaluated now and results.json's
#: that counts as a match (a batched and a single solve differ by round-off, ~1e-8).
MATCH_RTOL = 1e-6
POLICIES = ("all_nonoise", "all", "sel", "reg")
COST_START = 15.0  # minutes; docs/model.md, Objective
DT = 0.5  # minutes between saved points and NMPC samples
WHAT_POLICY = "committed {preset}-study policy, re-evaluated now"
WHAT_QUICK = "this run's quick-trained policy"
#: Iterations of the quick κ_sel training (docs/cli.md: how they were chosen).
QUICK_ITERATIONS = 800


def register(sub) -> None:
    p = sub.add_parser(
        "showcase",
        help="re-run the committed study's policies and the NMPC on the test sequence",
        description=(
            "Re-evaluate the committed full-study policies on the committed test sequence, "
            "check them against results.json, run the NMPC now on a stretch of it, and train "
            "a policy quickly beside them."
        ),
    )
    p.add_argument(
        "--results",
        default=None,
        metavar="DIR",
        help="a finished study (default: the repository's results/paper)",
    )
    p.add_argument(
        "--nmpc-minutes",
        type=float,
        default=60.0,
        metavar="MIN",
        help="run the NMPC over the first MIN minutes of the test sequence (default 60; "
        "at least the sequence's length: the whole sequence, ~1100 solves)",
    )
    p.add_argument(
        "--train-iterations",
        type=int,
        default=None,
        metavar="N",
        help=f"iterations of the quick κ_sel training (default {QUICK_ITERATIONS}; 0: none)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the quick training")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def default_results_dir() -> pathlib.Path:
    """The repository's ``results/paper``: beside the package in a clone, else in the cwd."""
    beside = pathlib.Path(__file__).resolve().parents[2] / "results" / "paper"
    if (beside / "results.json").exists():
        return beside
    return pathlib.Path("results") / "paper"


def _log(msg: str) -> None:
    print(f"[showcase {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _read_study(results_dir: pathlib.Path, train: bool) -> dict:
    """``results.json`` of the study in ``results_dir``; its policies, test sequence and (to
    ``train``) region checked to exist."""
    path = results_dir / "results.json"
    if not path.exists():
        raise UserInputError(
            f"no finished study in {results_dir} ({path.name} is missing); run from a clone of "
            "the repository (pip install -e .) or give --results DIR."
        )
    try:
        results = json.loads(path.read_text())
        ctrl = results["controllers"]
        for name in ("mpc", *POLICIES):
            float(ctrl[name]["no_noise"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserInputError(f"{path} is not a study's results.json ({err!r}).") from None
    needed = [results_dir / "sequences" / "test.csv"]
    needed += [results_dir / "policies" / f"{name}.eqx" for name in POLICIES]
    needed += [results_dir / "region" / "region.npz"] if train else []
    missing = [str(p) for p in needed if not p.exists()]
    if missing:
        raise UserInputError(f"the study in {results_dir} is incomplete: {', '.join(missing)}.")
    return results


@dataclasses.dataclass
class _Line:
    """One controller's row: its objectives on the whole sequence and on the stretch."""

    key: str
    label: str
    what: str
    whole: float
    stretch: float
    committed: float | None = None  # results.json's no-noise objective, where one is compared

    @property
    def rel_diff(self) -> float | None:
        if self.committed is None:
            return None
        return abs(self.whole - self.committed) / abs(self.committed)

    @property
    def matches(self) -> bool:
        return self.rel_diff is None or self.rel_diff <= MATCH_RTOL


def _save_times(t_end: float, stretch: float):
    """The 30 s grid over ``[0, t_end]`` with ``stretch`` and ``t_end`` on it; returns
    ``(ts, index of stretch)``."""
    import numpy as np

    ts = np.union1d(np.append(np.arange(0.0, t_end, DT), t_end), [stretch])
    return ts, int(np.searchsorted(ts, stretch))


def _policy_line(column, policy, seq, ts, k_stretch, **line) -> _Line:
    """``policy``'s objectives from the equimolar start, no noise: whole sequence and stretch."""
    import numpy as np

    from ..closed_loop import simulate

    sol = simulate(column, policy, column.initial_state(), seq, ts)
    cumulative = np.asarray(sol.cumulative)
    return _Line(whole=float(cumulative[-1]), stretch=float(cumulative[k_stretch]), **line)


def _nmpc_run(column, seq, minutes: float, progress: bool) -> tuple[float, int]:
    """The NMPC's cumulative objective over the first ``minutes``, and its number of solves."""
    from ..closed_loop import simulate_sampled
    from ..nmpc import NMPC

    ctrl = NMPC(column, sample_time=DT)
    res = simulate_sampled(
        column, ctrl, seq, column.initial_state(), t_end=minutes, dt=DT, progress=progress
    )
    return res.cumulative_objective, ctrl.summary()["n_solves"]


def quick_schedule(full, iterations: int) -> tuple[tuple[int, int], ...]:
    """The schedule ``full`` ((iterations, n_s), ...) shortened to ``iterations`` in the same
    proportions: every stage but the last rounded down, the last taking the rest; stages left
    with no iteration are dropped."""
    total = sum(its for its, _ in full)
    stages = [(its * iterations // total, n_s) for its, n_s in full[:-1]]
    stages.append((iterations - sum(its for its, _ in stages), full[-1][1]))
    return tuple((its, n_s) for its, n_s in stages if its > 0)


def quick_config(iterations: int):
    """The quick κ_sel's :class:`~distil_jax.training.TrainingConfig`: the full study's κ_sel
    with its schedule shortened to ``iterations`` (:func:`quick_schedule`) and without the
    study's polish (its compilation and 150 L-BFGS iterations alone would exceed the command's
    few minutes)."""
    from ..reproduce import PRESETS, training_config

    full = training_config("sel", PRESETS["full"])
    return dataclasses.replace(
        full,
        schedule=quick_schedule(full.schedule, iterations),
        polish_iterations=0,
        polish_horizon=None,
    )


def _quick_train(column, results_dir: pathlib.Path, iterations, seed: int, progress: bool):
    """κ_sel trained now on the committed region: the full study's settings on
    :func:`quick_schedule` (``iterations``, default :data:`QUICK_ITERATIONS`). Returns
    ``(policy, iterations, seconds)``."""
    from ..region import load_region
    from ..training import train

    config = quick_config(QUICK_ITERATIONS if iterations is None else iterations)
    region = load_region(results_dir / "region" / "region.npz", column)
    tic = time.perf_counter()
    result = train(
        column,
        config,
        region.initial_states,
        seed=seed,
        noise_set=region.noise,
        progress=progress,
    )
    return result.policy, config.iterations, time.perf_counter() - tic


def _check_args(args) -> None:
    check_seed(args.seed, "--seed")
    if not (math.isfinite(args.nmpc_minutes) and args.nmpc_minutes > COST_START):
        raise UserInputError(
            f"--nmpc-minutes must be a number of minutes above {COST_START:g} (the objective "
            f"starts there); got {args.nmpc_minutes:g}."
        )
    if args.train_iterations is not None and args.train_iterations < 0:
        raise UserInputError(f"--train-iterations must be >= 0; got {args.train_iterations}.")


def _row(line: _Line, what: str, objective: float, reference: float, match: bool) -> str:
    text = f"  {line.label:<15} {objective:10.6f} {objective / reference:8.3f}   {what}"
    if match and line.rel_diff is not None:
        verdict = "matches results.json" if line.matches else "DIFFERS from results.json's"
        if not line.matches:
            verdict += f" {line.committed:.6f}"
        text += f"; {verdict} (relative difference {line.rel_diff:.0e})"
    return text


def _print_tables(lines: list[_Line], mpc_now: str, *, t_end: float, stretch: float) -> None:
    """The whole-sequence table, then the stretch's (unless the stretch is the whole)."""
    mpc, whole_now = lines[0], stretch >= t_end
    header = f"  {'controller':<15} {'objective':>10} {'ratio':>8}   what it is"
    reference = (
        "the NMPC run now"
        if whole_now
        else f"κ_mpc's committed objective (--nmpc-minutes {math.ceil(t_end)} re-runs the NMPC: "
        f"{math.ceil(t_end / DT)} solves)"
    )
    print(f"Whole test sequence (0–{t_end:.1f} min), ratios to {reference}:\n{header}")
    mpc_committed = "the NMPC's committed objective (results.json), not re-run"
    for line in lines:
        what = line.what if line is not mpc else (mpc_now if whole_now else mpc_committed)
        print(_row(line, what, line.whole, mpc.whole, match=True))
    if whole_now:
        return
    print(
        f"\nFirst {stretch:g} min of the test sequence (objective from 15 to {stretch:g} min), "
        f"every controller run now, ratios to the NMPC:\n{header}"
    )
    for line in lines:
        print(_row(line, mpc_now if line is mpc else line.what, line.stretch, mpc.stretch, False))


def _summary(lines, *, results_dir, t_end, stretch, wall) -> dict:
    mpc = lines[0]
    whole = {
        ln.key: {
            "objective": ln.whole,
            "ratio_to_mpc": ln.whole / mpc.whole,
            "results_json": ln.committed,
            "relative_difference": ln.rel_diff,
        }
        for ln in lines
    }
    part = {
        ln.key: {"objective": ln.stretch, "ratio_to_mpc": ln.stretch / mpc.stretch} for ln in lines
    }
    return {
        "results": str(results_dir),
        "test_minutes": t_end,
        "nmpc_minutes": stretch,
        "whole": whole,
        "stretch": part,
        "matches_results_json": all(ln.matches for ln in lines),
        "wall_seconds": wall,
    }


def _committed_lines(column, results_dir, results, seq, ts, k_stretch) -> list[_Line]:
    """The study's four policies re-evaluated now."""
    from ..policy_io import load_policy
    from ..report import LABELS

    what = WHAT_POLICY.format(preset=results.get("preset", "?"))
    lines = []
    for name in POLICIES:
        _log(f"re-evaluating the committed {LABELS[name]} on the test sequence")
        policy, _ = load_policy(results_dir / "policies" / name, column)
        committed = float(results["controllers"][name]["no_noise"])
        line = dict(key=name, label=LABELS[name], what=what, committed=committed)
        lines.append(_policy_line(column, policy, seq, ts, k_stretch, **line))
    return lines


def _quick_line(column, results_dir, results, seq, ts, k_stretch, args) -> _Line:
    """κ_sel trained now (:func:`_quick_train`), evaluated like the committed policies."""
    _log("training κ_sel now (the full study's settings, shortened; --train-iterations)")
    progress = not args.no_progress
    policy, n, secs = _quick_train(column, results_dir, args.train_iterations, args.seed, progress)
    done = results["controllers"]["sel"].get("training", {}).get("iterations", "?")
    what = f"{WHAT_QUICK} ({n} iterations, {secs:.0f} s; committed: {done})"
    line = dict(key="sel_quick", label="κ_sel (quick)", what=what)
    return _policy_line(column, policy, seq, ts, k_stretch, **line)


def run(args) -> int:
    from ..column import Column
    from ..disturbances import read_disturbances

    tic = time.perf_counter()
    _check_args(args)
    results_dir = pathlib.Path(args.results) if args.results else default_results_dir()
    results = _read_study(results_dir, train=args.train_iterations != 0)
    committed_mpc = float(results["controllers"]["mpc"]["no_noise"])
    column = Column()
    seq = read_disturbances(results_dir / "sequences" / "test.csv")
    t_end = float(seq.t_end)
    stretch = min(args.nmpc_minutes, t_end)
    ts, k_stretch = _save_times(t_end, stretch)
    study = (column, results_dir, results, seq, ts, k_stretch)

    lines = _committed_lines(*study)
    if args.train_iterations != 0:
        lines.append(_quick_line(*study, args))
    _log(f"running the NMPC over the first {stretch:g} min of the test sequence")
    J_mpc, n_solves = _nmpc_run(column, seq, stretch, not args.no_progress)
    whole_now = stretch >= t_end
    mpc_line = _Line(
        "mpc",
        "κ_mpc",
        "",
        whole=J_mpc if whole_now else committed_mpc,
        stretch=J_mpc,
        committed=committed_mpc if whole_now else None,
    )
    lines.insert(0, mpc_line)
    mpc_now = f"NMPC run now (every 30 s, exact state; {n_solves} solves)"

    preset = results.get("preset", "?")
    print(f"distil-jax showcase: the study committed in {results_dir} (preset {preset}) run now")
    print(
        f"Test sequence {results_dir / 'sequences' / 'test.csv'}, {t_end:.1f} min, from the "
        "equimolar start, no measurement noise; objective ∫ l dt from 15 min\n"
    )
    _print_tables(lines, mpc_now, t_end=t_end, stretch=stretch)
    ok = all(ln.matches for ln in lines)
    n_checked = sum(ln.committed is not None for ln in lines)
    print(
        f"\n{n_checked} objectives re-run now checked against results.json (a match: relative "
        f"difference ≤ {MATCH_RTOL:.0e}): " + ("all match." if ok else "SOME DIFFER.")
    )
    wall = time.perf_counter() - tic
    summary = _summary(lines, results_dir=results_dir, t_end=t_end, stretch=stretch, wall=wall)
    print(json.dumps(summary))
    return 0 if ok else 1
