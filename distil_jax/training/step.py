"""One training iteration: the loss φ, its gradient through the closed loop, the RMSProp update.

φ(θ̄) = (1/n_s) Σ_s J(z_s(0), η_s, d_s; θ̄) + λ1 (λ2 ‖θ̄‖₁ + ½(1 − λ2) ‖θ̄‖₂²) (paper eqs.
nn-policy-sampled and elastic-reg), the minibatch's n_s trajectories in one solve
(:func:`distil_jax.closed_loop.batch_objective`), the gradient by reverse mode through the
solver. The optimiser is ``optax.rmsprop`` with Flux.jl's defaults (docs/training.md,
"Training"), its step size an optax schedule of the iteration count
(``optax.inject_hyperparams``), the gradient clipped to a global norm first if the config asks
(``TrainingConfig.clip_norm``), and every update guarded by ``optax.apply_if_finite``.

**Skipped steps.** ``apply_if_finite`` discards an update whose gradient is non-finite (and
never gives up: ``max_consecutive_errors`` is the largest int32). A step whose loss is
non-finite or in which any trajectory's solve failed gets a NaN gradient, so it is discarded the
same way. A discarded step leaves the parameters and RMSProp's statistics untouched; the
iteration count still advances, so the step size is always that of the iteration's index
(:func:`~distil_jax.training.learning_rate_at`).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .. import (
    _numerics,  # noqa: F401  (float64)
    parallel,
)
from ..closed_loop import SolverOptions, batch_objective
from ..disturbances import DisturbanceSequence
from ..errors import SolverFailure
from ..plant import AbstractPlant
from ..policy import AbstractPolicy
from .config import Phase, TrainingConfig, check_objective
from .data import TrainingData, sample_batch

__all__ = [
    "LossSpec",
    "TrainState",
    "elastic_net",
    "evaluate",
    "loss",
    "make_optimizer",
    "make_step",
    "train_step",
]

#: Traces of the jitted steps (read by the tests: a run compiles its step once).
_TRACE_COUNT = {"make_step": 0, "data_parallel_step": 0}

# apply_if_finite accepts a non-finite update after this many in a row: never, in effect (its
# counter saturates at the largest int32).
_NEVER = int(np.iinfo(np.int32).max)


class LossSpec(eqx.Module):
    """What the loss of a step is: J over ``horizon`` minutes (static), solved with ``solver``,
    averaged over the minibatch as ``objective`` says (static; :class:`TrainingConfig`), plus the
    elastic net λ1 = ``l1``, λ2 = ``l2_mix`` (traced, so penalised and plain runs share one
    compilation)."""

    horizon: float = eqx.field(static=True)
    l1: Float[Array, ""]
    l2_mix: Float[Array, ""]
    solver: SolverOptions
    objective: str = eqx.field(static=True)

    def __init__(
        self,
        horizon: float,
        l1=0.0,
        l2_mix=0.99,
        solver: SolverOptions | None = None,
        objective: str = "mean",
    ):
        self.horizon = float(horizon)
        self.l1 = jnp.asarray(l1, jnp.float64)
        self.l2_mix = jnp.asarray(l2_mix, jnp.float64)
        self.solver = SolverOptions() if solver is None else solver
        self.objective = check_objective(objective)

    @classmethod
    def of(cls, config: TrainingConfig, phase: Phase | None = None) -> LossSpec:
        """The loss of ``phase`` (default: the first) of a run of ``config``."""
        phase = config.phase(0) if phase is None else phase
        return cls(config.horizon, phase.l1, phase.l2_mix, config.solver, config.objective)


def reduce_objective(J: Float[Array, " B"], objective: str) -> Float[Array, ""]:
    """The minibatch's objective term: mean J (``"mean"``) or mean log J (``"log_mean"``,
    :class:`TrainingConfig`)."""
    return jnp.mean(jnp.log(J)) if objective == "log_mean" else jnp.mean(J)


class TrainState(eqx.Module):
    """What evolves during a phase (returned explicitly by :func:`make_step`): the ``policy``,
    the optimiser state and the count of failed trajectories; ``optim`` (static) updates it."""

    policy: AbstractPolicy
    opt_state: Any
    n_failed_trajectories: Int[Array, ""]
    optim: optax.GradientTransformation = eqx.field(static=True)

    @classmethod
    def initial(cls, policy: AbstractPolicy, optim: optax.GradientTransformation) -> TrainState:
        """The state before the first step (int64 counter: not weakly typed, no retrace)."""
        opt_state = optim.init(eqx.filter(policy, eqx.is_inexact_array))
        return cls(policy, opt_state, jnp.zeros((), jnp.int64), optim)

    @property
    def n_skipped(self) -> Int[Array, ""]:
        """Steps discarded so far (``apply_if_finite``'s count)."""
        return optax.tree_utils.tree_get(self.opt_state, "total_notfinite")


def _rmsprop_skipping_nonfinite(learning_rate, clip_norm=None) -> optax.GradientTransformation:
    rmsprop = optax.rmsprop(learning_rate, decay=0.9, eps=1e-8, eps_in_sqrt=False)
    if clip_norm is not None:  # the gradient clipped first; the guard still sees the raw one
        rmsprop = optax.chain(optax.clip_by_global_norm(clip_norm), rmsprop)
    return optax.apply_if_finite(rmsprop, max_consecutive_errors=_NEVER)


_OPTIMIZERS: dict[tuple, optax.GradientTransformation] = {}


def make_optimizer(
    config: TrainingConfig | None = None, phase: int = 0
) -> optax.GradientTransformation:
    """RMSProp (Flux.jl's defaults) at ``config``'s step-size schedule for ``phase``, on the
    gradient clipped to ``config.clip_norm`` if set, guarded by ``optax.apply_if_finite``
    (module doc).

    Equal settings return the same object: the optimiser is static in the jitted step, so a
    second run with the same step sizes reuses the compiled step.
    """
    config = TrainingConfig() if config is None else config
    p, clip = config.phase(phase), config.clip_norm
    decays = p.final_learning_rate is not None
    key = (p.learning_rate, p.final_learning_rate, p.schedule if decays else None, clip)
    if key not in _OPTIMIZERS:
        inject = optax.inject_hyperparams(_rmsprop_skipping_nonfinite, static_args="clip_norm")
        clipping = {} if clip is None else {"clip_norm": clip}
        _OPTIMIZERS[key] = inject(learning_rate=p.learning_rate_schedule(), **clipping)
    return _OPTIMIZERS[key]


def elastic_net(params, l1, l2_mix) -> Float[Array, ""]:
    """λ1 (λ2 ‖θ̄‖₁ + ½(1 − λ2)‖θ̄‖₂²) over all inexact-array leaves of ``params`` (elastic-reg)."""
    leaves = [x for x in jax.tree_util.tree_leaves(params) if eqx.is_inexact_array(x)]
    n1 = sum(jnp.sum(jnp.abs(x)) for x in leaves)
    n2 = sum(jnp.sum(x * x) for x in leaves)
    return l1 * (l2_mix * n1 + 0.5 * (1 - l2_mix) * n2)


def loss(
    policy: AbstractPolicy, plant: AbstractPlant, batch, spec: LossSpec
) -> tuple[Float[Array, ""], tuple[Float[Array, " B"], Bool[Array, " B"]]]:
    """φ of ``policy`` on ``batch = (z0s, noises, ds)`` or ``(z0s, noises, ds, mismatch)``
    (one :class:`~distil_jax.Mismatch` per member); returns ``(φ, (J, ok))`` with the
    per-trajectory J and solve success."""
    z0s, noises, ds, *rest = batch
    mismatch = rest[0] if rest else None
    J, ok = batch_objective(
        plant, policy, z0s, noises, ds, spec.horizon, mismatch=mismatch, options=spec.solver
    )
    value = reduce_objective(J, spec.objective)
    return value + elastic_net(policy, spec.l1, spec.l2_mix), (J, ok)


_value_and_grad = eqx.filter_value_and_grad(loss, has_aux=True)


def _update(state: TrainState, value, grads, J, ok):
    """The guarded RMSProp update of ``state`` by ``grads`` (module doc, "Skipped steps")."""
    good = jnp.isfinite(value) & jnp.all(ok)
    grads = jax.tree_util.tree_map(lambda g: jnp.where(good, g, jnp.nan), grads)
    params = eqx.filter(state.policy, eqx.is_inexact_array)
    updates, opt_state = state.optim.update(grads, state.opt_state, params)
    new = TrainState(
        policy=eqx.apply_updates(state.policy, updates),
        opt_state=opt_state,
        n_failed_trajectories=state.n_failed_trajectories + jnp.sum(~ok),
        optim=state.optim,
    )
    skipped = ~optax.tree_utils.tree_get(opt_state, "last_finite")
    return new, value, {"J": J, "ok": ok, "skipped": skipped}


def _train_step(state: TrainState, plant: AbstractPlant, batch, spec: LossSpec):
    (value, (J, ok)), grads = _value_and_grad(state.policy, plant, batch, spec)
    return _update(state, value, grads, J, ok)


#: ``train_step(state, plant, batch, spec)``: the update for a given minibatch
#: ``batch = (z0s, noises, ds)`` (or with a fourth entry, one :class:`~distil_jax.Mismatch` per
#: member), jitted: :func:`make_step` without the sampling, so that the caller can place the
#: batch (e.g. sharded over devices, :mod:`distil_jax.sharding`). Returns
#: ``(new_state, loss, info)`` as :func:`make_step`.
train_step = eqx.filter_jit(_train_step)


def make_step(
    state: TrainState,
    plant: AbstractPlant,
    data: TrainingData,
    key: PRNGKeyArray,
    batch_size: int,
    spec: LossSpec,
):
    """One iteration: draw ``batch_size`` samples from ``data`` with ``key``, φ and its
    gradient through the closed loop (``spec``), the guarded update (module doc).

    **Returns** ``(new_state, loss, info)``; ``info`` has the per-trajectory ``J`` and ``ok`` and
    the flag ``skipped`` (the update was discarded).

    ``batch_size``, ``spec.horizon``, ``spec.solver`` and ``state.optim`` are static (changing
    them recompiles). In a ``jax.distributed`` run (:mod:`distil_jax.parallel`) every process
    calls ``make_step`` with the same arguments: each draws the same minibatch, solves and
    differentiates its contiguous ``batch_size / process_count()`` members, one collective
    gathers the shares' losses, gradients and per-member results, and every process applies the
    same update to the averaged gradient. The step then equals the one-process step to the
    solver tolerance, not to round-off. **Raises** ValueError if ``batch_size`` is not a
    multiple of the number of processes.
    """
    if jax.process_count() == 1:
        return _make_step(state, plant, data, key, int(batch_size), spec)
    return _data_parallel_step(state, plant, data, key, int(batch_size), spec)


@eqx.filter_jit
def _make_step(state, plant, data, key, batch_size, spec):
    _TRACE_COUNT["make_step"] += 1
    return _train_step(state, plant, sample_batch(key, data, batch_size), spec)


# --------------------------------------------------------------------------- several processes
def _data_parallel_step(state, plant, data, key, batch_size, spec):
    from jax.experimental import multihost_utils

    parallel.check_split([batch_size], jax.process_count())
    local = _local_loss_and_grads(state.policy, plant, data, key, batch_size, spec)
    gathered = multihost_utils.process_allgather(local)  # (n_proc, L), NumPy, on every process
    return _apply_gathered(state, jnp.asarray(gathered), batch_size // jax.process_count())


@eqx.filter_jit
def _local_loss_and_grads(policy, plant, data, key, batch_size, spec):
    """This process's share of a data-parallel step: ``[loss, gradient, J, ok]`` flat."""
    _TRACE_COUNT["data_parallel_step"] += 1
    rank, b = jax.process_index(), batch_size // jax.process_count()
    part = slice(rank * b, (rank + 1) * b)
    share = tuple(
        jax.tree_util.tree_map(lambda x: x[part], a)
        if isinstance(a, DisturbanceSequence)
        else a[part]
        for a in sample_batch(key, data, batch_size)
    )
    (value, (J, ok)), grads = _value_and_grad(policy, plant, share, spec)
    flat, _ = jax.flatten_util.ravel_pytree(grads)
    return jnp.concatenate([value[None], flat, J, ok.astype(jnp.float64)])


@eqx.filter_jit
def _apply_gathered(state: TrainState, gathered, b: int):
    _, unravel = jax.flatten_util.ravel_pytree(eqx.filter(state.policy, eqx.is_inexact_array))
    n = gathered.shape[1] - 1 - 2 * b
    # Equal shares: the mean of the shares' losses (each mean J plus the same penalty) and
    # gradients is the whole minibatch's.
    value = jnp.mean(gathered[:, 0])
    grads = unravel(jnp.mean(gathered[:, 1 : 1 + n], axis=0))
    J = gathered[:, 1 + n : 1 + n + b].reshape(-1)
    ok = gathered[:, 1 + n + b :].reshape(-1) > 0.5
    return _update(state, value, grads, J, ok)


# --------------------------------------------------------------------------- evaluation
_objective = eqx.filter_jit(batch_objective)


def evaluate(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    z0s: Float[Array, "B nz"],
    noises: Float[Array, "B m"],
    ds: Float[Array, "B nd"],
    horizon: float,
    options: SolverOptions | None = None,
) -> Float[Array, ""]:
    """Mean J over given samples (a fixed evaluation set). **Raises** SolverFailure if any
    solve fails."""
    opts = SolverOptions() if options is None else options
    arrays = (jnp.asarray(z0s), jnp.asarray(noises), jnp.asarray(ds))
    J, ok = _objective(plant, policy, *arrays, float(horizon), options=opts)
    if not bool(jnp.all(ok)):
        bad = np.flatnonzero(~np.asarray(ok)).tolist()
        raise SolverFailure(f"evaluate: closed-loop solve failed for samples {bad}.")
    return jnp.mean(J)
