"""The offset-free policy κ_of (OffsetFreePolicy): the offset under mismatch goes to zero where a
static policy keeps one, the clamped integrators stay bounded under an unreachable
specification, gradients against finite differences, saving and the online forms."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax.closed_loop import SolverOptions, batch_objective, simulate
from distil_jax.disturbances import DisturbanceSequence
from distil_jax.offset_free import OffsetFreePolicy, clamp_excess, offset_free_from_static
from distil_jax.online import JitPolicy, NumpyPolicy, to_casadi
from distil_jax.policy import policy_with_params, trainable_params

NAMES = ["T1", "T5", "T10", "T16", "T21", "T25"]
TIGHT = SolverOptions(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12, max_steps=4096)


@pytest.fixture(scope="module")
def kappa_of(column):
    """κ_sel's trained network with two integrators built by hand: L_T integrates
    8·(T̄25 − 0.01) and V_B integrates −8·(T̄1 − 0.99). As T̄_i = 1 − x_i, without noise their
    steady state is the specification x_25 = 0.99, x_1 = 0.01 exactly."""
    sel, _ = dj.load_policy("results/paper/policies/sel", column)
    of = offset_free_from_static(
        sel, column, NAMES, controlled=[("T25", 8.0), ("T1", -8.0)], setpoints=[0.01, 0.99]
    )
    return sel, of


def _constant(d):
    return DisturbanceSequence(jnp.array([0.0, 1.0]), jnp.stack([d, d]))


def _run(column, policy, d, gain):
    ts = jnp.linspace(0.0, 240.0, 25)
    return simulate(column, policy, column.steady_state(), _constant(d), ts, gain_error=gain)


def test_the_untrained_policy_is_its_static_network(column, kappa_of):
    sel, of = kappa_of
    y = column.measurements(column.equimolar_state(), column.d_nominal)
    np.testing.assert_allclose(of(y), sel(y), rtol=1e-14)
    np.testing.assert_allclose(of.output(y, jnp.zeros(2)), sel(y), rtol=1e-14)
    # The default: no integral action until trained (G = g₀ = 0), r the nominal measurements.
    plain = OffsetFreePolicy(column, jax.random.PRNGKey(0), NAMES, width=5)
    y0 = column.measurements(column.steady_state(), column.d_nominal)
    assert np.all(np.asarray(plain.G) == 0) and np.all(np.asarray(plain.g0) == 0)
    np.testing.assert_allclose(plain.reference, np.asarray(y0)[[0, 4, 9, 15, 20, 24]], atol=1e-9)
    np.testing.assert_array_equal(plain.state_rhs(y, jnp.zeros(2)), jnp.zeros(2))


def test_the_offset_goes_to_zero_where_a_static_policy_keeps_one(column, kappa_of):
    # F −10 %, z_F −10 %, q_F 0.95 and the input-gain error [1.1, 0.9], no noise. The static
    # policy is the same module with G = g₀ = 0 (its integrators never move): the same compiled
    # closed loop, and κ_sel's function.
    _, of = kappa_of
    static = eqx.tree_at(lambda p: (p.G, p.g0), of, (jnp.zeros_like(of.G), jnp.zeros(2)))
    d, gain = jnp.array([0.9, 0.45, 0.95]), jnp.array([1.1, 0.9])
    ref = np.array([0.01, 0.99])
    err = {}
    for name, policy in (("static", static), ("offset-free", of)):
        sol = _run(column, policy, d, gain)
        err[name] = np.abs(np.asarray(sol.zs[-1][jnp.array([0, 24])]) - ref)
        if name == "static":
            np.testing.assert_array_equal(sol.cs, 0.0)
        else:
            assert np.all(np.abs(sol.cs[-1]) < of.c_max)  # an unclamped steady state
            g = of.controlled_variables(column.measurements(sol.zs[-1], d))
            assert np.all(np.abs(np.asarray(g)) < 1e-6)
    assert np.all(err["static"] > 4e-3)  # x_1 ≈ 0.0198, x_25 ≈ 0.9953
    assert np.all(err["offset-free"] < 2e-5)


def test_the_integrators_stay_bounded_under_an_unreachable_specification(column, kappa_of):
    # At nominal d under [1.1, 0.9] the boil-up reaching the plant is at most 0.9·3.25 = 2.925,
    # short of what x_1 = 0.01 needs: V_B's integrator is clamped and settles.
    _, of = kappa_of
    d = column.d_nominal
    sol = _run(column, of, d, jnp.array([1.1, 0.9]))
    g = np.asarray(jax.vmap(of.controlled_variables)(jax.vmap(column.measurements)(sol.zs, sol.ds)))
    bound = of.c_max + 0.1 * of.c_max + np.max(np.abs(g), axis=0) / of.anti_windup
    cs = np.asarray(sol.cs)
    assert cs[-1, 1] > of.c_max and float(sol.zs[-1, 0]) > 0.0115  # clamped, spec not reached
    assert np.all(np.abs(cs) <= bound)
    # Settled over the last 40 min, where a plain integrator of the same g (> 0.01 per minute)
    # would have moved by more than 0.4.
    assert g[-1, 1] > 0.01
    np.testing.assert_allclose(cs[-1], cs[-5], atol=1e-4)
    # With the coupling P, L_T's integrator holds g_L = P_LV g_V instead of g_L = 0: it gives up
    # some x_25 for x_1.
    coupled = eqx.tree_at(lambda p: p.P, of, jnp.array([[0.0, 1.0], [0.0, 0.0]]))
    sol_c = _run(column, coupled, d, jnp.array([1.1, 0.9]))
    g_c = np.asarray(coupled.controlled_variables(column.measurements(sol_c.zs[-1], d)))
    assert g_c[1] > 0.005 and abs(g_c[0] - g_c[1]) < 1e-5
    assert float(sol_c.zs[-1, 0]) < float(sol.zs[-1, 0]) and float(sol_c.zs[-1, 24]) < 0.9899
    # The clamp is zero inside the box, C¹ at its edge and of slope ≤ 1 beyond.
    c = jnp.array([-3.0, -1.05, -0.5, 0.0, 0.99, 1.05, 1.1, 3.0])
    w = clamp_excess(c, 1.0)
    np.testing.assert_allclose(w, [-1.95, -0.0125, 0, 0, 0, 0.0125, 0.05, 1.95], atol=1e-15)
    slope = jax.vmap(jax.grad(lambda x: clamp_excess(x, 1.0)))(c)
    np.testing.assert_allclose(slope, [1, 0.5, 0, 0, 0, 0.5, 1, 1], atol=1e-15)


def test_gradient_against_central_finite_differences(column, kappa_of):
    # One member from the equimolar state (its integrators run into the clamp within the
    # horizon) and one from the steady state under another d: every direction, and one along
    # the integral parameters alone (G, g₀, K, P act only through c).
    _, of = kappa_of
    small = offset_free_from_static(
        dj.MLPPolicy(column, jax.random.PRNGKey(4), names=["T5", "T21"], width=4),
        column,
        NAMES,
        controlled=[("T25", 8.0), ("T1", -8.0)],
        setpoints=[0.01, 0.99],
    )
    z0s = jnp.stack([column.equimolar_state(), column.steady_state()])
    ds = jnp.stack([column.d_nominal, column.d_nominal * jnp.array([1.1, 0.9, 0.95])])
    noises = jnp.zeros((2, column.n_measurements))
    params = trainable_params(small)

    def J(p):
        pol = policy_with_params(small, p)
        J, ok = batch_objective(column, pol, z0s, noises, ds, 2.0, options=TIGHT)
        return jnp.where(jnp.all(ok), jnp.sum(J), jnp.nan)

    g = eqx.filter_jit(jax.grad(J))(params)
    J_jit = eqx.filter_jit(J)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    v_all = jax.tree_util.tree_unflatten(
        tree, [jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    )
    zeros = jax.tree_util.tree_map(jnp.zeros_like, v_all)
    integral = eqx.tree_at(
        lambda p: (p.G, p.g0, p.K, p.P), zeros, (v_all.G, v_all.g0, v_all.K, v_all.P)
    )
    for v in (v_all, integral):
        along = lambda s, v=v: jax.tree_util.tree_map(lambda x, d: x + s * d, params, v)
        eps = 1e-5
        fd = (float(J_jit(along(eps))) - float(J_jit(along(-eps)))) / (2 * eps)
        pairs = zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v), strict=True)
        ad = sum(float(jnp.vdot(a, b)) for a, b in pairs)
        assert abs(ad) > 1e-8
        np.testing.assert_allclose(ad, fd, rtol=1e-5)  # the FD's own error is ~1e-6


def test_save_load_and_the_online_forms(tmp_path, column, kappa_of):
    _, of = kappa_of
    of = eqx.tree_at(
        lambda p: (p.g0, p.P), of, (of.g0 + jnp.array([0.1, -0.2]), jnp.array([[0, 0.5], [-1, 0]]))
    )
    dj.save_policy(tmp_path / "of", of, plant=column)
    loaded, meta = dj.load_policy(tmp_path / "of")
    assert type(loaded) is OffsetFreePolicy and meta["policy_class"] == "OffsetFreePolicy"
    assert (loaded.reference, loaded.c_max, loaded.anti_windup) == (
        of.reference,
        of.c_max,
        of.anti_windup,
    )
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(of), strict=True):
        np.testing.assert_array_equal(a, b)
    # The three online forms take the same RK4 step, from the equimolar state's measurements
    # (the integrators run into the clamp) down to the steady state's.
    y_start = np.asarray(column.measurements(column.equimolar_state(), column.d_nominal))
    y_end = np.asarray(column.measurements(column.steady_state(), column.d_nominal))
    fc = to_casadi(loaded)
    forms = (JitPolicy(loaded), NumpyPolicy(loaded))
    c = np.asarray(loaded.initial_controller_state())
    for s in np.linspace(0.0, 1.0, 8):
        y = (1 - s) * y_start + s * y_end
        u, c_next = (np.asarray(a).ravel() for a in fc(y, c))
        np.testing.assert_allclose(u, loaded.output(jnp.asarray(y), jnp.asarray(c)), atol=1e-13)
        for form in forms:
            np.testing.assert_allclose(form.state, c, rtol=0, atol=1e-12)
            np.testing.assert_allclose(form(y), u, rtol=0, atol=1e-13)
        c = c_next
    assert np.all(np.abs(c) < 3.0) and np.max(np.abs(c)) > loaded.c_max  # clamped, stable


def test_bad_arguments_are_refused(column):
    key = jax.random.PRNGKey(0)
    ref = [0.5] * 2
    make = lambda **kw: OffsetFreePolicy(column, key, ["T1", "T25"], width=3, reference=ref, **kw)
    with pytest.raises(ValueError, match="c_max must be a finite number > 0"):
        make(c_max=0.0)
    with pytest.raises(ValueError, match="anti_windup must be"):
        make(anti_windup=-1.0)
    with pytest.raises(ValueError, match="reference must be 2 finite values"):
        OffsetFreePolicy(column, key, ["T1", "T25"], width=3, reference=[0.5])
    with pytest.raises(ValueError, match="one \\(name, gain\\) per input \\(2\\)"):
        make(controlled=[("T1", 1.0)])
    with pytest.raises(ValueError, match="'T5' is not among"):
        make(controlled=[("T1", 1.0), ("T5", 1.0)])
    with pytest.raises(ValueError, match="setpoints need controlled"):
        make(setpoints=[0.0, 1.0])
    with pytest.raises(ValueError, match="coupling must have shape \\(2, 2\\)"):
        make(coupling=[1.0, 0.0])
    with pytest.raises(ValueError, match="must include the static policy's measurements"):
        offset_free_from_static(dj.MLPPolicy(column, key, ["T5"], width=2), column, ["T1"])
