"""Screen the training levers on the validation sequence (issue 20; a script, not a test).

Run from the repository root, one training at a time (pin it to a core on a shared machine)::

    python benchmarks/tune_training.py mpc                  # κ_mpc on the validation sequence
    python benchmarks/tune_training.py baseline [--test]     # results/paper/policies/* on it
    python benchmarks/tune_training.py evaluate --preset sel --load RUN.final.eqx [--test]
    python benchmarks/tune_training.py evaluate ... --gain-error 1.1,0.9  # also under g ∘ u
    python benchmarks/tune_training.py train --preset sel --schedule 2000x4,500x8 \\
        [--optimizer rmsprop|adam] [--lr 1e-3] [--decay none|last|cosine|exp] [--final-lr 1e-4] \\
        [--warmup 0] [--rms-decay 0.9] [--clip NORM] [--objective mean|log_mean] \\
        [--width 150] [--output-bias nominal|zero] [--horizon 20] \\
        [--curriculum 5:500] [--validate-every 0] [--seed 0] [--save PATH] [--test]
    python benchmarks/tune_training.py train --preset reg --measurements T8,T9,T10,T11,T14,T16,F ...
    python benchmarks/tune_training.py study --preset sel --seed 1 [--save PATH] [--test]
    python benchmarks/tune_training.py polish --preset sel --load POLICY [--polish-batch 256] \\
        [--iterations 150] [--horizon 20] [--validate-every 50] [--seed 0] [--save PATH] [--test]
    python benchmarks/tune_training.py polish --load results/mismatch/policies/sel_robust \
        --own-config [--gain-range 0.9:1.1] [--gain-error 1.1,0.9] ...

Every number it prints is a ratio of the cumulative objective (no noise, from t = 15 min, from the
equimolar start; docs/model.md, Objective) to κ_mpc's on the **validation sequence**: a
100-change sequence of seed ``dj.VALIDATION_SEED`` with the study's ``SequenceSettings``. κ_mpc's
value is computed once (``mpc``, about a minute) and cached in ``--cache`` (default
``/tmp/distil_jax_validation_mpc.json``). ``--test`` also prints the ratio on the study's test
sequence, read from ``results/paper/`` (its κ_mpc value from ``results/paper/results.json``): for
reporting a frozen choice only, never for choosing. ``--gain-error GL,GV`` (``baseline``,
``evaluate``) adds the validation ratio with the plant receiving g ∘ u, still divided by κ_mpc's
nominal objective: a check that a candidate does not run away under a gain error.

``train`` runs the study's training (``distil_jax.reproduce.training_config`` of the ``full``
preset, initial states and noise set of ``results/paper/region/region.npz``) with one lever
changed, through the package's own step (:func:`distil_jax.training.make_step`): the same
sampling, loss, gradient and guarded update as ``dj.train``, with the optimiser built here, so that
Adam and other step-size schedules can be tried without a training-config field for them.

- ``--schedule``: ``ITERSxBATCH,...`` (default: the study's).
- ``--optimizer``: ``rmsprop`` (Flux.jl's defaults, as the package) or ``adam`` (optax's
  defaults). ``--lr``: the initial step size.
- ``--decay``: ``last`` (geometric to ``--final-lr`` over the schedule's last stage, as the
  package), ``cosine`` or ``exp`` (cosine / geometric to ``--final-lr`` over the whole run), or
  ``none``. ``--warmup N``: a linear warm-up from 0 over the first N iterations (the decay of
  ``last`` still spans the last stage). ``--rms-decay``: RMSProp's decay of its second moment.
  ``--clip NORM``: the gradient clipped to that global norm before the optimiser.
- ``--objective``: the minibatch's objective, mean J or mean log J (``TrainingConfig.objective``).
- ``--width``, ``--output-bias``: the policy's hidden width and output-bias initialisation.
- ``--measurements NAME,...``: the policy reads these measurements only, trained without the
  penalty: with ``--preset reg``, κ_reg's retrain on a fixed selection (from a fresh
  initialisation, not the package's start from the penalised run's gains H; docs/training.md,
  κ_reg's procedure). ``evaluate`` needs it too for such a policy.
- ``--no-noise``: train without measurement noise η (a diagnostic for the noisy presets).
- ``--horizon``: t_f (minutes); ``--curriculum T:N``: the first N iterations on a T-minute horizon.
- ``--validate-every N``: validate every N iterations and keep the best validated policy (the
  printed ``best`` line; the ``final`` line is the last iterate's).
- ``--own-states N:FRAC``: after N iterations, run the policy in closed loop on the study's
  *training* sequence (``results/paper/sequences/train.csv``, the one the region came from; no
  noise, from the equimolar start), and let its states every 0.5 min from t = 15 min replace the
  fraction FRAC of the initial-state set (drawn at random, seeded) for the rest of the run: the
  states the policy itself visits, where the region has the NMPC's.
- ``--gain-range LO:HI``: each member's two input gains drawn from [LO, HI] in every minibatch
  (``dj.MismatchDistribution``), the robust training of the mismatch study.

``study`` trains ``--preset`` exactly as the full study does (``dj.train`` with
``distil_jax.reproduce.training_config(preset, PRESETS["full"])``, the polish included) at
``--seed``: the seeds' spread of the final preset.

``polish`` runs the package's polish (:mod:`distil_jax.training.polish`: L-BFGS on one fixed
sample of ``--polish-batch`` trajectories over ``--horizon`` minutes, drawn from the study's
training data with ``PRNGKey(--seed)``) for ``--iterations`` from a trained policy: ``--load``
a saved policy (``results/paper/policies/sel``) or a ``train --save`` file (``RUN.final.eqx``).
``--own-config`` draws the sample with the saved policy's own training settings instead of
``--preset``'s (a robust policy's gain box, κ_of's names; ``--gain-range`` replaces the box), and
``--gain-error`` adds the ratio under g ∘ u to every validation line.

Prints one line per validation and a closing summary (``RESULT ...``), with the wall time of the
training alone (validations excluded) and its CPU time (the process's, which on a machine shared
with other jobs is the better measure of the cost: pin the run to one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import equinox as eqx
import jax
import numpy as np
import optax

import distil_jax as dj
from distil_jax.closed_loop import simulate
from distil_jax.disturbances import SequenceSettings, generate_sequence, read_disturbances
from distil_jax.policy import MLPPolicy
from distil_jax.reproduce import POLICY_NAMES, training_config
from distil_jax.reproduce import PRESETS as STUDY_PRESETS
from distil_jax.training import LossSpec, TrainState, make_step, make_training_data

PAPER = "results/paper"
CACHE = "/tmp/distil_jax_validation_mpc.json"
DT = 0.5  # the studies' save/sample interval (distil_jax.studies)


# ----------------------------------------------------------------------------- the sequences
def validation_sequence(col):
    """The validation sequence: seed VALIDATION_SEED, the full study's settings."""
    n = STUDY_PRESETS["full"].n_changes
    return generate_sequence(dj.VALIDATION_SEED, col, SequenceSettings(n_changes=n))


