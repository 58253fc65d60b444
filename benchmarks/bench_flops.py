"""Item 6 — flop count of one forward closed-loop trajectory vs the measured time.

Flops of one trajectory = solver steps × (vector-field evaluations per step × flops of one
evaluation + flops of the Runge–Kutta update). The vector field is the project's own
(:func:`distil_jax.closed_loop` policy-in-the-loop term: measurements, policy, balances, stage
cost); XLA's cost analysis of its compiled evaluation gives the flops (a transcendental counted
as one flop, added from XLA's ``transcendentals``). The update is counted from the solver's
Butcher tableau (stage combinations, solution, error estimate and the PID controller's scaled
RMS norm, about 7 flops per state). The steps (accepted + rejected) are the ones diffrax reports
for the same trajectories.

The machine's limit is measured in the same run: float64 matrix–matrix product throughput in JAX
(``jnp.dot`` of 1024 × 1024 matrices, 2n³ flops), on all cores — the best this CPU does with
float64. "Ratio" = measured time / (flops / peak). It is a bound no ODE solver reaches (its work
is tiny, sequential vector operations), reported to show how far the run is from it.

Where the time goes (second table): the minibatch's forward solve and its gradient (the training
loss, reverse mode) per solver step, against the same solve — the same solver, step-size
controller, adjoint, tolerances, batch layout and state shape — of a *linear* vector field
``dy/dt = θ·λ ⊙ y`` whose rates span the column's spectrum (slowest to fastest real part of the
Jacobian at the first initial state), so that it too is held to steps at the explicit solver's
stability limit. Its cost per step is the integrator's own work (stage combinations, error norm,
step-size control, checkpoint writes, and in reverse mode the recomputation and transposition of
all of them), which no change to the model or the policy can remove; the rest of the closed
loop's cost per step is its vector field and its derivatives.

Two floors on the forward flop ratio, each measured against the flop bound of one closed-loop step
of the minibatch: the integrator alone per step (above: what no vector field can go below with
this solver), and the closed loop's vector field in a *minimal* fixed-step loop
(:func:`minimal_loop`: the solver's stages in a ``lax.fori_loop``, no error control — what no
integrator can go below with this vector field as XLA compiles it).

The lean solve (third table): one training step's loss and gradient
(:func:`distil_jax.training.loss` through reverse mode, minibatches 4 and 8) with the default
adaptive solve against the opt-in fixed-step one (``SolverOptions(step="fixed", dt=FIXED_DT)``,
``diffrax.ConstantStepSize`` at a step below Bosh3's stability limit on the column), timed
alternately in the same run: the ratio per solver step and per call, and how far the fixed
step's loss and gradient are from the adaptive ones and (full run) from a Tsit5 reference at
rtol 1e-8, atol 1e-10.
"""

from __future__ import annotations

import math
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import Figure, Result, time_alternating, time_calls, training_setup

ITEM = 6
TITLE = "Flop count of one forward trajectory vs measured time"

#: The fixed step (min) of the lean-solve comparison: 320 steps over 20 min, below Bosh3's
#: stability limit on the column (2.51 / 33.7 ≈ 0.074 min; docs/simulation.md, "Fixed steps").
FIXED_DT = 0.0625


def matmul_peak(n: int = 1024, repeats: int = 5) -> float:
    """Measured float64 matmul throughput (flop/s) of ``jnp.dot`` on this machine."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float64)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float64)
    f = jax.jit(jnp.dot)
    jax.block_until_ready(f(a, b))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(f(a, b))
        times.append(time.perf_counter() - start)
    return 2.0 * n**3 / min(times)


def vector_field_flops(column, policy, noise, d) -> tuple[float, float]:
    """(flops, transcendentals) of one evaluation of the closed loop's vector field."""
    from distil_jax.closed_loop import _checks, vector_field

    term = vector_field.policy_term(column)
    dist = _checks.as_sequence(column, d)
    args = (policy, noise, dist, jnp.ones(2), -jnp.inf)
    y0 = jnp.concatenate([column.equimolar_state(), jnp.zeros(2)])
    compiled = jax.jit(lambda y: term.vf(0.0, y, args)).lower(y0).compile()
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax: one dict per computation
        cost = cost[0]
    return float(cost.get("flops", 0.0)), float(cost.get("transcendentals", 0.0))


