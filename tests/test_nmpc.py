"""The NMPC baseline κ_mpc (paper §5.1, SPEC §6) in the sampled-data closed loop.

Accuracy of the prediction (the tolerance the tests state): the NMPC discretises the column with
one implicit-Euler step per 30-s sample. For a mode with time constant τ the exact response to a
held input over one step is (1 − e^{−r}) of its quasi-steady displacement, implicit Euler gives
r/(1 + r), r = h/τ; the difference is at most ≈ 23 % of the exact change (at r ≈ 2). The column
has liquid-hydraulic modes with τ of tenths of a minute (τ_L = 0.063 min per tray), so r spans
≈ 0.01–8 at h = 0.5 min: over one sample the predicted state must agree with the plant to within
30 % of the change the plant makes (measured: 15–20 %), and the error must shrink roughly in
proportion to the step (first order) when the NMPC is discretised more finely.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax import _equations, cli
from distil_jax.closed_loop import simulate_sampled
from distil_jax.column import Column
from distil_jax.controllers import ConstantController, SampledController
from distil_jax.cstr import CSTR
from distil_jax.nmpc import NMPC
from distil_jax.nmpc.model import (
    CASADI_OPS,
    casadi_measurements,
    casadi_rhs,
    casadi_stage_cost,
)

D_NOM = np.array([1.0, 0.5, 1.0])
D_STEP = np.array([1.2, 0.4, 0.8])  # every disturbance at the end of its range


@pytest.fixture(scope="module")
def col():
    return Column()


@pytest.fixture(scope="module")
def z_ss(col):
    return np.asarray(col.steady_state())


@pytest.fixture(scope="module")
def nmpc(col):
    return NMPC(col)


class _Replay:
    """Apply a given input sequence, one entry per sample (a SampledController)."""

    def __init__(self, U, h):
        self.U, self.h = np.asarray(U), h

    def reset(self):
        pass

    def __call__(self, t, z, y, d):
        return self.U[min(int(round(t / self.h)), len(self.U) - 1)]


def _column_functions_from_the_balances(col):
    """The column's CasADi rhs and stage cost built directly from the shared balances (the
    NMPC's model before it took any plant): the generic path must give the same expressions."""
    import casadi as ca

    num = lambda a: float(a) if np.ndim(a) == 0 else ca.DM(np.asarray(a, dtype=float))
    p = col.params()
    p = p._replace(
        **{k: num(v) for k, v in p._asdict().items() if k not in ("n_stages", "feed_stage")}
    )
    z, u, d = ca.SX.sym("z", col.n_states), ca.SX.sym("u", 2), ca.SX.sym("d", 3)
    rhs = _equations.column_rhs(p, z, u, d, CASADI_OPS)
    cost = _equations.stage_cost(
        z[0],
        z[col.n_stages - 1],
        u,
        num(col.u_nominal),
        num(col.x_bottom_ref),
        num(col.x_top_ref),
        num(col.input_weight),
    )
    return (z, u, d), rhs, cost


def test_generic_casadi_model_gives_the_columns_expressions(col):
    (z, u, d), rhs, cost = _column_functions_from_the_balances(col)
    f, ell = casadi_rhs(col), casadi_stage_cost(col)
    assert str(f(z, u, d)) == str(rhs)
    assert str(ell(z, u)) == str(cost)
    assert f.n_instructions() == 574 and ell.n_instructions() == 22  # the NLP's size is unchanged


def test_casadi_measurements_equal_the_jax_ones(col):
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.uniform(0.01, 0.99, 25), rng.uniform(0.3, 0.7, 25)])
    d = np.array([1.1, 0.45, 0.9])
    y = np.asarray(casadi_measurements(col)(z, d)).ravel()
    np.testing.assert_allclose(y, np.asarray(col.measurements(z, d)), rtol=0, atol=1e-15)


def test_state_bounds_are_the_plants():
    cstr = CSTR()
    with pytest.raises(ValueError, match="x_min are the column's composition"):
        NMPC(cstr, x_min=0.0)
    with pytest.raises(ValueError, match="for the column give x_min/x_max/M_min"):
        NMPC(Column(), z_min=0.0)
    ctrl = NMPC(cstr, sample_time=0.1, horizon=1.0, z_min=[0.0, 250.0])
    np.testing.assert_array_equal(ctrl.z_min, [0.0, 250.0])
    np.testing.assert_array_equal(ctrl.z_max, [np.inf, np.inf])
    with pytest.raises(ValueError, match="z_min <= z_max"):
        NMPC(cstr, z_min=[0.0, 400.0], z_max=[1.0, 300.0])
    with pytest.raises(ValueError, match="must be a distil_jax AbstractPlant"):
        NMPC("column")