def _save_times(seq) -> np.ndarray:
    t_end = float(seq.t_end)
    ts = DT * np.arange(int(np.ceil(t_end / DT - 1e-9)) + 1, dtype=float)
    ts[-1] = t_end
    return ts


def policy_objective(col, policy, seq, gain_error=None) -> float:
    """Cumulative objective of ``policy`` on ``seq``, no noise, from the equimolar start (the
    plant receiving ``gain_error`` ∘ u if given)."""
    ts = jax.numpy.asarray(_save_times(seq))
    gain = None if gain_error is None else jax.numpy.asarray(gain_error, jax.numpy.float64)
    sol = simulate(col, policy, col.initial_state(), seq, ts, gain_error=gain)
    return float(sol.cumulative_objective)


def mpc_objective(col, seq, cache: str) -> float:
    """κ_mpc's cumulative objective on the validation sequence (cached in ``cache``)."""
    if os.path.exists(cache):
        with open(cache) as f:
            return float(json.load(f)["mpc_no_noise"])
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC

    tic = time.perf_counter()
    res = simulate_sampled(col, NMPC(col, sample_time=DT), seq, col.initial_state(), dt=DT)
    value = float(res.cumulative_objective)
    record = {
        "mpc_no_noise": value,
        "seed": dj.VALIDATION_SEED,
        "n_changes": STUDY_PRESETS["full"].n_changes,
        "t_end": float(seq.t_end),
        "wall_seconds": time.perf_counter() - tic,
    }
    with open(cache, "w") as f:
        json.dump(record, f, indent=2)
    return value