def rk_update_flops(tableau, n: int) -> tuple[int, float]:
    """(vector-field evaluations per step, flops of one step's update) for an explicit RK pair."""
    stages = len(tableau.a_lower) + 1
    evals = stages - 1 if tableau.fsal else stages
    flops = 0.0
    for a in tableau.a_lower:  # stage i: y0 + dt · Σ_j a_ij k_j
        nnz = int(np.count_nonzero(np.asarray(a)))
        flops += (2 * nnz + 1) * n
    flops += (2 * int(np.count_nonzero(np.asarray(tableau.b_sol))) + 1) * n  # solution
    flops += 2 * int(np.count_nonzero(np.asarray(tableau.b_error))) * n  # error estimate
    flops += 7 * n  # PID: scale = atol + rtol·max(|y0|, |y1|), error / scale, RMS
    return evals, flops


def _spectrum_extremes(column, z) -> tuple[float, float]:
    """(slowest, fastest) decay rate, min and max |Re λ| over the nonzero eigenvalues of the
    column's Jacobian at state ``z`` and nominal inputs (1/min)."""
    jac = jax.jacfwd(lambda v: column.rhs(v, column.u_nominal, column.d_nominal))(jnp.asarray(z))
    rates = np.abs(np.linalg.eigvals(np.asarray(jac)).real)
    rates = rates[rates > 1e-12]
    return float(rates.min()), float(rates.max())


def minimal_loop(column, static, solver, z0s, noises, ds, horizon: float, n_steps: int):
    """The closed loop's joint vector field in a *minimal* fixed-step loop, as a probe.

    ``lax.fori_loop`` over ``n_steps`` equal steps of ``solver``'s own Butcher tableau (the
    stages its solution uses), without error estimate, step-size control, checkpoints or
    saving: what the vector field costs per step with next to no integrator around it. Returns
    ``f(params) -> mean J`` over the members. A measurement probe of this benchmark, not a solver
    of the project: it has no error control, so its J differs from the adaptive solve's by the
    fixed-step error (reported).
    """
    import equinox as eqx

    from distil_jax import closed_loop

    tab = solver.tableau
    b = np.asarray(tab.b_sol)
    stages = int(np.max(np.nonzero(b)[0])) + 1
    a = [np.asarray(row) for row in tab.a_lower]
    c = np.asarray(tab.c)
    term = closed_loop.vector_field.joint_policy_term(column, d_shared=False)
    B, n = z0s.shape[0], column.n_states
    y0 = jnp.concatenate([jnp.asarray(z0s).T, jnp.zeros((2, B))])
    dt = horizon / n_steps

    noises_t, ds_t, gains = jnp.asarray(noises).T, jnp.asarray(ds).T, jnp.ones((2, B))

    def run(p):
        args = (eqx.combine(p, static), noises_t, ds_t, gains, -jnp.inf)

        def step(i, y):
            t = i * dt
            ks = [term.vf(t, y, args)]
            for j in range(1, stages):
                yj = y + dt * sum(float(w) * k for w, k in zip(a[j - 1], ks, strict=False) if w)
                ks.append(term.vf(t + float(c[j - 1]) * dt, yj, args))
            return y + dt * sum(float(w) * k for w, k in zip(b[:stages], ks, strict=True) if w)

        return jnp.mean(jax.lax.fori_loop(0, n_steps, step, y0)[n])

    return run


