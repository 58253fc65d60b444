"""Smoke tests: every benchmark runs at a tiny size and reports well-formed, finite numbers.

No timing is asserted (benchmarks are not tests). The PyTorch benchmark is skipped when torch is
not installed (the ``test`` extra does not install it; the ``bench`` extra does). The sharding
benchmark (item 7) runs in tests/test_sharding.py, which also checks its equality.
"""

import math
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # benchmarks/ is a top-level directory, not part of the package
    sys.path.insert(0, str(ROOT))


def _check(result, name):
    from benchmarks import Result

    assert isinstance(result, Result)
    assert result.name == name and result.title
    assert result.figures, "a benchmark must report at least one headline figure"
    for fig in result.figures:
        assert isinstance(fig.value, float) and math.isfinite(fig.value), fig
        assert fig.met in (None, True, False)
    assert result.columns and result.rows
    for row in result.rows:
        assert len(row) == len(result.columns), row
    return result


def test_gradient_benchmark_tiny():
    pytest.importorskip("torch")
    pytest.importorskip("torchdiffeq")
    from benchmarks import bench_gradient

    r = _check(bench_gradient.run(quick=True), "gradient")
    runs = r.data
    if hasattr(os, "sched_setaffinity") and runs["all_cores"]["cores"] > 1:
        # The comparison is re-run in a child restricted to one core, and data-parallel.
        assert runs["one_core"]["cores"] == 1
        assert len(r.rows) == 2 * len(runs["all_cores"]["rows"]) + 1
        dp = runs.pop("data_parallel")
        assert dp["processes"] == 2 and dp["ratio"] > 0 and math.isfinite(dp["ratio"])
        assert dp["loss_rel_diff"][0] < 1e-4  # the first step: same policy on both sides
    for run in runs.values():
        assert run["data"]
        for entry in run["data"].values():
            assert entry["ratio"] > 0 and math.isfinite(entry["ratio"])
            # Same closed loop on both sides: the per-step losses agree to the solver tolerance.
            assert max(entry["loss_rel_diff"]) < 1e-4


def test_run_in_child_sets_what_must_precede_jax():
    from benchmarks import process_info, run_in_child

    here = process_info()
    flags = "--xla_cpu_enable_fast_math=false"
    child = run_in_child("benchmarks:process_info", {}, env={"XLA_FLAGS": flags})
    assert child == {"cores": here["cores"], "xla_flags": flags}
    if hasattr(os, "sched_setaffinity"):
        assert run_in_child("benchmarks:process_info", {}, cores=1)["cores"] == 1


def test_run_in_child_failure_raises_with_the_childs_error():
    from benchmarks import run_in_child

    with pytest.raises(RuntimeError, match=r"(?s)benchmarks:no_such_function failed.*ImportError"):
        run_in_child("benchmarks:no_such_function", {})


def test_forward_benchmark_tiny():
    from benchmarks import bench_forward

    r = _check(bench_forward.run(quick=True), "forward")
    assert {"LSODA", "RK45"} <= set(r.data)
    for method in ("LSODA", "RK45"):
        # solve_ivp and distil_jax integrate the same closed loop.
        assert max(r.data[method]["rel_diff"]) < 1e-4
        assert r.data[method]["median_s"] > 0
    assert r.data["jax_per_trajectory_s"] > 0


def test_online_benchmark_tiny():
    from benchmarks import bench_online

    r = _check(bench_online.run(quick=True), "online")
    assert r.data["n_warm_solves"] >= 1
    assert 0 < r.data["policy_jit_s"] < r.data["nmpc_median_s"]
    # The target form is timed in a child process with synchronous dispatch.
    assert 0 < r.data["policy_jit_sync_s"] < r.data["nmpc_median_s"]
    assert r.data["ratio_jit_sync"] == r.data["nmpc_median_s"] / r.data["policy_jit_sync_s"]
    # JAX's floor (an empty jitted call) is measured in the same child, and only there.
    assert 0 < r.data["policy_floor_sync_s"] < r.data["nmpc_median_s"]
    assert "policy_floor_s" not in r.data
    assert r.data["nmpc_median_s"] <= r.data["nmpc_p95_s"]


def test_scaling_benchmark_tiny():
    from benchmarks import bench_scaling

    r = _check(bench_scaling.run(quick=True), "scaling")
    assert math.isfinite(r.data["exponent"]) and math.isfinite(r.data["per_step_exponent"])
    assert all(r.data[k]["steps"] > 0 for k in r.data if k.startswith("n"))