class Judge:
    """Ratios to κ_mpc on the validation sequence (and, if asked, the test sequence)."""

    def __init__(self, col, cache: str, test: bool):
        self.col = col
        self.val_seq = validation_sequence(col)
        self.val_mpc = mpc_objective(col, self.val_seq, cache)
        self.test_seq = read_disturbances(f"{PAPER}/sequences/test.csv") if test else None
        if test:
            with open(f"{PAPER}/results.json") as f:
                self.test_mpc = json.load(f)["controllers"]["mpc"]["no_noise"]

    def validation(self, policy, gain_error=None) -> float:
        """The ratio on the validation sequence; under ``gain_error`` still divided by κ_mpc's
        *nominal* objective."""
        return policy_objective(self.col, policy, self.val_seq, gain_error) / self.val_mpc

    def line(self, label: str, policy, gain_error=None) -> str:
        """``label``'s validation ratio, under ``gain_error`` too if given, and the test ratio
        if the judge has the test sequence."""
        line = f"{label} validation {self.validation(policy):.4f}"
        if gain_error is not None:
            line += f"  gain error {gain_error}: {self.validation(policy, gain_error):.4f}"
        if self.test_seq is not None:
            line += f"  TEST {self.test(policy):.4f}"
        return line

    def test(self, policy) -> float:
        return policy_objective(self.col, policy, self.test_seq) / self.test_mpc


# ----------------------------------------------------------------------------- the optimiser
def step_sizes(args, n: int, last: int) -> optax.Schedule:
    """The step size of each of ``n`` iterations (``last``: the schedule's last stage)."""
    lr0, lr1 = args.lr, args.final_lr
    if args.decay == "none":
        main = optax.constant_schedule(lr0)
    elif args.decay == "last":
        decay = optax.exponential_decay(lr0, max(1, last - 1), lr1 / lr0)
        # (after a warm-up, ``main`` counts from its end: the decay still spans the last stage)
        main = optax.join_schedules(
            [optax.constant_schedule(lr0), decay], [max(0, n - last - args.warmup)]
        )
    elif args.decay == "cosine":
        main = optax.cosine_decay_schedule(lr0, max(1, n - args.warmup), alpha=lr1 / lr0)
    else:  # exp over the whole run
        main = optax.exponential_decay(lr0, max(1, n - args.warmup - 1), lr1 / lr0)
    if args.warmup:
        warm = optax.linear_schedule(0.0, lr0, args.warmup)
        main = optax.join_schedules([warm, main], [args.warmup])
    # The count as float64: optax's int32 count would make the step size float32.
    return lambda count: main(jax.numpy.asarray(count, jax.numpy.float64))


def optimiser(args, n: int, last: int) -> optax.GradientTransformation:
    never = int(np.iinfo(np.int32).max)

    def build(learning_rate):
        if args.optimizer == "adam":
            inner = optax.adam(learning_rate)
        else:  # the package's: Flux.jl's RMSProp defaults
            inner = optax.rmsprop(learning_rate, decay=args.rms_decay, eps=1e-8, eps_in_sqrt=False)
        if args.clip:
            inner = optax.chain(optax.clip_by_global_norm(args.clip), inner)
        return optax.apply_if_finite(inner, max_consecutive_errors=never)

    return optax.inject_hyperparams(build)(learning_rate=step_sizes(args, n, last))