def time_breakdown(setup, z0s, noises, ds, repeats: int) -> dict:
    """Forward and gradient of the minibatch's training loss over the set-up's horizon vs the
    integrator alone (module doc): wall times (alternating, medians), solver steps and times
    per step."""
    import diffrax
    import equinox as eqx

    from distil_jax import closed_loop

    col, opts, B = setup.column, setup.options, z0s.shape[0]
    horizon = float(setup.config.horizon)
    params, static = eqx.partition(setup.policy, eqx.is_inexact_array)
    z0s, noises, ds = (jnp.asarray(a) for a in (z0s, noises, ds))

    def loss(p):
        J, _ = closed_loop.batch_objective(
            col, eqx.combine(p, static), z0s, noises, ds, horizon, options=opts
        )
        return jnp.mean(J)

    slow, fast = _spectrum_extremes(col, z0s[0])
    n_aug = col.n_states + 2
    rates = -jnp.asarray(np.geomspace(slow, fast, n_aug))[:, None]
    y0 = jnp.concatenate([z0s.T, jnp.full((2, B), 0.5)])
    term = diffrax.ODETerm(lambda t, y, theta: theta * rates * y)
    max_steps = opts.max_steps or closed_loop.default_max_steps(horizon)

    def linear(theta):
        sol = closed_loop.options.solve(
            term,
            y0,
            theta,
            0.0,
            horizon,
            diffrax.SaveAt(t1=True),
            closed_loop.options.pid_controller(opts, joint=B > 1),
            opts,
            max_steps,
        )
        return jnp.mean(sol.ys[-1]), sol.stats["num_steps"]

    sol = setup.forward(z0s, noises, ds)
    n_closed = int(np.max(np.asarray(sol.num_steps)))
    minimal = minimal_loop(col, static, opts.solver, z0s, noises, ds, horizon, n_closed)
    fns = {
        "closed loop, forward": jax.jit(loss),
        "closed loop, gradient": jax.jit(jax.grad(loss)),
        "integrator only, forward": jax.jit(linear),
        "integrator only, gradient": jax.jit(jax.grad(lambda th: linear(th)[0])),
        "minimal loop, forward": jax.jit(minimal),
    }
    args = {k: (jnp.asarray(1.0) if k.startswith("integrator") else params) for k in fns}
    timings = time_alternating(
        {k: (lambda k=k: jax.block_until_ready(fns[k](args[k]))) for k in fns}, repeats
    )
    steps = {
        "closed loop": n_closed,
        "integrator only": int(fns["integrator only, forward"](jnp.asarray(1.0))[1]),
        "minimal loop": n_closed,
    }
    J_adaptive = float(fns["closed loop, forward"](params))
    J_minimal = float(fns["minimal loop, forward"](params))
    per_step = {k: t.median / steps[k.split(",")[0]] for k, t in timings.items()}
    share = {
        mode: per_step[f"integrator only, {mode}"] / per_step[f"closed loop, {mode}"]
        for mode in ("forward", "gradient")
    }
    return {
        "batch": B,
        "median_s": {k: t.median for k, t in timings.items()},
        "steps": steps,
        "per_step_s": per_step,
        "integrator_share": share,
        "minimal_loop_rel_diff_J": abs(J_minimal - J_adaptive) / abs(J_adaptive),
        "rates_per_min": (slow, fast),
    }


def lean_solve_comparison(setup, batches, repeats: int, reference: bool) -> dict:
    """The training step's loss and gradient, adaptive against fixed steps (module doc): per
    minibatch the wall times (alternating, medians), the steps, the per-step and per-call
    ratios (adaptive time / fixed time: > 1 means the fixed step is faster) and the relative
    differences of the loss and the gradient."""
    import diffrax
    import equinox as eqx

    from distil_jax import training
    from distil_jax.closed_loop import SolverOptions, default_max_steps

    horizon = float(setup.config.horizon)
    solvers = {
        "adaptive": SolverOptions(),
        "fixed": SolverOptions(step="fixed", dt=FIXED_DT),
    }
    if reference:
        solvers["reference"] = SolverOptions(
            solver=diffrax.Tsit5(), rtol=1e-8, atol=1e-10, max_steps=default_max_steps(horizon)
        )
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(training.loss, has_aux=True))
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])
    out = {}
    for batch in batches:
        samples = tuple(jnp.asarray(a) for a in setup.samples(jax.random.PRNGKey(11), batch))
        specs = {k: training.LossSpec(horizon, 0.0, 0.99, o) for k, o in solvers.items()}

        def call(k, samples=samples, specs=specs):
            return jax.block_until_ready(
                value_and_grad(setup.policy, setup.column, samples, specs[k])
            )

        values = {k: call(k) for k in solvers}
        timed = ("adaptive", "fixed")
        timings = time_alternating({k: (lambda k=k: call(k)) for k in timed}, repeats)
        steps = {
            "adaptive": int(np.max(np.asarray(setup.forward(*samples).num_steps))),
            "fixed": math.ceil(horizon / FIXED_DT),
        }
        per_step = {k: timings[k].median / steps[k] for k in timed}
        truth = values["reference" if reference else "adaptive"]
        rel = {}
        for k in ("adaptive", "fixed") if reference else ("fixed",):
            (loss_k, _), g_k = values[k]
            (loss_t, _), g_t = truth
            rel[k] = {
                "loss": abs(float(loss_k) - float(loss_t)) / abs(float(loss_t)),
                "gradient": float(
                    np.linalg.norm(flat(g_k) - flat(g_t)) / np.linalg.norm(flat(g_t))
                ),
            }
        out[f"batch_{batch}"] = {
            "median_s": {k: timings[k].median for k in timed},
            "steps": steps,
            "per_step_s": per_step,
            "ratio_per_step": per_step["adaptive"] / per_step["fixed"],
            "ratio_per_call": timings["adaptive"].median / timings["fixed"].median,
            "rel_diff_against": "reference" if reference else "adaptive",
            "rel_diff": rel,
        }
    return out


