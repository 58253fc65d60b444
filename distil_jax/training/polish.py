"""The polish: L-BFGS on one fixed sample, after the stochastic phases (docs/training.md).

RMSProp on minibatches of 4–8 trajectories ends where the minibatches' noise lets it, not at a
minimum of the objective. The polish draws one larger sample of ``polish_batch`` trajectories
(initial states, noise, disturbances and mismatch drawn as a minibatch is,
:func:`~distil_jax.training.sample_batch`) and minimises the mean of their J with
``optax.lbfgs`` (its zoom line search) for ``polish_iterations`` iterations: a deterministic
objective, a sample-average approximation of the expected one.

**Failed trajectories.** The objective the line search sees is +inf when any trajectory of the
sample fails or J is not finite, so a trial point there is rejected like one that does not
decrease the objective. An iteration that still ends non-finite stops the polish and keeps the
last finite policy (recorded as skipped).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from ..plant import AbstractPlant
from .step import TrainState, loss

__all__ = ["polish_optimizer", "polish_step"]

_LBFGS = optax.lbfgs()


def polish_optimizer() -> optax.GradientTransformationExtraArgs:
    """The polish's optimiser: ``optax.lbfgs()`` with its defaults (memory 10, zoom line
    search). One object, so that every run reuses the compiled :func:`polish_step`."""
    return _LBFGS


def _guarded_objective(params, static, plant, batch, spec) -> Float[Array, ""]:
    """The sample's loss, or +inf if any trajectory failed or the loss is not finite."""
    value, (_, ok) = loss(eqx.combine(params, static), plant, batch, spec)
    return jnp.where(jnp.all(ok) & jnp.isfinite(value), value, jnp.inf)


@eqx.filter_jit
def polish_step(state: TrainState, plant: AbstractPlant, batch, spec):
    """One L-BFGS iteration on the fixed ``batch`` (``spec``: the loss, as a phase's).

    **Returns** ``(new_state, value)``: ``value`` is the sample's objective at the iterate the
    step starts from (+inf if it failed there)."""
    params, static = eqx.partition(state.policy, eqx.is_inexact_array)

    def value_fn(p):
        return _guarded_objective(p, static, plant, batch, spec)

    value, grad = optax.value_and_grad_from_state(value_fn)(params, state=state.opt_state)
    updates, opt_state = state.optim.update(
        grad, state.opt_state, params, value=value, grad=grad, value_fn=value_fn
    )
    policy = eqx.combine(optax.apply_updates(params, updates), static)
    new = TrainState(policy, opt_state, state.n_failed_trajectories, state.optim)
    return new, value
