"""The sets a training run samples from, and the minibatch draw (docs/training.md, "Training")."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .. import _numerics  # noqa: F401  (float64)
from ..disturbances import DisturbanceSequence, SequenceSettings
from ..measurements import NoiseModel
from ..mismatch import Mismatch, MismatchDistribution
from ..plant import AbstractPlant
from .config import TrainingConfig

__all__ = [
    "TrainingData",
    "disturbance_levels",
    "make_training_data",
    "open_loop_states",
    "sample_batch",
]


class TrainingData(eqx.Module):
    """The discretised distributions a run samples from.

    **Arguments:**

    - ``initial_states``: (N, n_z) the initial-state set.
    - ``noise_set``: (N_η, m) the discretised noise, or None: then η ~ ``noise_model``.
    - ``noise_model``: used without a ``noise_set``.
    - ``d_levels``: (L, n_d) the disturbance levels, per component.
    - ``replace``: draw initial states with replacement (static).
    - ``mismatch``: each member's plant–model mismatch is drawn from it (static; None: none).
    - ``dwell_levels``, ``change_horizon``: with dwell levels (static; None: d constant over
      each member's horizon), each member's disturbances change along its trajectory as in the
      paper's sequences (§4.2.2): after a dwell drawn from ``dwell_levels`` (minutes) one
      disturbance, drawn at random, moves to another of its levels, until ``change_horizon``.
    """

    initial_states: Float[Array, "N nz"]
    noise_set: Float[Array, "Nn m"] | None
    noise_model: NoiseModel | None
    d_levels: Float[Array, "L nd"]
    replace: bool = eqx.field(static=True, default=True)
    mismatch: MismatchDistribution | None = eqx.field(static=True, default=None)
    dwell_levels: tuple[float, ...] | None = eqx.field(static=True, default=None)
    change_horizon: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if self.noise_set is None and self.noise_model is None:
            raise ValueError("TrainingData needs a noise_set or a noise_model (zero for no noise).")
        if self.dwell_levels is not None and self.d_levels.shape[0] < 2:
            raise ValueError(
                "changing disturbances (dwell_levels) need at least 2 levels per disturbance; "
                f"got d_levels of shape {self.d_levels.shape}."
            )


def disturbance_levels(plant: AbstractPlant, n_levels: int = 15) -> Float[Array, "L nd"]:
    """``n_levels`` equally spaced levels of each disturbance over ``[d_min, d_max]``
    (docs/model.md, "Disturbance sequences")."""
    s = jnp.linspace(0.0, 1.0, n_levels)[:, None]
    return plant.d_min + s * (plant.d_max - plant.d_min)


def _check_states(plant: AbstractPlant, states, what: str) -> jnp.ndarray:
    arr = np.asarray(states, dtype=float) if not isinstance(states, jax.Array) else states
    n = plant.n_states
    if arr.ndim != 2 or arr.shape[1] != n:
        raise ValueError(f"{what} must have shape (N, {n}); got shape {np.shape(arr)}.")
    if arr.shape[0] == 0:
        raise ValueError(f"{what} is empty; give at least one state (N >= 1).")
    plant.check_state_values(arr, what)
    return jnp.asarray(arr, jnp.float64)


def _check_noise_set(plant: AbstractPlant, noise_set) -> jnp.ndarray:
    m = plant.n_measurements
    ns = np.asarray(noise_set, dtype=float)
    if ns.ndim != 2 or ns.shape[1] != m or ns.shape[0] == 0:
        raise ValueError(f"noise_set must have shape (N, {m}) with N >= 1; got {ns.shape}.")
    if not np.all(np.isfinite(ns)):
        raise ValueError("noise_set contains non-finite values.")
    return jnp.asarray(ns)


def make_training_data(
    plant: AbstractPlant,
    config: TrainingConfig,
    initial_states,
    noise_set=None,
    noise_model: NoiseModel | None = None,
) -> TrainingData:
    """Check and bundle the sampling sets for ``config``.

    ``noise_set`` (N_η, m) or ``noise_model`` give η (default: the plant's
    :class:`~distil_jax.NoiseModel`); without ``config.noise`` η = 0 whatever is given.
    Raises ValueError for sets of the wrong shape or with unphysical or non-finite values, or
    a ``config.mismatch`` that does not fit the plant.
    """
    z = _check_states(plant, initial_states, "initial_states")
    if noise_set is not None:
        noise_set = _check_noise_set(plant, noise_set)
    if not config.noise:  # κ_all^{no noise}: a zero noise model (η ≡ 0, same code path)
        zeros = np.zeros(plant.n_measurements)
        noise_set, noise_model = None, NoiseModel(plant, std=zeros, bound=zeros)
    elif noise_set is None and noise_model is None:
        noise_model = NoiseModel(plant)
    if config.disturbances in ("levels", "changes"):
        levels = disturbance_levels(plant)
    else:
        levels = plant.d_nominal[None, :]
    if config.mismatch is not None:
        config.mismatch.check(plant)
    dwell = None
    if config.disturbances == "changes":
        dwell = tuple(float(v) for v in SequenceSettings().dwell_levels())
    return TrainingData(
        z,
        noise_set,
        noise_model,
        levels,
        replace=config.replace,
        mismatch=config.mismatch,
        dwell_levels=dwell,
        change_horizon=float(config.horizon),
    )


def sample_batch(
    key: PRNGKeyArray, data: TrainingData, batch: int
) -> (
    tuple[Float[Array, "B nz"], Float[Array, "B m"], Float[Array, "B nd"]]
    | tuple[Float[Array, "B nz"], Float[Array, "B m"], Float[Array, "B nd"], Mismatch]
):
    """Draw ``batch`` samples ``(z0s, noises, ds)`` from ``data``: initial states uniformly
    (with replacement if ``data.replace``), η from the noise set or model, each disturbance
    component independently from its levels. With ``data.mismatch`` also a fourth entry, one
    :class:`~distil_jax.Mismatch` per member (``members=batch``), drawn with
    ``fold_in(key, 3)`` (the first three draws are those of a run without mismatch)."""
    N = data.initial_states.shape[0]
    if not data.replace and batch > N:
        raise ValueError(
            f"batch size {batch} exceeds the {N} initial states; cannot sample without replacement."
        )
    kz, kn, kd = jax.random.split(key, 3)
    idx = jax.random.choice(kz, N, (batch,), replace=data.replace)
    z0s = data.initial_states[idx]
    if data.noise_set is not None:
        noises = data.noise_set[jax.random.randint(kn, (batch,), 0, data.noise_set.shape[0])]
    else:
        noises = data.noise_model.sample(kn, (batch,))
    start = _level_indices(kd, data.d_levels, batch)
    if data.dwell_levels is None:
        ds = _levels_at(data.d_levels, start)
    else:
        ds = _draw_changes(jax.random.fold_in(key, 4), data, start)
    if data.mismatch is None:
        return z0s, noises, ds
    return z0s, noises, ds, data.mismatch.sample(jax.random.fold_in(key, 3), batch)


def _level_indices(key: PRNGKeyArray, levels: Float[Array, "L nd"], n: int):
    # Each member's level index per component, drawn uniformly: (n, n_d).
    L, n_d = levels.shape
    return jax.random.randint(key, (n, n_d), 0, L)


def _levels_at(levels: Float[Array, "L nd"], idx):
    # The values of level indices idx (..., n_d), component by component.
    return levels[idx, jnp.arange(levels.shape[1])]


def _draw_levels(key: PRNGKeyArray, levels: Float[Array, "L nd"], n: int) -> Float[Array, "n nd"]:
    return _levels_at(levels, _level_indices(key, levels, n))


def _draw_changes(key: PRNGKeyArray, data: TrainingData, start) -> DisturbanceSequence:
    """One disturbance sequence per member from the level indices ``start`` (n, n_d), then a
    change after each dwell (:class:`TrainingData`), stacked (``times`` (n, K + 2), ``values``
    (n, K + 2, n_d)). K, the changes that can fall within the horizon at the shortest dwell, is
    static."""
    levels = data.d_levels
    L, n_d = levels.shape
    n = start.shape[0]
    dwell = jnp.asarray(data.dwell_levels)
    K = max(1, math.ceil(data.change_horizon / min(data.dwell_levels)))
    kt, kj, kl = jax.random.split(key, 3)
    times = jnp.cumsum(dwell[jax.random.randint(kt, (n, K), 0, dwell.size)], axis=1)
    which = jax.random.randint(kj, (K, n), 0, n_d)
    # The new level is one of the L - 1 others (the paper's sequences always change the plant).
    other = jax.random.randint(kl, (K, n), 0, L - 1)
    members = jnp.arange(n)

    def change(idx, step):
        j, r = step
        idx = idx.at[members, j].set(r + (r >= idx[members, j]))
        return idx, idx

    _, later = jax.lax.scan(change, start, (which, other))  # (K, n, n_d)
    idx = jnp.concatenate([start[None], later, later[-1:]], axis=0).transpose(1, 0, 2)
    values = _levels_at(levels, idx)
    ends = times[:, -1:] + 1.0
    times = jnp.concatenate([jnp.zeros((n, 1)), times, ends], axis=1)
    return jax.vmap(DisturbanceSequence)(times, values)


def open_loop_states(
    plant: AbstractPlant,
    key: PRNGKeyArray,
    n: int,
    *,
    duration: tuple[float, float] = (1.0, 10.0),
    input_spread: float = 0.03,
) -> Float[Array, "n nz"]:
    """``n`` states from short open-loop runs around the nominal steady state.

    A stand-in for the operating region (tests, no region file): from the steady state, each run
    holds constant inputs u⁰ ∘ (1 + ε), ε ~ U(±``input_spread``), and constant disturbances
    drawn from the 15 levels per range, for a duration ~ U(``duration``) minutes.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer; got {n!r}.")
    z_ss = plant.steady_state()
    ku, kd, kt = jax.random.split(key, 3)
    spread = jax.random.uniform(ku, (n, plant.n_inputs), minval=-1, maxval=1) * input_spread
    us = plant.u_nominal * (1 + spread)
    ds = _draw_levels(kd, disturbance_levels(plant), n)
    ts = jax.random.uniform(kt, (n,), minval=duration[0], maxval=duration[1])
    return _open_loop_final(plant, z_ss, us, ds, ts)


@eqx.filter_jit
def _open_loop_final(plant: AbstractPlant, z_ss, us, ds, ts):
    import diffrax

    def run(u, d, t1):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, z, args: plant.rhs(z, u, d)),
            diffrax.Tsit5(),
            0.0,
            t1,
            None,
            z_ss,
            stepsize_controller=diffrax.PIDController(rtol=1e-7, atol=1e-9),
            max_steps=4096,
        )
        return sol.ys[-1]

    return jax.vmap(run)(us, ds, ts)