def _breakdown_note(parts: dict) -> str:
    med, steps, per = parts["median_s"], parts["steps"], parts["per_step_s"]

    def side(what: str) -> str:
        fwd, grad = f"{what}, forward", f"{what}, gradient"
        return (
            f"{what} {steps[what]} steps, forward {med[fwd] * 1e3:.1f} ms "
            f"({per[fwd] * 1e6:.0f} µs/step), gradient {med[grad] * 1e3:.1f} ms "
            f"({per[grad] * 1e6:.0f} µs/step)"
        )

    slow, fast = parts["rates_per_min"]
    share = parts["integrator_share"]
    return (
        f"Where the time goes (minibatch {parts['batch']}, the training loss and its gradient): "
        f"{side('closed loop')}; {side('integrator only')}. 'Integrator only' is the same solve "
        "(solver, step-size controller, adjoint, tolerances, joint batch, state shape) of a linear "
        f"vector field θ·λ⊙y with rates λ from −{slow:.3g} to −{fast:.3g} /min (the column's "
        "Jacobian at the first initial state), so its cost per step is the integrator's own work. "
        f"That is {share['forward']:.0%} of the closed loop's time per step forward and "
        f"{share['gradient']:.0%} in the gradient; the rest is the vector field and its "
        "derivatives. 'Minimal loop': the closed loop's vector field in a fixed-step "
        "lax.fori_loop of the same tableau's stages with the closed loop's step count and no "
        "error estimate, step-size control or checkpoints (a probe, not a solver: its mean J "
        f"differs from the adaptive solve's by {parts['minimal_loop_rel_diff_J']:.1e} relative), "
        f"forward {med['minimal loop, forward'] * 1e3:.1f} ms "
        f"({per['minimal loop, forward'] * 1e6:.0f} µs/step)."
    )


def _lean_note(lean: dict) -> str:
    parts = []
    for key, e in lean.items():
        med, steps = e["median_s"], e["steps"]
        errs = "; ".join(
            f"{k} loss {v['loss']:.1e}, gradient {v['gradient']:.1e}"
            for k, v in e["rel_diff"].items()
        )
        parts.append(
            f"minibatch {key.split('_')[1]}: adaptive {steps['adaptive']} steps "
            f"{med['adaptive'] * 1e3:.1f} ms, fixed {steps['fixed']} steps "
            f"{med['fixed'] * 1e3:.1f} ms → {e['ratio_per_step']:.2f}× per step, "
            f"{e['ratio_per_call']:.2f}× per call "
            f"(relative to the {e['rel_diff_against']}: {errs})"
        )
    return (
        f"Lean solve: the training step's loss and gradient with the adaptive solve against "
        f"SolverOptions(step='fixed', dt={FIXED_DT}) (alternating calls; ratio > 1: the fixed "
        "step is faster): " + "; ".join(parts) + "."
    )


