"""Probe: the NMPC's NLP solved by Fatrop (CasADi's structure-exploiting OCP solver) against the
package's IPOPT NMPC, from the same states (a script, not a test).

    python benchmarks/fatrop_probe.py [--solves 80]

Fatrop needs each stage's dynamics as x_{k+1} = F(x_k, u_k) with an identity on x_{k+1}; implicit
Euler, z_{k+1} = z_k + h f(z_{k+1}, u_k, d), fits that only with the slope v_k as further
controls of stage k: x_{k+1} = x_k + h v_k, and v_k = f(x_k + h v_k, u_k, d) a stage equality
(with x_0 = the measured state at stage 0). The solution is the NMPC's NLP's. The states are
those of κ_mpc's closed loop over the first hour of the paper study's test sequence; from each,
the NMPC solves cold (``reset()``: no warm start) and Fatrop warm-started from its own shifted
previous solution, at IPOPT's mu_init and tol. Prints the median solve times, Fatrop's median
iterations and the largest difference of the first input.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import casadi as ca
import numpy as np


def fatrop_nlp(col, nmpc):
    """The NLP in Fatrop's stage-wise form, its bounds and its structure options."""
    from distil_jax.nmpc.model import casadi_rhs, casadi_stage_cost

    N, h, nz, nu = nmpc.n_intervals, nmpc.sample_time, col.n_states, col.n_inputs
    f, cost = casadi_rhs(col), casadi_stage_cost(col)
    p = ca.SX.sym("p", nz + col.n_disturbances)
    X = [ca.SX.sym(f"x{k}", nz) for k in range(N + 1)]
    w, g, J, lo, hi = [], [], 0, [], []
    free = np.full(nz, np.inf)
    for k in range(N):
        u, v = ca.SX.sym(f"u{k}", nu), ca.SX.sym(f"v{k}", nz)
        w += [X[k], u, v]
        lo += [nmpc.z_min if k else -free, nmpc.u_min, -free]
        hi += [nmpc.z_max if k else free, nmpc.u_max, free]
        z_next = X[k] + h * v
        g.append(X[k + 1] - z_next)  # the stage's dynamics
        if k == 0:
            g.append(X[0] - p[:nz])  # the measured state
        g.append(v - f(z_next, u, p[nz:]))  # implicit Euler's slope
        J += h * cost(z_next, u)
    w.append(X[N])
    lo.append(nmpc.z_min)
    hi.append(nmpc.z_max)
    structure = {
        "structure_detection": "manual",
        "N": N,
        "nx": [nz] * (N + 1),
        "nu": [nu + nz] * N + [0],
        "ng": [2 * nz] + [nz] * (N - 1) + [0],
    }
    nlp = {"x": ca.vertcat(*w), "p": p, "f": J, "g": ca.vertcat(*g)}
    return nlp, np.concatenate(lo), np.concatenate(hi), structure


def _pack(Z, U, h):
    """States z_0..z_N and inputs u_0..u_{N-1} → the stage-wise decision vector."""
    blocks = [np.concatenate([Z[k], U[k], (Z[k + 1] - Z[k]) / h]) for k in range(len(U))]
    return np.concatenate([*blocks, Z[-1]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solves", type=int, default=80)
    args = ap.parse_args()
    import distil_jax as dj
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.nmpc import NMPC

    col = dj.Column()
    nmpc = NMPC(col)
    nz, nu, N, h = col.n_states, col.n_inputs, nmpc.n_intervals, nmpc.sample_time
    nlp, lbw, ubw, structure = fatrop_nlp(col, nmpc)
    ipopt = nmpc.ipopt_options
    opts = {
        "expand": True,
        "print_time": False,
        "error_on_fail": False,
        **structure,
        "fatrop": {"mu_init": ipopt["mu_init"], "tol": ipopt["tol"], "print_level": 0},
    }
    here = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:  # CasADi's Fatrop interface writes a file here
        os.chdir(tmp)
        try:
            fatrop = ca.nlpsol("fatrop", "fatrop", nlp, opts)
        finally:
            os.chdir(here)
    seq = dj.read_disturbances("results/paper/sequences/test.csv")
    run = simulate_sampled(col, nmpc, seq, col.initial_state(), 60.0 + 0.5 * args.solves)
    Z, D = np.asarray(run.z), np.asarray(run.d)
    t_ipopt, t_fatrop, iters, du, failures, guess = [], [], [], [], 0, None
    for k in range(120, 120 + args.solves):
        nmpc.reset()
        tic = time.perf_counter()
        u_ipopt = nmpc(0.0, Z[k], None, D[k])
        t_ipopt.append(time.perf_counter() - tic)
        if guess is None:
            guess = _pack(nmpc.prediction.z, nmpc.prediction.u, h)
        tic = time.perf_counter()
        sol = fatrop(x0=guess, p=np.concatenate([Z[k], D[k]]), lbx=lbw, ubx=ubw, lbg=0, ubg=0)
        t_fatrop.append(time.perf_counter() - tic)
        stats = fatrop.stats()
        failures += not stats.get("success", False)
        iters.append(stats.get("iter_count", -1))
        x = np.asarray(sol["x"]).ravel()
        du.append(float(np.abs(x[nz : nz + nu] - u_ipopt).max()))
        blocks = x[:-nz].reshape(N, 2 * nz + nu)
        Zs, Us = np.vstack([blocks[:, :nz], x[-nz:]]), blocks[:, nz : nz + nu]
        guess = _pack(np.vstack([Zs[1:], Zs[-1:]]), np.vstack([Us[1:], Us[-1:]]), h)
    print(
        f"{args.solves} solves: IPOPT (cold) median {np.median(t_ipopt) * 1e3:.1f} ms; Fatrop "
        f"(warm) median {np.median(t_fatrop) * 1e3:.1f} ms, {np.median(iters):.0f} iterations, "
        f"{failures} failures; max |Δu_0| {max(du):.1e}"
    )


if __name__ == "__main__":
    main()