# ----------------------------------------------------------------------------- the run
def parse_schedule(text: str | None, default):
    if not text:
        return tuple(default)
    return tuple(tuple(int(v) for v in s.split("x")) for s in text.split(","))


def batch_at(schedule, i: int) -> int:
    end = 0
    for its, b in schedule:
        end += its
        if i < end:
            return b
    return schedule[-1][1]


def own_states(col, policy, states, frac: float, seed: int):
    """``states`` with the fraction ``frac`` of them (at random) replaced by the states
    ``policy`` visits on the study's training sequence (every 0.5 min from t = 15 min, cycled if
    fewer)."""
    seq = read_disturbances(f"{PAPER}/sequences/train.csv")
    ts = _save_times(seq)
    sol = simulate(col, policy, col.initial_state(), seq, jax.numpy.asarray(ts))
    visited = np.asarray(sol.zs)[ts >= 15.0]
    states = np.array(states)
    rng = np.random.default_rng(seed)
    n = int(round(frac * len(states)))
    idx = rng.choice(len(states), size=n, replace=False)
    states[idx] = visited[rng.permutation(np.arange(n) % len(visited))]
    print(f"  own states: {n} of {len(states)} replaced ({len(visited)} visited)", flush=True)
    return jax.numpy.asarray(states)


