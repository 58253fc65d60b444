"""Piecewise-constant disturbance sequences d(t) = [F, z_F, q_F] (SPEC §7, §9).

A sequence is a list of change times (minutes, first = 0) and the values held from each change
until the next; the last row marks the end of the run (its values repeat the row before).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._numerics import is_concrete

__all__ = ["DisturbanceSequence"]


class DisturbanceSequence(eqx.Module):
    """d(t) held constant between change times (SPEC §9 CSV layout: one row per change).

    ``times``: (K,) increasing, ``times[0] == 0``, ``times[-1]`` = end of the run.
    ``values``: (K, 3) rows ``[F, z_F, q_F]``; row k holds on [times[k], times[k+1]).
    """

    times: Float[Array, " K"]
    values: Float[Array, "K 3"]

    def __init__(self, times, values):
        times = jnp.asarray(times, dtype=jnp.float64)
        values = jnp.asarray(values, dtype=jnp.float64)
        if times.ndim != 1 or times.shape[0] < 1:
            raise ValueError(f"times must be a non-empty 1-D array; got shape {times.shape}.")
        if values.shape != (times.shape[0], 3):
            raise ValueError(
                f"values must have shape (len(times), 3) = ({times.shape[0]}, 3) with columns "
                f"F, zF, qF; got shape {values.shape}."
            )
        if is_concrete(times):
            t = np.asarray(times)
            if not np.all(np.isfinite(t)) or t[0] != 0.0 or np.any(np.diff(t) <= 0):
                raise ValueError(
                    "times must be finite, start at 0 and be strictly increasing; got "
                    f"{t[:5]}{'...' if t.size > 5 else ''}."
                )
        self.times = times
        self.values = values

    @classmethod
    def constant(cls, d, t_end: float) -> DisturbanceSequence:
        """Disturbances held at ``d`` from 0 to ``t_end``."""
        d = jnp.asarray(d, dtype=jnp.float64)
        return cls(jnp.array([0.0, float(t_end)]), jnp.stack([d, d]))

    @property
    def t_end(self) -> Float[Array, ""]:
        """End of the run (the last row's time)."""
        return self.times[-1]

    @property
    def jump_times(self) -> Float[Array, " K-2"]:
        """Interior change times, where d jumps (for a step-size controller's ``jump_ts``)."""
        return self.times[1:-1]

    def __call__(self, t) -> Float[Array, " 3"]:
        """d(t): the row of the last change at or before t (right-continuous)."""
        k = jnp.searchsorted(self.times, t, side="right") - 1
        return self.values[jnp.clip(k, 0, self.times.shape[0] - 1)]
