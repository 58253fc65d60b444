"""Optimise-and-learn training of output-feedback policies (paper §3, §5.2.2; SPEC §4–§5).

Each iteration samples ``n_s`` trajectories and takes one RMSProp step on

    φ(θ̄) = (1/n_s) Σ_s J(z_s(0), η_s, d_s; θ̄)  +  λ1 (λ2 ‖θ̄‖₁ + ½(1 − λ2) ‖θ̄‖₂²)

(paper eqs. nn-policy-sampled and elastic-reg; the penalty only for κ_reg, on all of θ̄ = (H, θ)),
J = ∫_0^{t_f} l dt of the continuous closed loop, the minibatch's n_s trajectories in one
solve (:func:`distil_jax.closed_loop.batch_objective`; by default one joint ODE, see
:class:`~distil_jax.closed_loop.SolverOptions`), its gradient by reverse mode through the solver.

Choices where the paper and SPEC are silent (a process-control reading of the paper):

* **Samples.** Initial states are drawn uniformly (with replacement, as the paper's "independently
  sampled") from a caller-supplied discretised set ``initial_states`` (N, 2n) — the operating
  region's 1000 points, or for tests states of short open-loop runs around the steady state
  (:func:`open_loop_states`). Noise η (held along the trajectory) is drawn from a caller-supplied
  discretised set ``noise_set`` (N_η, m) or, without one, freshly from :class:`NoiseModel`;
  κ_all^{no noise} uses η = 0.
* **Disturbances.** Constant along each training trajectory, each of F, z_F, q_F drawn
  independently from the 15 equally spaced levels of its SPEC §7 range. The sampled initial state
  comes from operation under *other* disturbances, so every trajectory is a disturbance-rejection
  (step) problem from the operating region, and a constant d over t_f matches the sequences'
  dwell times (0.5–10 min) being of the order of the horizon.
* **Horizon.** ``horizon = 20`` min by default: the NMPC's prediction horizon (SPEC §6), long
  enough for the product compositions to respond to a disturbance through the column (the slow
  composition dynamics dominate J), short enough that an explicit solver (≈ 200 steps) and
  reverse mode stay cheap, and the horizon of the benchmarks' training-step figures.
* **Optimiser.** ``optax.rmsprop(1e-3, decay=0.9, eps=1e-8, eps_in_sqrt=False)``: Flux.jl's
  ``RMSProp`` defaults (η = 0.001, ρ = 0.9, ε added to √v), as the paper used Flux.
* **κ_reg's second stage.** After the penalised run the entries |H_i| < 0.001 are zeroed and
  frozen; the retrained policy is built on the *selected measurements only*, which is the same
  function as a zero, frozen H entry (its W0 column then multiplies 0). Its W0 (selected columns),
  b0, W1, b1 are reset to their initial values; the selected H entries keep their trained values
  (H is not part of θ in the paper's "θ reset to its initial guess") and stay trainable. The
  retrain runs without the penalty, on ``retrain_schedule`` if one is given, else on the same
  schedule. They can differ because the two phases do different jobs: λ1 and the *penalised*
  phase's length set the sparsity together, while the retrain is an ordinary unpenalised
  training of the smaller policy, which gains from as many iterations as any other policy.
* **Randomness.** One seed: ``PRNGKey(seed)`` splits into the initial-policy key and the training
  key; iteration ``i`` of phase ``p`` uses ``fold_in(fold_in(train_key, p), i)``, so a resumed
  run draws exactly the samples an uninterrupted run would.
* **Processes.** Under ``jax.distributed`` (:mod:`distil_jax.parallel`, ``distil-jax train
  --processes N``) each minibatch is split equally between the processes
  (:func:`make_step`): the same draws, the members solved in N groups.
* **Trust.** A step whose loss or gradient is non-finite, or in which any trajectory's solve
  fails, leaves parameters and optimiser state untouched and is counted (``n_skipped``; failed
  trajectories in ``n_failed_trajectories``, per iteration in the history). A run whose
  parameters end non-finite (only a step size of the order of 1e300 can overflow RMSProp's
  bounded update) raises instead of returning them. Checkpoints (one file: header JSON +
  serialised leaves) are written to a temporary file and renamed.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from . import (
    _numerics,  # noqa: F401  (float64)
    parallel,
)
from ._io import atomic_write
from ._version import __version__
from .closed_loop import SolverOptions, batch_objective
from .column import Column
from .errors import SolverFailure, UserInputError, check_seed
from .measurements import NoiseModel
from .policy import AbstractPolicy, MLPPolicy

__all__ = [
    "PRESETS",
    "TrainingConfig",
    "TrainingData",
    "TrainingResult",
    "TrainState",
    "disturbance_levels",
    "elastic_net",
    "evaluate",
    "initial_policy",
    "learning_rate_at",
    "make_optimizer",
    "make_step",
    "checkpoint_progress",
    "open_loop_states",
    "preset",
    "sample_batch",
    "train",
    "train_step",
]

CHECKPOINT_MAGIC = b"DISTIL-JAX-CHECKPOINT v1\n"


# --------------------------------------------------------------------------- configuration
@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """Everything that defines a training run (saved with the policy and in checkpoints).

    ``schedule``: ((iterations, n_s), ...) run in order — the paper's ((2000, 1), (750, 2)).
    ``retrain_schedule``: the κ_reg retrain's schedule (None = ``schedule``; see module doc).
    ``names``: measurement names the policy reads (None = all). ``noise``: train with η.
    ``l1``/``l2_mix``: elastic net λ1, λ2 (``l1 = 0``: no penalty). ``select_threshold``: |H|
    below which a measurement is dropped after a penalised run (then retrained, ``retrain``).
    ``horizon``: t_f in minutes. ``disturbances``: ``"levels"`` (see module doc) or ``"nominal"``.
    ``replace``: sample initial states with replacement. ``learning_rate``: RMSProp step size;
    ``final_learning_rate``: if given, the step size decays geometrically from ``learning_rate``
    to it over the last schedule stage (the paper's variance-reducing stage); None = constant.
    """

    preset: str = "all"
    names: tuple[str, ...] | None = None
    width: int = 30
    noise: bool = True
    l1: float = 0.0
    l2_mix: float = 0.99
    select_threshold: float = 1e-3
    retrain: bool = True
    schedule: tuple[tuple[int, int], ...] = ((2000, 1), (750, 2))
    retrain_schedule: tuple[tuple[int, int], ...] | None = None
    horizon: float = 20.0
    learning_rate: float = 1e-3
    final_learning_rate: float | None = None
    disturbances: str = "levels"
    replace: bool = True
    rtol: float = 1e-6
    atol: float = 1e-8

    def __post_init__(self):
        if not isinstance(self.width, int) or isinstance(self.width, bool) or self.width <= 0:
            raise ValueError(f"policy width must be a positive integer; got {self.width!r}.")
        if not (isinstance(self.horizon, int | float) and math.isfinite(self.horizon)):
            raise ValueError(f"the training horizon must be a finite number; got {self.horizon!r}.")
        if self.horizon <= 0:
            raise ValueError(f"the training horizon must be > 0 minutes; got {self.horizon}.")
        _check_schedule("training schedule", self.schedule)
        if self.retrain_schedule is not None:
            _check_schedule("retrain schedule", self.retrain_schedule)
        if not (0 <= self.l1 < math.inf and 0 <= self.l2_mix <= 1):
            raise ValueError(
                f"need a finite λ1 >= 0 and 0 <= λ2 <= 1; got {self.l1}, {self.l2_mix}."
            )
        if not 0 < self.learning_rate < math.inf:
            raise ValueError(f"the learning rate must be finite and > 0; got {self.learning_rate}.")
        if self.final_learning_rate is not None and not 0 < self.final_learning_rate < math.inf:
            raise ValueError(
                "the final learning rate must be finite and > 0, or None; got "
                f"{self.final_learning_rate}."
            )
        if self.disturbances not in ("levels", "nominal"):
            raise ValueError(
                f"disturbances must be 'levels' or 'nominal'; got {self.disturbances!r}."
            )
        if self.names is not None:
            if isinstance(self.names, str):
                raise ValueError(
                    f"names must be a sequence of measurement names, e.g. ({self.names!r},); got "
                    f"the string {self.names!r}."
                )
            object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "schedule", tuple(tuple(s) for s in self.schedule))
        if self.retrain_schedule is not None:
            object.__setattr__(
                self, "retrain_schedule", tuple(tuple(s) for s in self.retrain_schedule)
            )

    @property
    def iterations(self) -> int:
        """Iterations of the (first) run; κ_reg's retrain: ``phase_lengths[1]``."""
        return _n_iterations(self.schedule)

    def phase_schedule(self, phase: int) -> tuple[tuple[int, int], ...]:
        """The schedule of ``phase``: 0 the (penalised) run, 1 κ_reg's retrain."""
        if phase == 1 and self.retrain_schedule is not None:
            return self.retrain_schedule
        return self.schedule

    @property
    def n_phases(self) -> int:
        """2 for the κ_reg procedure (penalised run, then retrain), else 1."""
        return 2 if (self.penalised and self.retrain) else 1

    @property
    def phase_lengths(self) -> list[int]:
        """The iterations of each phase."""
        return [_n_iterations(self.phase_schedule(p)) for p in range(self.n_phases)]

    @property
    def batch_sizes(self) -> list[int]:
        """Every minibatch size the run uses (both phases)."""
        return [b for p in range(self.n_phases) for _, b in self.phase_schedule(p)]

    @property
    def penalised(self) -> bool:
        return self.l1 > 0

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["names"] = None if self.names is None else list(self.names)
        d["schedule"] = [list(s) for s in self.schedule]
        if self.retrain_schedule is not None:
            d["retrain_schedule"] = [list(s) for s in self.retrain_schedule]
        return d

    @classmethod
    def from_json(cls, d: dict) -> TrainingConfig:
        """The config of :meth:`to_json` (also of files written before a field existed)."""
        d = dict(d)
        d["names"] = None if d.get("names") is None else tuple(d["names"])
        return cls(**d)  # __post_init__ turns the schedules' lists into tuples

    def with_overrides(
        self, *, iterations: int | None = None, batch: int | None = None, **kw
    ) -> TrainingConfig:
        """A copy with the schedule rescaled/replaced (CLI ``--iterations``/``--batch``).

        ``iterations`` N: one stage of N iterations (at ``batch`` or the last stage's batch),
        for the retrain too; ``batch`` alone: every stage, of both phases, at that batch size.
        """
        if batch is not None and (not isinstance(batch, int) or batch < 1):
            raise ValueError(f"batch must be a positive integer; got {batch!r}.")
        if iterations is not None and (not isinstance(iterations, int) or iterations < 1):
            raise ValueError(f"iterations must be a positive integer; got {iterations!r}.")

        def rescale(sched):
            if sched is None:
                return None
            if iterations is not None:
                return ((iterations, batch if batch is not None else sched[-1][1]),)
            if batch is not None:
                return tuple((it, batch) for it, _ in sched)
            return sched

        kw.setdefault("retrain_schedule", rescale(self.retrain_schedule))
        return dataclasses.replace(self, schedule=rescale(self.schedule), **kw)


def _n_iterations(schedule) -> int:
    return sum(it for it, _ in schedule)


def _check_schedule(what: str, schedule) -> None:
    if not schedule:
        raise ValueError(f"the {what} is empty; give ((iterations, batch), ...).")
    for stage in schedule:
        if (
            len(stage) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in stage)
            or stage[0] < 0
            or stage[1] < 1
        ):
            raise ValueError(
                f"each {what} stage must be (iterations >= 0, batch size >= 1); got {stage}."
            )


