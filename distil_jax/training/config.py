"""What defines a training run: :class:`TrainingConfig`, its phases and the presets.

The settings and the choices behind their defaults are in docs/training.md ("Training").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import diffrax
import jax.numpy as jnp
import optax

from ..closed_loop import SolverOptions
from ..errors import UserInputError
from ..mismatch import MismatchDistribution

__all__ = [
    "OBJECTIVES",
    "PRESETS",
    "Phase",
    "TrainingConfig",
    "learning_rate_at",
    "preset",
]

Schedule = tuple[tuple[int, int], ...]


@dataclasses.dataclass(frozen=True)
class Phase:
    """One training run of a procedure: ``index`` (its key stream and checkpoint tag), its
    ``schedule`` ((iterations, n_s), ...), the elastic net's ``l1``/``l2_mix`` and the step size
    ``learning_rate``, decaying geometrically to ``final_learning_rate`` (if not None) over the
    schedule's last stage."""

    index: int
    schedule: Schedule
    l1: float
    l2_mix: float
    learning_rate: float
    final_learning_rate: float | None

    @property
    def n_iterations(self) -> int:
        return sum(it for it, _ in self.schedule)

    def batch_size(self, i: int) -> int:
        """n_s of iteration ``i`` (0-based)."""
        end = 0
        for iterations, batch in self.schedule:
            end += iterations
            if i < end:
                return batch
        return self.schedule[-1][1]

    def learning_rate_schedule(self) -> optax.Schedule:
        """The step size of each iteration as an optax schedule of the iteration count."""
        lr0, lr1 = self.learning_rate, self.final_learning_rate
        if lr1 is None:
            return optax.constant_schedule(lr0)
        last = self.schedule[-1][0]
        decay = optax.exponential_decay(lr0, max(1, last - 1), lr1 / lr0)
        schedule = optax.join_schedules(
            [optax.constant_schedule(lr0), decay], [self.n_iterations - last]
        )
        # The count as float64: optax's int32 count would make the decayed value float32.
        return lambda count: schedule(jnp.asarray(count, jnp.float64))


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """Everything that defines a training run (saved with the policy and in checkpoints).

    **Arguments:**

    - ``preset``: the preset's name (a label). ``names``: the measurements the policy reads
      (None = all); ``width``: its hidden width. ``noise``: train with measurement noise η.
    - ``l1``, ``l2_mix``: the elastic net's λ1, λ2 (paper eq. elastic-reg; ``l1 = 0``: none).
      A penalised run with ``retrain`` is κ_reg's procedure: the measurements with
      |H| ≥ ``select_threshold`` are kept and the policy on them retrained without the penalty,
      on ``retrain_schedule`` (None = ``schedule``) at ``retrain_learning_rate`` decaying to
      ``retrain_final_learning_rate`` (each None: the penalised phase's).
    - ``schedule``: ((iterations, n_s), ...) run in order, the paper's ((2000, 1), (750, 2)).
    - ``horizon``: t_f in minutes. ``learning_rate``: RMSProp's step size;
      ``final_learning_rate``: if given, the step size decays geometrically to it over the last
      stage of each phase's schedule.
    - ``disturbances``: ``"levels"`` (each component from 15 levels of its range, constant
      over each member's horizon), ``"changes"`` (drawn so at the start, then changed along the
      trajectory as in the paper's disturbance sequences: one component at a time, after dwell
      times of 0.5–10 min; :class:`~distil_jax.training.TrainingData`) or ``"nominal"``.
      ``replace``: draw initial states with replacement.
    - ``solver``: how the closed loop is integrated
      (:class:`~distil_jax.closed_loop.SolverOptions`; its tolerances are the run's).
    - ``mismatch``: a :class:`~distil_jax.MismatchDistribution` (None: the nominal plant):
      every iteration each member's plant–model mismatch is drawn from it (docs/mismatch.md).
    - ``objective``: how the minibatch's cumulative objectives J_i make the loss: ``"mean"``
      (the paper's φ, mean J_i) or ``"log_mean"`` (mean log J_i: each member's *relative*
      change counts the same, so members whose J is small — an easy disturbance or mismatch —
      are not outweighed by those with a large, partly unavoidable J; docs/training.md).
    - ``clip_norm``: if given, each gradient is clipped to this global norm before RMSProp
      (``optax.clip_by_global_norm``; None: not clipped, the paper's). The gradient's norm
      falls by about three orders of magnitude over a run (≈ 1 at the start, ≈ 4e-4 at a trained
      κ_sel), so a clip sized for the end acts on the early steps throughout (docs/training.md).
    - ``polish_iterations``: if > 0, the procedure ends with that many L-BFGS iterations on one
      fixed sample of ``polish_batch`` trajectories, drawn as a minibatch is
      (:mod:`~distil_jax.training.polish`; 0: none, the paper's), each trajectory over
      ``polish_horizon`` minutes (None: ``horizon``). The last phase must be unpenalised
      (L-BFGS needs a smooth objective).

    **Raises:** ValueError for a setting out of range.
    """

    preset: str = "all"
    names: tuple[str, ...] | None = None
    width: int = 30
    noise: bool = True
    l1: float = 0.0
    l2_mix: float = 0.99
    select_threshold: float = 1e-3
    retrain: bool = True
    schedule: Schedule = ((2000, 1), (750, 2))
    retrain_schedule: Schedule | None = None
    horizon: float = 20.0
    learning_rate: float = 1e-3
    final_learning_rate: float | None = None
    disturbances: str = "levels"
    replace: bool = True
    solver: SolverOptions = dataclasses.field(default_factory=SolverOptions)
    mismatch: MismatchDistribution | None = None
    retrain_learning_rate: float | None = None
    retrain_final_learning_rate: float | None = None
    objective: str = "mean"
    clip_norm: float | None = None
    polish_iterations: int = 0
    polish_batch: int = 256
    polish_horizon: float | None = None

    def __post_init__(self):
        self._check()
        if self.names is not None:
            object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "schedule", tuple(tuple(s) for s in self.schedule))
        if self.retrain_schedule is not None:
            object.__setattr__(
                self, "retrain_schedule", tuple(tuple(s) for s in self.retrain_schedule)
            )

    def _check(self) -> None:
        if not isinstance(self.width, int) or isinstance(self.width, bool) or self.width <= 0:
            raise ValueError(f"policy width must be a positive integer; got {self.width!r}.")
        if not (isinstance(self.horizon, int | float) and math.isfinite(self.horizon)):
            raise ValueError(f"the training horizon must be a finite number; got {self.horizon!r}.")
        if self.horizon <= 0:
            raise ValueError(f"the training horizon must be > 0 minutes; got {self.horizon}.")
        check_objective(self.objective)
        c = self.clip_norm
        if c is not None and (
            isinstance(c, bool) or not isinstance(c, int | float) or not 0 < c < math.inf
        ):
            raise ValueError(f"clip_norm must be a finite number > 0, or None; got {c!r}.")
        for what, n, low in (
            ("polish_iterations", self.polish_iterations, 0),
            ("polish_batch", self.polish_batch, 1),
        ):
            if isinstance(n, bool) or not isinstance(n, int) or n < low:
                raise ValueError(f"{what} must be an integer >= {low}; got {n!r}.")
        ph = self.polish_horizon
        if ph is not None and (
            isinstance(ph, bool) or not isinstance(ph, int | float) or not 0 < ph < math.inf
        ):
            raise ValueError(f"polish_horizon must be a finite number > 0, or None; got {ph!r}.")
        if self.polish_iterations and self.l1 > 0 and not self.retrain:
            raise ValueError(
                "the polish (polish_iterations > 0) needs an unpenalised last phase: with l1 > 0 "
                "set retrain=True (κ_reg's procedure, whose retrain is unpenalised) or l1 = 0."
            )
        _check_schedule("training schedule", self.schedule)
        if self.retrain_schedule is not None:
            _check_schedule("retrain schedule", self.retrain_schedule)
        if not (0 <= self.l1 < math.inf and 0 <= self.l2_mix <= 1):
            raise ValueError(
                f"need a finite λ1 >= 0 and 0 <= λ2 <= 1; got {self.l1}, {self.l2_mix}."
            )
        if not 0 < self.learning_rate < math.inf:
            raise ValueError(f"the learning rate must be finite and > 0; got {self.learning_rate}.")
        for what, lr in (
            ("final learning rate", self.final_learning_rate),
            ("retrain learning rate", self.retrain_learning_rate),
            ("retrain final learning rate", self.retrain_final_learning_rate),
        ):
            if lr is not None and not (isinstance(lr, int | float) and 0 < lr < math.inf):
                raise ValueError(f"the {what} must be finite and > 0, or None; got {lr!r}.")
        if self.disturbances not in ("levels", "nominal", "changes"):
            raise ValueError(
                f"disturbances must be 'levels', 'nominal' or 'changes'; got {self.disturbances!r}."
            )
        if isinstance(self.names, str):
            raise ValueError(
                f"names must be a sequence of measurement names, e.g. ({self.names!r},); got "
                f"the string {self.names!r}."
            )
        if not isinstance(self.solver, SolverOptions):
            raise ValueError(f"solver must be a SolverOptions; got {type(self.solver).__name__}.")
        if self.disturbances == "changes" and self.solver.step == "fixed":
            raise ValueError(
                "disturbances='changes' needs the adaptive solver (SolverOptions(step="
                "'adaptive')): a fixed step does not stop at a disturbance change."
            )
        if self.mismatch is not None and not isinstance(self.mismatch, MismatchDistribution):
            raise ValueError(
                "mismatch must be a MismatchDistribution or None; got "
                f"{type(self.mismatch).__name__}."
            )

    # ------------------------------------------------------------------ the procedure
    @property
    def penalised(self) -> bool:
        return self.l1 > 0

    def phase(self, index: int) -> Phase:
        """Phase 0: the (penalised) run on ``schedule``; phase 1: κ_reg's unpenalised retrain
        on ``retrain_schedule`` (or ``schedule``)."""
        if index == 0:
            return Phase(0, self.schedule, self.l1, self.l2_mix, *self._learning_rates)
        schedule = self.schedule if self.retrain_schedule is None else self.retrain_schedule
        lr0, lr1 = self.retrain_learning_rate, self.retrain_final_learning_rate
        return Phase(
            1,
            schedule,
            0.0,
            self.l2_mix,
            self.learning_rate if lr0 is None else lr0,
            self.final_learning_rate if lr1 is None else lr1,
        )

    @property
    def _learning_rates(self) -> tuple[float, float | None]:
        return self.learning_rate, self.final_learning_rate

    @property
    def phases(self) -> tuple[Phase, ...]:
        """The runs of the procedure: (training, retraining) for κ_reg, else (training,)."""
        if self.penalised and self.retrain:
            return (self.phase(0), self.phase(1))
        return (self.phase(0),)

    @property
    def n_phases(self) -> int:
        return len(self.phases)

    @property
    def iterations(self) -> int:
        """Iterations of the (first) run."""
        return self.phase(0).n_iterations

    def phase_schedule(self, phase: int) -> Schedule:
        """The schedule of phase ``phase`` (:meth:`phase`)."""
        return self.phase(phase).schedule

    @property
    def polish_phase(self) -> int | None:
        """The polish's index (its key stream and checkpoint tag: after the phases), or None
        without a polish."""
        return self.n_phases if self.polish_iterations else None

    @property
    def phase_lengths(self) -> list[int]:
        """The iterations of each phase, the polish's last if there is one."""
        polish = [self.polish_iterations] if self.polish_iterations else []
        return [p.n_iterations for p in self.phases] + polish

    @property
    def batch_sizes(self) -> list[int]:
        """Every minibatch size the run uses (all phases; not the polish's sample)."""
        return [b for p in self.phases for _, b in p.schedule]

    # ------------------------------------------------------------------ files
    def to_json(self) -> dict:
        """The config as JSON-ready data (``solver``: its fields, solver and adjoint by name;
        ``mismatch`` and the retrain's step sizes only if set, so configs without them read
        as before those fields existed)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["names"] = None if self.names is None else list(self.names)
        d["schedule"] = [list(s) for s in self.schedule]
        if self.retrain_schedule is not None:
            d["retrain_schedule"] = [list(s) for s in self.retrain_schedule]
        d["solver"] = _solver_to_json(self.solver)
        for key in ("retrain_learning_rate", "retrain_final_learning_rate"):
            if d[key] is None:  # files written before these fields existed read the same
                del d[key]
        if self.objective == "mean":  # files written before the field existed read the same
            del d["objective"]
        if self.clip_norm is None:  # the same
            del d["clip_norm"]
        if not self.polish_iterations:  # the same
            del d["polish_iterations"], d["polish_batch"]
        if self.polish_horizon is None:
            del d["polish_horizon"]
        if self.mismatch is None:
            del d["mismatch"]
        else:
            d["mismatch"] = self.mismatch.to_json()
        return d

    @classmethod
    def from_json(cls, d: dict) -> TrainingConfig:
        """The config of :meth:`to_json`, also of files written before a field existed (and of
        those that kept the tolerances as top-level ``rtol``/``atol``)."""
        d = dict(d)
        d["names"] = None if d.get("names") is None else tuple(d["names"])
        solver = dict(d.get("solver") or {})
        for tol in ("rtol", "atol"):
            if tol in d:
                solver.setdefault(tol, d.pop(tol))
        d["solver"] = _solver_from_json(solver)
        if d.get("mismatch") is not None:
            d["mismatch"] = MismatchDistribution.from_json(d["mismatch"])
        return cls(**d)  # __post_init__ turns the schedules' lists into tuples

    def with_overrides(
        self, *, iterations: int | None = None, batch: int | None = None, **kw
    ) -> TrainingConfig:
        """A copy with the schedule rescaled or replaced, and fields ``kw`` replaced.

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