def run_training(args, judge: Judge) -> None:
    col = judge.col
    config = training_config(args.preset, STUDY_PRESETS["full"])
    if args.measurements:
        # κ_reg's retrain alone: the policy on a fixed subset, without the penalty.
        names = tuple(args.measurements.split(","))
        config = dataclasses.replace(config, names=names, l1=0.0, retrain_schedule=None)
    if args.no_noise:
        config = dataclasses.replace(config, noise=False)
    if args.disturbances:
        config = dataclasses.replace(config, disturbances=args.disturbances)
    config = with_gain_range(config, args.gain_range)
    if config.n_phases != 1:
        raise SystemExit(
            "train screens one-phase presets (all, all_nonoise, sel), or reg with --measurements."
        )
    schedule = parse_schedule(args.schedule, config.schedule)
    width = args.width or config.width
    config = dataclasses.replace(config, schedule=schedule, width=width)
    region = dj.load_region(f"{PAPER}/region/region.npz", col)
    data = make_training_data(col, config, region.initial_states, region.noise)
    k_init, k_train = jax.random.split(jax.random.PRNGKey(args.seed))
    key = jax.random.fold_in(k_train, 0)
    policy = MLPPolicy(col, k_init, names=config.names, width=width, output_bias=args.output_bias)
    n = sum(its for its, _ in schedule)
    state = TrainState.initial(policy, optimiser(args, n, schedule[-1][0]))
    short = None
    if args.curriculum:
        t_short, n_short = args.curriculum.split(":")
        short = (
            LossSpec(float(t_short), 0.0, 0.99, config.solver, args.objective),
            int(n_short),
        )
    spec = LossSpec(args.horizon or config.horizon, 0.0, 0.99, config.solver, args.objective)
    own = None
    if args.own_states:
        try:
            at, frac = args.own_states.split(":")
            own = (int(at), float(frac))
        except ValueError:
            own = (0, 0.0)
        if not (0 < own[0] < n and 0.0 < own[1] <= 1.0):
            raise SystemExit(
                f"--own-states: expected N:FRAC with 0 < N < {n} (the iterations) and "
                f"0 < FRAC <= 1; got {args.own_states!r}"
            )
    best = (np.inf, -1, None)
    train_seconds, tic = 0.0, time.perf_counter()
    cpu_seconds, cpu = 0.0, time.process_time()
    losses = []
    for i in range(n):
        if own is not None and i == own[0]:
            data = make_training_data(
                col,
                config,
                own_states(col, state.policy, region.initial_states, own[1], args.seed),
                region.noise,
            )
        s = short[0] if short is not None and i < short[1] else spec
        state, loss, _ = make_step(
            state, col, data, jax.random.fold_in(key, i), batch_at(schedule, i), s
        )
        losses.append(float(loss))
        done = i + 1
        if args.validate_every and (done % args.validate_every == 0 or done == n):
            train_seconds += time.perf_counter() - tic
            cpu_seconds += time.process_time() - cpu
            r = judge.validation(state.policy)
            if r < best[0]:
                best = (r, done, state.policy)
            print(
                f"  it {done:6d}  loss(last 100) {np.mean(losses[-100:]):.3e}  val {r:.4f}",
                flush=True,
            )
            tic, cpu = time.perf_counter(), time.process_time()
    train_seconds += time.perf_counter() - tic
    cpu_seconds += time.process_time() - cpu
    final = judge.validation(state.policy)
    if final < best[0]:
        best = (final, n, state.policy)
    line = (
        f"RESULT preset={args.preset} measurements={args.measurements} schedule={schedule} "
        f"opt={args.optimizer} lr={args.lr:g} rms_decay={args.rms_decay:g} clip={args.clip} "
        f"decay={args.decay} final_lr={args.final_lr:g} warmup={args.warmup} width={width} "
        f"bias={args.output_bias} noise={config.noise} horizon={spec.horizon:g} "
        f"curriculum={args.curriculum} own_states={args.own_states} "
        f"gain_range={args.gain_range} disturbances={config.disturbances} "
        f"objective={args.objective} "
        f"seed={args.seed} | train {train_seconds:.0f} s wall, {cpu_seconds:.0f} s CPU "
        f"({1e3 * cpu_seconds / n:.1f} ms/it CPU) "
        f"skipped {int(state.n_skipped)} | validation final {final:.4f} best {best[0]:.4f} "
        f"(it {best[1]})"
    )
    if judge.test_seq is not None:
        line += f" | TEST final {judge.test(state.policy):.4f}"
        if best[1] != n:
            line += f" best {judge.test(best[2]):.4f}"
    print(line, flush=True)
    if args.save:
        eqx.tree_serialise_leaves(args.save + ".final.eqx", state.policy)
        eqx.tree_serialise_leaves(args.save + ".best.eqx", best[2])


def with_gain_range(config, gain_range):
    """``config`` training over each input's gain uniform in ``gain_range`` (None: unchanged)."""
    if gain_range is None:
        return config
    lo, hi = gain_range
    mismatch = dj.MismatchDistribution(gain_low=(lo, lo), gain_high=(hi, hi))
    return dataclasses.replace(config, mismatch=mismatch)


def run_study(args, judge: Judge) -> None:
    """The full study's training of ``--preset`` at ``--seed`` through ``dj.train``."""
    col = judge.col
    config = training_config(args.preset, STUDY_PRESETS["full"])
    region = dj.load_region(f"{PAPER}/region/region.npz", col)
    cpu = time.process_time()
    result = dj.train(
        col, config, region.initial_states, seed=args.seed, noise_set=region.noise, progress=False
    )
    cpu = time.process_time() - cpu
    line = (
        f"RESULT study preset={args.preset} seed={args.seed} | {cpu:.0f} s CPU | "
        f"validation {judge.validation(result.policy):.4f}"
    )
    if judge.test_seq is not None:
        line += f" | TEST {judge.test(result.policy):.4f}"
    print(line, flush=True)
    if args.save:
        dj.save_policy(args.save, result.policy, plant=col, force=True)