PRESETS: dict[str, TrainingConfig] = {
    "all": TrainingConfig(preset="all", names=None, width=30, noise=True),
    "all_nonoise": TrainingConfig(preset="all_nonoise", names=None, width=30, noise=False),
    "reg": TrainingConfig(preset="reg", names=None, width=30, noise=True, l1=0.01, l2_mix=0.99),
    "sel": TrainingConfig(preset="sel", names=("T5", "T10", "T16", "T21"), width=150, noise=True),
}


def preset(name: str, **overrides) -> TrainingConfig:
    """The SPEC §4 presets ``all``, ``all_nonoise``, ``reg``, ``sel`` (any field overridable)."""
    if name not in PRESETS:
        raise UserInputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}.")
    return dataclasses.replace(PRESETS[name], **overrides)


# --------------------------------------------------------------------------- data and sampling
class TrainingData(eqx.Module):
    """The discretised distributions a run samples from.

    ``initial_states`` (N, 2n); ``noise_set`` (N_η, m) or None (then η ~ ``noise_model``, or 0 if
    that is None too); ``d_levels`` (L, 3) the disturbance levels per component.
    """

    initial_states: Float[Array, "N 2n"]
    noise_set: Float[Array, "Nn m"] | None
    noise_model: NoiseModel | None
    d_levels: Float[Array, "L 3"]


