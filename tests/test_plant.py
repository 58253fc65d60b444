"""The plant interface: a user-defined plant runs through the closed loop like the column."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj


class Tank(dj.AbstractPlant):
    """A gravity-drained tank: A dh/dt = q_in − k·d·√h, measured level, level set point."""

    area: jax.Array
    k: jax.Array
    h_ref: jax.Array
    u_nominal: jax.Array
    u_min: jax.Array
    u_max: jax.Array
    d_nominal: jax.Array
    d_min: jax.Array
    d_max: jax.Array
    state_names: ClassVar[tuple[str, ...]] = ("h",)
    input_names: ClassVar[tuple[str, ...]] = ("q_in",)
    disturbance_names: ClassVar[tuple[str, ...]] = ("valve",)
    measurement_names: ClassVar[tuple[str, ...]] = ("h", "valve")

    def __init__(self):
        self.area, self.k, self.h_ref = jnp.asarray(2.0), jnp.asarray(0.5), jnp.asarray(1.0)
        self.u_nominal, self.u_min, self.u_max = (jnp.asarray([v]) for v in (0.5, 0.0, 1.0))
        self.d_nominal, self.d_min, self.d_max = (jnp.asarray([v]) for v in (1.0, 0.8, 1.2))

    def dynamics(self, z, u, d, ops):
        return ops.concat([(u[0] - self.k * d[0] * ops.sqrt(z[0])) / self.area])

    def outputs(self, z, d, ops):
        return ops.concat([z[0], d[0]])

    def cost(self, z, u, ops):
        return (z[0] - self.h_ref) ** 2 + 1e-3 * (u[0] - self.u_nominal[0]) ** 2

    def is_physical(self, z):
        return jnp.all(jnp.isfinite(z)) & jnp.all(z > 0)

    def initial_state(self):
        return jnp.asarray([0.5])


class Level(dj.AbstractPolicy):
    """u = u⁰ + K (h_ref − h), clipped into the bounds."""

    selection: dj.MeasurementSelection
    gain: jax.Array

    def __call__(self, y):
        return jnp.clip(0.5 + self.gain * (1.0 - self.selection(y)), 0.0, 1.0)


@pytest.fixture
def tank():
    return Tank()


def test_a_user_plant_has_the_derived_interface(tank):
    assert (tank.n_states, tank.n_inputs, tank.n_disturbances, tank.n_measurements) == (1, 1, 1, 2)
    z, u, d = jnp.asarray([1.0]), tank.u_nominal, tank.d_nominal
    np.testing.assert_allclose(tank.rhs(z, u, d), [0.0], atol=1e-15)
    np.testing.assert_allclose(tank.measurements(z, d), [1.0, 1.0])
    assert float(tank.stage_cost(jnp.asarray([1.5]), u)) == pytest.approx(0.25)
    np.testing.assert_allclose(tank.steady_state(), [1.0], rtol=1e-10)
    np.testing.assert_allclose(tank.steady_state(d=jnp.asarray([1.2])), [(0.5 / 0.6) ** 2])
    # The batch forms (members as columns) default to vmap of the single-member methods.
    Z = jnp.asarray([[0.5, 1.0, 2.0]])
    U, D = jnp.full((1, 3), 0.4), jnp.full((1, 3), 1.1)
    expect = np.stack([tank.rhs(Z[:, b], U[:, b], D[:, b]) for b in range(3)], axis=1)
    np.testing.assert_allclose(tank.rhs_batch(Z, U, D), expect, rtol=1e-15)
    assert tank.stage_cost_batch(Z, U).shape == (3,)
    assert tank.measurements_batch(Z, D).shape == (2, 3)
    assert tank.noise_std_bound()[0].shape == (2,)
    assert np.all(tank.noise_std_bound()[0] == 0)


def test_a_user_plant_gets_clear_errors(tank):
    with pytest.raises(ValueError, match=r"u must have shape \(1,\) = \[q_in\]"):
        tank.rhs(jnp.asarray([1.0]), jnp.ones(2), tank.d_nominal)
    with pytest.raises(ValueError, match=r"z0: state 0 is not physical"):
        dj.simulate(tank, _level(tank), jnp.asarray([-1.0]), tank.d_nominal, jnp.array([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"valve = nan \(row 0\) must be finite"):
        tank.check_disturbance_values(jnp.asarray([jnp.nan]))
    with pytest.raises(ValueError, match=r"gain_error must have shape \(1,\)"):
        dj.simulate(
            tank,
            _level(tank),
            tank.initial_state(),
            tank.d_nominal,
            jnp.array([0.0, 1.0]),
            gain_error=jnp.ones(2),
        )

    class Incomplete(dj.AbstractPlant):
        state_names: ClassVar[tuple[str, ...]] = ("h",)

    with pytest.raises(TypeError):
        Incomplete()


def _level(tank, gain=2.0):
    return Level(dj.select_measurements(tank, ["h"]), jnp.asarray(gain))


def test_a_user_plant_in_the_continuous_and_sampled_closed_loop(tank):
    policy = _level(tank)
    ts = jnp.linspace(0.0, 30.0, 7)
    sol = dj.simulate(tank, policy, tank.initial_state(), tank.d_nominal, ts, cost_start=None)
    assert bool(sol.ok) and sol.zs.shape == (7, 1) and sol.us.shape == (7, 1)
    assert sol.cs.shape == (7, 0)
    assert abs(float(sol.zs[-1, 0]) - 1.0) < 0.05  # P control settles near the set point
    res = dj.simulate_sampled(tank, policy, tank.d_nominal, tank.initial_state(), 30.0, dt=0.5)
    assert res.z.shape == (61, 1)
    np.testing.assert_allclose(res.z[-1], sol.zs[-1], atol=5e-3)
    # A batch is one joint solve or a vmap of solves; both agree with single runs.
    z0s = jnp.asarray([[0.5], [1.5], [0.8]])
    for batching in ("joint", "vmap"):
        opts = dj.SolverOptions(batching=batching)
        sols = dj.simulate_batch(tank, policy, z0s, tank.d_nominal, ts, options=opts)
        for b in range(3):
            one = dj.simulate(tank, policy, z0s[b], tank.d_nominal, ts)
            np.testing.assert_allclose(sols.zs[b], one.zs, rtol=1e-5)
    J, ok = dj.batch_objective(tank, policy, z0s, jnp.zeros((3, 2)), jnp.ones((3, 1)), 5.0)
    assert J.shape == (3,) and bool(jnp.all(ok))


def test_mlp_and_stateful_policies_fit_any_plant(tank, key):
    for policy in (
        dj.MLPPolicy(tank, key, names=["h"], width=4),
        dj.StatefulMLPPolicy(tank, key, names=["h"], width=4, n_memory=1),
    ):
        u = policy(tank.measurements(tank.initial_state(), tank.d_nominal))
        assert u.shape == (1,)
        # "nominal" output bias: u = u⁰ at the hidden units' midpoint
        assert 0.0 < float(u[0]) < 1.0
        sol = dj.simulate(
            tank, policy, tank.initial_state(), tank.d_nominal, jnp.linspace(0, 5.0, 3)
        )
        assert bool(sol.ok) and sol.cs.shape == (3, policy.n_controller_states)


def test_a_stateful_policy_integrates_its_states(tank, key):
    policy = dj.StatefulMLPPolicy(tank, key, names=["h"], width=4, n_memory=2, memory_scale=1.0)
    ts = jnp.linspace(0.0, 10.0, 5)
    sol = dj.simulate(tank, policy, tank.initial_state(), tank.d_nominal, ts, cost_start=None)
    assert float(jnp.max(jnp.abs(sol.cs[-1] - sol.cs[0]))) > 1e-3
    # Its applied inputs are output(y, c) at the saved states.
    y = jax.vmap(tank.measurements)(sol.zs, sol.ds)
    np.testing.assert_allclose(sol.us, jax.vmap(policy.output)(y, sol.cs), rtol=1e-12)
    # Joint batch solve: the same states (to the tolerance) as single runs.
    z0s = jnp.asarray([[0.5], [1.5]])
    sols = dj.simulate_batch(tank, policy, z0s, tank.d_nominal, ts, cost_start=None)
    one = dj.simulate(tank, policy, z0s[1], tank.d_nominal, ts, cost_start=None)
    np.testing.assert_allclose(sols.cs[1], one.cs, rtol=1e-5, atol=1e-8)
    # The sampled-data loop integrates c as well, driven by the held measurement.
    res = dj.simulate_sampled(tank, policy, tank.d_nominal, tank.initial_state(), 10.0, dt=0.1)
    np.testing.assert_allclose(res.c[-1], sol.cs[-1], rtol=1e-2)


def test_a_static_policy_costs_nothing_extra(column, key):
    # No controller states: the augmented state is [z, J, J_c] exactly as before.
    policy = dj.MLPPolicy(column, key, names=["T5", "T20"], width=4)
    assert policy.n_controller_states == 0
    assert policy.initial_controller_state().shape == (0,)
    y = column.measurements(column.equimolar_state(), column.d_nominal)
    assert jnp.array_equal(policy.output(y, jnp.zeros(0)), policy(y))
    from distil_jax.policy import trainable_params

    assert eqx.tree_equal(trainable_params(policy), eqx.filter(policy, eqx.is_inexact_array))


def test_a_run_too_long_to_hold_is_refused_before_any_work(tank):
    from distil_jax.closed_loop import sample_times

    assert sample_times(0.0, 1.2, 0.5).tolist() == [0.0, 0.5, 1.0, 1.2]
    for t_end in (1e9, 1e300):
        with pytest.raises(ValueError, match="samples, more than the 10,000,000 a run may have"):
            dj.simulate_sampled(tank, _level(tank), tank.d_nominal, tank.initial_state(), t_end)


def test_column_steady_state_needs_non_negative_flows(column):
    # With no feed the balances have a root at x = 0 whose bottoms flow is negative: refused.
    z = column.steady_state()
    assert bool(column.is_physical_steady_state(z, column.u_nominal, column.d_nominal))
    n = column.n_stages
    low_bottoms = z.at[n].set(column.M0[0] - 0.06)  # B = B_s + K_B (M_1 − M0_1) = −0.1
    assert bool(column.is_physical(low_bottoms))
    assert not bool(
        column.is_physical_steady_state(low_bottoms, column.u_nominal, column.d_nominal)
    )
    with pytest.raises(Exception, match="no physical steady state found"):
        column.steady_state(d=jnp.asarray([0.0, 0.5, 1.0]))