def run_polish(args, judge: Judge) -> None:
    """The package's polish from a trained policy, validated every ``--validate-every``."""
    from distil_jax.training.data import sample_batch
    from distil_jax.training.polish import polish_optimizer, polish_step

    col = judge.col
    config = training_config(args.preset, STUDY_PRESETS["full"])
    if len(args.load) != 1:
        raise SystemExit("polish: --load one policy (a saved policy path or a RUN.final.eqx).")
    path = args.load[0]
    if path.endswith(".eqx"):
        names = tuple(args.measurements.split(",")) if args.measurements else config.names
        like = MLPPolicy(col, jax.random.PRNGKey(0), names=names, width=args.width or config.width)
        policy = eqx.tree_deserialise_leaves(path, like)
    else:
        policy, meta = dj.load_policy(path, col)
        if args.own_config:  # the settings it was trained with: its mismatch, noise, horizon
            config = dj.TrainingConfig.from_json(meta["training_config"])
    names = tuple(policy.measurement_names)
    config = dataclasses.replace(config, names=names, l1=0.0, retrain_schedule=None)
    if args.no_noise:
        config = dataclasses.replace(config, noise=False)
    config = with_gain_range(config, args.gain_range)
    region = dj.load_region(f"{PAPER}/region/region.npz", col)
    data = make_training_data(col, config, region.initial_states, region.noise)
    batch = sample_batch(jax.random.PRNGKey(args.seed), data, args.polish_batch)
    spec = LossSpec(args.horizon or config.horizon, 0.0, 0.99, config.solver, args.objective)
    state = TrainState.initial(policy, polish_optimizer())
    start = judge.validation(policy)
    best = (start, 0, policy)
    gain = args.gain_error

    def under_gain(p) -> str:
        return "" if gain is None else f"  g = {list(gain)}: {judge.validation(p, gain):.4f}"

    print(f"  it      0  validation {start:.4f}{under_gain(policy)}", flush=True)
    cpu, cpu_seconds = time.process_time(), 0.0
    value = float("nan")
    for i in range(1, args.iterations + 1):
        state, value = polish_step(state, col, batch, spec)
        if args.validate_every and (i % args.validate_every == 0 or i == args.iterations):
            cpu_seconds += time.process_time() - cpu
            r = judge.validation(state.policy)
            if r < best[0]:
                best = (r, i, state.policy)
            print(
                f"  it {i:6d}  sample objective {float(value):.4e}  val {r:.4f}"
                + under_gain(state.policy),
                flush=True,
            )
            cpu = time.process_time()
    cpu_seconds += time.process_time() - cpu
    final = judge.validation(state.policy)
    line = (
        f"RESULT polish preset={args.preset} load={path} batch={args.polish_batch} "
        f"iterations={args.iterations} horizon={spec.horizon:g} seed={args.seed} | "
        f"{cpu_seconds:.0f} s CPU | validation start {start:.4f} final {final:.4f} "
        f"best {best[0]:.4f} (it {best[1]})"
    )
    if judge.test_seq is not None:
        line += f" | TEST start {judge.test(policy):.4f} final {judge.test(state.policy):.4f}"
    print(line, flush=True)
    if args.save:
        eqx.tree_serialise_leaves(args.save + ".final.eqx", state.policy)
        dj.save_policy(args.save, state.policy, plant=col, force=True)


def run_evaluate(args, judge: Judge) -> None:
    """Ratios of policies saved by ``train --save`` (``--load PATH.final.eqx`` ...)."""
    config = training_config(args.preset, STUDY_PRESETS["full"])
    names = tuple(args.measurements.split(",")) if args.measurements else config.names
    like = MLPPolicy(
        judge.col, jax.random.PRNGKey(0), names=names, width=args.width or config.width
    )
    for path in args.load:
        policy = eqx.tree_deserialise_leaves(path, like)
        print(judge.line(f"EVALUATE {path}", policy, args.gain_error), flush=True)


def _gain_pair(text: str) -> tuple[float, float]:
    """``GL,GV`` → two positive finite gains."""
    try:
        gains = tuple(float(v) for v in text.split(","))
    except ValueError:
        gains = ()
    if len(gains) != 2 or not all(np.isfinite(g) and g > 0 for g in gains):
        raise argparse.ArgumentTypeError(f"expected two positive gains GL,GV; got {text!r}")
    return gains