def disturbance_levels(column: Column, n_levels: int = 15) -> Float[Array, "L 3"]:
    """``n_levels`` equally spaced levels of each disturbance over its range (SPEC §7)."""
    s = jnp.linspace(0.0, 1.0, n_levels)[:, None]
    return column.d_min + s * (column.d_max - column.d_min)


def _check_states(column: Column, states, what: str) -> jnp.ndarray:
    arr = np.asarray(states, dtype=float) if not isinstance(states, jax.Array) else states
    n = column.n_states
    if arr.ndim != 2 or arr.shape[1] != n:
        raise ValueError(f"{what} must have shape (N, {n}); got shape {np.shape(arr)}.")
    if arr.shape[0] == 0:
        raise ValueError(f"{what} is empty; give at least one state (N >= 1).")
    column.check_state_values(arr, what)  # finite, x in [0, 1], M > 0
    return jnp.asarray(arr, jnp.float64)


def make_training_data(
    column: Column,
    config: TrainingConfig,
    initial_states,
    noise_set=None,
    noise_model: NoiseModel | None = None,
) -> TrainingData:
    """Check and bundle the sampling sets for ``config`` (noise only if ``config.noise``)."""
    z = _check_states(column, initial_states, "initial_states")
    m = column.n_measurements
    if noise_set is not None:
        ns = np.asarray(noise_set, dtype=float)
        if ns.ndim != 2 or ns.shape[1] != m or ns.shape[0] == 0:
            raise ValueError(f"noise_set must have shape (N, {m}) with N >= 1; got {ns.shape}.")
        if not np.all(np.isfinite(ns)):
            raise ValueError("noise_set contains non-finite values.")
        noise_set = jnp.asarray(ns)
    if not config.noise:  # κ_all^{no noise}: a zero noise model (η ≡ 0, same code path)
        zeros = np.zeros(m)
        noise_set, noise_model = None, NoiseModel(column, std=zeros, bound=zeros)
    elif noise_set is None and noise_model is None:
        noise_model = NoiseModel(column)
    if config.disturbances == "levels":
        levels = disturbance_levels(column)
    else:
        levels = column.d_nominal[None, :]
    return TrainingData(z, noise_set, noise_model, levels)