def test_solvers_benchmark_tiny():
    from benchmarks import bench_solvers

    r = _check(bench_solvers.run(quick=True), "solvers")
    for entry in r.data.values():
        assert entry["ok"] and entry["steps"] > 0
        assert math.isfinite(entry["J"]) and entry["grad_rel_err"] < 1e-2


def test_flops_benchmark_tiny():
    from benchmarks import bench_flops

    r = _check(bench_flops.run(quick=True), "flops")
    assert r.data["vf_flops"] > 1000  # policy matvecs + balances of 25 stages
    assert r.data["evals_per_step"] == 3  # the default Bosh3 is FSAL: 4 stages, 3 new ones
    import diffrax

    assert bench_flops.rk_update_flops(diffrax.Tsit5.tableau, 52)[0] == 6  # FSAL, 7 stages
    assert bench_flops.rk_update_flops(diffrax.Heun.tableau, 52)[0] == 2  # not FSAL
    assert r.data["peak_flops"] > 0
    parts = r.data["breakdown"]
    assert parts["batch"] == 4 and all(v > 0 for v in parts["steps"].values())
    assert all(0 < v < 10 for v in parts["integrator_share"].values())
    assert math.isfinite(r.data["integrator_floor_ratio"]) and r.data["integrator_floor_ratio"] > 0
    assert math.isfinite(r.data["minimal_loop_ratio"]) and r.data["minimal_loop_ratio"] > 0
    # The probe integrates the same closed loop: its J is the adaptive solve's to the
    # fixed-step error of a 2-minute horizon.
    assert parts["minimal_loop_rel_diff_J"] < 1e-2
    slow, fast = parts["rates_per_min"]
    assert 0 < slow < 0.1 and 25 < fast < 40  # the column's modes: ~0.008 to ~33 /min
    lean = r.data["lean_solve"]["batch_4"]  # the training step, adaptive vs fixed steps
    assert lean["ratio_per_step"] > 0 and lean["steps"]["fixed"] == 32  # 2 min / 0.0625
    assert lean["rel_diff"]["fixed"]["loss"] < 1e-3


def test_minimal_loop_probe_is_the_fixed_step_solve_of_the_closed_loop():
    # The flop benchmark's probe must integrate the very closed loop diffrax does: with equal
    # fixed steps of the same tableau it equals diffrax's constant-step solve to round-off.
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks import bench_flops, training_setup
    from distil_jax import closed_loop

    setup = training_setup(n_states=8, horizon=1.0)
    col, B, n_steps = setup.column, 3, 20
    z0s, noises, ds = (jnp.asarray(a) for a in setup.samples(jax.random.PRNGKey(5), B))
    params, static = eqx.partition(setup.policy, eqx.is_inexact_array)
    probe = bench_flops.minimal_loop(col, static, diffrax.Bosh3(), z0s, noises, ds, 1.0, n_steps)(
        params
    )
    sol = diffrax.diffeqsolve(
        closed_loop.vector_field.joint_policy_term(col, d_shared=False),
        diffrax.Bosh3(),
        0.0,
        1.0,
        1.0 / n_steps,
        jnp.concatenate([z0s.T, jnp.zeros((2, B))]),
        args=(setup.policy, noises.T, ds.T, jnp.ones((2, B)), -jnp.inf),
        stepsize_controller=diffrax.ConstantStepSize(),
        saveat=diffrax.SaveAt(t1=True),
    )
    assert int(sol.stats["num_steps"]) == n_steps
    np.testing.assert_allclose(float(probe), float(jnp.mean(sol.ys[-1][col.n_states])), rtol=1e-12)


def test_flops_benchmark_spectrum_of_the_spec_column():
    """The integrator-only field spans the column's own rates (SPEC: fastest ≈ −33 /min)."""
    import distil_jax as dj
    from benchmarks import bench_flops

    col = dj.Column()
    slow, fast = bench_flops._spectrum_extremes(col, col.steady_state())
    assert 30 < fast < 36 and 0 < slow < 0.05


