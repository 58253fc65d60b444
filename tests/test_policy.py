"""The policy module: the paper's MLP policy (SPEC §4) and the abstract interface."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax.policy import AbstractPolicy, MLPPolicy, policy_with_params, trainable_params


def _random_y(key, column, n=64):
    """Plausible candidate measurements, widened beyond the physical range."""
    y = column.measurements(column.equimolar_state(), column.d_nominal)
    return y + jax.random.normal(key, (n, y.shape[0])) * 2.0


def test_output_within_paper_bounds_for_any_parameters(column, key):
    k1, k2, k3 = jax.random.split(key, 3)
    pol = MLPPolicy(column, k1)
    # Large random parameters saturate the sigmoids; u must still lie in [½u_max, u_max].
    params = jax.tree_util.tree_map(
        lambda x: 50 * jax.random.normal(k2, x.shape), trainable_params(pol)
    )
    big = policy_with_params(pol, params)
    ys = _random_y(k3, column)
    for p in (pol, big):
        u = jax.vmap(p)(ys)
        assert u.shape == (64, 2)
        u_max = np.asarray(column.u_max)
        assert np.all(np.asarray(u) >= 0.5 * u_max) and np.all(np.asarray(u) <= u_max)


def test_formula_matches_paper(column, key):
    pol = MLPPolicy(column, key, names=["T5", "T10", "F"], width=7)
    k = jax.random.PRNGKey(3)
    pol = eqx.tree_at(lambda p: p.H, pol, jax.random.normal(k, (3,)))
    y = _random_y(key, column, 1)[0]
    zeta = y[jnp.array([4, 9, 25])]
    sig = jax.nn.sigmoid
    expected = (
        0.5 * column.u_max * (1 + sig(pol.W1 @ sig(pol.W0 @ (pol.H * zeta) + pol.b0) + pol.b1))
    )
    np.testing.assert_allclose(pol(y), expected, rtol=1e-14)


def test_initialisation_glorot_zero_bias_unit_gain(column, key):
    pol = MLPPolicy(column, key, width=150)
    assert pol.W0.shape == (150, 30) and pol.W1.shape == (2, 150)
    np.testing.assert_array_equal(pol.H, np.ones(30))
    np.testing.assert_array_equal(pol.b0, 0.0)
    # b1 puts the output at u⁰ when the hidden units sit at their midpoint 0.5
    mid = 0.5 * column.u_max * (1 + jax.nn.sigmoid(pol.W1 @ jnp.full(150, 0.5) + pol.b1))
    np.testing.assert_allclose(mid, column.u_nominal, rtol=1e-12)
    zero = MLPPolicy(column, key, width=150, output_bias="zero")
    np.testing.assert_array_equal(zero.b1, 0.0)
    with pytest.raises(ValueError, match="output_bias must be 'nominal' or 'zero'"):
        MLPPolicy(column, key, output_bias="mean")
    lim0, lim1 = np.sqrt(6 / 180), np.sqrt(6 / 152)
    assert np.abs(pol.W0).max() <= lim0 and np.abs(pol.W0).max() > 0.9 * lim0
    assert np.abs(pol.W1).max() <= lim1
    # Same key, same policy; another key, another one.
    assert np.array_equal(MLPPolicy(column, key, width=150).W0, pol.W0)
    assert not np.array_equal(MLPPolicy(column, jax.random.PRNGKey(1), width=150).W0, pol.W0)


def test_selection_by_name_ignores_other_measurements(column, key):
    names = ["T5", "T10", "T16", "T21"]
    pol = MLPPolicy(column, key, names=names, width=150)
    assert pol.measurement_names == tuple(names) and pol.n_inputs == 4
    y = _random_y(key, column, 1)[0]
    mask = np.ones(30, bool)
    mask[[4, 9, 15, 20]] = False
    y2 = y.at[np.flatnonzero(mask)].add(3.0)
    np.testing.assert_array_equal(pol(y), pol(y2))
    assert not np.array_equal(pol(y), pol(y.at[4].add(3.0)))


def test_u_max_is_not_a_parameter(column, key):
    pol = MLPPolicy(column, key)
    leaves = jax.tree_util.tree_leaves(trainable_params(pol))
    assert sum(x.size for x in leaves) == 30 + 30 * 30 + 30 + 2 * 30 + 2
    grads = eqx.filter_grad(
        lambda p: jnp.sum(p(column.measurements(column.equimolar_state(), column.d_nominal)))
    )(pol)
    assert grads.H.shape == (30,)


def test_bad_inputs_raise(column, key):
    with pytest.raises(ValueError, match="width must be a positive integer"):
        MLPPolicy(column, key, width=0)
    with pytest.raises(ValueError, match="width must be a positive integer"):
        MLPPolicy(column, key, width=-3)
    with pytest.raises(ValueError, match="unknown measurement name"):
        MLPPolicy(column, key, names=["T5", "T99"])
    with pytest.raises(ValueError, match="empty"):
        MLPPolicy(column, key, names=[])
    pol = MLPPolicy(column, key)
    with pytest.raises(ValueError, match=r"full candidate-measurement vector of shape \(30,\)"):
        pol(jnp.zeros(4))


def test_abstract_policy_interface(column, key, make_proportional):
    with pytest.raises(TypeError):
        AbstractPolicy()  # abstract

    p = make_proportional(["T5", "T21"], [0.1, -0.1])  # conftest: only __call__
    assert p.measurement_names == ("T5", "T21") and p.n_inputs == 2
    assert p(jnp.zeros(30)).shape == (2,)
    # The default batch form (members as columns) is a vmap of __call__.
    ys = jax.random.uniform(key, (30, 5))
    np.testing.assert_array_equal(p.batch(ys), jnp.stack([p(ys[:, b]) for b in range(5)], 1))


@pytest.mark.parametrize("names", [None, ["T5", "T10", "T16", "T21"], ["M25", "T3", "F"]])
def test_mlp_batch_equals_per_column_calls(column, key, names):
    pol = MLPPolicy(column, key, names=names, width=7)
    pol = eqx.tree_at(lambda p: p.H, pol, jax.random.uniform(key, pol.H.shape, minval=-2, maxval=2))
    ys = jax.random.uniform(jax.random.fold_in(key, 1), (30, 9), minval=-1.0, maxval=2.0)
    us = pol.batch(ys)
    assert us.shape == (2, 9)
    for b in range(9):
        np.testing.assert_allclose(us[:, b], pol(ys[:, b]), rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match=r"shape \(30, B\)"):
        pol.batch(ys.T)
    with pytest.raises(ValueError, match=r"shape \(30, B\)"):
        pol.batch(ys[:, 0])
