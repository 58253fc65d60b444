"""Online forms of a trained static policy: jitted, NumPy and the CasADi export (the stateful
forms: tests/test_stateful.py)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax.measurements import NoiseModel, select_measurements
from distil_jax.online import JitPolicy, NumpyPolicy, to_casadi, use_synchronous_dispatch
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
    with pytest.raises(TypeError, match="MLPPolicy and StatefulMLPPolicy; got Constant"):
        NumpyPolicy(p)
    with pytest.raises(TypeError, match="MLPPolicy"):
        to_casadi(p)


def test_jit_policy_equals_jax_policy_and_never_recompiles(column, policy):
    f = JitPolicy(policy)
    ys = _measurement_vectors(column)
    expected = np.asarray(jax.vmap(policy)(jnp.asarray(ys)))
    got = np.stack([f(y) for y in ys])
    assert isinstance(got, np.ndarray) and got.dtype == np.float64
    u = f(ys[0])
    u[0] = -1.0  # a new, writable array each call
    np.testing.assert_allclose(f(ys[0]), expected[0], rtol=0, atol=1e-13)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13)
    np.testing.assert_allclose(f(list(ys[0])), expected[0], rtol=0, atol=1e-13)
    # A wrong shape is refused before the call: it would otherwise trigger a new compilation.
    with pytest.raises(ValueError, match=r"shape \(30,\); got shape \(29,\)"):
        f(np.zeros(29))
    assert f._fn._cache_size() == 1
    assert repr(f).startswith(f"JitPolicy({policy.n_inputs} inputs:")


def test_jit_policy_takes_any_policy_and_copies_its_weights(column):
    class Linear(AbstractPolicy):
        selection: object
        w: jax.Array

        def __call__(self, y):
            return jnp.array([2.7, 3.2]) + self.w * self.selection(y).sum()

    w = np.array([0.01, -0.02])
    p = Linear(select_measurements(column, ["T1", "T2"]), w)
    with pytest.raises(ValueError, match="n_candidates .* must be a positive integer; got None"):
        JitPolicy(p)
    f = JitPolicy(p, n_candidates=column.n_measurements)
    y = _measurement_vectors(column)[0]
    expected = np.array([2.7, 3.2]) + w * (y[0] + y[1])
    w[:] = 0.0  # the jitted form holds its own copy of the weights
    np.testing.assert_allclose(f(y), expected, rtol=0, atol=1e-15)
    with pytest.raises(TypeError, match="AbstractPolicy; got function"):
        JitPolicy(lambda y: y)

    class Scalar(Linear):
        def __call__(self, y):
            return jnp.sum(y)

    with pytest.raises(ValueError, match=r"return a vector of inputs; it returned \(\)"):
        JitPolicy(Scalar(p.selection, p.w), n_candidates=column.n_measurements)
    # A static policy has no states: state is empty, reset does nothing, dt plays no part.
    assert f.state.shape == (0,) and f.n_controller_states == 0
    f.reset()
    np.testing.assert_allclose(f(y), expected, rtol=0, atol=1e-15)


def test_use_synchronous_dispatch_refuses_once_jax_has_started():
    # This test process has long created JAX's CPU backend: the flag would be ignored.
    with pytest.raises(RuntimeError, match="must run before JAX's first computation"):
        use_synchronous_dispatch()


def test_use_synchronous_dispatch_in_a_fresh_process():
    import subprocess
    import sys

    code = (
        "import distil_jax as dj, numpy as np, jax\n"
        "dj.online.use_synchronous_dispatch()\n"
        "col = dj.Column()\n"
        "f = dj.JitPolicy(dj.MLPPolicy(col, jax.random.PRNGKey(0)))\n"
        "u = f(np.asarray(col.measurements(col.steady_state(), col.d_nominal)))\n"
        "print(jax.config.read('jax_cpu_enable_async_dispatch'), u.shape)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["False", "(2,)"]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_measurements_the_policy_reads_are_refused(column, bad):
    policy = MLPPolicy(column, jax.random.PRNGKey(1), names=["T5", "T10", "T16", "T21"], width=8)
    y = _measurement_vectors(column)[0]
    y_bad = y.copy()
    y_bad[9] = bad  # T10
    forms = {"numpy": NumpyPolicy(policy), "jit": JitPolicy(policy)}
    for form in forms.values():
        with pytest.raises(ValueError, match=rf"measurement T10 \(entry 9\) is {bad}: .*refused"):
            form(y_bad)
        np.testing.assert_allclose(form(y), policy(y), rtol=0, atol=1e-13)  # still usable
