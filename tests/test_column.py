"""The column model (SPEC §1): steady states, conservation, JAX = CasADi, signs, transforms."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax.nmpc import casadi_rhs


def _random_points(col, rng, n=100):
    for _ in range(n):
        z = np.concatenate(
            [rng.uniform(0.0, 1.0, col.n_stages), rng.uniform(0.2, 0.8, col.n_stages)]
        )
        u = rng.uniform([0.0, 0.0], [2.75, 3.25])
        d = rng.uniform(np.asarray(col.d_min), np.asarray(col.d_max))
        yield z, u, d


_rhs = eqx.filter_jit(lambda col, z, u, d: col.rhs(z, u, d))


def test_nominal_steady_state(column):
    z = np.asarray(column.steady_state())
    assert z.shape == (50,)
    assert abs(z[0] - 0.0087) < 1e-4
    assert abs(z[24] - 0.9893) < 1e-4
    np.testing.assert_allclose(z[25:], 0.5, atol=2e-4)
    assert np.max(np.abs(_rhs(column, z, column.u_nominal, column.d_nominal))) < 1e-8


def test_column_a_steady_state(column_a):
    z = np.asarray(column_a.steady_state())
    assert z.shape == (82,)
    assert abs(z[0] - 0.01) < 1e-4
    assert abs(z[40] - 0.99) < 1e-4


def test_steady_state_other_inputs_and_under_vmap(column):
    ds = jnp.array([[1.1, 0.5, 1.0], [0.9, 0.45, 0.9]])
    zs = jax.vmap(lambda d: column.steady_state(d=d))(ds)
    for z, d in zip(zs, ds, strict=True):
        assert np.max(np.abs(_rhs(column, z, column.u_nominal, d))) < 1e-8


def test_steady_state_fails_loudly(column):
    # Slow tray hydraulics and almost no reflux: the trays above the feed would need negative
    # holdups (M = M0 + τ_L (L − L0) < 0), so there is no physical steady state.
    col = dj.Column(tau_L=1.0)
    with pytest.raises(Exception, match="steady_state"):
        jax.block_until_ready(col.steady_state(u=jnp.array([0.1, 3.25])))
    with pytest.raises(Exception, match="steady_state"):
        jax.block_until_ready(column.steady_state(z_guess=jnp.full(50, jnp.nan)))


def test_steady_state_checks_given_values_before_solving(column):
    with pytest.raises(ValueError, match=r"steady_state: zF = 2\.0 \(row 0\) must be finite"):
        column.steady_state(d=[1.0, 2.0, 1.0])
    with pytest.raises(ValueError, match=r"u = \[L_T, V_B\] must be finite and > 0"):
        column.steady_state(u=[float("nan"), 3.0])
    # The CLI shows the solver's own reason, not Equinox's framing around it.
    from distil_jax.errors import runtime_message

    try:
        jax.block_until_ready(dj.Column(tau_L=1.0).steady_state(u=jnp.array([0.1, 3.25])))
    except Exception as err:  # noqa: BLE001 - Equinox's runtime error type is private
        msg = runtime_message(err)
        assert msg.startswith("steady_state: ") and "\n" not in msg, msg
        assert "stack" not in msg and "EQX_ON_ERROR" not in msg, msg
    else:
        raise AssertionError("expected no steady state")


@pytest.mark.parametrize("which", ["default", "column_a"])
def test_conservation(which, column, column_a):
    col = column if which == "default" else column_a
    n = col.n_stages
    rng = np.random.default_rng(1)
    for z, u, d in _random_points(col, rng, 50):
        dz = np.asarray(_rhs(col, z, u, d))
        x, M = z[:n], z[n:]
        dx, dM = dz[:n], dz[n:]
        F, zF = d[0], d[1]
        D = 0.5 + 10.0 * (M[-1] - 0.5)
        B = 0.5 + 10.0 * (M[0] - 0.5)
        # total: d/dt ΣM = F − D − B
        np.testing.assert_allclose(dM.sum(), F - D - B, rtol=0, atol=1e-12)
        # component: d/dt Σ M x = Σ (M dx + x dM) = F z_F − D x_n − B x_1
        np.testing.assert_allclose(
            (M * dx + x * dM).sum(), F * zF - D * x[-1] - B * x[0], rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("which", ["default", "column_a"])
def test_jax_and_casadi_agree(which, column, column_a):
    col = column if which == "default" else column_a
    if which == "column_a":  # exercise the K2 term too
        col = eqx.tree_at(lambda c: c.lam, col, jnp.asarray(0.2))
    f = casadi_rhs(col)
    rng = np.random.default_rng(2)
    worst = 0.0
    for z, u, d in _random_points(col, rng, 100):
        a = np.asarray(_rhs(col, z, u, d))
        b = np.asarray(f(z, u, d)).ravel()
        worst = max(worst, np.max(np.abs(a - b)) / np.max(np.abs(a)))
    assert worst < 1e-12


def _simulate(col, z0, u, d, t1):
    term = diffrax.ODETerm(lambda t, z, args: col.rhs(z, u, d))
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Kvaerno5(),
        0.0,
        t1,
        0.01,
        z0,
        saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, t1, 201)),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
        max_steps=20000,
    )
    return sol.ys


def test_step_response_signs(column):
    z0 = column.steady_state()
    u0, d0 = column.u_nominal, column.d_nominal
    n = column.n_stages
    base = _simulate(column, z0, u0, d0, 30.0)[-1]
    more_L = _simulate(column, z0, u0 + jnp.array([0.02, 0.0]), d0, 30.0)[-1]
    more_V = _simulate(column, z0, u0 + jnp.array([0.0, 0.02]), d0, 30.0)[-1]
    # More reflux: purer top (x_n up) and less pure bottom (x_1 up).
    assert more_L[n - 1] > base[n - 1] and more_L[0] > base[0]
    # More boilup: the opposite.
    assert more_V[n - 1] < base[n - 1] and more_V[0] < base[0]


def test_open_loop_from_equimolar_stays_in_bounds(column):
    ys = np.asarray(
        _simulate(column, column.equimolar_state(), column.u_nominal, column.d_nominal, 200.0)
    )
    x = ys[:, : column.n_stages]
    assert np.all(x >= 0.0) and np.all(x <= 1.0)
    assert np.all(ys[:, column.n_stages :] > 0.0)
    assert abs(x[-1, 0] - 0.0087) < 5e-3  # on its way to the steady state


def test_jit_vmap_grad_and_finite_differences(column):
    rng = np.random.default_rng(3)
    zs = jnp.asarray(np.stack([p[0] for p in _random_points(column, rng, 8)]))
    u, d = column.u_nominal, column.d_nominal
    batched = jax.jit(jax.vmap(lambda z: column.rhs(z, u, d)))(zs)
    loop = jnp.stack([_rhs(column, z, u, d) for z in zs])
    np.testing.assert_allclose(batched, loop, rtol=1e-14, atol=1e-14)

    w = jnp.asarray(rng.normal(size=50))

    def scalar(u, alpha):
        c = eqx.tree_at(lambda c: c.alpha, column, alpha)
        return jnp.dot(w, c.rhs(zs[0], u, d))

    gu, galpha = jax.grad(scalar, argnums=(0, 1))(u, column.alpha)
    h = 1e-6
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (scalar(u + e, column.alpha) - scalar(u - e, column.alpha)) / (2 * h)
        np.testing.assert_allclose(gu[i], fd, rtol=1e-6)
    fd = (scalar(u, column.alpha + h) - scalar(u, column.alpha - h)) / (2 * h)
    np.testing.assert_allclose(galpha, fd, rtol=1e-6)


def test_measurements_and_temperatures(column):
    z = column.steady_state()
    d = column.d_nominal
    y = column.measurements(z, d)
    assert y.shape == (30,)
    names = column.measurement_names
    assert names[:3] == ("T1", "T2", "T3") and names[24] == "T25"
    assert names[25:] == ("F", "TF", "qF", "M1", "M25")
    T = column.temperatures(z)
    np.testing.assert_allclose(y[:25], (T - 341.9) / (357.4 - 341.9), rtol=1e-12)
    np.testing.assert_allclose(y[25:], [1.0, 0.5, 1.0, z[25], z[49]], rtol=1e-12)
    np.testing.assert_allclose(column.compositions_from_temperatures(T), z[:25], rtol=1e-12)
    assert column.state_names[0] == "x1" and column.state_names[-1] == "M25"


def test_stage_cost(column):
    z = column.equimolar_state()
    u = jnp.array([2.0, 3.0])
    expected = (
        (0.5 - 0.01) ** 2 + (0.5 - 0.99) ** 2 + 1e-3 * ((3.0 - 3.065) ** 2 + (2.0 - 2.564) ** 2)
    )
    np.testing.assert_allclose(column.stage_cost(z, u), expected, rtol=1e-14)


def test_default_parameters_match_spec(column):
    np.testing.assert_allclose(column.L0[: 13 - 1], 3.564)  # trays 2..13
    np.testing.assert_allclose(column.L0[13 - 1 :], 2.564)  # trays 14..24
    assert column.L0.shape == (23,)
    np.testing.assert_allclose(column.u_nominal, [2.564, 3.065])
    np.testing.assert_allclose(column.u_max, [2.75, 3.25])
    assert (column.n_stages, column.feed_stage) == (25, 13)
    assert float(column.alpha) == 1.75 and float(column.tau_L) == 0.063


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_stages=2, feed_stage=1), "n_stages must be >= 3"),
        (dict(n_stages=25.0), "n_stages must be an integer"),
        (dict(feed_stage=1), r"feed_stage must be an integer tray index in 2\.\.24"),
        (dict(feed_stage=25), r"feed_stage .* 2\.\.24"),
        (dict(alpha=1.0), r"'alpha' must be finite and > 1"),
        (dict(alpha="x"), r"'alpha' must be a number; got 'x'"),
        (dict(lam=float("nan")), r"'lam' must be finite; got nan"),
        (dict(alpha=0.5), r"'alpha' must be finite and > 1"),
        (dict(M0=0.0), r"'M0' must be finite and > 0"),
        (dict(M0=np.full(25, -0.1)), r"'M0' must be finite and > 0"),
        (dict(M0=np.ones(24)), r"M0 must have shape \(25,\)"),
        (dict(tau_L=0.0), r"'tau_L' must be finite and > 0"),
        (dict(D_s=-0.5), r"'D_s' must be finite and >= 0"),
        (dict(LT_nominal=-1.0), r"'LT_nominal' must be finite and >= 0"),
        (dict(L0=-1.0), r"'L0' must be finite and >= 0"),
        (dict(u_min=(0.0, 4.0)), "u_min must be <= u_max"),
        (dict(T_bL=360.0), "T_bH .* must exceed T_bL"),
        (dict(d_max=(1.2, 1.5, 1.0)), "0 <= z_F <= 1"),
        (dict(d_nominal=(5.0, 0.5, 1.0)), r"d_nominal must lie within \[d_min, d_max\]"),
        (dict(LT_nominal=5.0), r"nominal inputs .* must lie within \[u_min, u_max\]"),
        (dict(x_top_ref=2.0), r"'x_top_ref' must be finite and >= 0.0 and <= 1.0"),
        (dict(x_bottom_ref=-0.1), r"'x_bottom_ref' must be finite and >= 0.0"),
    ],
)
def test_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        dj.Column(**kwargs)


@pytest.mark.parametrize(
    "z, u, d, match",
    [
        (np.zeros(49), np.ones(2), np.ones(3), r"z must have shape \(50,\)"),
        (np.zeros((2, 50)), np.ones(2), np.ones(3), r"z must have shape \(50,\)"),
        (np.zeros(50), np.ones(3), np.ones(3), r"u must have shape \(2,\)"),
        (np.zeros(50), np.ones(2), np.ones(2), r"d must have shape \(3,\)"),
    ],
)
def test_bad_shapes(column, z, u, d, match):
    with pytest.raises(ValueError, match=match):
        column.rhs(z, u, d)


def test_stage_cost_measurements_and_start_state_check_their_inputs(column):
    z, u = column.equimolar_state(), column.u_nominal
    with pytest.raises(ValueError, match=r"z must have shape \(50,\)"):
        column.stage_cost(z[:10], u)
    with pytest.raises(ValueError, match=r"u must have shape \(2,\)"):
        column.stage_cost(z, np.ones(3))
    with pytest.raises(ValueError, match=r"x0 is a mole fraction and must lie in \[0, 1\]"):
        column.equimolar_state(2.0)
    # float32 input is computed in float64, like rhs.
    y = column.measurements(np.asarray(z, np.float32), np.asarray(column.d_nominal, np.float32))
    assert y.dtype == jnp.float64


def test_batch_methods_equal_the_per_member_ones(column, column_a):
    # Members as columns (the joint batch solve's layout): column b = the one-member method.
    rng = np.random.default_rng(7)
    for col in (column, column_a):
        pts = list(_random_points(col, rng, n=7))
        Z, U, D = (np.stack(a, axis=1) for a in zip(*pts, strict=True))
        dz = np.asarray(col.rhs_batch(Z, U, D))
        y = np.asarray(col.measurements_batch(Z, D))
        cost = np.asarray(col.stage_cost_batch(Z, U))
        assert dz.shape == Z.shape and y.shape == (col.n_measurements, 7) and cost.shape == (7,)
        for b, (z, u, d) in enumerate(pts):
            np.testing.assert_allclose(dz[:, b], np.asarray(col.rhs(z, u, d)), rtol=0, atol=1e-14)
            np.testing.assert_array_equal(y[:, b], np.asarray(col.measurements(z, d)))
            np.testing.assert_allclose(cost[b], float(col.stage_cost(z, u)), rtol=1e-15)


@pytest.mark.parametrize(
    "z, u, d",
    [
        (np.zeros((50,)), np.zeros((2, 1)), np.zeros((3, 1))),  # one member as a vector
        (np.zeros((50, 3)), np.zeros((2, 4)), np.zeros((3, 3))),  # B differs
        (np.zeros((3, 50)), np.zeros((2, 3)), np.zeros((3, 3))),  # members as rows
        (np.zeros((50, 0)), np.zeros((2, 0)), np.zeros((3, 0))),  # no member
    ],
)
def test_batch_methods_bad_shapes(column, z, u, d):
    with pytest.raises(ValueError, match=r"shape \(\d+, B\)"):
        column.rhs_batch(z, u, d)
