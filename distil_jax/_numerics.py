"""Numerical set-up shared by every JAX module of the package.

Importing this module turns on float64 in JAX (``jax_enable_x64``): the column's compositions
reach 1e-3 of their bounds and the objective is a sum of squares of such small numbers, so the
model and its gradients are computed in double precision throughout.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def is_concrete(value) -> bool:
    """True unless ``value`` (or a leaf of it) is a JAX tracer, i.e. its number is known now."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(value))


def as_f64(value, shape: tuple[int, ...], name: str, *, broadcast: bool = False):
    """``value`` as a float64 JAX array of ``shape``; ValueError naming ``name`` otherwise."""
    arr = jnp.asarray(value, dtype=jnp.float64)
    if broadcast and arr.shape == ():
        arr = jnp.full(shape, arr)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got shape {arr.shape}.")
    if is_concrete(arr) and not np.all(np.isfinite(np.asarray(arr))):
        raise ValueError(f"{name} must be finite; got {value!r}.")
    return arr
