"""distil_jax: closed-loop training of output-feedback NN control policies for distillation.

``import distil_jax as dj`` turns on float64 in JAX (see :mod:`distil_jax._numerics`). CasADi is
only imported by :mod:`distil_jax.nmpc`; ``dj.NMPC`` imports it on first use.
"""

from . import (
    _numerics,  # noqa: F401  (enables float64 before any array is made)
    parallel,
)
from ._version import __version__
from .closed_loop import (
    ClosedLoopSolution,
    SampledResult,
    SolverOptions,
    batch_objective,
    simulate,
    simulate_batch,
    simulate_sampled,
    trajectory_objective,
)
from .column import Column
from .controllers import ConstantController, SampledController
from .cstr import CSTR
from .disturbances import (
    TEST_SEED,
    TRAINING_SEED,
    VALIDATION_SEED,
    DisturbanceSequence,
    SequenceSettings,
    generate_sequence,
    plot_disturbances,
    read_disturbances,
    write_disturbances,
)
from .errors import SolverFailure, UserInputError
from .estimation import EKFState, EstimatorController, ExtendedKalmanFilter, InputDisturbancePlant
from .measurements import MeasurementSelection, NoiseModel, select_measurements
from .mismatch import InputGainPlant, Mismatch, MismatchDistribution
from .offset_free import OffsetFreePolicy
from .online import JitPolicy, NumpyPolicy, to_casadi, use_synchronous_dispatch
from .plant import AbstractPlant
from .policy import AbstractPolicy, AbstractStatefulPolicy, MLPPolicy, StatefulMLPPolicy
from .policy_io import load_policy, save_policy
from .progress import AbstractProgressMeter, NoProgressMeter, TqdmProgressMeter
from .region import (
    OperatingRegion,
    RegionSettings,
    build_region,
    iman_conover,
    load_region,
    plot_region_violin,
    save_region,
)
from .training import PRESETS, TrainingConfig, TrainingResult, preset, train

__all__ = [
    "__version__",
    "AbstractPlant",
    "AbstractPolicy",
    "AbstractProgressMeter",
    "AbstractStatefulPolicy",
    "CSTR",
    "ClosedLoopSolution",
    "Column",
    "ConstantController",
    "DisturbanceSequence",
    "EKFState",
    "EstimatorController",
    "ExtendedKalmanFilter",
    "InputDisturbancePlant",
    "JitPolicy",
    "MLPPolicy",
    "MeasurementSelection",
    "InputGainPlant",
    "Mismatch",
    "MismatchDistribution",
    "NMPC",
    "NoProgressMeter",
    "NoiseModel",
    "NumpyPolicy",
    "OffsetFreePolicy",
    "OperatingRegion",
    "PRESETS",
    "RegionSettings",
    "SampledController",
    "SampledResult",
    "SequenceSettings",
    "SolverFailure",
    "SolverOptions",
    "StatefulMLPPolicy",
    "TEST_SEED",
    "TRAINING_SEED",
    "TrainingConfig",
    "TrainingResult",
    "TqdmProgressMeter",
    "UserInputError",
    "VALIDATION_SEED",
    "batch_objective",
    "build_region",
    "generate_sequence",
    "iman_conover",
    "load_policy",
    "load_region",
    "parallel",
    "plot_disturbances",
    "plot_region_violin",
    "preset",
    "read_disturbances",
    "save_policy",
    "save_region",
    "select_measurements",
    "simulate",
    "simulate_batch",
    "simulate_sampled",
    "to_casadi",
    "train",
    "trajectory_objective",
    "use_synchronous_dispatch",
    "write_disturbances",
]


def __getattr__(name: str):
    if name == "NMPC":  # lazy: importing CasADi is the NMPC's business only
        from .nmpc import NMPC

        return NMPC
    raise AttributeError(f"module 'distil_jax' has no attribute {name!r}")
