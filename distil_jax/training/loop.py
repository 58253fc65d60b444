"""The training loop: :func:`train` runs a procedure of phases (docs/training.md, "Training").

A phase trains one policy on its schedule, one :func:`~distil_jax.training.make_step` per
iteration, iteration ``i`` of phase ``p`` drawing with ``fold_in(fold_in(train_key, p), i)``
(``train_key``: the second half of ``split(PRNGKey(seed))``), so a resumed run draws what an
uninterrupted one would. The plain procedure is one phase; κ_reg's is the penalised phase, the
selection of the measurements it kept and the retraining of the policy restricted to them
(paper §5.2.2; :mod:`distil_jax.training.selection`). With ``polish_iterations`` either ends with
the polish (:mod:`distil_jax.training.polish`), index and key stream ``n_phases``: its fixed
sample is drawn once with ``fold_in(train_key, n_phases)``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import parallel
from ..errors import SolverFailure, check_seed
from ..measurements import NoiseModel
from ..plant import AbstractPlant
from ..policy import AbstractPolicy, MLPPolicy
from ..progress import AbstractProgressMeter, NoProgressMeter, Progress, as_progress_meter
from . import checkpoint
from .config import Phase, TrainingConfig
from .data import TrainingData, make_training_data, sample_batch
from .polish import polish_optimizer, polish_step
from .selection import restrict, selected_inputs
from .step import LossSpec, TrainState, make_optimizer, make_step

__all__ = ["TrainingResult", "initial_policy", "train"]


@dataclasses.dataclass
class TrainingResult:
    """What :func:`train` returns: the trained ``policy`` and its ``initial_policy``; the
    ``history`` per iteration (``loss`` as computed, ``skipped`` whether the update was
    discarded, ``failed`` trajectories, ``phase``) and its counters; ``selected_names`` (the
    measurements the policy reads); the ``config`` and ``seed`` of the run; for κ_reg the
    ``penalised_policy`` of the first phase."""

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
        """The run in numbers: its iterations (the polish's included), the minibatch losses'
        first, last-50 mean and least (the phases' alone), the counters, and with a polish
        its fixed sample's objective at its start and end."""
        loss = np.asarray(self.history["loss"], dtype=float)
        good = np.isfinite(loss) & ~np.asarray(self.history["skipped"], bool)
        polish = np.asarray(self.history["phase"]) == self.config.polish_phase
        finite = loss[good & ~polish]
        tail = finite[-min(50, finite.size) :] if finite.size else finite
        out = {
            "iterations": int(loss.size),
            "first_loss": float(finite[0]) if finite.size else None,
            "final_loss_mean_last_50": float(tail.mean()) if tail.size else None,
            "min_loss": float(finite.min()) if finite.size else None,
            "n_skipped": self.n_skipped,
            "n_failed_trajectories": self.n_failed_trajectories,
        }
        if self.config.polish_iterations:
            sample = loss[good & polish]
            out["polish_objective_start"] = float(sample[0]) if sample.size else None
            out["polish_objective_end"] = float(sample[-1]) if sample.size else None
        return out


def initial_policy(plant: AbstractPlant, config: TrainingConfig, seed: int) -> MLPPolicy:
    """The seed's initial policy (key: the first half of ``split(PRNGKey(seed))``)."""
    k_init, _ = jax.random.split(jax.random.PRNGKey(seed))
    return MLPPolicy(plant, k_init, names=config.names, width=config.width)


def _phase_key(seed: int, phase: int):
    _, k_train = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.fold_in(k_train, phase)


@dataclasses.dataclass
class _Run:
    """One call of :func:`train`: what it trains on, its record so far, where it reports."""

    plant: AbstractPlant
    config: TrainingConfig
    data: TrainingData
    seed: int
    checkpoint_path: str | None
    checkpoint_every: int
    callback: Callable[[int, int, float], None] | None
    saved: checkpoint.Saved | None = None
    bar: Progress = dataclasses.field(default_factory=Progress)
    history: dict = dataclasses.field(
        default_factory=lambda: {"loss": [], "skipped": [], "failed": [], "phase": []}
    )
    penalised: AbstractPolicy | None = None
    keep: list[int] | None = None
    _running: float | None = None

    @property
    def done(self) -> int:
        """Iterations done before this call (those of the checkpoint resumed from)."""
        return len(self.history["loss"])

    def train_phase(self, phase: Phase, policy: AbstractPolicy) -> AbstractPolicy:
        """Train ``policy`` for ``phase`` (from the checkpoint if it holds this phase). A phase
        finished before the checkpoint returns κ_reg's penalised policy (the only earlier
        result a later phase needs; the later phase resumes from the checkpoint's state)."""
        saved = self.saved
        if saved is not None and saved.phase > phase.index:  # finished before the checkpoint
            return saved.penalised
        if saved is not None and saved.phase == phase.index:
            state, start = saved.state, saved.iteration
        else:
            state, start = TrainState.initial(policy, make_optimizer(self.config, phase.index)), 0
        spec = LossSpec.of(self.config, phase)
        key = _phase_key(self.seed, phase.index)
        self._running = None
        for i in range(start, phase.n_iterations):
            step_key = jax.random.fold_in(key, i)
            state, loss, info = make_step(
                state, self.plant, self.data, step_key, phase.batch_size(i), spec
            )
            failed = int(np.sum(~np.asarray(info["ok"])))
            self._record(
                phase.index,
                phase.n_iterations,
                i,
                float(loss),
                bool(info["skipped"]),
                failed,
                state,
                int(state.n_skipped),
            )
        return state.policy

    def polish(self, policy: AbstractPolicy) -> AbstractPolicy:
        """The polish of ``policy`` (:mod:`distil_jax.training.polish`; from the checkpoint
        if it holds the polish, ``policy`` then unused)."""
        config, index = self.config, self.config.polish_phase
        n = config.polish_iterations
        saved = self.saved
        if saved is not None and saved.phase == index:
            state, start = saved.state, saved.iteration
        else:
            state, start = TrainState.initial(policy, polish_optimizer()), 0
        last = config.phases[-1]  # unpenalised (TrainingConfig checks it)
        horizon = config.horizon if config.polish_horizon is None else config.polish_horizon
        spec = LossSpec(horizon, last.l1, last.l2_mix, config.solver, config.objective)
        batch = sample_batch(_phase_key(self.seed, index), self.data, config.polish_batch)
        self._running = None
        stopped = any(self.history["skipped"][len(self.history["loss"]) - start :])
        for i in range(start, n):
            if stopped:  # an earlier iteration ended non-finite: the rest are skipped
                self._record(index, n, i, math.nan, True, 0, state, self._skips + 1)
                continue
            new, value = polish_step(state, self.plant, batch, spec)
            value = float(value)
            stopped = not (math.isfinite(value) and _all_finite(new.policy))
            if not stopped:
                state = new
            self._record(index, n, i, value, stopped, 0, state, self._skips + stopped)
        return state.policy

    @property
    def _skips(self) -> int:
        return int(np.sum(self.history["skipped"]))

    def _record(self, index, n, i, loss, skipped, failed, state, n_skipped) -> None:
        """Iteration ``i`` (0-based) of the ``n`` of phase ``index``: its history entry, the
        progress bar, the checkpoint when due and the callback."""
        self.history["loss"].append(loss)
        self.history["skipped"].append(skipped)
        self.history["failed"].append(failed)
        self.history["phase"].append(index)
        if not skipped:
            self._running = loss if self._running is None else 0.95 * self._running + 0.05 * loss
        shown = "nan" if self._running is None else f"{self._running:.4g}"
        self.bar.update(1, loss=shown, skipped=n_skipped)
        done = i + 1
        due = done % self.checkpoint_every == 0 or done == n
        if self.checkpoint_path is not None and due:
            checkpoint.save(
                self.checkpoint_path,
                self.config,
                self.seed,
                (index, done),
                self.history,
                state,
                self.penalised,
                self.keep,
            )
        if self.callback is not None:
            self.callback(index, i, loss)


def _train_plain(run: _Run, init: AbstractPolicy) -> AbstractPolicy:
    """One phase on ``schedule``."""
    return run.train_phase(run.config.phase(0), init)


def _train_kappa_reg(run: _Run, init: MLPPolicy) -> AbstractPolicy:
    """Penalised training, selection of the inputs whose |H| stayed above the threshold, and
    the unpenalised retraining of the policy restricted to them."""
    penalised_phase, retrain_phase = run.config.phases
    run.penalised = run.train_phase(penalised_phase, init)
    run.keep = selected_inputs(run.penalised, run.config.select_threshold)
    return run.train_phase(retrain_phase, restrict(init, run.penalised, run.plant, run.keep))


def _starting_policy(plant, config, seed, policy) -> tuple[AbstractPolicy, TrainingConfig]:
    """The policy the run starts from, and ``config`` describing it (a given policy's
    measurements, and its width if it is an MLPPolicy, replace the config's)."""
    if policy is None:
        return initial_policy(plant, config, seed), config
    if not isinstance(policy, AbstractPolicy):
        raise TypeError(f"policy must be an AbstractPolicy; got {type(policy).__name__}.")
    given = {"names": tuple(policy.measurement_names)}
    if isinstance(policy, MLPPolicy):
        given["width"] = int(policy.width)
    if config.n_phases == 2 and not isinstance(policy, MLPPolicy):
        raise ValueError("the κ_reg selection-and-retrain procedure needs an MLPPolicy.")
    return policy, dataclasses.replace(config, **given)


def _check_run(config: TrainingConfig, data: TrainingData, checkpoint_every, resume, path):
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be a positive integer; got {checkpoint_every!r}.")
    if resume and path is None:
        raise ValueError("resume=True needs a checkpoint_path.")
    N = data.initial_states.shape[0]
    for b in config.batch_sizes + ([config.polish_batch] if config.polish_iterations else []):
        if not config.replace and b > N:
            raise ValueError(
                f"batch size {b} exceeds the {N} initial states; cannot sample without replacement."
            )
    parallel.check_split(config.batch_sizes, jax.process_count())


def _all_finite(tree) -> bool:
    leaves = jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_inexact_array))
    return all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


