"""A lower bound on what the held measurement noise costs any offset-free controller.

    python -m benchmarks.offset_free_bound [--sequence validation|test]

A controller that is offset-free under every input-gain error of a 2-parameter family (κ_of,
κ_mpc^EKF-OF, any integral controller) pins, at each closed-loop steady state, two functions
φ(y) = 0 of the measurements it reads (its integrators' rates, or an estimator's innovations): the
steady state must reach the same y* at every gain error while its inputs differ, so the
controller's equilibrium cannot depend on its own state. With the held bias η of SPEC §3 it pins
φ(y + η) = 0 instead. Linearised at the steady state at the specifications (x_1 = 0.01,
x_25 = 0.99) for the disturbance d, y = G_y u + G_d d, the applied inputs move by
Δu = −(Φ G_y)⁻¹ Φ η (Φ = ∂φ/∂y), a linear unbiased estimate of u from y. By the Gauss–Markov
theorem its covariance is at least (G_yᵀ Σ⁻¹ G_y)⁻¹ (Σ the noise's covariance), whatever Φ, so
the steady-state objective rises by at least

    E[Δl] = tr(G_x C G_xᵀ) + w tr(C),   C = (G_yᵀ Σ⁻¹ G_y)⁻¹,

with G_x the rows x_1 and x_25 of the steady-state gain and w = 0.001 the input weight. The
script sums E[Δl] over the sequence's dwell times (from t = 15 min), a bound on the increase of
the mean-over-noise cumulative objective that leaves out the transients, and divides it by
κ_mpc's nominal objective on that sequence (the reference of the issue's goal "nominal plant,
mean over noise ≤ 1.3 × κ_mpc's nominal"). Knowing d exactly is granted (it only lowers the
bound). Two measurement sets: κ_of's 28 (T̄1…T̄25, F, T̄_F, q_F) and the 30 candidates, the
holdups M_1 and M_25 included. The noise's variance is the truncated normal's (scipy).

**Both goals.** A controller need not be offset-free; any one, linearised at the steady state,
maps the measurements to its commanded inputs as Δu = F Δy (F infinite for an integrator). The
applied inputs' error e = γ ∘ u − u* then obeys e = S (δ + F η) with S = (I − F G_y)⁻¹ and
δ = (γ − 1) ∘ u* the error the gain γ makes: A = S F satisfies A G_y = S − I, so the noise
costs at least N = tr(W (S − I) C (S − I)ᵀ), and the gain error without noise R = δᵀ Sᵀ W S δ,
with W = G_xᵀ G_x + w I the steady-state objective's Hessian in e. Both are convex in S;
minimising N + μ Σ R over the gain errors of :data:`GAINS` gives S = C (C + μ Σ δδᵀ)⁻¹ in every
segment, and over μ this traces the least N for each summed R over the sequence. The issue's
goals ask for noise at the nominal plant ≤ 1.3 × κ_mpc's nominal and every gain error of the
grid ≤ 1.3 × the mismatch-aware NMPC's objective. At the two gains of :data:`GAINS` the
specifications are reachable, and the objective penalises the applied inputs, so there the
aware NMPC solves the nominal problem in a wider input box: 0.009314 and 0.009316 on the
validation sequence against κ_mpc's 0.009316 (``train_offset_free aware``). With noise-free
parts at those references, N must stay ≤ 0.3 × κ_mpc and each R ≤ 0.3 × κ_mpc, so ΣR ≤ 0.6 ×
κ_mpc. The script prints the front and the smallest max(N / 0.3, ΣR / 0.6) (in κ_mpc's units).
Above 1, no controller meets both goals, to this linear steady-state order.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import truncnorm

import distil_jax as dj
from benchmarks.gain_grid import MPC_VALIDATION

T_START = 15.0
#: Two gain errors of the grid where the specifications are reachable (the aware NMPC's
#: objective there is κ_mpc's nominal), in two directions of the inputs (module doc).
GAINS = ((1.1, 1.1), (1.1, 1.0))


def noise_variance(col) -> np.ndarray:
    """Per-measurement variance of SPEC §3's truncated normal noise."""
    std, bound = col.noise_std_bound()
    a = bound / std
    return std**2 * truncnorm(-a, a).var()


def spec_steady_state(col, d, z_guess, u_guess):
    """The steady state with x_1, x_n at their specifications under disturbance d: (z, u) by
    Newton's method on u, the steady-state gain from the implicit function theorem."""
    n = col.n_stages
    target = np.array([col.x_bottom_ref, col.x_top_ref])
    u, z = np.asarray(u_guess, float), z_guess
    for _ in range(60):
        z = col.steady_state(jnp.asarray(u), jnp.asarray(d), z_guess=z, t_settle=1000.0)
        gain = steady_gain(col, z, u, d)
        err = np.asarray(z)[[0, n - 1]] - target
        if np.max(np.abs(err)) < 1e-10:
            return z, u, gain
        step = np.linalg.solve(gain[[0, n - 1]], err)
        # The high-purity column is strongly nonlinear: damp the first steps.
        u = u - step * min(1.0, 0.05 / np.max(np.abs(step)))
    raise RuntimeError(f"no steady state at the specifications for d = {d}")


def steady_gain(col, z, u, d) -> np.ndarray:
    """dz/du at a steady state: −(∂f/∂z)⁻¹ ∂f/∂u."""
    A, B = jax.jacobian(col.rhs, (0, 1))(z, jnp.asarray(u), jnp.asarray(d))
    return -np.linalg.solve(np.asarray(A), np.asarray(B))


