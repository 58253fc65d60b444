"""Candidate measurements, their selection by name, and the measurement noise (paper Table 3).

The policy sees ``col.measurements(z, d) + η`` (then the entries it selects). ``η`` is additive,
independent per entry, truncated normal: temperatures (in T̄ units) σ = 0.015, |η| ≤ 0.05
(i.e. σ = 0.015·(T_bH − T_bL) K truncated at ±0.775 K); the flow F, the liquid fraction q_F and
the holdups σ = 0.03, |η| ≤ 0.1. T̄_F is a temperature and gets the temperature noise. In
training the noise of a trajectory is drawn once and held (a constant bias).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._numerics import as_f64
from .plant import AbstractPlant

__all__ = ["MeasurementSelection", "NoiseModel", "select_measurements"]


class MeasurementSelection(eqx.Module):
    """A subset of the candidate measurements, by name, in the order given.

    ``indices`` are positions in ``plant.measurement_names``; ``sel(y)`` picks them from a
    (…, n_measurements) array.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    indices: tuple[int, ...] = eqx.field(static=True)

    def __call__(self, y: Float[Array, "... m"]) -> Float[Array, "... k"]:
        return jnp.asarray(y)[..., jnp.asarray(self.indices)]

    def __len__(self) -> int:
        return len(self.indices)


def select_measurements(
    plant: AbstractPlant, names: Sequence[str] | None = None
) -> MeasurementSelection:
    """Measurement selection by names (e.g. ``["T5", "T10", "T16", "T21"]``); all if None.

    Raises ValueError for an empty selection, an unknown name (listing the valid ones) or a
    duplicate.
    """
    valid = plant.measurement_names
    if names is None:
        names = valid
    if isinstance(names, str):
        raise ValueError(f"measurement names must be a list of names, not the string {names!r}.")
    names = tuple(names)
    if not names:
        raise ValueError("measurement selection is empty; give at least one name.")
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise ValueError(
            f"unknown measurement name(s) {unknown}; valid names are {', '.join(valid)}."
        )
    seen: set[str] = set()
    dups = [n for n in names if n in seen or seen.add(n)]
    if dups:
        raise ValueError(f"duplicate measurement name(s) {sorted(set(dups))} in the selection.")
    return MeasurementSelection(names=names, indices=tuple(valid.index(n) for n in names))


def _shape(shape) -> tuple[int, ...]:
    """A sample shape: an int n is ``(n,)``; anything else must be a tuple of ints >= 0."""
    if isinstance(shape, numbers.Integral) and not isinstance(shape, bool):
        shape = (int(shape),)
    if not (
        isinstance(shape, tuple)
        and all(isinstance(k, numbers.Integral) and not isinstance(k, bool) for k in shape)
        and all(k >= 0 for k in shape)
    ):
        raise ValueError(f"shape must be an int or a tuple of ints >= 0; got {shape!r}.")
    return tuple(int(k) for k in shape)


class NoiseModel(eqx.Module):
    """Independent truncated-normal additive noise on the candidate measurements (paper §4.2.2).

    ``std`` and ``bound`` are in the units the policy sees (T̄ for temperatures). ``sample`` draws
    η = σ·ξ with ξ ~ N(0, 1) truncated to ±bound/σ (``jax.random.truncated_normal``);
    ``extreme`` puts every entry at ±bound with random signs (the mis-specified-noise study).
    """

    std: Float[Array, " m"]
    bound: Float[Array, " m"]

    def __init__(self, plant: AbstractPlant | None = None, *, std=None, bound=None):
        if std is None or bound is None:
            if plant is None:
                raise ValueError(
                    "NoiseModel needs a plant (its noise_std_bound() gives the defaults) or both "
                    "std and bound."
                )
            default_std, default_bound = plant.noise_std_bound()
            std = default_std if std is None else std
            bound = default_bound if bound is None else bound
        m = np.shape(std)[0] if np.ndim(std) == 1 else None
        if m is None:
            raise ValueError(f"std must be a 1-D array (one entry per measurement); got {std!r}.")
        self.std = as_f64(std, (m,), "std")
        self.bound = as_f64(bound, (m,), "bound")
        if np.any(np.asarray(self.std) < 0) or np.any(np.asarray(self.bound) < 0):
            raise ValueError("noise std and bound must be >= 0.")

    @property
    def size(self) -> int:
        return self.std.shape[0]

    def sample(self, key: PRNGKeyArray, shape: tuple[int, ...] | int = ()) -> Float[Array, "... m"]:
        """Truncated-normal noise of shape ``shape + (m,)`` (an int n means ``(n,)``); the same key
        gives the same sample."""
        shape = _shape(shape)
        safe_std = jnp.where(self.std > 0, self.std, 1.0)
        limit = jnp.where(self.std > 0, self.bound / safe_std, 0.0)
        xi = jax.random.truncated_normal(key, -limit, limit, shape + (self.size,), jnp.float64)
        return jnp.where(self.std > 0, self.std * xi, 0.0)

    def extreme(
        self, key: PRNGKeyArray, shape: tuple[int, ...] | int = ()
    ) -> Float[Array, "... m"]:
        """Every entry at ± its bound, the signs drawn independently (docs/studies.md)."""
        shape = _shape(shape)
        signs = jax.random.rademacher(key, shape + (self.size,), dtype=jnp.float64)
        return signs * self.bound

    def zeros(self, shape: tuple[int, ...] | int = ()) -> Float[Array, "... m"]:
        return jnp.zeros(_shape(shape) + (self.size,))
