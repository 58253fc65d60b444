"""distil_jax: closed-loop training of output-feedback NN control policies for distillation.

``import distil_jax as dj`` turns on float64 in JAX (see :mod:`distil_jax._numerics`).
"""

from . import _numerics  # noqa: F401  (enables float64 before any array is made)
from ._version import __version__
from .column import Column
from .measurements import (
    MeasurementSelection,
    NoiseModel,
    select_measurements,
)

__all__ = [
    "__version__",
    "Column",
    "MeasurementSelection",
    "NoiseModel",
    "select_measurements",
]