def _gain_range(text: str) -> tuple[float, float]:
    """``LO:HI`` → 0 < LO ≤ HI, finite."""
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        lo = hi = float("nan")
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise argparse.ArgumentTypeError(f"expected LO:HI with 0 < LO <= HI; got {text!r}")
    return lo, hi


def run_baseline(args, judge: Judge) -> None:
    for name in POLICY_NAMES:
        policy, _ = dj.load_policy(f"{PAPER}/policies/{name}", judge.col)
        print(judge.line(f"BASELINE {name:12s}", policy, args.gain_error), flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", choices=("mpc", "baseline", "train", "evaluate", "polish", "study"))
    p.add_argument("--cache", default=CACHE)
    p.add_argument("--test", action="store_true", help="also the test ratio (reporting only)")
    p.add_argument(
        "--gain-range",
        type=_gain_range,
        default=None,
        metavar="LO:HI",
        help="train/polish: each member's input gains drawn from [LO, HI] (robust training)",
    )
    p.add_argument(
        "--gain-error",
        type=_gain_pair,
        default=None,
        metavar="GL,GV",
        help="baseline/evaluate/polish: also the validation ratio with the plant receiving g ∘ u",
    )
    p.add_argument("--preset", default="sel")
    p.add_argument("--schedule", default=None)
    p.add_argument("--optimizer", choices=("rmsprop", "adam"), default="rmsprop")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--decay", choices=("none", "last", "cosine", "exp"), default="last")
    p.add_argument("--final-lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=0)
    p.add_argument(
        "--objective",
        choices=("mean", "log_mean"),
        default="mean",
        help="the minibatch's objective (TrainingConfig.objective)",
    )
    p.add_argument(
        "--rms-decay", type=float, default=0.9, help="RMSProp's decay (the package's: 0.9)"
    )
    p.add_argument("--clip", type=float, default=None, help="clip the gradient's global norm first")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--measurements", default=None, help="NAME,NAME,...: train on these only")
    p.add_argument("--no-noise", action="store_true", help="train without measurement noise")
    p.add_argument(
        "--disturbances",
        choices=("levels", "changes"),
        default=None,
        help="the training disturbances (TrainingConfig.disturbances; default: the preset's)",
    )
    p.add_argument("--output-bias", choices=("nominal", "zero"), default="nominal")
    p.add_argument("--horizon", type=float, default=None)
    p.add_argument("--curriculum", default=None, help="T:N, the first N iterations at t_f = T")
    p.add_argument("--validate-every", type=int, default=0)
    p.add_argument("--own-states", default=None, help="N:FRAC, see the module doc")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default=None)
    p.add_argument("--load", nargs="+", default=(), help="evaluate: saved .eqx files")
    p.add_argument("--iterations", type=int, default=150, help="polish: L-BFGS iterations")
    p.add_argument("--polish-batch", type=int, default=256, help="polish: the sample's size")
    p.add_argument(
        "--own-config",
        action="store_true",
        help="polish: draw the sample with the loaded policy's own training settings (its "
        "mismatch distribution, noise) instead of --preset's",
    )
    args = p.parse_args(argv)
    col = dj.Column()
    judge = Judge(col, args.cache, args.test)
    print(
        f"κ_mpc on the validation sequence: {judge.val_mpc:.6g} (seed {dj.VALIDATION_SEED}, "
        f"{float(judge.val_seq.t_end):.1f} min)",
        flush=True,
    )
    if args.what == "baseline":
        run_baseline(args, judge)
    elif args.what == "train":
        run_training(args, judge)
    elif args.what == "evaluate":
        run_evaluate(args, judge)
    elif args.what == "polish":
        run_polish(args, judge)
    elif args.what == "study":
        run_study(args, judge)


if __name__ == "__main__":
    main()
