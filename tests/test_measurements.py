"""Measurement selection and the noise model (SPEC §3)."""

import jax
import numpy as np
import pytest
from scipy import stats

import distil_jax as dj


def test_selection_by_name(column):
    sel = dj.select_measurements(column, ["T5", "T10", "T16", "T21"])
    assert sel.indices == (4, 9, 15, 20) and len(sel) == 4
    y = np.arange(30.0)
    np.testing.assert_array_equal(sel(y), [4.0, 9.0, 15.0, 20.0])
    np.testing.assert_array_equal(sel(np.stack([y, y + 1])), [[4, 9, 15, 20], [5, 10, 16, 21]])
    assert dj.select_measurements(column).names == column.measurement_names
    sel = dj.select_measurements(column, ["qF", "F", "M25"])
    assert sel.indices == (27, 25, 29)


@pytest.mark.parametrize(
    "names, match",
    [
        (["T5", "T26"], r"unknown measurement name\(s\) \['T26'\]; valid names are T1, T2"),
        (["T5", "x5"], r"unknown .*'x5'"),
        (["T5", "T5", "F"], r"duplicate measurement name\(s\) \['T5'\]"),
        ([], "empty"),
        ("T5", "list of names"),
    ],
)
def test_selection_errors(column, names, match):
    with pytest.raises(ValueError, match=match):
        dj.select_measurements(column, names)


def test_noise_statistics_and_bounds(column):
    noise = dj.NoiseModel(column)
    eta = np.asarray(noise.sample(jax.random.PRNGKey(0), (100_000,)))
    assert eta.shape == (100_000, 30)
    is_T = np.r_[np.ones(25, bool), False, True, False, False, False]
    # std of N(0, σ) truncated at ±b: σ·sqrt(1 − 2φ(c)c/(2Φ(c)−1)), c = b/σ
    for mask, sigma, bound in ((is_T, 0.015, 0.05), (~is_T, 0.03, 0.1)):
        sub = eta[:, mask]
        assert np.all(np.abs(sub) <= bound)
        assert np.max(np.abs(sub)) > 0.98 * bound  # the truncation is reached
        expected = stats.truncnorm(-bound / sigma, bound / sigma, scale=sigma).std()
        np.testing.assert_allclose(sub.std(axis=0), expected, rtol=0.02)
        np.testing.assert_allclose(sub.mean(axis=0), 0.0, atol=5 * expected / np.sqrt(1e5))
    # In kelvin the temperature bound is ±0.775 K (Table 3).
    np.testing.assert_allclose(0.05 * (357.4 - 341.9), 0.775)
    np.testing.assert_allclose(np.asarray(noise.std)[is_T], 0.015)


def test_sample_shape_may_be_an_int(column):
    nm = dj.NoiseModel(column)
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(nm.sample(key, 5), nm.sample(key, (5,)))
    assert nm.extreme(key, 4).shape == (4, 30) and nm.zeros(3).shape == (3, 30)
    with pytest.raises(ValueError, match="shape must be an int or a tuple of ints"):
        nm.sample(key, (2.5,))


def test_same_key_same_sample(column):
    noise = dj.NoiseModel(column)
    k = jax.random.PRNGKey(7)
    np.testing.assert_array_equal(noise.sample(k, (3,)), noise.sample(k, (3,)))
    assert not np.allclose(noise.sample(k, (3,)), noise.sample(jax.random.PRNGKey(8), (3,)))


def test_extreme_noise(column):
    noise = dj.NoiseModel(column)
    eta = np.asarray(noise.extreme(jax.random.PRNGKey(1), (50,)))
    np.testing.assert_allclose(np.abs(eta), np.broadcast_to(np.asarray(noise.bound), eta.shape))
    assert (eta > 0).any() and (eta < 0).any()
    np.testing.assert_array_equal(noise.zeros((2,)), np.zeros((2, 30)))


def test_noise_model_of_other_column(column_a):
    noise = dj.NoiseModel(column_a)
    assert noise.size == 46
    with pytest.raises(ValueError, match="std must be a 1-D array"):
        dj.NoiseModel(std=0.1, bound=0.2)
    with pytest.raises(ValueError, match="bound must have shape"):
        dj.NoiseModel(std=np.ones(3), bound=np.ones(4))