def test_formulation_sizes_and_protocol(nmpc, col):
    assert isinstance(nmpc, SampledController)
    assert nmpc.n_intervals == 40  # N_H = 41 time points over 20 min
    assert "N_H=41" in repr(nmpc)
    np.testing.assert_array_equal(nmpc.u_min, np.asarray(col.u_min))
    np.testing.assert_array_equal(nmpc.u_max, np.asarray(col.u_max))


def test_closed_loop_from_equimolar_reaches_specs_within_30_min(nmpc, col):
    res = simulate_sampled(col, nmpc, D_NOM, col.equimolar_state(), 30.0)
    u0 = res.u[0]
    assert np.all(u0 >= np.asarray(col.u_min)) and np.all(u0 <= np.asarray(col.u_max))
    assert np.all(res.u >= np.asarray(col.u_min)) and np.all(res.u <= np.asarray(col.u_max))
    assert nmpc.n_failures == 0 and len(nmpc.stats) == res.t.shape[0]
    # The start-up from x = 0.5 is far from the specifications ...
    assert abs(res.z[0, 0] - 0.01) > 0.1
    # ... and by 30 min (already for the last 5 min) both products are within 2e-3.
    late = res.t >= 25.0
    assert np.all(np.abs(res.z[late, 0] - 0.01) < 2e-3)
    assert np.all(np.abs(res.z[late, 24] - 0.99) < 2e-3)
    # Every solve is recorded with its status, iterations and wall time.
    for rec in nmpc.stats:
        assert rec.success and rec.status == "Solve_Succeeded"
        assert rec.iterations >= 1 and rec.wall_time > 0
    s = nmpc.summary()
    assert s["n_solves"] == len(nmpc.stats) and s["n_failures"] == 0
    assert s["statuses"] == {"Solve_Succeeded": len(nmpc.stats)}
    assert s["wall_time_p95"] >= s["wall_time_median"] > 0


def test_dual_warm_start_gives_the_same_inputs_in_fewer_iterations(col, z_ss):
    # From the steady state, all three disturbances step to their range ends: 20 solves, each
    # warm-started from the previous one. Starting IPOPT from the shifted multipliers as well
    # must not change the solutions (beyond IPOPT's tolerance) and must save iterations.
    runs = {}
    for dual in (False, True):
        ctrl = NMPC(col, dual_warm_start=dual)
        res = simulate_sampled(col, ctrl, D_STEP, z_ss, 10.0)
        assert ctrl.n_failures == 0
        runs[dual] = (np.asarray(res.u), [r.iterations for r in ctrl.stats])
    (u_primal, it_primal), (u_dual, it_dual) = runs[False], runs[True]
    np.testing.assert_allclose(u_dual, u_primal, rtol=0, atol=1e-7)
    assert it_dual[0] == it_primal[0]  # the first solve has nothing to shift: the same start
    assert sum(it_dual[1:]) < sum(it_primal[1:])
    # Without warm_start there is nothing to shift, and so no dual warm start either.
    assert not NMPC(col, warm_start=False).dual_warm_start


def test_the_warm_started_solves_start_from_a_small_barrier(col, z_ss):
    # The solves from the shifted multipliers start at warm_mu_init (default 1e-9), the first
    # at mu_init: the same inputs as with the warm start's barrier at mu_init, in fewer
    # iterations; ipopt_options given by the caller still set both instances.
    runs = {}
    for warm_mu in (1e-4, 1e-9):
        ctrl = NMPC(col, warm_mu_init=warm_mu)
        res = simulate_sampled(col, ctrl, D_STEP, z_ss, 10.0)
        assert ctrl.n_failures == 0
        runs[warm_mu] = (np.asarray(res.u), [r.iterations for r in ctrl.stats])
    (u_old, it_old), (u_new, it_new) = runs[1e-4], runs[1e-9]
    np.testing.assert_allclose(u_new, u_old, rtol=0, atol=1e-7)
    assert it_new[0] == it_old[0] and sum(it_new[1:]) < sum(it_old[1:])
    default = NMPC(col)
    assert default.ipopt_options["mu_init"] == 1e-4
    assert default.warm_ipopt_options["mu_init"] == 1e-9
    given = NMPC(col, ipopt_options={"mu_init": 1e-3})
    assert given.ipopt_options["mu_init"] == given.warm_ipopt_options["mu_init"] == 1e-3


