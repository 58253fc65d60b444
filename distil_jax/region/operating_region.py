"""The operating region's records: its settings, the fit, the NMPC run and the region itself."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..disturbances import DisturbanceSequence

__all__ = ["POINT_KEYS", "OperatingRegion", "RegionFit", "RegionSettings", "RegionTrajectory"]

#: The :class:`OperatingRegion` fields that are the sampled points, under the same names in
#: :func:`~distil_jax.region.sample_region`'s dict and in the region file.
POINT_KEYS = (
    "initial_states",
    "noise",
    "T_points",
    "M_points",
    "T_target_corr",
    "M_target_corr",
)


@dataclass(frozen=True)
class RegionSettings:
    """How the region is fitted and discretised.

    ``n_points`` quasi-random initial states and noise vectors (1000); ``truncation`` in standard
    deviations (3); ``keep_from`` (min): trajectory samples at t ≥ keep_from enter the fit (15,
    the start of the disturbance sequence); ``sample_time`` (min) of the NMPC closed loop (0.5).

    **Raises** ValueError for an ``n_points`` below 2 or a non-positive or non-finite value.
    """

    n_points: int = 1000
    truncation: float = 3.0
    keep_from: float = 15.0
    sample_time: float = 0.5

    def __post_init__(self):
        if isinstance(self.n_points, bool) or not isinstance(self.n_points, (int, np.integer)):
            raise ValueError(f"n_points must be an integer >= 2; got {self.n_points!r}.")
        if self.n_points < 2:
            raise ValueError(f"n_points must be an integer >= 2; got {self.n_points!r}.")
        if not (math.isfinite(self.truncation) and self.truncation > 0):
            raise ValueError(
                f"truncation must be > 0 standard deviations; got {self.truncation!r}."
            )
        if not (math.isfinite(self.keep_from) and self.keep_from >= 0):
            raise ValueError(f"keep_from must be >= 0 minutes; got {self.keep_from!r}.")
        if not (math.isfinite(self.sample_time) and self.sample_time > 0):
            raise ValueError(f"sample_time must be > 0 minutes; got {self.sample_time!r}.")


@dataclass(frozen=True)
class RegionFit:
    """The two fitted normals, each truncated at ±``truncation``σ (docs/nmpc.md, Operating
    region).

    For the column: ``T_*`` the tray temperatures (K), ``M_*`` the holdups (kmol). For another
    plant (:func:`~distil_jax.region.region_coordinates`): ``T_*`` the normal over its states and
    ``M_*`` empty (size 0).
    """

    T_mean: np.ndarray
    T_cov: np.ndarray
    M_mean: np.ndarray
    M_cov: np.ndarray
    truncation: float

    @property
    def T_std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.T_cov))

    @property
    def M_std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.M_cov))


@dataclass(frozen=True)
class RegionTrajectory:
    """The NMPC closed-loop run: samples every ``sample_time`` (rows of
    :class:`~distil_jax.closed_loop.SampledResult`).

    ``t`` (K,), ``z`` (K, n_z), ``u`` (K, n_u) applied, ``d`` (K, n_d); ``kept`` (K,) bool, the
    samples that entered the fit; the NMPC's per-solve ``solve_seconds``, ``solve_iterations``,
    ``solve_success`` (K,).
    """

    t: np.ndarray
    z: np.ndarray
    u: np.ndarray
    d: np.ndarray
    kept: np.ndarray
    solve_seconds: np.ndarray
    solve_iterations: np.ndarray
    solve_success: np.ndarray


@dataclass(frozen=True)
class OperatingRegion:
    """The operating region, its discretisation and how it was made.

    ``initial_states`` (n_points, n_z) and ``noise`` (n_points, n_measurements) are what training
    samples from (row i of each is one quasi-random point; draw rows of the two independently).
    ``T_points``/``M_points`` are the points of the two normals (:class:`RegionFit`) before the
    conversion to states; ``T_target_corr``/``M_target_corr`` the correlation matrices
    Iman–Conover was given (the fitted ones, made positive definite if needed). ``sequence``: the
    training disturbance sequence; ``metadata``: seeds, settings, NMPC statistics, versions.
    """

    initial_states: np.ndarray
    noise: np.ndarray
    fit: RegionFit
    T_points: np.ndarray
    M_points: np.ndarray
    T_target_corr: np.ndarray
    M_target_corr: np.ndarray
    trajectory: RegionTrajectory
    sequence: DisturbanceSequence
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(self.initial_states.shape[0])
