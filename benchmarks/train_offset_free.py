"""Train κ_of (dj.OffsetFreePolicy) over sampled gain errors and noise; score it on the
validation sequence (never the test sequence) against κ_sel.

    python -m benchmarks.train_offset_free evaluate                 # the untrained κ_of, by gain
    python -m benchmarks.train_offset_free train --out DIR [--iterations N --batch B ...]
    python -m benchmarks.train_offset_free evaluate --policy DIR/offset_free

κ_of starts from the study's trained κ_sel network (results/paper/policies/sel) with two
integrators on T̄21 (→ L_T) and T̄5 (→ V_B), their controlled variables read from all the
temperatures. Every score is the cumulative objective (from t = 15 min) on
``dj.generate_sequence(dj.VALIDATION_SEED, col)`` (the study's settings) from the equimolar
state: without noise and the mean over ``--n-noise`` held noise realisations, at the nominal
plant and under the input-gain error [1.1, 0.9]. docs/offset_free.md reports the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import distil_jax as dj
from distil_jax.offset_free import offset_free_from_static
from distil_jax.policy_io import save_training_result
from distil_jax.studies import noise_realisations

SEL = "results/paper/policies/sel"
REGION = "results/paper/region/region.npz"
NAMES = [f"T{i}" for i in range(1, 26)] + ["F", "TF", "qF"]
GAIN = (1.1, 0.9)


def initial_kappa_of(col, gain: float, init: str = "local", coupling: bool = True):
    """κ_sel's network with two integrators. ``init="pair"``: L_T integrates gain·(T̄21 − r),
    V_B −gain·(T̄5 − r). ``init="regression"``: g = gain·[0.99 − x̂_25, x̂_1 − 0.01] with x̂
    the noise-regularised least-squares estimate from the temperatures over the operating
    region's states (ridge weight N σ² per temperature: the held noise's variance)."""
    sel, _ = dj.load_policy(SEL, col)
    if init == "pair":
        of = offset_free_from_static(sel, col, NAMES, controlled=[("T21", gain), ("T5", -gain)])
    else:
        of = offset_free_from_static(sel, col, NAMES)
        G, g0 = local_controlled_variables(col, of, gain)
        of = eqx.tree_at(lambda p: (p.G, p.g0), of, (jnp.asarray(G), jnp.asarray(g0)))
    if coupling:
        of = eqx.tree_at(lambda p: p.P, of, jnp.asarray(saturation_coupling(col, of)))
    return of


def saturation_coupling(col, of):
    """P so that, with input i saturated and its integrator clamped, integrator j's condition
    g_j = P_ji g_i is (locally) the constrained optimum of (x_1 − 0.01)² + (x_25 − 0.99)²:
    the error e = x − x_spec orthogonal to x's response to input j."""
    idx = np.asarray(of.selection.indices)
    Gy, Gx, *_ = _sensitivities(col, idx)
    T = np.asarray(of.G) @ Gy @ np.linalg.inv(Gx)  # g ≈ T e near nominal
    P = np.zeros((2, 2))
    for j, i in ((0, 1), (1, 0)):
        # T[j] − P_ji T[i] = λ Gx[:, j]ᵀ, solved for (P_ji, λ).
        P[j, i] = np.linalg.solve(np.stack([T[i], Gx[:, j]], axis=1), T[j])[0]
    print("saturation coupling P", P.tolist())
    return P