def test_prediction_is_implicit_euler_of_the_shared_model(nmpc, col, z_ss):
    nmpc.reset()
    nmpc(0.0, z_ss, None, D_STEP)
    P = nmpc.prediction
    assert P.z.shape == (41, 50) and P.u.shape == (40, 2) and P.t[-1] == 20.0
    np.testing.assert_array_equal(P.z[0], z_ss)
    rhs = jax.jit(lambda z, u, d: col.rhs(z, u, d))
    h = nmpc.sample_time
    for k in range(40):
        f = np.asarray(rhs(jnp.asarray(P.z[k + 1]), jnp.asarray(P.u[k]), jnp.asarray(D_STEP)))
        np.testing.assert_allclose(P.z[k + 1], P.z[k] + h * f, rtol=0, atol=1e-7)
    # State bounds of SPEC §6 hold on the plan.
    assert np.all(P.z[:, :25] >= -1e-9) and np.all(P.z[:, :25] <= 1 + 1e-9)
    assert np.all(P.z[:, 25:] >= 0)


@pytest.mark.parametrize(("start", "d"), [("steady", D_STEP), ("equimolar", D_NOM)])
def test_prediction_agrees_with_plant_over_one_sample(col, z_ss, start, d):
    z0 = z_ss if start == "steady" else np.asarray(col.equimolar_state())
    errors = {}
    for h in (0.5, 0.125):
        ctrl = NMPC(col, sample_time=h, horizon=40 * h)
        u0 = ctrl(0.0, z0, None, d)
        P = ctrl.prediction
        # The first input is the one applied (clipped onto the bounds IPOPT relaxes by ~1e-8).
        np.testing.assert_allclose(P.u[0], u0, rtol=0, atol=1e-7)
        m = int(round(0.5 / h))
        plant = simulate_sampled(col, _Replay(P.u[:m], h), d, z0, 0.5, dt=h)
        change = np.abs(plant.z[-1] - z0).max()
        errors[h] = np.abs(P.z[m] - plant.z[-1]).max()
        if h == 0.5:
            assert change > 5e-3  # a real transient, not a steady state
            assert errors[h] <= 0.3 * change, (errors[h], change)
    # First-order convergence: a 4x finer step cuts the error at 30 s by at least 40 %.
    assert errors[0.125] < 0.6 * errors[0.5], errors


def test_forced_ipopt_failure_holds_nominal_input_and_is_counted(col):
    ctrl = NMPC(col, max_iter=1)
    res = simulate_sampled(col, ctrl, D_NOM, col.equimolar_state(), 2.0)
    n = res.t.shape[0]
    assert ctrl.n_failures == n == len(ctrl.stats)
    assert all(not r.success and r.status == "Maximum_Iterations_Exceeded" for r in ctrl.stats)
    assert all(r.iterations == 1 for r in ctrl.stats)
    np.testing.assert_array_equal(res.u, np.tile(np.asarray(col.u_nominal), (n, 1)))
    ref = simulate_sampled(
        col, ConstantController(np.asarray(col.u_nominal)), D_NOM, col.equimolar_state(), 2.0
    )
    np.testing.assert_allclose(res.z, ref.z, rtol=0, atol=1e-12)
    s = ctrl.summary()
    assert s["n_failures"] == n and s["statuses"] == {"Maximum_Iterations_Exceeded": n}
    assert ctrl.prediction is None
    ctrl.reset()
    assert ctrl.stats == [] and ctrl.n_failures == 0


def test_failure_after_success_holds_the_previous_input(col, z_ss):
    ctrl = NMPC(col, max_iter=10)
    u1 = ctrl(0.0, z_ss, None, D_NOM)
    assert ctrl.stats[-1].success, ctrl.stats[-1]
    plan = ctrl.prediction
    # From the equimolar state IPOPT needs ~20-35 iterations: the limit of 10 makes it fail.
    u2 = ctrl(0.5, np.asarray(col.equimolar_state()), None, D_NOM)
    assert not ctrl.stats[-1].success and ctrl.stats[-1].status == "Maximum_Iterations_Exceeded"
    np.testing.assert_array_equal(u2, u1)
    assert ctrl.n_failures == 1 and ctrl.prediction is plan
    assert ctrl.stats[-1].u == tuple(u1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0.0}, "horizon must be a finite number > 0"),
        ({"horizon": -20.0}, "horizon must be a finite number > 0"),
        ({"sample_time": 0.0}, "sample_time must be a finite number > 0"),
        ({"sample_time": -0.5}, "sample_time must be a finite number > 0"),
        ({"horizon": 20.2}, "horizon must be a whole multiple of sample_time"),
        ({"horizon": 0.25}, "horizon must be a whole multiple of sample_time"),
        ({"u_min": [2.0, 0.0], "u_max": [1.0, 3.25]}, "u_min <= u_max"),
        ({"x_min": 0.6, "x_max": 0.4}, "x_min <= x_max"),
        ({"u_min": [0.0, 0.0, 0.0]}, r"u_min must be a scalar or have shape \(2,\)"),
        ({"max_iter": 0}, "max_iter must be an integer >= 1"),
        ({"tol": -1.0}, "tol must be a finite number > 0"),
        ({"warm_mu_init": 0.0}, "warm_mu_init must be a finite number > 0"),
        ({"warm_mu_init": float("nan")}, "warm_mu_init must be a finite number > 0"),
    ],
)
def test_bad_construction(col, kwargs, match):
    with pytest.raises(ValueError, match=match):
        NMPC(col, **kwargs)