def train(
    plant: AbstractPlant,
    config: TrainingConfig,
    initial_states,
    *,
    seed: int = 0,
    noise_set=None,
    noise_model: NoiseModel | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 100,
    resume: bool = False,
    progress: bool | AbstractProgressMeter = True,
    callback: Callable[[int, int, float], None] | None = None,
    policy: AbstractPolicy | None = None,
) -> TrainingResult:
    """Train a policy per ``config`` on ``plant``.

    **Arguments:**

    - ``initial_states``: (N, n_z) the discretised initial-state set. ``noise_set``: (N_η, m)
      the discretised noise (else η ~ ``noise_model``, default the plant's noise).
    - ``checkpoint_path``: written atomically every ``checkpoint_every`` iterations and at the
      end of each phase; ``resume=True`` continues from it (same config and seed), ending
      bit-identical to an uninterrupted run.
    - ``progress``: True (a tqdm bar), False, or an
      :class:`~distil_jax.progress.AbstractProgressMeter`.
    - ``callback(phase, iteration, loss)``: called after every iteration (raising from it
      interrupts the run; the last checkpoint stays valid).
    - ``policy``: start from this :class:`~distil_jax.AbstractPolicy` instead of the seed's
      MLPPolicy (κ_reg needs an MLPPolicy); the result's config then records its measurements
      (and width).

    In a ``jax.distributed`` run (:mod:`distil_jax.parallel`) every process calls ``train``
    with the same arguments and gets the same result; every minibatch size must be a multiple
    of the number of processes; process 0 alone shows progress and writes the checkpoint.

    **Returns** a :class:`TrainingResult`.

    **Raises** ValueError or UserInputError for bad inputs, a checkpoint of another run, or a
    κ_reg run that selects nothing; FileNotFoundError to resume without a checkpoint;
    SolverFailure if the parameters end non-finite.
    """
    check_seed(seed)
    init, config = _starting_policy(plant, config, seed, policy)
    data = make_training_data(plant, config, initial_states, noise_set, noise_model)
    path = None if checkpoint_path is None else os.fspath(checkpoint_path)
    _check_run(config, data, checkpoint_every, resume, path)
    writer = jax.process_index() == 0  # every process holds the same state; one writes
    run = _Run(plant, config, data, seed, path if writer else None, checkpoint_every, callback)
    if resume:
        run.saved = checkpoint.load(path, config, seed, plant, init)
        run.history = run.saved.history
    meter = as_progress_meter(progress) if writer else NoProgressMeter()
    procedure = _train_kappa_reg if config.n_phases == 2 else _train_plain
    total = sum(config.phase_lengths)
    with meter.start(total, f"train {config.preset}", "it", initial=run.done) as run.bar:
        trained = procedure(run, init)
        if config.polish_iterations:
            trained = run.polish(trained)
    if not _all_finite(trained):
        raise SolverFailure(
            f"training ended with non-finite parameters (learning rate {config.learning_rate:g}: "
            "the updates overflowed); nothing is returned. Use a smaller learning rate."
        )
    return TrainingResult(
        policy=trained,
        initial_policy=init,
        history={k: np.asarray(v) for k, v in run.history.items()},
        n_skipped=int(np.sum(run.history["skipped"])),
        n_failed_trajectories=int(np.sum(run.history["failed"])),
        selected_names=tuple(trained.measurement_names),
        config=config,
        seed=seed,
        penalised_policy=run.penalised,
    )
