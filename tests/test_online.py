"""Online forms of a trained policy: NumPy evaluation and the CasADi export."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax.measurements import NoiseModel, select_measurements
from distil_jax.online import NumpyPolicy, to_casadi
from distil_jax.policy import AbstractPolicy, MLPPolicy


def _trained_like(policy, key):
    """Perturb every weight so that H ≠ 1 and the biases ≠ their initial values."""
    leaves, tree = jax.tree_util.tree_flatten(policy)
    keys = jax.random.split(key, len(leaves))
    leaves = [
        x + 0.3 * jax.random.normal(k, x.shape)
        if isinstance(x, jax.Array) and x.dtype == float
        else x
        for x, k in zip(leaves, keys, strict=True)
    ]
    return jax.tree_util.tree_unflatten(tree, leaves)


@pytest.fixture(scope="module", params=["all", "sel"])
def policy(request, column):
    if request.param == "all":
        p = MLPPolicy(column, jax.random.PRNGKey(0))
    else:
        p = MLPPolicy(column, jax.random.PRNGKey(1), names=["T5", "T10", "T16", "T21"], width=150)
    return _trained_like(p, jax.random.PRNGKey(7))


def _measurement_vectors(column, n=20):
    z = column.steady_state()
    y0 = np.asarray(column.measurements(z, column.d_nominal))
    noise = np.asarray(NoiseModel(column).sample(jax.random.PRNGKey(3), (n,)))
    wide = np.random.default_rng(0).uniform(-3, 3, (5, y0.size))  # saturating arguments
    return np.concatenate([y0 + noise, wide])


def test_numpy_policy_equals_jax_policy(column, policy):
    f = NumpyPolicy(policy)
    ref = jax.jit(jax.vmap(policy))
    ys = _measurement_vectors(column)
    expected = np.asarray(ref(jnp.asarray(ys)))
    got = np.stack([f(y) for y in ys])
    assert got.shape == expected.shape == (ys.shape[0], 2)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13)
    assert not np.allclose(got[0], got[1])  # the inputs really reach the output
    # A list works; a wrong shape is refused before any work.
    np.testing.assert_allclose(f(list(ys[0])), expected[0], rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match=r"shape \(30,\); got shape \(4,\)"):
        f(np.zeros(4))
    # The weights are copied at construction: a policy whose leaves are NumPy arrays, changed in
    # place afterwards, does not change the NumPy form.
    leaves = {name: np.array(getattr(policy, name)) for name in ("H", "W0", "b0", "W1", "b1")}
    held = eqx.tree_at(lambda p: [getattr(p, k) for k in leaves], policy, list(leaves.values()))
    g = NumpyPolicy(held)
    for a in leaves.values():
        a[...] = 0.0
    np.testing.assert_allclose(g(ys[0]), expected[0], rtol=0, atol=1e-13)
    assert repr(f).startswith(f"NumpyPolicy({policy.n_inputs} inputs, width {policy.width}:")


def test_unread_measurements_are_ignored(column):
    policy = MLPPolicy(column, jax.random.PRNGKey(1), names=["T5", "T10", "T16", "T21"], width=8)
    f = NumpyPolicy(policy)
    y = _measurement_vectors(column)[0]
    read = set(policy.selection.indices)
    unread = [i for i in range(y.size) if i not in read]
    assert len(unread) == 26
    y_nan = y.copy()
    y_nan[unread] = np.nan
    np.testing.assert_array_equal(f(y_nan), f(y))


def test_casadi_export_equals_jax_policy(column, policy):
    fc = to_casadi(policy)
    ys = _measurement_vectors(column)
    expected = np.asarray(jax.vmap(policy)(jnp.asarray(ys)))
    got = np.stack([np.asarray(fc(y)).ravel() for y in ys])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13)
    assert fc.name_in() == ["y"] and fc.name_out() == ["u"]


def test_other_policies_are_refused(column):
    class Constant(AbstractPolicy):
        selection: object

        def __call__(self, y):
            return jnp.array([2.7, 3.2]) + 0.0 * self.selection(y).sum()

    p = Constant(select_measurements(column, ["T1"]))
    with pytest.raises(TypeError, match="MLPPolicy; got Constant"):
        NumpyPolicy(p)
    with pytest.raises(TypeError, match="MLPPolicy"):
        to_casadi(p)
