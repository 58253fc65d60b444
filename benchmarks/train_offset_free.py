"""Train κ_of (dj.OffsetFreePolicy) over sampled gain errors and noise; score it on the
validation sequence (never the test sequence) against κ_sel.

    python -m benchmarks.train_offset_free evaluate                 # the untrained κ_of, by gain
    python -m benchmarks.train_offset_free train --out DIR [--iterations N --batch B ...]
    python -m benchmarks.train_offset_free evaluate --policy DIR/offset_free
    python -m benchmarks.train_offset_free compare DIR1/offset_free DIR2/offset_free ...
    python -m benchmarks.train_offset_free aware --out FILE.json [--workers 2]
    python -m benchmarks.train_offset_free compare DIR1/offset_free ... --aware FILE.json
    python -m benchmarks.train_offset_free split DIR1/offset_free ...   # J's two terms, by gain
    python -m benchmarks.train_offset_free equilibrium DIR1/offset_free ...  # c at steady state
    python -m benchmarks.train_offset_free recentre DIR1/offset_free --out PATH
    python -m benchmarks.train_offset_free scaled --out DIR [--param alpha=0.95:1.05] [--seed S]

κ_of starts from the study's trained κ_sel network (results/paper/policies/sel) with two
integrators on T̄21 (→ L_T) and T̄5 (→ V_B), their controlled variables read from all the
temperatures. Every score is the cumulative objective (from t = 15 min) on
``dj.generate_sequence(dj.VALIDATION_SEED, col)`` (the study's settings) from the equimolar
state: without noise and the mean over ``--n-noise`` held noise realisations, at the nominal
plant and under the input-gain error [1.1, 0.9]. ``compare`` scores saved policies over a
wider set of mismatches (:data:`COMPARE_CASES`) as ratios to κ_mpc's objective on the same
sequence (:data:`MPC_VALIDATION`, the study's NMPC without noise). ``aware`` runs the
mismatch-aware NMPC (the NMPC given the true plant, as the mismatch study's) in each mismatch
case of ``compare`` on the same sequence and writes its objectives; ``compare --aware FILE``
then adds the issue's goal ratios (each mismatch case to the aware NMPC of that case, the nominal
ones to κ_mpc) and marks which goals a policy meets on the validation sequence. ``equilibrium``
holds the nominal disturbances for 800 min in the gain cases of :data:`EQUILIBRIUM_CASES` and
prints where each policy's integrators settle, and whether they sit at their clamp.
``recentre`` saves a policy whose integrators read c − c_nom (its nominal equilibrium, folded
into the network's biases), so that their clamp box is centred there (:func:`recentred`).
``scaled`` trains and scores, in one process, the committed chain's two stages (2000 iterations
at 20 min, seed S; 1600 at 40 min, seed S + 1) for :class:`ScaledOffsetFreePolicy`, whose
integrators scale the static output instead of shifting its pre-activation; it prints the
``compare --aware`` lines and the ``equilibrium`` rows, and saves the two stages' parameters
(``DIR/stage0.eqx``, ``DIR/stage1.eqx``; an experiment, not a policy file ``load_policy`` reads).
docs/offset_free.md reports the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax.numpy as jnp
import numpy as np

import distil_jax as dj
from distil_jax.offset_free import OffsetFreePolicy, offset_free_start
from distil_jax.policy_io import save_training_result
from distil_jax.studies import noise_realisations

SEL = "results/paper/policies/sel"
REGION = "results/paper/region/region.npz"
NAMES = [f"T{i}" for i in range(1, 26)] + ["F", "TF", "qF"]
GAIN = (1.1, 0.9)
#: κ_mpc's cumulative objective on the validation sequence (docs/training.md, Tuning on the
#: validation sequence; ``python benchmarks/tune_training.py mpc``).
MPC_VALIDATION = 0.009316
#: ``compare``'s cases: gain errors of the [0.9, 1.1]² grid's corners and an edge, and parameter
#: mismatches (the column's α = 1.75 and holdups M0 = 0.5 kmol scaled).
COMPARE_CASES = {
    "nominal": None,
    "g=[1.1,1.1]": dj.Mismatch(gain=(1.1, 1.1)),
    "g=[1.1,0.9]": dj.Mismatch(gain=(1.1, 0.9)),
    "g=[0.9,0.9]": dj.Mismatch(gain=(0.9, 0.9)),
    "g=[0.9,1.1]": dj.Mismatch(gain=(0.9, 1.1)),
    "g=[1.1,1.0]": dj.Mismatch(gain=(1.1, 1.0)),
    "alpha x0.95": dj.Mismatch(params={"alpha": 1.75 * 0.95}),
    "alpha x1.05": dj.Mismatch(params={"alpha": 1.75 * 1.05}),
    "M0 x0.8": dj.Mismatch(params={"M0": 0.5 * 0.8}),
}


def initial_kappa_of(
    col, gain: float, init: str = "local", coupling: bool = True, extra_names=(), **kwargs
):
    """κ_sel's network with two integrators (:func:`distil_jax.offset_free.offset_free_start`:
    ``init`` "pair", T̄21 → L_T and T̄5 → V_B, or "local", the exact local method's), reading
    NAMES and ``extra_names``; ``kwargs`` (``c_max``, ``integral_range``) go to it."""
    sel, _ = dj.load_policy(SEL, col)
    names = NAMES + [n for n in extra_names if n not in NAMES]
    return offset_free_start(sel, col, names, cvs=init, gain=gain, coupling=coupling, **kwargs)


def scores(col, policy, sequence, n_noise: int) -> dict:
    """Cumulative objectives on ``sequence``: nominal and under GAIN, without noise and mean
    over ``n_noise`` realisations."""
    ts = jnp.asarray(np.append(np.arange(0.0, float(sequence.t_end), 0.5), sequence.t_end))
    etas = noise_realisations(dj.NoiseModel(col), dj.VALIDATION_SEED, n_noise)
    noise = jnp.concatenate([jnp.zeros((1, col.n_measurements)), etas])
    z0 = jnp.broadcast_to(col.initial_state(), (noise.shape[0], col.n_states))
    out = {}
    for name, gain in (("nominal", None), ("gain", jnp.asarray(GAIN))):
        sol = dj.simulate_batch(col, policy, z0, sequence, ts, noise=noise, gain_error=gain)
        J = np.asarray(sol.cumulative_objective)
        out[name] = {"no_noise": float(J[0]), "mean_noise": float(J[1:].mean())}
    return out


def _evaluate(args, col, sequence) -> None:
    runs = {"sel": dj.load_policy(SEL, col)[0]}
    if args.policy:
        runs[args.policy] = dj.load_policy(args.policy, col)[0]
    else:
        for g in args.gains:
            for cp in (False, True):
                key = f"of_untrained_{args.init}_gain{g:g}" + ("_coupled" if cp else "")
                runs[key] = initial_kappa_of(col, g, args.init, cp)
    for name, policy in runs.items():
        t = time.perf_counter()
        print(
            name,
            json.dumps(scores(col, policy, sequence, args.n_noise)),
            f"({time.perf_counter() - t:.0f} s)",
            flush=True,
        )


#: The issue's goals for κ_of as (the compare row's key, its reference, the limit): "mpc" is
#: κ_mpc's nominal objective, "aware" the mismatch-aware NMPC's in the same mismatch case.
GOALS = {
    "nominal": ("mpc", 1.15),
    **{k: ("aware", 1.3) for k in COMPARE_CASES if k != "nominal"},
    "noise nominal": ("mpc", 1.3),
    "noise g=[1.1,0.9]": ("aware", 1.5),
}


def _aware_case(name: str) -> tuple[str, float]:
    """Job: the mismatch-aware NMPC's cumulative objective in one COMPARE_CASES case on the
    validation sequence (sampled every 30 s from the equimolar state, as the study's)."""
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC

    col, mismatch = dj.Column(), COMPARE_CASES[name]
    nmpc = NMPC.mismatch_aware(col, mismatch, sample_time=0.5)
    sequence = dj.generate_sequence(dj.VALIDATION_SEED, col)
    res = simulate_sampled(col, nmpc, sequence, col.initial_state(), dt=0.5, mismatch=mismatch)
    return name, float(res.cumulative_objective)


def _aware(args) -> None:
    import concurrent.futures as cf
    import multiprocessing as mp

    if os.path.exists(args.out) and not args.force:
        raise SystemExit(f"{args.out} exists; pass --force to overwrite it.")
    names = [k for k in COMPARE_CASES if k != "nominal"]
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
        out = dict(pool.map(_aware_case, names))
    out = {"sequence_seed": dj.VALIDATION_SEED, "mpc": MPC_VALIDATION, "aware": out}
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
    os.replace(tmp, args.out)
    print(json.dumps(out))


def goal_ratios(row: dict, aware: dict) -> dict:
    """The compare ``row`` (ratios to κ_mpc's nominal objective) as the goals' ratios:
    {key: (ratio, limit)}, each mismatch case to the aware NMPC of that case."""
    out = {}
    for key, (ref, limit) in GOALS.items():
        case = key.removeprefix("noise ")
        ratio = row[key] if ref == "mpc" else row[key] * MPC_VALIDATION / aware[case]
        out[key] = (ratio, limit)
    return out


def _read_aware(path):
    """The aware NMPC's objectives from ``aware``'s file, or None without one."""
    if not path:
        return None
    with open(path) as f:
        saved = json.load(f)
    if saved.get("mpc") != MPC_VALIDATION or set(saved["aware"]) != set(COMPARE_CASES) - {
        "nominal"
    }:
        raise SystemExit(f"{path} is not this script's aware file; rerun `aware`.")
    return saved["aware"]


def _compare_one(args, col, sequence, label, policy, aware) -> None:
    ts = jnp.asarray(np.append(np.arange(0.0, float(sequence.t_end), 0.5), sequence.t_end))
    etas = noise_realisations(dj.NoiseModel(col), dj.VALIDATION_SEED, args.n_noise)
    z0 = jnp.broadcast_to(col.initial_state(), (args.n_noise, col.n_states))
    row = {}
    for name, mismatch in COMPARE_CASES.items():
        sol = dj.simulate(col, policy, col.initial_state(), sequence, ts, mismatch=mismatch)
        row[name] = float(sol.cumulative_objective) / MPC_VALIDATION
    for name, gain in (("nominal", None), ("g=[1.1,0.9]", jnp.asarray(GAIN))):
        sol = dj.simulate_batch(col, policy, z0, sequence, ts, noise=etas, gain_error=gain)
        row[f"noise {name}"] = float(np.mean(sol.cumulative_objective)) / MPC_VALIDATION
    print(label, json.dumps({k: round(v, 3) for k, v in row.items()}), flush=True)
    if aware is not None:
        goals = goal_ratios(row, aware)
        met = sum(r <= lim for r, lim in goals.values())
        cells = {k: f"{r:.3f}{' ok' if r <= lim else ''}" for k, (r, lim) in goals.items()}
        print(f"  goals met {met}/{len(goals)}:", json.dumps(cells), flush=True)


def _compare(args, col, sequence) -> None:
    aware = _read_aware(args.aware)
    for path in args.policies:
        _compare_one(args, col, sequence, path, dj.load_policy(path, col)[0], aware)


def _split(args, col, sequence) -> None:
    """The objective of each policy in each gain case of COMPARE_CASES split into its
    composition and input terms (sums over the 0.5-min grid from t = 15 min), and the mean
    applied input's deviation from the nominal input."""
    ts = jnp.asarray(np.append(np.arange(0.0, float(sequence.t_end), 0.5), sequence.t_end))
    u_nominal = jnp.asarray(col.u_nominal)[:, None]
    for path in args.policies:
        policy = dj.load_policy(path, col)[0]
        for name, mismatch in COMPARE_CASES.items():
            if mismatch is not None and mismatch.params:
                continue
            sol = dj.simulate(col, policy, col.initial_state(), sequence, ts, mismatch=mismatch)
            later = np.asarray(sol.ts) >= 15.0
            z, u = jnp.asarray(sol.zs)[later].T, jnp.asarray(sol.us)[later].T  # applied inputs
            # The column's stage cost, once with the applied inputs and once with u⁰ (its input
            # term zero): the composition term and the rest.
            total = 0.5 * float(jnp.sum(col.stage_cost_batch(z, u)))
            u0 = jnp.broadcast_to(u_nominal, u.shape)
            composition = 0.5 * float(jnp.sum(col.stage_cost_batch(z, u0)))
            du = np.asarray(u - u_nominal).T
            x1, xn = np.asarray(z[0]), np.asarray(z[col.n_stages - 1])
            row = {
                "J": float(sol.cumulative_objective),
                "composition": composition,
                "input": total - composition,
                "mean_du": np.round(du.mean(axis=0), 3).tolist(),
                "mean_x1": round(float(x1.mean()), 4),
                "mean_xn": round(float(xn.mean()), 4),
            }
            print(path, name, json.dumps(row), flush=True)


#: The gain cases of ``equilibrium`` (COMPARE_CASES' keys).
EQUILIBRIUM_CASES = ("nominal", "g=[1.1,1.1]", "g=[1.1,1.0]", "g=[0.9,0.9]", "g=[1.1,0.9]")


def equilibrium(col, policy, mismatch, t_end: float = 800.0):
    """The closed loop's state at ``t_end`` from the equimolar start at the nominal
    disturbances, no noise: (c, the applied u, x_1, x_n), and whether it has settled (c moved
    by < 1e-6 over the last 100 min)."""
    ts = jnp.asarray([0.0, t_end - 100.0, t_end])
    sol = dj.simulate(
        col, policy, col.initial_state(), jnp.asarray(col.d_nominal), ts, mismatch=mismatch
    )
    cs, z, u = np.asarray(sol.cs), np.asarray(sol.zs)[-1], np.asarray(sol.us)[-1]
    settled = bool(np.abs(cs[-1] - cs[-2]).max() < 1e-6)
    return cs[-1], u, float(z[0]), float(z[col.n_stages - 1]), settled


def _print_equilibria(col, label: str, policy) -> None:
    """One line per EQUILIBRIUM_CASES case: :func:`equilibrium`, and which c are clamped."""
    for name in EQUILIBRIUM_CASES:
        c, u, x1, xn, settled = equilibrium(col, policy, COMPARE_CASES[name])
        row = {
            "c": np.round(c, 3).tolist(),
            "clamped": (np.abs(c) > policy.c_max).tolist(),
            "u_applied": np.round(u, 4).tolist(),
            "x1": round(x1, 5),
            "xn": round(xn, 5),
            "settled": settled,
        }
        print(label, name, json.dumps(row), flush=True)


def _equilibrium(args, col) -> None:
    for path in args.policies:
        _print_equilibria(col, path, dj.load_policy(path, col)[0])


def recentred(col, policy):
    """``policy`` with its integrators shifted by their nominal equilibrium c_nom: the returned
    policy at (y, c) outputs what ``policy`` does at (y, c + c_nom), and its clamp box is
    centred at c_nom. (Its integrators still start at 0, now c_nom of the old ones.)"""
    import equinox as eqx

    c_nom = jnp.asarray(equilibrium(col, policy, None)[0])
    k = len(policy.selection)
    b0 = policy.b0 + policy.W0[:, k:] @ c_nom
    b1 = policy.b1 + policy.K @ c_nom
    return eqx.tree_at(lambda p: (p.b0, p.b1), policy, (b0, b1)), c_nom


#: ScaledOffsetFreePolicy's integral scale s: u = u_static ∘ exp(s K c); with K = 4 / c_max at
#: the start, the box |c| ≤ c_max reaches factors e^(±0.16).
INTEGRAL_SCALE = 0.04


class ScaledOffsetFreePolicy(OffsetFreePolicy):
    """κ_of whose integrators scale the static part of the output: u = clip(u_s ∘ exp(s K c))
    with u_s = low + (high − low) σ(W1 h + b1) and s = :data:`INTEGRAL_SCALE`, clipped to the
    output box (the actuators'). The integrators, their clamp and h are κ_of's. Under an input
    gain error γ the correction that holds the steady state is u_s / γ at every disturbance,
    one value of c, where κ_of's shift of the pre-activation needs another value after each
    change. An experiment of this script (docs/offset_free.md)."""

    def output(self, y, c):
        import equinox as eqx

        # κ_of's output without its shift K c: u_s = low + (high − low) σ(W1 h + b1).
        static = OffsetFreePolicy.output(eqx.tree_at(lambda p: p.K, self, 0.0 * self.K), y, c)
        bound = lambda v: jnp.reshape(np.asarray(v), (-1,) + (1,) * (jnp.ndim(y) - 1))
        scaled = static * jnp.exp(INTEGRAL_SCALE * (self.K @ jnp.asarray(c)))
        return jnp.clip(scaled, bound(self.u_low), bound(self.u_high))


def scaled_from(col, policy: OffsetFreePolicy) -> ScaledOffsetFreePolicy:
    """``policy``'s parameters in a :class:`ScaledOffsetFreePolicy` (the same output at c = 0)."""
    import equinox as eqx
    import jax

    new = ScaledOffsetFreePolicy(
        col,
        jax.random.PRNGKey(0),
        policy.selection.names,
        policy.width,
        c_max=policy.c_max,
        anti_windup=policy.anti_windup,
    )
    names = ("H", "W0", "b0", "W1", "b1", "K", "G", "g0", "P")
    get = lambda p: tuple(getattr(p, n) for n in names)
    new = eqx.tree_at(get, new, get(policy))
    if new.reference != policy.reference or new.selection != policy.selection:
        raise ValueError("the policy's reference or selection is not the default one")
    return new


#: The committed κ_of chain that ``scaled`` and ``single`` rerun: (iterations, horizon) per stage,
#: minibatch 4, RMSProp 1e-3, stage k at seed S + k.
CHAIN = ((2000, 20.0), (1600, 40.0))


def _train_and_score(args, col, policy, label: str) -> None:
    """Train ``policy`` through :data:`CHAIN` over ``--gain-range``/``--param``, save each
    stage's parameters in ``--out`` (``stageK.eqx``), then print the ``compare --aware`` lines
    and the ``equilibrium`` rows of the result."""
    import equinox as eqx

    aware = _read_aware(args.aware)
    region = dj.load_region(REGION, col)
    mismatch = mismatch_distribution(args, col)
    for stage, (iterations, horizon) in enumerate(CHAIN):
        config = dj.preset(
            "sel",
            schedule=((iterations, 4),),
            horizon=horizon,
            learning_rate=1e-3,
            final_learning_rate=None,
            mismatch=mismatch,
        )
        tic = time.perf_counter()
        result = dj.train(
            col,
            config,
            region.initial_states,
            noise_set=region.noise,
            seed=args.seed + stage,
            policy=policy,
            progress=False,
        )
        policy = result.policy
        loss = np.asarray(result.history["loss"])
        print(
            f"stage {stage}: loss first/last 10 {loss[:10].mean():.3e} {loss[-10:].mean():.3e}, "
            f"skipped {result.n_skipped} ({time.perf_counter() - tic:.0f} s)",
            flush=True,
        )
        eqx.tree_serialise_leaves(os.path.join(args.out, f"stage{stage}.eqx"), policy)
    sequence = dj.generate_sequence(dj.VALIDATION_SEED, col)
    _compare_one(args, col, sequence, f"{args.out} ({label})", policy, aware)
    _print_equilibria(col, f"{args.out} ({label})", policy)


def _scaled(args, col) -> None:
    policy = scaled_from(col, initial_kappa_of(col, 4.0, "pair", True))
    _train_and_score(args, col, policy, "scaled")


class SingleIntegratorPolicy(OffsetFreePolicy):
    """κ_of with one integrator: G (1, k), g₀ (1,), K (n_u, 1), P (1, 1) and the network's
    c-input one column. Its integrator acts along ``SINGLE_DIRECTION`` (L_T up, V_B down: the
    distillate–bottoms split), the one direction of the inputs the temperatures resolve; the
    inputs' common direction, which they barely see (docs/offset_free.md, "What the held bias
    costs"), is left to the static network. An experiment of this script."""

    @property
    def n_controller_states(self) -> int:
        return self.G.shape[0]


#: The single integrator's direction in the output pre-activations: L_T up and V_B down.
SINGLE_DIRECTION = (1.0, -1.0)


def single_from(col, policy: OffsetFreePolicy, gain: float) -> SingleIntegratorPolicy:
    """``policy``'s network (its integrators dropped) with one integrator: K = K₀₀ ·
    :data:`SINGLE_DIRECTION`, and the controlled variable the temperatures weighted by their
    steady-state gain along that direction, scaled to the loop gain of ``gain`` · T̄21, integrated
    towards their reference values; at c = 0 the output is ``policy``'s at c = 0."""
    import equinox as eqx
    import jax

    from benchmarks.offset_free_bound import steady_gain

    names = policy.selection.names
    z = col.steady_state()
    dz = steady_gain(col, z, np.asarray(col.u_nominal), np.asarray(col.d_nominal))
    dy = np.asarray(jax.jacobian(col.measurements, 0)(z, jnp.asarray(col.d_nominal))) @ dz
    along = -(dy @ np.asarray(SINGLE_DIRECTION))[np.asarray(policy.selection.indices)]
    along = np.where([n.startswith("T") and n != "TF" for n in names], along, 0.0)
    t21 = along[names.index("T21")]
    G = (gain * t21 / float(along @ along)) * along
    new = SingleIntegratorPolicy(
        col,
        jax.random.PRNGKey(0),
        names,
        policy.width,
        c_max=policy.c_max,
        anti_windup=policy.anti_windup,
    )
    k = len(policy.selection)
    fields = lambda p: (p.H, p.W0, p.b0, p.W1, p.b1, p.K, p.G, p.g0, p.P)
    values = (
        policy.H,
        policy.W0[:, : k + 1].at[:, k:].set(0.0),
        policy.b0,
        policy.W1,
        policy.b1,
        policy.K[0, 0] * jnp.asarray(SINGLE_DIRECTION)[:, None],
        jnp.asarray(G)[None, :],
        jnp.zeros(1),
        jnp.zeros((1, 1)),
    )
    return eqx.tree_at(fields, new, values)


def _single(args, col) -> None:
    policy = single_from(col, initial_kappa_of(col, 4.0, "pair", True), args.gain)
    _train_and_score(args, col, policy, "single")


def parameter_ranges(col, specs: list[str]) -> dict[str, tuple[float, float]]:
    """``["alpha=0.95:1.05", ...]`` (factors of the column's value) → ``{"alpha": (lo, hi)}``
    for :class:`distil_jax.MismatchDistribution` (a stage vector must be uniform: one value
    is drawn for every stage)."""
    out = {}
    for spec in specs:
        name, sep, rng = spec.partition("=")
        lo, sep2, hi = rng.partition(":")
        if not (sep and sep2) or not hasattr(col, name):
            raise SystemExit(f"--param needs NAME=LO:HI with a Column parameter; got {spec!r}.")
        value = np.asarray(getattr(col, name), float)
        if value.ndim and np.ptp(value) > 0:
            raise SystemExit(f"--param {name}: the column's value is not uniform over stages.")
        nominal = float(value.reshape(-1)[0])
        out[name] = (float(lo) * nominal, float(hi) * nominal)
    return out


def mismatch_distribution(args, col) -> dj.MismatchDistribution:
    """Each member's gains from ``--gain-range``, and the ``--param`` ranges."""
    return dj.MismatchDistribution(
        gain_low=(args.gain_range[0],) * 2,
        gain_high=(args.gain_range[1],) * 2,
        params=parameter_ranges(col, args.param),
    )


def _train(args, col) -> None:
    region = dj.load_region(REGION, col)
    mismatch = mismatch_distribution(args, col)
    config = dj.preset(
        "sel",
        schedule=((args.iterations, args.batch),),
        horizon=args.horizon,
        learning_rate=args.learning_rate,
        final_learning_rate=args.final_learning_rate,
        mismatch=mismatch,
        objective=args.objective,
    )
    if args.start:
        init = dj.load_policy(args.start, col)[0]
    else:
        box = {"c_max": args.c_max, "integral_range": args.integral_range}
        init = initial_kappa_of(
            col, args.gain, args.init, not args.no_coupling, args.extra_names, **box
        )
    result = dj.train(
        col,
        config,
        region.initial_states,
        noise_set=region.noise,
        seed=args.seed,
        policy=init,
        checkpoint_path=os.path.join(args.out, "checkpoint.eqx"),
        checkpoint_every=25,
        resume=args.resume,
    )
    loss = np.asarray(result.history["loss"])
    print("loss first/last 10:", loss[:10].mean(), loss[-10:].mean(), "skipped", result.n_skipped)
    save_training_result(os.path.join(args.out, "offset_free"), result, plant=col, force=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "what",
        choices=[
            "evaluate",
            "train",
            "compare",
            "aware",
            "split",
            "equilibrium",
            "recentre",
            "scaled",
            "single",
        ],
    )
    p.add_argument("policies", nargs="*", help="compare: saved policies")
    p.add_argument("--policy", help="evaluate this saved policy (else the untrained κ_of)")
    p.add_argument("--gains", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    p.add_argument("--gain", type=float, default=10.0, help="the initial integral gain")
    p.add_argument("--init", choices=["local", "pair"], default="local")
    p.add_argument("--no-coupling", action="store_true")
    p.add_argument("--c-max", type=float, default=1.0, help="the integrators' clamp box")
    p.add_argument("--integral-range", type=float, default=4.0, help="K starts as this / c_max")
    p.add_argument("--start", help="train on from this saved κ_of")
    p.add_argument("--n-noise", type=int, default=20)
    p.add_argument("--out", default="/tmp/kappa_of")
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument(
        "--final-learning-rate", type=float, default=None, help="decay to it geometrically"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=LO:HI",
        help="train: also draw this Column parameter from [LO, HI] × its value (repeatable)",
    )
    p.add_argument(
        "--gain-range",
        type=lambda t: tuple(float(v) for v in t.split(":")),
        default=(0.9, 1.1),
        metavar="LO:HI",
        help="train: each input's gain drawn from [LO, HI] (default 0.9:1.1)",
    )
    p.add_argument("--resume", action="store_true")
    p.add_argument(
        "--objective",
        choices=["mean", "log_mean"],
        default="mean",
        help="train: the minibatch's loss, mean J or mean log J (TrainingConfig.objective)",
    )
    p.add_argument(
        "--extra-names",
        type=lambda t: [n for n in t.split(",") if n],
        default=[],
        metavar="M1,M25",
        help="train: measurements κ_of reads besides T1…T25, F, TF, qF (from scratch only)",
    )
    p.add_argument("--aware", help="compare: the file `aware` wrote (adds the goal ratios)")
    p.add_argument("--workers", type=int, default=2, help="aware: processes")
    p.add_argument("--force", action="store_true", help="aware: overwrite --out")
    args = p.parse_args(argv)
    col = dj.Column()
    if args.what == "aware":
        if args.out == p.get_default("out"):
            p.error("aware needs --out FILE.json")
        _aware(args)
    elif args.what == "train":
        os.makedirs(args.out, exist_ok=True)
        _train(args, col)
    elif args.what in ("scaled", "single"):
        if args.out == p.get_default("out") or not args.aware:
            p.error(f"{args.what} needs --out DIR and --aware FILE.json")
        if os.path.exists(os.path.join(args.out, "stage0.eqx")):
            p.error(f"{args.out} holds an earlier run (stage0.eqx); choose another --out")
        _read_aware(args.aware)  # a bad file fails here, before any training
        os.makedirs(args.out, exist_ok=True)
        (_scaled if args.what == "scaled" else _single)(args, col)
    elif args.what in ("equilibrium", "recentre"):
        if not args.policies or (args.what == "recentre" and len(args.policies) != 1):
            p.error(f"{args.what} needs saved policies (recentre: one, and --out PATH)")
        for path in args.policies:
            if not isinstance(dj.load_policy(path, col)[0], dj.OffsetFreePolicy):
                p.error(f"{args.what} reads κ_of policies (dj.OffsetFreePolicy); {path} is not one")
        if args.what == "equilibrium":
            _equilibrium(args, col)
        else:
            if args.out == p.get_default("out"):
                p.error("recentre needs --out PATH")
            taken = [f for f in (args.out + ".eqx", args.out + ".json") if os.path.exists(f)]
            if taken:
                p.error(f"refusing to overwrite {', '.join(taken)}; choose another --out")
            policy, c_nom = recentred(col, dj.load_policy(args.policies[0], col)[0])
            dj.save_policy(
                args.out,
                policy,
                plant=col,
                extra={"recentred_from": args.policies[0], "c_nom": c_nom.tolist()},
            )
            print(f"{args.out}: c_nom " + ", ".join(f"{v:.4f}" for v in np.asarray(c_nom)))
    elif args.what == "split":
        if not args.policies:
            p.error("split needs one or more saved policies")
        _split(args, col, dj.generate_sequence(dj.VALIDATION_SEED, col))
    elif args.what == "compare":
        if not args.policies:
            p.error("compare needs one or more saved policies")
        _compare(args, col, dj.generate_sequence(dj.VALIDATION_SEED, col))
    else:
        _evaluate(args, col, dj.generate_sequence(dj.VALIDATION_SEED, col))


if __name__ == "__main__":
    main()
