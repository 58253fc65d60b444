"""The closed loop's vector field: the plant, its running costs and the controller's own states.

The augmented state of one trajectory is ``[z, J, J_c, c]``::

    d/dt [z, J, J_c, c] = [f(z, u, d), l(z, u), l(z, u)·1(t ≥ t_c), f_c(ŷ, c)],
    u = g ∘ κ(ŷ, c),   ŷ = h(z, d) + η

with ``J`` the objective from the start of the run, ``J_c`` the cumulative objective from
``cost_start`` (docs/model.md "Objective"), ``c`` the policy's internal states (none for a static
policy, whose layout is then ``[z, J, J_c]``), η the measurement noise held along the trajectory
(paper §3.1) and ``g`` the multiplicative input-gain error (1 by default). A batch is one ODE with
the members as columns, ``(n_z + 2 + n_c, B)``.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..disturbances import DisturbanceSequence
from ..plant import AbstractPlant

__all__ = ["plant_vector_field", "policy_term", "joint_policy_term", "split_state"]


def plant_vector_field(
    plant: AbstractPlant,
    y: Float[Array, "nz+2 ..."],
    u: Float[Array, "nu ..."],
    d: Float[Array, "nd ..."],
    t,
    cost_start,
) -> Float[Array, "nz+2 ..."]:
    """d/dt of ``[z, J, J_c]`` at applied inputs ``u`` (module doc): the one plant code path of
    the continuous and the sampled-data closed loop. One member: ``y`` (n_z+2,) (extra trailing
    entries are ignored), ``u`` (n_u,), ``d`` (n_d,); B members as columns: ``y`` (n_z+2, B),
    ``u`` (n_u, B), ``d`` (n_d, B)."""
    n = plant.n_states
    z = y[:n]
    if jnp.ndim(y) == 1:
        cost, dz = plant.stage_cost(z, u), plant.rhs(z, u, d)
    else:
        cost, dz = plant.stage_cost_batch(z, u), plant.rhs_batch(z, u, d)
    counted = jnp.where(t >= cost_start, cost, 0.0)
    return jnp.concatenate([dz, jnp.stack([cost, counted])])


def split_state(plant: AbstractPlant, y):
    """``(z, J, J_c, c)`` of an augmented state (one member or members as columns)."""
    n = plant.n_states
    return y[:n], y[n], y[n + 1], y[n + 2 :]


def _controlled(plant, policy, y, y_meas, gain, d, t, cost_start, batch: bool):
    # The policy's inputs, applied through the gain error, and the controller-state derivative.
    if policy.n_controller_states == 0:
        u = gain * (policy.batch(y_meas) if batch else policy(y_meas))
        return plant_vector_field(plant, y, u, d, t, cost_start)
    c = y[plant.n_states + 2 :]
    if batch:
        u, dc = policy.output_batch(y_meas, c), policy.state_rhs_batch(y_meas, c)
    else:
        u, dc = policy.output(y_meas, c), policy.state_rhs(y_meas, c)
    return jnp.concatenate([plant_vector_field(plant, y, gain * u, d, t, cost_start), dc])


def policy_term(plant: AbstractPlant) -> diffrax.ODETerm:
    """One trajectory as an ODE, state ``[z, J, J_c, c]``, the policy inside the vector field;
    ``args`` = (policy, noise (m,), disturbance sequence, gain (n_u,), cost_start)."""

    def vf(t, y, args):
        policy, noise, dist, gain, cost_start = args
        d = dist(t)
        y_meas = plant.measurements(y[: plant.n_states], d) + noise
        return _controlled(plant, policy, y, y_meas, gain, d, t, cost_start, batch=False)

    return diffrax.ODETerm(vf)


def joint_policy_term(plant: AbstractPlant, d_shared: bool) -> diffrax.ODETerm:
    """The batch as one ODE, one member per column: state (n_z+2+n_c, B), ``args`` = (policy,
    noises (m, B), disturbances, gains (n_u, B), cost_start); the disturbances are a shared
    sequence (``d_shared``), constant per-member values (n_d, B) or one
    :class:`~distil_jax.DisturbanceSequence` per member (its leaves with a leading axis B)."""

    def vf(t, Y, args):
        policy, noises, dist, gains, cost_start = args
        z = Y[: plant.n_states]
        if d_shared:
            d = jnp.broadcast_to(dist(t)[:, None], (plant.n_disturbances, Y.shape[1]))
        elif isinstance(dist, DisturbanceSequence):
            d = jax.vmap(lambda member: member(t))(dist).T
        else:
            d = dist
        y_meas = plant.measurements_batch(z, d) + noises
        return _controlled(plant, policy, Y, y_meas, gains, d, t, cost_start, batch=True)

    return diffrax.ODETerm(vf)