def sample_batch(
    key: PRNGKeyArray, data: TrainingData, batch: int, replace: bool = True
) -> tuple[Float[Array, "B 2n"], Float[Array, "B m"], Float[Array, "B 3"]]:
    """Draw ``batch`` samples (z0, η, d) from ``data`` (see module doc)."""
    N = data.initial_states.shape[0]
    if not replace and batch > N:
        raise ValueError(
            f"batch size {batch} exceeds the {N} initial states; cannot sample without replacement."
        )
    kz, kn, kd = jax.random.split(key, 3)
    idx = jax.random.choice(kz, N, (batch,), replace=replace)
    z0s = data.initial_states[idx]
    if data.noise_set is not None:
        noises = data.noise_set[jax.random.randint(kn, (batch,), 0, data.noise_set.shape[0])]
    elif data.noise_model is not None:
        noises = data.noise_model.sample(kn, (batch,))
    else:  # no noise: m = n_stages + 5 candidate measurements
        noises = jnp.zeros((batch, data.initial_states.shape[1] // 2 + 5))
    L = data.d_levels.shape[0]
    lvl = jax.random.randint(kd, (batch, 3), 0, L)
    ds = data.d_levels[lvl, jnp.arange(3)[None, :]]
    return z0s, noises, ds


def open_loop_states(
    column: Column,
    key: PRNGKeyArray,
    n: int,
    *,
    duration: tuple[float, float] = (1.0, 10.0),
    input_spread: float = 0.03,
) -> Float[Array, "n 2n"]:
    """``n`` states from short open-loop runs around the nominal steady state.

    A stand-in for the operating region (tests, no ``--region``): from the steady state, each run
    holds constant inputs u⁰ ∘ (1 + ε), ε ~ U(±``input_spread``), and constant disturbances
    drawn from the 15 levels per range, for a duration ~ U(``duration``) minutes.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer; got {n!r}.")
    z_ss = column.steady_state()
    ku, kd, kt = jax.random.split(key, 3)
    us = column.u_nominal * (1 + jax.random.uniform(ku, (n, 2), minval=-1, maxval=1) * input_spread)
    levels = disturbance_levels(column)
    ds = levels[jax.random.randint(kd, (n, 3), 0, levels.shape[0]), jnp.arange(3)[None, :]]
    ts = jax.random.uniform(kt, (n,), minval=duration[0], maxval=duration[1])

    return _open_loop_final(column, z_ss, us, ds, ts)


@eqx.filter_jit
def _open_loop_final(col: Column, z_ss, us, ds, ts):
    import diffrax

    def run(u, d, t1):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, z, args: col.rhs(z, u, d)),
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


# --------------------------------------------------------------------------- loss and step
def elastic_net(params, l1: float, l2_mix: float) -> Float[Array, ""]:
    """λ1 (λ2 ‖θ̄‖₁ + ½(1 − λ2)‖θ̄‖₂²) over all inexact-array leaves of ``params`` (elastic-reg)."""
    leaves = [x for x in jax.tree_util.tree_leaves(params) if eqx.is_inexact_array(x)]
    n1 = sum(jnp.sum(jnp.abs(x)) for x in leaves)
    n2 = sum(jnp.sum(x * x) for x in leaves)
    return l1 * (l2_mix * n1 + 0.5 * (1 - l2_mix) * n2)


def _batch_objective(params, static, column, z0s, noises, ds, horizon, opts):
    policy = eqx.combine(params, static)
    return batch_objective(column, policy, z0s, noises, ds, horizon, options=opts)


_batch_objective_jit = eqx.filter_jit(_batch_objective)


def _loss(params, static, column, batch, horizon, l1, l2_mix, opts):
    z0s, noises, ds = batch
    J, ok = _batch_objective(params, static, column, z0s, noises, ds, horizon, opts)
    loss = jnp.mean(J)
    # λ1 is traced (0 without the penalty) so that penalised and plain runs share one compile.
    loss = loss + elastic_net(params, l1, l2_mix)
    return loss, (J, ok)


class TrainState(eqx.Module):
    """What evolves during a run (returned explicitly by :func:`make_step`)."""

    params: Any
    opt_state: Any
    n_skipped: Array
    n_failed_trajectories: Array

    @classmethod
    def initial(
        cls, params, optim: optax.GradientTransformation, learning_rate: float = 1e-3
    ) -> TrainState:
        """Fresh state at ``learning_rate``; the counters are int64 (not weakly typed, so the
        step never retraces)."""
        zero = jnp.zeros((), jnp.int64)
        opt_state = optim.init(params)
        hyper = dict(opt_state.hyperparams)
        hyper["learning_rate"] = jnp.asarray(learning_rate, jnp.float64)
        return cls(params, opt_state._replace(hyperparams=hyper), zero, zero)


def learning_rate_at(config: TrainingConfig, i: int, phase: int = 0) -> float:
    """The step size of iteration ``i`` (0-based) of ``phase`` (see ``final_learning_rate``)."""
    lr0, lr1 = config.learning_rate, config.final_learning_rate
    schedule = config.phase_schedule(phase)
    last = schedule[-1][0]
    start = _n_iterations(schedule) - last
    if lr1 is None or i < start:
        return lr0
    frac = (i - start) / max(1, last - 1)
    return float(lr0 * (lr1 / lr0) ** frac)


def _with_learning_rate(state: TrainState, lr: float) -> TrainState:
    hyper = dict(state.opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(lr, jnp.float64)
    return eqx.tree_at(lambda s: s.opt_state, state, state.opt_state._replace(hyperparams=hyper))


def make_optimizer(config: TrainingConfig | None = None) -> optax.GradientTransformation:
    """RMSProp with Flux.jl's defaults (module doc), the learning rate a hyperparameter in the
    optimiser *state* (``optax.inject_hyperparams``; set by :meth:`TrainState.initial`).

    One shared object: the optimiser is a static argument of the jitted step, so every run
    (any learning rate) reuses ``make_step``'s compilation.
    """
    return _RMSPROP


_RMSPROP = optax.inject_hyperparams(optax.rmsprop)(
    learning_rate=1e-3, decay=0.9, eps=1e-8, eps_in_sqrt=False
)


_TRACE_COUNT = {"make_step": 0, "data_parallel_step": 0}


def make_step(
    state: TrainState,
    static,
    column: Column,
    data: TrainingData,
    key: PRNGKeyArray,
    batch_size: int,
    horizon: float,
    l1,
    l2_mix,
    replace: bool,
    optim: optax.GradientTransformation,
    opts: SolverOptions,
):
    """One iteration: sample, loss and gradient through the closed loop, guarded RMSProp update.

    ``static`` is the non-array part of the policy (``eqx.partition(policy,
    eqx.is_inexact_array)[1]``), ``state.params`` the rest; ``batch_size``, ``horizon``,
    ``replace``, ``optim`` and ``opts`` are static (changing them recompiles); ``l1``/``l2_mix``
    (the elastic net's λ1, λ2) and the learning rate (in ``state.opt_state``) are traced.
    Returns ``(new_state, loss, info)`` where ``info`` has per-trajectory ``J`` and ``ok`` and the
    flag ``skipped`` (the update was not applied: non-finite loss/gradient or a failed solve).

    **Several processes.** In a ``jax.distributed`` run (:mod:`distil_jax.parallel`) every
    process calls ``make_step`` with the same arguments and the minibatch is split between them:
    every process draws the same minibatch from ``key``, solves and differentiates its own
    contiguous ``batch_size / process_count()`` members (one joint solve, on its own device),
    the shares' losses, gradients and per-member results are gathered to every process in one
    collective, and every process applies the same guarded update to the same averaged gradient,
    so the state stays identical on all of them. The members are then solved in
    ``process_count()`` groups instead of one, so the step equals the one-process step to the
    solver tolerance, not to round-off. ``batch_size`` must be a multiple of the number of
    processes (ValueError otherwise).
    """
    # Normalise the traced scalars so that a Python float and an array hit the same compilation.
    l1 = jnp.asarray(l1, jnp.float64)
    l2_mix = jnp.asarray(l2_mix, jnp.float64)
    args = (state, static, column, data, key, int(batch_size), float(horizon), l1, l2_mix)
    args += (bool(replace), optim, opts)
    if jax.process_count() == 1:
        return _make_step(*args)
    return _data_parallel_step(*args)


@eqx.filter_jit
def _make_step(
    state: TrainState,
    static,
    column: Column,
    data: TrainingData,
    key: PRNGKeyArray,
    batch_size: int,
    horizon: float,
    l1: Float[Array, ""],
    l2_mix: Float[Array, ""],
    replace: bool,
    optim: optax.GradientTransformation,
    opts: SolverOptions,
):
    _TRACE_COUNT["make_step"] += 1
    batch = sample_batch(key, data, batch_size, replace)
    return _train_step(state, static, column, batch, horizon, l1, l2_mix, optim, opts)


def _train_step(state, static, column, batch, horizon, l1, l2_mix, optim, opts):
    (loss, (J, ok)), grads = eqx.filter_value_and_grad(_loss, has_aux=True)(
        state.params, static, column, batch, horizon, l1, l2_mix, opts
    )
    return _guarded_update(state, loss, grads, J, ok, optim)


def _all_finite(tree) -> Bool[Array, ""]:
    leaves = jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_inexact_array))
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _guarded_update(state, loss, grads, J, ok, optim):
    good = jnp.isfinite(loss) & _all_finite(grads) & jnp.all(ok)
    # Zero the gradient of a bad step so the optimiser's arithmetic stays finite; the result
    # is then discarded anyway.
    safe_grads = jax.tree_util.tree_map(lambda g: jnp.where(good, g, 0.0), grads)
    updates, new_opt = optim.update(safe_grads, state.opt_state, state.params)
    new_params = eqx.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree_util.tree_map(
        lambda a, b: jnp.where(good, a, b) if eqx.is_array(a) else a, new, old
    )
    new_state = TrainState(
        params=keep(new_params, state.params),
        opt_state=keep(new_opt, state.opt_state),
        n_skipped=state.n_skipped + jnp.where(good, 0, 1),
        n_failed_trajectories=state.n_failed_trajectories + jnp.sum(~ok),
    )
    return new_state, loss, {"J": J, "ok": ok, "skipped": ~good}


# --------------------------------------------------------------------------- data parallel
def _data_parallel_step(state, static, column, data, key, batch_size, *args):
    """:func:`make_step` over the processes of a ``jax.distributed`` run (its doc)."""
    from jax.experimental import multihost_utils

    n_proc, rank = jax.process_count(), jax.process_index()
    parallel.check_split([batch_size], n_proc)
    horizon, l1, l2_mix, replace, optim, opts = args
    local = _local_loss_and_grads(
        state.params, static, column, data, key, batch_size, horizon, l1, l2_mix, replace, opts,
        rank, n_proc,
    )  # fmt: skip
    gathered = multihost_utils.process_allgather(local)  # (n_proc, L), NumPy, on every process
    return _apply_gathered(state, jnp.asarray(gathered), batch_size // n_proc, optim)


@eqx.filter_jit
def _local_loss_and_grads(
    params, static, column, data, key, batch_size, horizon, l1, l2_mix, replace, opts, rank, n_proc
):
    """This process's share of a data-parallel step: ``[loss, gradient, J, ok]`` flat."""
    _TRACE_COUNT["data_parallel_step"] += 1
    b = batch_size // n_proc
    batch = tuple(
        a[rank * b : (rank + 1) * b] for a in sample_batch(key, data, batch_size, replace)
    )
    (loss, (J, ok)), grads = eqx.filter_value_and_grad(_loss, has_aux=True)(
        params, static, column, batch, horizon, l1, l2_mix, opts
    )
    flat, _ = jax.flatten_util.ravel_pytree(grads)
    return jnp.concatenate([loss[None], flat, J, ok.astype(jnp.float64)])


@eqx.filter_jit
def _apply_gathered(state, gathered, b, optim):
    _, unravel = jax.flatten_util.ravel_pytree(state.params)
    n = gathered.shape[1] - 1 - 2 * b
    # Equal shares: the mean of the shares' losses (each mean J plus the same penalty) and
    # gradients is the whole minibatch's.
    loss = jnp.mean(gathered[:, 0])
    grads = unravel(jnp.mean(gathered[:, 1 : 1 + n], axis=0))
    J = gathered[:, 1 + n : 1 + n + b].reshape(-1)
    ok = gathered[:, 1 + n + b :].reshape(-1) > 0.5
    return _guarded_update(state, loss, grads, J, ok, optim)


#: The update for a given minibatch ``(z0s, noises, ds)``, jitted: the guarded RMSProp step of
#: :func:`make_step` without the sampling, so that the batch can be placed (e.g. sharded over
#: devices, :mod:`distil_jax.sharding`) by the caller. Arguments: ``(state, static, column,
#: batch, horizon, l1, l2_mix, optim, opts)``; returns ``(new_state, loss, info)``.
train_step = eqx.filter_jit(_train_step)


def evaluate(
    column: Column,
    policy: AbstractPolicy,
    z0s: Float[Array, "B 2n"],
    noises: Float[Array, "B m"],
    ds: Float[Array, "B 3"],
    horizon: float,
    options: SolverOptions | None = None,
) -> Float[Array, ""]:
    """Mean J over given samples (a fixed evaluation set); raises if any solve fails."""
    opts = SolverOptions() if options is None else options
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    J, ok = _batch_objective_jit(
        params,
        static,
        column,
        jnp.asarray(z0s),
        jnp.asarray(noises),
        jnp.asarray(ds),
        float(horizon),
        opts,
    )
    if not bool(jnp.all(ok)):
        from .errors import SolverFailure

        bad = np.flatnonzero(~np.asarray(ok)).tolist()
        raise SolverFailure(f"evaluate: closed-loop solve failed for samples {bad}.")
    return jnp.mean(J)


# --------------------------------------------------------------------------- checkpoints
def _serialise(tree) -> bytes:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    return buf.getvalue()


def _save_checkpoint(path: str, header: dict, tree) -> None:
    head = json.dumps(header).encode()
    atomic_write(path, CHECKPOINT_MAGIC + len(head).to_bytes(8, "little") + head + _serialise(tree))


def _read_checkpoint_header(path: str) -> tuple[dict, bytes]:
    with open(path, "rb") as f:
        raw = f.read()
    if not raw.startswith(CHECKPOINT_MAGIC):
        raise UserInputError(f"{path} is not a distil_jax training checkpoint.")
    off = len(CHECKPOINT_MAGIC)
    try:
        n = int.from_bytes(raw[off : off + 8], "little")
        header = json.loads(raw[off + 8 : off + 8 + n])
    except (ValueError, UnicodeDecodeError) as err:
        raise UserInputError(f"checkpoint {path} is corrupt (bad header): {err}") from None
    return header, raw[off + 8 + n :]


def checkpoint_progress(path: str | os.PathLike) -> tuple[int, int]:
    """``(iterations done, iterations in all)`` of the run a checkpoint was written by."""
    path = os.fspath(path)
    header, _ = _read_checkpoint_header(path)
    try:
        config = TrainingConfig.from_json(header["config"])
        phase, done = int(header["phase"]), int(header["iteration"])
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"checkpoint {path} is corrupt (bad header): {err}") from None
    lengths = config.phase_lengths
    return sum(lengths[:phase]) + done, sum(lengths)


def _saved_config(header: dict) -> dict | None:
    """The checkpoint's config as this version writes it (fields added since get defaults)."""
    try:
        return TrainingConfig.from_json(header["config"]).to_json()
    except (KeyError, TypeError, ValueError):
        return header.get("config")


def _deserialise(payload: bytes, template, path: str):
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
    except Exception as err:
        raise UserInputError(f"checkpoint {path} is corrupt or does not match: {err}") from None


# --------------------------------------------------------------------------- the training loop
@dataclasses.dataclass
class TrainingResult:
    """``policy`` the trained policy; ``history`` per-iteration arrays (``loss`` as computed,
    ``skipped`` whether the update was discarded, ``failed`` trajectories, ``phase``); counters;
    ``selected_names`` (κ_reg: the measurements kept); ``initial_policy``; for κ_reg the
    ``penalised_policy`` of the first stage."""

    policy: AbstractPolicy
    initial_policy: AbstractPolicy
    history: dict
    n_skipped: int
    n_failed_trajectories: int
    selected_names: tuple[str, ...]
    config: TrainingConfig
    seed: int
    penalised_policy: AbstractPolicy | None = None

    def summary(self) -> dict:
        loss = np.asarray(self.history["loss"], dtype=float)
        finite = loss[np.isfinite(loss) & ~np.asarray(self.history["skipped"], bool)]
        tail = finite[-min(50, finite.size) :] if finite.size else finite
        return {
            "iterations": int(loss.size),
            "first_loss": float(finite[0]) if finite.size else None,
            "final_loss_mean_last_50": float(tail.mean()) if tail.size else None,
            "min_loss": float(finite.min()) if finite.size else None,
            "n_skipped": self.n_skipped,
            "n_failed_trajectories": self.n_failed_trajectories,
        }


def initial_policy(column: Column, config: TrainingConfig, seed: int) -> MLPPolicy:
    """The seed's initial policy (key = first half of ``split(PRNGKey(seed))``)."""
    k_init, _ = jax.random.split(jax.random.PRNGKey(seed))
    return MLPPolicy(column, k_init, names=config.names, width=config.width)


def _restrict(
    init: MLPPolicy, trained: MLPPolicy, column: Column, keep: Sequence[int]
) -> MLPPolicy:
    """κ_reg's retrain start: ``init`` on the kept inputs, H from ``trained`` (module doc)."""
    names = [init.selection.names[i] for i in keep]
    idx = jnp.asarray(keep)
    template = MLPPolicy(column, jax.random.PRNGKey(0), names=names, width=init.width)
    return eqx.tree_at(
        lambda p: (p.H, p.W0, p.b0, p.W1, p.b1),
        template,
        (trained.H[idx], init.W0[:, idx], init.b0, init.W1, init.b1),
    )


def _phase_iteration_keys(seed: int, phase: int):
    _, k_train = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.fold_in(k_train, phase)


def train(
    column: Column,
    config: TrainingConfig,
    initial_states,
    *,
    seed: int = 0,
    noise_set=None,
    noise_model: NoiseModel | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 100,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, int, float], None] | None = None,
    options: SolverOptions | None = None,
    policy: AbstractPolicy | None = None,
) -> TrainingResult:
    """Train a policy per ``config`` (module doc); returns a :class:`TrainingResult`.

    ``initial_states`` (N, 2n): the discretised initial-state set. ``noise_set`` (N_η, m): the
    discretised noise (else η ~ ``noise_model`` or the SPEC noise). ``checkpoint_path``: written
    atomically every ``checkpoint_every`` iterations and at the end of each phase;
    ``resume=True`` continues from it (same config and seed required) and ends bit-identical to
    an uninterrupted run. ``callback(phase, iteration, loss)`` is called after every iteration
    (raising from it interrupts the run; the last checkpoint stays valid). ``policy``: start
    from this policy instead of the seed's :class:`MLPPolicy` (any :class:`AbstractPolicy`;
    the κ_reg retrain needs an MLPPolicy); ``config.names`` (and, for an MLPPolicy,
    ``config.width``) are then replaced by the policy's own in the result's config.

    In a ``jax.distributed`` run of several processes (:mod:`distil_jax.parallel`) every
    process calls ``train`` with the same arguments; each step then splits the minibatch
    between them (:func:`make_step`; every minibatch size must be a multiple of the number of
    processes), every process returns the same result, and only process 0 shows progress and
    writes the checkpoint (``callback`` is called on every process).
    """
    check_seed(seed)
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be a positive integer; got {checkpoint_every!r}.")
    opts = SolverOptions(rtol=config.rtol, atol=config.atol) if options is None else options
    data = make_training_data(column, config, initial_states, noise_set, noise_model)
    N = data.initial_states.shape[0]
    for b in config.batch_sizes:
        if not config.replace and b > N:
            raise ValueError(
                f"batch size {b} exceeds the {N} initial states; cannot sample without replacement."
            )
    parallel.check_split(config.batch_sizes, jax.process_count())
    # A data-parallel run keeps identical state on every process; one of them writes.
    writer = jax.process_index() == 0
    if policy is None:
        init = initial_policy(column, config, seed)
    elif not isinstance(policy, AbstractPolicy):
        raise TypeError(f"policy must be an AbstractPolicy; got {type(policy).__name__}.")
    else:
        init = policy
        # The result (and a saved policy's metadata) must describe the policy trained, not the
        # preset's default architecture: its measurements, and its width if it is an MLP.
        given = {"names": tuple(policy.measurement_names)}
        if isinstance(policy, MLPPolicy):
            given["width"] = int(policy.width)
        config = dataclasses.replace(config, **given)
    optim = make_optimizer(config)
    n_phases = config.n_phases
    if n_phases == 2 and not isinstance(init, MLPPolicy):
        raise ValueError("the κ_reg selection-and-retrain procedure needs an MLPPolicy.")
    ckpt = None if checkpoint_path is None else os.fspath(checkpoint_path)
    if resume and ckpt is None:
        raise ValueError("resume=True needs a checkpoint_path.")

    history = {"loss": [], "skipped": [], "failed": [], "phase": []}
    phase, it0 = 0, 0
    policy = init
    keep_idx: list[int] | None = None
    penalised_policy = None
    state = None
    if resume:
        if not os.path.exists(ckpt):
            raise FileNotFoundError(f"no checkpoint to resume from at {ckpt}.")
        header, payload = _read_checkpoint_header(ckpt)
        saved_config = _saved_config(header)
        if saved_config != config.to_json() or header.get("seed") != seed:
            saved = dict(saved_config or {}, seed=header.get("seed"))
            now = dict(config.to_json(), seed=seed)
            diff = [
                f"{k}: {saved.get(k)!r} there, {now.get(k)!r} now"
                for k in sorted(set(saved) | set(now))
                if saved.get(k) != now.get(k)
            ]
            raise UserInputError(
                f"checkpoint {ckpt} was written by a different configuration or seed "
                f"({'; '.join(diff[:4])}{'; ...' if len(diff) > 4 else ''}): resume with the "
                "same settings, or start afresh (the checkpoint is then overwritten)."
            )
        phase, it0 = header["phase"], header["iteration"]
        history = header["history"]
        keep_idx = header.get("keep")
        if phase == 1:
            policy = _restrict(init, init, column, keep_idx)
        params0, static = eqx.partition(policy, eqx.is_inexact_array)
        tmpl_state = TrainState.initial(params0, optim, config.learning_rate)
        pen_tmpl = eqx.filter(init, eqx.is_inexact_array) if phase == 1 else None
        state, pen_params = _deserialise(payload, (tmpl_state, pen_tmpl), ckpt)
        if phase == 1:
            penalised_policy = eqx.combine(pen_params, eqx.partition(init, eqx.is_inexact_array)[1])
        policy = eqx.combine(state.params, static)

    bar = None
    if progress and writer:
        from tqdm.auto import tqdm

        lengths = config.phase_lengths
        bar = tqdm(total=sum(lengths), desc=f"train {config.preset}", unit="it")
        bar.update(sum(lengths[:phase]) + it0)

    try:
        while phase < n_phases:
            l1 = config.l1 if phase == 0 else 0.0
            params, static = eqx.partition(policy, eqx.is_inexact_array)
            if state is None:
                state = TrainState.initial(params, optim, config.learning_rate)
            phase_key = _phase_iteration_keys(seed, phase)
            schedule = config.phase_schedule(phase)
            boundaries = np.cumsum([s[0] for s in schedule])
            n_iter = int(boundaries[-1])
            running = None
            for i in range(it0, n_iter):
                b = schedule[int(np.searchsorted(boundaries, i, side="right"))][1]
                key = jax.random.fold_in(phase_key, i)
                if config.final_learning_rate is not None:
                    state = _with_learning_rate(state, learning_rate_at(config, i, phase))
                state, loss, info = make_step(
                    state,
                    static,
                    column,
                    data,
                    key,
                    b,
                    float(config.horizon),
                    jnp.asarray(l1, jnp.float64),
                    jnp.asarray(config.l2_mix, jnp.float64),
                    config.replace,
                    optim,
                    opts,
                )
                loss_f, skipped = float(loss), bool(info["skipped"])
                history["loss"].append(loss_f)
                history["skipped"].append(skipped)
                history["failed"].append(int(np.sum(~np.asarray(info["ok"]))))
                history["phase"].append(phase)
                if not skipped:
                    running = loss_f if running is None else 0.95 * running + 0.05 * loss_f
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        loss=f"{running:.4g}" if running is not None else "nan",
                        skipped=int(state.n_skipped),
                    )
                done = i + 1
                due = done % checkpoint_every == 0 or done == n_iter
                if ckpt is not None and writer and due:
                    pen = (
                        None
                        if penalised_policy is None
                        else eqx.filter(penalised_policy, eqx.is_inexact_array)
                    )
                    _save_checkpoint(
                        ckpt,
                        {
                            "format": 1,
                            "package_version": __version__,
                            "config": config.to_json(),
                            "seed": seed,
                            "phase": phase,
                            "iteration": done,
                            "keep": keep_idx,
                            "history": history,
                        },
                        (state, pen),
                    )
                if callback is not None:
                    callback(phase, i, loss_f)
            policy = eqx.combine(state.params, static)
            if phase == 0 and n_phases == 2:
                penalised_policy = policy
                H = np.asarray(policy.H)
                keep_idx = [int(i) for i in np.flatnonzero(np.abs(H) >= config.select_threshold)]
                if not keep_idx:
                    raise ValueError(
                        f"the elastic net (λ1 = {config.l1}) drove every |H| below "
                        f"{config.select_threshold}: no measurement selected. Lower λ1."
                    )
                policy = _restrict(init, policy, column, keep_idx)
            phase, it0, state = phase + 1, 0, None
    finally:
        if bar is not None:
            bar.close()

    if not bool(_all_finite(policy)):
        raise SolverFailure(
            f"training ended with non-finite parameters (learning rate {config.learning_rate:g}: "
            "the updates overflowed); nothing is returned. Use a smaller learning rate."
        )
    return TrainingResult(
        policy=policy,
        initial_policy=init,
        history={k: np.asarray(v) for k, v in history.items()},
        n_skipped=int(np.sum(history["skipped"])),
        n_failed_trajectories=int(np.sum(history["failed"])),
        selected_names=tuple(policy.measurement_names),
        config=config,
        seed=seed,
        penalised_policy=penalised_policy,
    )