def gls_covariance(Gy, var) -> np.ndarray:
    """C = (G_yᵀ Σ⁻¹ G_y)⁻¹, Σ = diag(var): the least covariance of a linear unbiased estimate
    of the inputs from the measurements."""
    return np.linalg.inv(Gy.T @ (Gy / var[:, None]))


def steady_noise_cost(Gy, Gx, var, weight, phi=None) -> float:
    """The steady-state objective's rise E[Δl] (per minute) when the held noise η (variances
    ``var``) enters a controller that pins Φ (y + η) = Φ y* (``phi``, 2 × m); ``phi=None``: its
    lower bound over every Φ (module doc), attained by Φ = G_yᵀ Σ⁻¹."""
    if phi is None:
        cov = gls_covariance(Gy, var)
    else:
        A = np.linalg.solve(phi @ Gy, phi)  # Δu = −A η
        cov = (A * var) @ A.T
    return float(np.trace(Gx @ cov @ Gx.T) + weight * np.trace(cov))


def trade_off(segments, weight: float, gains, mu: float) -> tuple[float, list[float]]:
    """One point of the steady-state trade-off (module doc, "Both goals"): the summed noise
    cost N, and the summed cost R_i of each gain error of ``gains`` without noise, for the
    controllers that minimise N + μ Σ_i R_i segment by segment. ``segments``: (length, G_y, G_x,
    var, u)."""
    N, R = 0.0, np.zeros(len(gains))
    for length, Gy, Gx, var, u in segments:
        C = gls_covariance(Gy, var)
        W = Gx.T @ Gx + weight * np.eye(Gx.shape[1])
        deltas = [(np.asarray(g) - 1.0) * u for g in gains]
        S = C @ np.linalg.inv(C + mu * sum(np.outer(e, e) for e in deltas))
        E = S - np.eye(S.shape[0])
        N += length * float(np.trace(W @ E @ C @ E.T))
        R += length * np.array([float(e @ S.T @ W @ S @ e) for e in deltas])
    return N, R.tolist()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", choices=("validation", "test"), default="validation")
    args = p.parse_args(argv)
    col = dj.Column()
    seed = dj.VALIDATION_SEED if args.sequence == "validation" else dj.TEST_SEED
    seq = dj.generate_sequence(seed, col)
    if args.sequence == "validation":
        mpc = MPC_VALIDATION
    else:
        with open("results/paper/results.json") as f:
            mpc = json.load(f)["controllers"]["mpc"]["no_noise"]
    sets = {"κ_of's 28 (T̄1…T̄25, F, T̄_F, q_F)": np.arange(28), "all 30": np.arange(30)}
    var, w = noise_variance(col), float(col.input_weight)
    times = np.asarray(seq.times, float)
    values = np.asarray(seq.values, float)
    z, u = col.steady_state(), np.asarray(col.u_nominal, float)
    segments = []  # (length, G_y of all 30 measurements, G_x, u) per dwell from T_START
    for k in range(len(values) - 1):
        t0, t1 = max(times[k], T_START), times[k + 1]
        if t1 <= t0:
            continue
        z, u, gain = spec_steady_state(col, values[k], z, u)
        Cy = np.asarray(jax.jacobian(col.measurements, 0)(z, jnp.asarray(values[k])))
        segments.append((t1 - t0, Cy @ gain, gain[[0, col.n_stages - 1]], u))
    lengths = np.array([seg[0] for seg in segments])
    print(
        f"{args.sequence} sequence (seed {seed}): {len(segments)} dwell segments from t = "
        f"{T_START:g} min; κ_mpc's nominal objective {mpc:.6f}"
    )
    for name, rows in sets.items():
        r = np.array([steady_noise_cost(Gy[rows], Gx, var[rows], w) for _, Gy, Gx, _ in segments])
        bound = float(np.dot(r, lengths))
        print(
            f"measurements {name}: E[Δl] per minute median {np.median(r):.3e} "
            f"(min {r.min():.3e}, max {r.max():.3e}); summed {bound:.5f} = "
            f"{bound / mpc:.3f} × κ_mpc's nominal objective"
        )
    print(
        "so an offset-free controller's mean over noise is at least its noise-free ratio plus "
        "that (1 + it, if its noise-free objective is κ_mpc's or more)"
    )
    print(
        f"\nBoth goals, κ_of's 28 measurements: noise cost N (nominal plant) against the costs "
        f"R of g = {GAINS[0]} and {GAINS[1]} without noise, each / κ_mpc's nominal objective"
    )
    print(
        "| μ | N | R at " + " | R at ".join(str(g) for g in GAINS) + " | max(N / 0.3, ΣR / 0.6) |"
    )
    print("|---|---|---|---|---|")
    of_segments = [(L, Gy[:28], Gx, var[:28], u) for L, Gy, Gx, u in segments]
    best = None
    for mu in np.logspace(-2, 8, 41):
        N, R = trade_off(of_segments, w, GAINS, mu)
        need = max(N / (0.3 * mpc), sum(R) / (0.6 * mpc))
        if best is None or need < best[0]:
            best = (need, mu, N / mpc, [r / mpc for r in R])
        if round(np.log10(mu) * 4) % 4 == 0:
            cells = " | ".join(f"{r / mpc:.3f}" for r in R)
            print(f"| {mu:.0e} | {N / mpc:.3f} | {cells} | {need:.2f} |")
    need, mu, N, R = best
    print(
        f"the smallest max(N / 0.3, ΣR / 0.6) over μ: {need:.2f} (μ = {mu:.2g}: N {N:.3f}, R "
        + ", ".join(f"{r:.3f}" for r in R)
        + "); above 1, no controller meets both goals (noise ≤ 0.3 and each gain error ≤ 0.3 × "
        "κ_mpc beyond noise-free parts at the references)"
    )


if __name__ == "__main__":
    main()
