"""What the mismatch study runs: its presets, cases, controllers and the names of its outputs
(:mod:`distil_jax.mismatch_study`)."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from ..column import Column

_GRID = tuple((a, b) for a in (0.9, 1.0, 1.1) for b in (0.9, 1.0, 1.1))
SOURCE_POLICIES = ("all", "sel", "reg")
TRAINED_POLICIES = ("sel_robust", "reg_robust", "offset_free")
#: The trainings before the sweep's, in the order they start (the longest first); κ_of's
#: warm-up is saved as a policy of its own, the start of ``offset_free``.
_TRAININGS = ("reg_robust", "offset_free_warmup", "sel_robust", "offset_free")


@dataclasses.dataclass(frozen=True)
class MismatchPreset:
    """Sizes of one mismatch study (module doc). ``training``: the ``reproduce`` preset whose
    κ_sel and κ_reg settings the robust policies take; ``gain_range``: each input's gain of the
    training distribution; ``sel_robust_gain_range``, ``reg_robust_gain_range``: κ_sel robust's
    and κ_reg robust's instead (None: ``gain_range``); ``of_*``: κ_of's training;
    ``param_cases``: ``(name, factor)``."""

    name: str
    n_changes: int = 100
    gains: tuple[tuple[float, float], ...] = _GRID
    param_cases: tuple[tuple[str, float], ...] = (
        ("alpha", 0.95),
        ("alpha", 1.05),
        ("tau_L", 1.5),
        ("M0", 0.75),
    )
    n_noise: int = 20
    ekf_n_noise: int = 5
    ekf_noise_cases: tuple[str, ...] = ("nominal", "gain_1.1_0.9")
    training: str = "full"
    gain_range: tuple[float, float] = (0.9, 1.1)
    # Chosen on the validation sequence (docs/mismatch_study.md): over [0.9, 1.1]² κ_sel robust's
    # nominal ratio rises more than κ_sel's + 0.1; over [0.925, 1.075]² it stays within it and
    # still halves κ_sel's objective under [1.1, 0.9].
    sel_robust_gain_range: tuple[float, float] | None = (0.925, 1.075)
    reg_robust_gain_range: tuple[float, float] | None = None
    # κ_of: a warm-up at the training preset's horizon, then ``of_schedule`` at ``of_horizon``.
    of_warmup_schedule: tuple[tuple[int, int], ...] = ((2000, 4),)
    of_schedule: tuple[tuple[int, int], ...] = ((1600, 4),)
    of_horizon: float = 40.0
    of_learning_rate: float = 1e-3
    of_gain: float = 4.0
    sweep_l1: tuple[float, ...] = (1.25e-4, 2.5e-4, 5e-4, 1e-3, 2e-3, 4e-3)
    # The sweep's penalised phase (None: κ_reg's) and its policies' training on the kept ones.
    sweep_schedule: tuple[tuple[int, int], ...] | None = None
    sweep_retrain_schedule: tuple[tuple[int, int], ...] = ((1000, 4), (500, 8))
    # The robust policies' schedules; None: those of the ``training`` preset's κ_sel and κ_reg.
    robust_schedule: tuple[tuple[int, int], ...] | None = None
    robust_retrain_schedule: tuple[tuple[int, int], ...] | None = None
    # ((policy, L-BFGS iterations), ...): the trained policies that end with the polish on one
    # fixed sample (TrainingConfig.polish_iterations), drawn over their own mismatch
    # distribution; the sweep's are never polished.
    polish: tuple[tuple[str, int], ...] = ()
    polish_batch: int = 256
    polish_horizon: float | None = None  # None: the policy's training horizon

    def __post_init__(self):
        unknown = sorted({n for n, _ in self.polish} - set(TRAINED_POLICIES))
        if unknown:
            raise ValueError(
                f"polish names {unknown}; only the study's trained policies "
                f"{list(TRAINED_POLICIES)} can end with the polish."
            )

    def to_json(self) -> dict:
        d = json.loads(json.dumps(dataclasses.asdict(self)))
        if not self.polish:  # a directory made before the polish existed resumes
            del d["polish"], d["polish_batch"], d["polish_horizon"]
        if self.reg_robust_gain_range is None:  # nor one made before κ_reg robust's own box
            del d["reg_robust_gain_range"]
        return d


MISMATCH_PRESETS = {
    # κ_sel robust ends with the paper study's polish (150 L-BFGS iterations, 256 trajectories
    # of 40 min) over its own gain box; κ_reg robust and κ_of got worse with it on the
    # validation sequence (docs/mismatch_study.md).
    "full": MismatchPreset("full", polish=(("sel_robust", 150),), polish_horizon=40.0),
    "quick": MismatchPreset(
        "quick",
        n_changes=3,
        gains=((1.0, 1.0), (1.1, 0.9)),
        param_cases=(("alpha", 1.05),),
        n_noise=2,
        ekf_n_noise=1,
        ekf_noise_cases=("gain_1.1_0.9",),
        training="quick",
        of_warmup_schedule=((3, 1),),
        of_schedule=((3, 1),),
        of_horizon=10.0,
        sweep_l1=(1e-3, 4e-3),
        sweep_schedule=((4, 1),),
        sweep_retrain_schedule=((4, 1),),
        robust_schedule=((4, 1),),
        robust_retrain_schedule=((4, 1),),
    ),
}


@dataclasses.dataclass(frozen=True)
class Case:
    """One plant of the study: ``gain`` (None: none) and ``params`` ``((name, factor), ...)``."""

    name: str
    gain: tuple[float, float] | None = None
    params: tuple[tuple[str, float], ...] = ()

    def mismatch(self, plant):
        """The :class:`~distil_jax.Mismatch` of this case for ``plant`` (factors applied)."""
        from ..mismatch import Mismatch

        params = {n: f * np.asarray(getattr(plant, n)) for n, f in self.params}
        return Mismatch(self.gain, params)

    @property
    def is_nominal(self) -> bool:
        return self.gain is None and not self.params

    def label(self) -> str:
        if self.is_nominal:
            return "nominal"
        if self.gain is not None:
            return f"g = [{self.gain[0]:g}, {self.gain[1]:g}]"
        return ", ".join(f"{n} ×{f:g}" for n, f in self.params)


def _gain_case(g) -> Case:
    g = (float(g[0]), float(g[1]))
    if g == (1.0, 1.0):
        return Case("nominal")
    return Case(f"gain_{g[0]:g}_{g[1]:g}", gain=g)


def study_cases(preset: MismatchPreset) -> list[Case]:
    """The cases of ``preset``: the nominal plant first, the gain errors, the parameters."""
    cases = [Case("nominal")]
    cases += [c for c in map(_gain_case, preset.gains) if not c.is_nominal]
    cases += [Case(f"{n}_x{f:g}", params=((n, float(f)),)) for n, f in preset.param_cases]
    return cases


@dataclasses.dataclass(frozen=True)
class MismatchRun:
    """What every job of one mismatch study shares (pickled into the worker processes)."""

    out: str
    source: str
    column: Column
    preset: MismatchPreset
    seed: int
    progress: bool

    def path(self, *parts: str) -> str:
        return os.path.join(self.out, *parts)

    def log(self, msg: str) -> None:
        log(msg)


def log(msg: str) -> None:
    print(f"[mismatch {time.strftime('%H:%M:%S')}] {msg}", flush=True)


#: The cases whose trajectories are kept for the figures.
_TRACED = ("nominal", "gain_1.1_0.9")


def sweep_name(l1: float, robust: bool) -> str:
    return f"sweep/l1_{l1:g}" + ("_robust" if robust else "")


def _sweep_names(preset: MismatchPreset) -> list[str]:
    return [sweep_name(l1, robust) for robust in (False, True) for l1 in preset.sweep_l1]


def _nmpc_runs(run: MismatchRun) -> list[tuple[str, str, int | None]]:
    """Every NMPC run of the study: ``(controller, case, noise index or None)``."""
    p, names = run.preset, [c.name for c in study_cases(run.preset)]
    runs = [("mpc", c, None) for c in names]
    runs += [("mpc_aware", c, None) for c in names if c != "nominal"]
    runs += [("mpc_ekf_of", c, None) for c in names]
    runs += [("mpc_ekf", c, None) for c in names if c in _TRACED]
    runs += [
        ("mpc_ekf_of", c, i) for c in p.ekf_noise_cases if c in names for i in range(p.ekf_n_noise)
    ]
    return runs


def _nmpc_key(controller: str, case: str, noise: int | None) -> str:
    return f"nmpc/{controller}__{case}" + ("" if noise is None else f"__noise{noise}")