OBJECTIVES = ("mean", "log_mean")


def check_objective(objective) -> str:
    """``objective`` if it is one of :data:`OBJECTIVES`; else ValueError."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}; got {objective!r}.")
    return objective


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


# SolverOptions in JSON: numbers and strings as they are, the diffrax solver and adjoint by
# class name (rebuilt with their default arguments).
_DIFFRAX_FIELDS = ("solver", "adjoint")


def _solver_to_json(opts: SolverOptions) -> dict[str, Any]:
    d = {f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)}
    for name in _DIFFRAX_FIELDS:
        if d.get(name) is not None:
            d[name] = type(d[name]).__name__
    return d


def _solver_from_json(d: dict[str, Any]) -> SolverOptions:
    d = dict(d)
    for name in _DIFFRAX_FIELDS:
        if isinstance(d.get(name), str):
            cls = getattr(diffrax, d[name], None)
            if cls is None:
                raise ValueError(f"unknown diffrax {name} {d[name]!r} in a saved config.")
            d[name] = cls()
    return SolverOptions(**d)


def learning_rate_at(config: TrainingConfig, i: int, phase: int = 0) -> float:
    """The step size of iteration ``i`` (0-based) of phase ``phase``."""
    return float(config.phase(phase).learning_rate_schedule()(i))


PRESETS: dict[str, TrainingConfig] = {
    "all": TrainingConfig(preset="all", names=None, width=30, noise=True),
    "all_nonoise": TrainingConfig(preset="all_nonoise", names=None, width=30, noise=False),
    "reg": TrainingConfig(preset="reg", names=None, width=30, noise=True, l1=0.01, l2_mix=0.99),
    "sel": TrainingConfig(preset="sel", names=("T5", "T10", "T16", "T21"), width=150, noise=True),
}


def preset(name: str, **overrides) -> TrainingConfig:
    """The policies' presets ``all``, ``all_nonoise``, ``reg``, ``sel`` (docs/training.md,
    "Policies"), any field overridable."""
    if name not in PRESETS:
        raise UserInputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}.")
    return dataclasses.replace(PRESETS[name], **overrides)