def test_runner_renders_and_writes(tmp_path, monkeypatch):
    """The runner's report from a real (tiny) result: Markdown and JSON with the expected parts."""
    import json

    from benchmarks import Figure, Result
    from benchmarks import __main__ as runner

    res = Result(
        name="demo",
        title="demo",
        figures=[Figure("ratio", 123.0, ">= 100"), Figure("exponent", 1.5, "<= 1.2", "")],
        columns=["a", "b"],
        rows=[["x", 1.0]],
        notes=["a note"],
    )
    assert res.figures[0].met is True and res.figures[1].met is False
    info = runner.machine_info()
    assert {"date", "cpu", "cores", "versions"} <= set(info)
    md = runner.render_markdown(info, {"demo": res, "other": "skipped: torch"}, quick=True, wall=1)
    for part in ("## Machine", "## Summary", "MISSED", "met", "skipped: torch", "a note"):
        assert part in md
    # main() end to end, with the suite replaced by the result above (the benchmarks themselves
    # are exercised by the tests above).
    monkeypatch.setattr(runner, "run_suite", lambda names, quick: {"online": res})
    out = tmp_path / "R.md"
    assert runner.main(["--quick", "--only", "online", "--out", str(out)]) == 0
    assert "## online: demo" in out.read_text()
    payload = json.loads(out.with_suffix(".json").read_text())
    assert payload["quick"] is True
    assert payload["results"]["online"]["figures"][0]["value"] == 123.0
    # The report can be re-rendered from the JSON without running anything.
    again = tmp_path / "again.md"
    assert runner.main(["--from-json", str(out.with_suffix(".json")), "--out", str(again)]) == 0
    assert again.read_text() == out.read_text()


def test_offset_free_goal_ratios_take_each_case_to_its_reference():
    from benchmarks import train_offset_free as tof

    row = {key: 2.0 for key in tof.GOALS}  # every objective 2 × κ_mpc's nominal one
    aware = {case: 0.5 * tof.MPC_VALIDATION for case in tof.COMPARE_CASES if case != "nominal"}
    goals = tof.goal_ratios(row, aware)
    assert set(goals) == set(tof.GOALS)
    # The nominal cases against κ_mpc, every mismatch (with or without noise) against the aware
    # NMPC of that case, each with the limit.
    assert goals["nominal"] == (2.0, 1.15) and goals["noise nominal"] == (2.0, 1.3)
    assert goals["g=[1.1,1.1]"] == pytest.approx((4.0, 1.3))
    assert goals["alpha x1.05"] == pytest.approx((4.0, 1.3))
    assert goals["noise g=[1.1,0.9]"] == pytest.approx((4.0, 1.5))


def test_warm_start_benchmark_reads_nmpc_keywords_and_rejects_bad_ones():
    import argparse

    from benchmarks.bench_warm_start import _keyword

    assert _keyword("mu_init=1e-4") == ("mu_init", 1e-4)
    assert _keyword("dual_warm_start=False") == ("dual_warm_start", False)
    for bad, says in (("mu_init", "KEY=VALUE"), ("1x=2", "KEY=VALUE"), ("tol=small", "number")):
        with pytest.raises(argparse.ArgumentTypeError, match=says):
            _keyword(bad)


def test_recentred_kappa_of_is_the_same_function_with_its_box_at_the_equilibrium():
    import jax.numpy as jnp
    import numpy as np

    import distil_jax as dj
    from benchmarks.train_offset_free import equilibrium, recentred

    col = dj.Column()
    policy = dj.load_policy(ROOT / "results/mismatch/policies/offset_free", col)[0]
    moved, c_nom = recentred(col, policy)
    assert np.abs(np.asarray(c_nom)).max() > 0.1  # the committed κ_of settles off centre
    y = col.measurements(col.steady_state(), jnp.asarray(col.d_nominal))
    for c in (jnp.zeros(2), jnp.asarray([0.3, -0.2])):
        np.testing.assert_allclose(moved.output(y, c), policy.output(y, c + c_nom), rtol=1e-12)
    c_eq, *_, settled = equilibrium(col, moved, None)
    assert settled and np.abs(c_eq).max() < 1e-4


def test_own_states_replace_the_asked_fraction_with_visited_states():
    import numpy as np

    import distil_jax as dj
    from benchmarks.tune_training import own_states

    col = dj.Column()
    policy = dj.load_policy(ROOT / "results/paper/policies/sel", col)[0]
    states = np.tile(np.asarray(col.initial_state()), (40, 1))
    out = np.asarray(own_states(col, policy, states, 0.25, seed=0))
    changed = np.abs(out - states).max(axis=1) > 1e-9
    assert changed.sum() == 10 and out.shape == states.shape
    # the visited states are the column's: compositions in [0, 1], holdups positive
    x, M = out[changed, : col.n_stages], out[changed, col.n_stages :]
    assert np.all((x >= 0) & (x <= 1)) and np.all(M > 0)
    np.testing.assert_array_equal(own_states(col, policy, states, 0.25, seed=0), out)