def _sensitivities(col, idx):
    """Steady-state gains (central differences at nominal): measurements ``idx`` and
    x = [x_25, x_1] with respect to u (n_u) and d (n_d)."""
    u0, d0 = np.asarray(col.u_nominal), np.asarray(col.d_nominal)

    def ss(u, d):
        z = col.steady_state(jnp.asarray(u), jnp.asarray(d))
        y = np.asarray(col.measurements(z, jnp.asarray(d)))[idx]
        return y, np.asarray([z[24], z[0]])

    def gains(base, which, h):
        cols_y, cols_x = [], []
        for j in range(base.size):
            e = np.zeros(base.size)
            e[j] = h
            # q_F's nominal 1 is its physical bound: a backward difference there.
            one_sided = which == "d" and d0[j] + h > 1.0
            up = ss(u0 + e, d0) if which == "u" else ss(u0, d0 + (0 if one_sided else e))
            dn = ss(u0 - e, d0) if which == "u" else ss(u0, d0 - e)
            step = h if one_sided else 2 * h
            cols_y.append((up[0] - dn[0]) / step)
            cols_x.append((up[1] - dn[1]) / step)
        return np.stack(cols_y, 1), np.stack(cols_x, 1)

    Gy, Gx = gains(u0, "u", 1e-3)
    Gyd, Gxd = gains(d0, "d", 1e-3)
    return Gy, Gx, Gyd, Gxd, ss(u0, d0)


def local_controlled_variables(col, of, gain: float):
    """G, g₀ of the exact local method (self-optimising control) at the nominal point: the
    combination H of the selected measurements minimising the steady-state error of
    [x_25, x_1] caused by disturbances over their ranges and the noise's σ, scaled so that
    H Δζ estimates Δ[x_25, x_1]; then g = gain·[−(x̂_25 − 0.99), x̂_1 − 0.01]."""
    idx = np.asarray(of.selection.indices)
    Gy, Gx, Gyd, Gxd, (y_nom, x_nom) = _sensitivities(col, idx)
    F = Gyd - Gy @ np.linalg.solve(Gx, Gxd)  # optimal measurement change per unit d
    Wd = np.diag(0.5 * (np.asarray(col.d_max) - np.asarray(col.d_min)))
    std, _ = col.noise_std_bound()
    Y = np.concatenate([F @ Wd, np.diag(np.asarray(std)[idx])], axis=1)
    H0 = np.linalg.solve(Y @ Y.T, Gy).T  # (n_u, k)
    H = Gx @ np.linalg.solve(H0 @ Gy, H0)  # H Gy = Gx: H Δζ estimates Δx
    D = gain * np.diag([-1.0, 1.0])
    x_spec = np.array([0.99, 0.01])
    r = np.asarray(of.reference)
    # g = D (H (ζ − y_nom) + x_nom − x_spec), written as G (ζ − r) + g₀.
    G = D @ H
    noise_x = np.sqrt(((H * np.asarray(std)[idx]) ** 2).sum(axis=1))
    print("local CVs: x error std from noise", noise_x, "from d", np.abs(H @ F @ Wd).sum(axis=1))
    g0 = D @ (H @ (r - y_nom) + x_nom - x_spec)
    return G, g0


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


def _train(args, col) -> None:
    region = dj.load_region(REGION, col)
    mismatch = dj.MismatchDistribution(gain_low=(0.9, 0.9), gain_high=(1.1, 1.1))
    config = dj.preset(
        "sel",
        schedule=((args.iterations, args.batch),),
        horizon=args.horizon,
        learning_rate=args.learning_rate,
        mismatch=mismatch,
    )
    if args.start:
        init = dj.load_policy(args.start, col)[0]
    else:
        init = initial_kappa_of(col, args.gain, args.init, not args.no_coupling)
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
    p.add_argument("what", choices=["evaluate", "train"])
    p.add_argument("--policy", help="evaluate this saved policy (else the untrained κ_of)")
    p.add_argument("--gains", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    p.add_argument("--gain", type=float, default=10.0, help="the initial integral gain")
    p.add_argument("--init", choices=["local", "pair"], default="local")
    p.add_argument("--no-coupling", action="store_true")
    p.add_argument("--start", help="train on from this saved κ_of")
    p.add_argument("--n-noise", type=int, default=20)
    p.add_argument("--out", default="/tmp/kappa_of")
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true")
    args = p.parse_args(argv)
    col = dj.Column()
    if args.what == "train":
        os.makedirs(args.out, exist_ok=True)
        _train(args, col)
    else:
        _evaluate(args, col, dj.generate_sequence(dj.VALIDATION_SEED, col))


if __name__ == "__main__":
    main()