def run(quick: bool = False) -> Result:
    horizon = 2.0 if quick else 20.0
    big = 4 if quick else 64
    repeats = 1 if quick else 5
    setup = training_setup(n_states=8, horizon=horizon)
    col, policy = setup.column, setup.policy
    z0s, noises, ds = (np.asarray(a) for a in setup.samples(jax.random.PRNGKey(5), big))
    n_aug = col.n_states + 2

    f_vf, f_tr = vector_field_flops(col, policy, jnp.asarray(noises[0]), jnp.asarray(ds[0]))
    solver = setup.options.solver  # the default solver (an explicit RK pair)
    evals, f_rk = rk_update_flops(solver.tableau, n_aug)
    per_step = evals * (f_vf + f_tr) + f_rk
    peak = statistics.median(matmul_peak() for _ in range(1 if quick else 3))

    rows, figures, data = [], [], {}
    for batch in (1,) if quick else (1, big):
        out = {}

        def forward(b=batch, out=out):
            out["sol"] = jax.block_until_ready(setup.forward(z0s[:b], noises[:b], ds[:b]))

        timing = time_calls(forward, repeats)
        steps = np.asarray(out["sol"].num_steps)
        per_traj = timing.median / batch
        flops = float(np.mean(steps)) * per_step
        bound = flops / peak
        ratio = per_traj / bound
        rows.append(
            [
                f"batch {batch}",
                f"{np.mean(steps):.0f}",
                f"{flops / 1e6:.2f}",
                f"{per_traj * 1e3:.3f}",
                f"{bound * 1e6:.1f}",
                f"{flops / per_traj / 1e9:.2f}",
                f"{ratio:.0f}",
            ]
        )
        figures.append(Figure(f"measured / flop bound, batch {batch}", ratio, "<= 3"))
        data[f"batch_{batch}"] = {
            **timing.as_dict(),
            "steps_mean": float(np.mean(steps)),
            "steps_max": int(steps.max()),
            "flops": flops,
            "ratio": ratio,
        }
    parts = time_breakdown(setup, z0s, noises, ds, repeats)
    for mode in ("forward", "gradient"):
        figures.append(
            Figure(
                f"integrator's share of the time per step, {mode}, batch {big}",
                100 * parts["integrator_share"][mode],
                "",
                "%",
            )
        )
    # The two floors (module doc), per step against the flop bound of a closed-loop step of the
    # same minibatch: the integrator alone (a linear field of the same shape) and the vector
    # field in a minimal fixed-step loop.
    step_bound = big * per_step / peak
    floor = parts["per_step_s"]["integrator only, forward"] / step_bound
    minimal = parts["per_step_s"]["minimal loop, forward"] / step_bound
    figures += [
        Figure(f"integrator alone per step / flop bound per step, forward, batch {big}", floor, ""),
        Figure(f"minimal fixed-step loop / flop bound, forward, batch {big}", minimal, ""),
    ]
    lean = lean_solve_comparison(setup, (4,) if quick else (4, 8), repeats, reference=not quick)
    for key, entry in lean.items():
        b = key.split("_")[1]
        figures += [
            Figure(
                f"training step, adaptive / fixed-step time per step, batch {b}",
                entry["ratio_per_step"],
                "",
            ),
            Figure(
                f"training step, adaptive / fixed-step time per call, batch {b}",
                entry["ratio_per_call"],
                "",
            ),
        ]
    data.update(
        {
            "lean_solve": lean,
            "integrator_floor_ratio": floor,
            "minimal_loop_ratio": minimal,
            "breakdown": parts,
            "vf_flops": f_vf,
            "vf_transcendentals": f_tr,
            "rk_update_flops": f_rk,
            "evals_per_step": evals,
            "peak_flops": peak,
        }
    )
    notes = [
        f"One vector-field evaluation: {f_vf:.0f} flops + {f_tr:.0f} transcendentals (tanh; XLA "
        "cost analysis); "
        f"{type(solver).__name__}: {evals} evaluations per step + {f_rk:.0f} flops of update "
        f"→ {per_step:.0f} flops per step for {n_aug} states.",
        f"Peak: {peak / 1e9:.1f} GFLOP/s (float64 1024² matmul, best of 5, all cores, same run).",
        f"Horizon {horizon} min; per-trajectory time = batch time / batch; "
        + (
            "the batch is one joint solve (batching='joint'): every member takes the batch's "
            "steps, and the flop count uses that shared count."
            if setup.options.batching == "joint"
            else "in a vmapped batch every member pays for the slowest member's steps (the flop "
            "count uses each member's own)."
        ),
        _breakdown_note(parts),
        f"The integrator alone takes {floor:.1f}× the flop bound of one closed-loop step of the "
        f"same minibatch ({big} × {per_step:.0f} flops at the peak): with this solver no vector "
        "field, however cheap, would bring the forward solve's ratio below that. The closed "
        f"loop's vector field in a minimal fixed-step loop (no integrator work to speak of) takes "
        f"{minimal:.1f}× the bound per step: the vector field alone, as XLA compiles it for this "
        f"CPU, is {'above' if minimal > 3 else 'within'} the 3× target.",
        _lean_note(lean),
    ]
    return Result(
        name="flops",
        title=TITLE,
        figures=figures,
        columns=[
            "forward",
            "steps",
            "Mflop / trajectory",
            "measured (ms / traj.)",
            "flop bound (µs)",
            "achieved GFLOP/s",
            "ratio",
        ],
        rows=rows,
        notes=notes,
        data=data,
    )