def test_scaled_kappa_of_starts_as_kappa_of_and_keeps_the_output_box():
    import jax
    import jax.numpy as jnp
    import numpy as np

    import distil_jax as dj
    from benchmarks.train_offset_free import initial_kappa_of, scaled_from

    col = dj.Column()
    policy = initial_kappa_of(col, 4.0, "pair", True)
    scaled = scaled_from(col, policy)
    y = col.measurements(col.steady_state(), jnp.asarray(col.d_nominal))
    np.testing.assert_allclose(scaled.output(y, jnp.zeros(2)), policy.output(y, jnp.zeros(2)))
    np.testing.assert_allclose(scaled.state_rhs(y, jnp.ones(2)), policy.state_rhs(y, jnp.ones(2)))
    # c scales the static output by exp(s K c), inside the box: u rises with c₁ and stops at u_high
    us = np.stack([np.asarray(scaled.output(y, jnp.asarray([c, 0.0]))) for c in (0.0, 0.2, 5.0)])
    assert us[1, 0] > us[0, 0] and us[2, 0] == policy.u_high[0]
    ys = jnp.stack([y, y], axis=1)  # members as columns, as the batch forms take them
    np.testing.assert_allclose(
        scaled.output_batch(ys, jnp.full((2, 2), 0.2)),
        jnp.stack([scaled.output(y, jnp.full(2, 0.2))] * 2, 1),
    )
    assert jax.grad(lambda c: scaled.output(y, c)[0])(jnp.zeros(2))[0] > 0


def test_offset_free_noise_bound_is_below_every_pinned_combination():
    import jax
    import jax.numpy as jnp
    import numpy as np

    import distil_jax as dj
    from benchmarks.offset_free_bound import (
        noise_variance,
        spec_steady_state,
        steady_noise_cost,
        trade_off,
    )

    col = dj.Column()
    d = np.asarray(col.d_nominal)
    z, u, gain = spec_steady_state(col, d, col.steady_state(), col.u_nominal)
    assert abs(float(z[0]) - 0.01) < 1e-9 and abs(float(z[24]) - 0.99) < 1e-9
    # The gain is the steady state's sensitivity: a central difference agrees.
    h = 1e-5
    zp = col.steady_state(jnp.asarray(u + [h, 0]), jnp.asarray(d), z_guess=z, t_settle=1000.0)
    zm = col.steady_state(jnp.asarray(u - [h, 0]), jnp.asarray(d), z_guess=z, t_settle=1000.0)
    np.testing.assert_allclose(
        (np.asarray(zp) - np.asarray(zm))[[0, 24]] / (2 * h), gain[[0, 24], 0], rtol=1e-4
    )
    Gy = np.asarray(jax.jacobian(col.measurements, 0)(z, jnp.asarray(d)))[:28] @ gain
    Gx, var, w = gain[[0, 24]], noise_variance(col)[:28], float(col.input_weight)
    bound = steady_noise_cost(Gy, Gx, var, w)
    assert bound > 0
    # Generalised least squares attains it; pinning T̄21 and T̄5, or any other pair of
    # combinations, costs more.
    assert steady_noise_cost(Gy, Gx, var, w, Gy.T / var) == pytest.approx(bound, rel=1e-9)
    pair = np.zeros((2, 28))
    pair[0, 20] = pair[1, 4] = 1.0
    assert steady_noise_cost(Gy, Gx, var, w, pair) > 1.5 * bound
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert steady_noise_cost(Gy, Gx, var, w, rng.normal(size=(2, 28))) >= bound * (1 - 1e-12)
    # The trade-off between noise and a gain error: no feedback pays the whole gain error and no
    # noise; a large μ removes the gain error's cost and pays at most the offset-free bound,
    # all of it once two gain errors in independent directions must be removed.
    segment = [(10.0, Gy, Gx, var, np.asarray(u))]
    W = Gx.T @ Gx + w * np.eye(2)
    delta = 0.1 * np.asarray(u)
    N0, (R0,) = trade_off(segment, w, [(1.1, 1.1)], 1e-12)
    assert N0 < 1e-12 and R0 == pytest.approx(10 * delta @ W @ delta, rel=1e-6)
    points = [trade_off(segment, w, [(1.1, 1.1)], mu) for mu in np.logspace(0, 9, 10)]
    Ns, Rs = np.array([p[0] for p in points]), np.array([p[1][0] for p in points])
    assert np.all(np.diff(Ns) >= -1e-15) and np.all(np.diff(Rs) <= 1e-15)
    assert Rs[-1] < 1e-3 * R0 and Ns[-1] <= 10 * bound * (1 + 1e-9)
    N2, R2 = trade_off(segment, w, [(1.1, 1.1), (1.1, 1.0)], 1e12)
    assert N2 == pytest.approx(10 * bound, rel=1e-3) and max(R2) < 1e-6 * R0
    # The truncated normal's variance is below the untruncated σ².
    std, _ = col.noise_std_bound()
    assert np.all(noise_variance(col) < std**2) and np.all(noise_variance(col) > 0.8 * std**2)