def test_bad_call_inputs(nmpc, z_ss):
    with pytest.raises(ValueError, match=r"full state .* of shape \(50,\); got shape \(30,\)"):
        nmpc(0.0, np.zeros(30), None, D_NOM)
    with pytest.raises(ValueError, match=r"d must have shape \(3,\)"):
        nmpc(0.0, z_ss, None, np.ones(2))
    with pytest.raises(ValueError, match="needs the current disturbance"):
        nmpc(0.0, z_ss, None, None)
    bad = z_ss.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite state"):
        nmpc(0.0, bad, None, D_NOM)


def test_invalid_ipopt_option_is_an_error_not_a_held_input(col):
    with pytest.raises(ValueError, match="IPOPT rejected the NMPC set-up"):
        NMPC(col, ipopt_options={"linear_solver": "no_such_solver"})


def test_cli_simulate_with_mpc_and_unknown_controller(tmp_path, capsys):
    csv = tmp_path / "d.csv"
    csv.write_text("t,F,zF,qF\n0.0,1.0,0.5,1.0\n1.0,1.1,0.5,1.0\n2.0,1.1,0.5,1.0\n")
    out = tmp_path / "out.csv"
    rc = cli.main(
        ["simulate", "--controller", "mpc", "--disturbances", str(csv), "--out", str(out)]
    )
    assert rc == 0
    rows = out.read_text().splitlines()
    assert rows[0].startswith("t,x1,") and len(rows) == 1 + 5
    rc = cli.main(
        ["simulate", "--controller", "mcp", "--disturbances", str(csv), "--out", str(out)]
        + ["--force"]
    )
    assert rc == 2
    assert "neither 'mpc'" in capsys.readouterr().err


@pytest.fixture
def default_sigint():
    """Python's default SIGINT handler, the signal unblocked in this thread, for the test; what
    was there before is put back. The NMPC's interrupt handling acts under that handler only,
    and another test or library in the same pytest worker may have left a different handler or
    mask behind (CI saw both Ctrl-C tests fail on one worker in a run where they pass alone)."""
    import signal

    handler = signal.getsignal(signal.SIGINT)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, handler if handler is not None else signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_SETMASK, mask)


@pytest.mark.usefixtures("default_sigint")
def test_ctrl_c_during_a_solve_stops_the_run(col):
    """CasADi turns a SIGINT inside IPOPT into a failed solve; the NMPC re-raises it instead
    (a Ctrl-C must not become a held input and a silently altered result)."""
    import os
    import signal
    import threading
    import time

    ctrl = NMPC(col)
    ctrl.reset()
    z, d = np.asarray(col.equimolar_state()), D_NOM
    ctrl(0.0, z, None, d)  # warm: the next solves take ~20-50 ms each
    timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    deadline = time.perf_counter() + 60.0  # a loaded machine may start the timer late
    try:
        with pytest.raises(KeyboardInterrupt):
            k = 0
            while time.perf_counter() < deadline:  # ends by the interrupt
                k += 1
                ctrl(0.5 * k, z, None, d)
    finally:
        timer.cancel()
    assert all(r.success for r in ctrl.stats), [r.status for r in ctrl.stats]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.usefixtures("default_sigint")
def test_ctrl_c_that_casadi_turns_into_a_runtime_error_still_stops_the_run():
    import signal

    from distil_jax.nmpc.controller import _interrupts_reach_the_caller

    def evaluation_interrupted():  # what CasADi does with an interrupt in a function evaluation
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            raise RuntimeError("Error in Function::call for 'nlp_f'") from None

    with pytest.raises(KeyboardInterrupt), _interrupts_reach_the_caller():
        evaluation_interrupted()
    with pytest.raises(RuntimeError, match="nlp_f"), _interrupts_reach_the_caller():
        raise RuntimeError("Error in Function::call for 'nlp_f'")  # no interrupt: left as is
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
