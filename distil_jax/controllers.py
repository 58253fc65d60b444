"""Sampled-data controllers driven from Python (the NMPC, constant inputs, user code).

The closed-loop simulator calls a controller every sample (30 s by default) with the plant's
exact state, the (possibly noisy) candidate measurements and the current disturbance, and holds
its output over the sample. JAX policies (``distil_jax.policy``) are controllers too, but run
inside a jitted loop; anything else implements this protocol.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["SampledController", "ConstantController"]


@runtime_checkable
class SampledController(Protocol):
    """A Python-level controller: ``reset()`` before a run, then ``u = ctrl(t, z, y, d)``."""

    def reset(self) -> None: ...

    def __call__(self, t: float, z: np.ndarray, y: np.ndarray, d: np.ndarray) -> np.ndarray: ...


class ConstantController:
    """The same inputs u at all times (for the column ``--controller constant:LT,VB``)."""

    def __init__(self, u):
        u = np.asarray(u, dtype=float)
        if u.ndim != 1 or u.size < 1 or not np.all(np.isfinite(u)):
            raise ValueError(
                f"a constant controller needs a 1-D array of finite inputs (for the column "
                f"[L_T, V_B]); got {u}."
            )
        self.u = u

    def reset(self) -> None:
        pass

    def __call__(self, t, z, y, d) -> np.ndarray:
        return self.u