def test_single_integrator_kappa_of_starts_static_and_moves_the_split_only():
    import jax.numpy as jnp
    import numpy as np

    import distil_jax as dj
    from benchmarks.train_offset_free import initial_kappa_of, single_from

    col = dj.Column()
    policy = initial_kappa_of(col, 4.0, "pair", True)
    single = single_from(col, policy, 4.0)
    assert single.n_controller_states == 1 and single.initial_controller_state().shape == (1,)
    z = col.steady_state()
    y = col.measurements(z, jnp.asarray(col.d_nominal))
    np.testing.assert_allclose(single.output(y, jnp.zeros(1)), policy.output(y, jnp.zeros(2)))
    # A positive c raises L_T and lowers V_B; hotter temperatures (T̄ above the reference) make
    # c grow: the loop closes with negative feedback.
    du = np.asarray(single.output(y, jnp.asarray([0.1]))) - np.asarray(
        single.output(y, jnp.zeros(1))
    )
    assert du[0] > 0 > du[1]
    hot = jnp.asarray(y).at[:25].add(0.01)
    assert float(single.state_rhs(hot, jnp.zeros(1))[0]) > 0
    assert float(single.state_rhs(y, jnp.zeros(1))[0]) == 0.0
    # The closed loop runs with one controller state, and the integrator moves under a gain error.
    ts = jnp.asarray([0.0, 30.0])
    d = jnp.asarray(col.d_nominal)
    sol = dj.simulate(col, single, z, d, ts, gain_error=jnp.asarray([1.0, 1.05]))
    assert np.asarray(sol.cs).shape == (2, 1) and abs(float(sol.cs[-1, 0])) > 1e-3


def test_tuning_script_reads_gain_pairs_and_ranges_and_rejects_bad_ones():
    import argparse

    from benchmarks.tune_training import _gain_pair, _gain_range

    assert _gain_pair("1.1,0.9") == (1.1, 0.9)
    assert _gain_range("0.98:1.02") == (0.98, 1.02)
    for bad in ("1.1", "1.1,0", "a,b", "1,2,3", "1,inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="two positive gains"):
            _gain_pair(bad)
    for bad in ("1.02:0.98", "0:1", "x:1", "1", "1:2:3"):
        with pytest.raises(argparse.ArgumentTypeError, match="0 < LO <= HI"):
            _gain_range(bad)


def test_tuning_scripts_step_sizes_decay_over_the_last_stage_after_a_warm_up():
    import argparse

    import jax.numpy as jnp
    import optax

    from benchmarks.tune_training import optimiser, step_sizes

    args = argparse.Namespace(lr=5e-2, final_lr=1e-4, decay="last", warmup=1000)
    lr = step_sizes(args, 5000, 2000)  # 3000 constant (the first 1000 warming up), 2000 decaying
    for it, expected in ((0, 0.0), (500, 2.5e-2), (1000, 5e-2), (2999, 5e-2), (4999, 1e-4)):
        assert float(lr(it)) == pytest.approx(expected, rel=1e-9, abs=1e-12), it
    assert float(lr(3000)) == pytest.approx(5e-2) and float(lr(3001)) < 5e-2
    # The optimiser's other levers reach it: clipping bounds the first RMSProp step's input.
    args = argparse.Namespace(
        lr=1e-2, final_lr=1e-4, decay="none", warmup=0, optimizer="rmsprop", rms_decay=0.9, clip=1.0
    )
    grads = {"w": jnp.array([30.0, 40.0])}  # norm 50
    clipped = optimiser(args, 10, 5)
    plain = optimiser(argparse.Namespace(**{**vars(args), "clip": None}), 10, 5)
    u_clip, _ = clipped.update(grads, clipped.init(grads))
    u_plain, _ = plain.update(grads, plain.init(grads))
    # RMSProp normalises a single step, so the clipped and plain first steps agree in direction
    # and size; the second moment they keep differs by the clip factor² (1/50²).
    assert jnp.allclose(u_clip["w"], u_plain["w"], rtol=1e-6)
    nu = lambda state: optax.tree_utils.tree_get(state, "nu")["w"]
    s_clip = clipped.update(grads, clipped.init(grads))[1]
    s_plain = plain.update(grads, plain.init(grads))[1]
    assert jnp.allclose(nu(s_clip) * 2500.0, nu(s_plain), rtol=1e-9)
