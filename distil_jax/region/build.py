"""Building the operating region: the NMPC run, the fit and the discretisation (paper §5.2.2
steps 1–3; docs/nmpc.md, Operating region).

1. :func:`run_operating_region`: the plant under the NMPC (κ_mpc) through the training
   disturbance sequence from ``plant.initial_state()`` (the column: the equimolar state), with
   :func:`~distil_jax.closed_loop.simulate_sampled`, sampled every ``sample_time``.
2. :func:`fit_region`: the two normals of the samples from ``keep_from`` on, in the plant's
   region coordinates (:func:`~distil_jax.region.region_coordinates`).
3. :func:`sample_region`: ``n_points`` quasi-random states and noise vectors
   (:mod:`~distil_jax.region.sampling`).

:func:`build_region` runs the three from one seed into an :class:`OperatingRegion`.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from .._version import __version__
from ..column import Column
from ..disturbances import (
    TRAINING_SEED,
    DisturbanceSequence,
    SequenceSettings,
    generate_sequence,
)
from ..plant import AbstractPlant
from ..progress import AbstractProgressMeter
from .coordinates import region_coordinates
from .io import REGION_FORMAT_VERSION
from .operating_region import (
    POINT_KEYS,
    OperatingRegion,
    RegionFit,
    RegionSettings,
    RegionTrajectory,
)
from .sampling import sample_noise, sample_truncated_mvn

__all__ = ["build_region", "fit_region", "run_operating_region", "sample_region"]


def run_operating_region(
    plant: AbstractPlant,
    sequence: DisturbanceSequence,
    *,
    nmpc=None,
    sample_time: float = 0.5,
    progress: bool | AbstractProgressMeter = False,
):
    """Step 1: ``plant`` under the NMPC through ``sequence`` from ``plant.initial_state()``.

    **Arguments:** ``nmpc``: the controller (default ``NMPC(plant, sample_time=sample_time)``);
    ``progress``: bool or an :class:`~distil_jax.progress.AbstractProgressMeter`, one tick per
    sample.

    **Returns** ``(result, nmpc)``: the :class:`~distil_jax.closed_loop.SampledResult` (samples
    every ``sample_time``, to the sequence's end) and the controller, whose ``stats`` hold one
    record per solve (aligned with the samples).

    **Raises** ValueError if the given NMPC's sample time is not ``sample_time``.
    """
    from ..closed_loop import simulate_sampled
    from ..nmpc import NMPC

    if nmpc is None:
        nmpc = NMPC(plant, sample_time=sample_time)
    elif abs(nmpc.sample_time - sample_time) > 1e-12:
        raise ValueError(
            f"the NMPC's sample time ({nmpc.sample_time} min) must equal the closed loop's "
            f"({sample_time} min)."
        )
    result = simulate_sampled(
        plant, nmpc, sequence, plant.initial_state(), dt=sample_time, progress=progress
    )
    return result, nmpc


def _normal(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample mean (k,) and unbiased sample covariance (k, k) of the rows of ``X`` (K, k)."""
    if X.shape[1] == 0:
        return np.zeros(0), np.zeros((0, 0))
    return X.mean(axis=0), np.atleast_2d(np.cov(X, rowvar=False))


def fit_region(
    plant: AbstractPlant,
    t: np.ndarray,
    z: np.ndarray,
    *,
    keep_from: float = 15.0,
    truncation=3.0,
) -> tuple[RegionFit, np.ndarray]:
    """Step 2: the two normals of the samples ``z`` (K, n_z) at times ``t`` (K,) ≥ ``keep_from``.

    The column's are over the tray temperatures and the holdups; another plant's over its states
    (:func:`~distil_jax.region.region_coordinates`).

    **Returns** ``(fit, kept)`` with ``kept`` (K,) the boolean mask of the samples used (sample
    mean and unbiased sample covariance).

    **Raises** ValueError for a ``z`` not of shape (K, n_z) or fewer than 2 kept samples.
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or z.shape[1] != plant.n_states or z.shape[0] != t.shape[0]:
        raise ValueError(
            f"z must have shape ({t.shape[0]}, {plant.n_states}) matching t; got {z.shape}."
        )
    kept = t >= keep_from
    if kept.sum() < 2:
        raise ValueError(
            f"fewer than 2 trajectory samples at t >= keep_from = {keep_from} min "
            f"(the run ends at {t[-1] if t.size else 'nothing'}); use a longer sequence."
        )
    first, second = region_coordinates(plant).split(z[kept])
    (T_mean, T_cov), (M_mean, M_cov) = _normal(first), _normal(second)
    fit = RegionFit(T_mean, T_cov, M_mean, M_cov, truncation=float(truncation))
    return fit, kept


def sample_region(
    plant: AbstractPlant, fit: RegionFit, n_points: int, seed: int, noise_model=None
) -> dict[str, np.ndarray]:
    """Step 3: ``n_points`` quasi-random initial states and noise vectors from ``fit``.

    Each normal is sampled by :func:`~distil_jax.region.sample_truncated_mvn`, cut at the
    coordinates' hard limits (the column's temperatures at the boiling points, so compositions
    stay in [0, 1]), and the points are converted to states; the noise
    (:func:`~distil_jax.region.sample_noise`) is ``noise_model``'s (default
    ``NoiseModel(plant)``). Independent streams from ``numpy.random.SeedSequence(seed)``.

    **Returns** a dict with ``initial_states`` (n_points, n_z), ``noise`` (n_points, m),
    ``T_points``, ``M_points``, ``T_marginals``, ``M_marginals``, ``T_target_corr``,
    ``M_target_corr``.

    **Raises** ValueError if a sampled state is not physical (the column: a non-positive holdup
    within ±truncation σ).
    """
    from ..measurements import NoiseModel

    noise_model = NoiseModel(plant) if noise_model is None else noise_model
    coords = region_coordinates(plant)
    rng_T, rng_M, rng_noise = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
    )
    lo, hi = coords.limits(np.shape(fit.T_mean)[0])
    T_points, T_marg, T_corr = sample_truncated_mvn(
        fit.T_mean, fit.T_cov, n_points, fit.truncation, rng_T, lower=lo, upper=hi
    )
    if lo is not None or hi is not None:
        T_points = np.clip(T_points, lo, hi)  # round-off at a cut bound; a no-op elsewhere
    M_points, M_marg, M_corr = sample_truncated_mvn(
        fit.M_mean, fit.M_cov, n_points, fit.truncation, rng_M
    )
    states = coords.join(T_points, M_points)
    coords.check_points(states)
    return {
        "initial_states": states,
        "noise": sample_noise(noise_model, n_points, rng_noise),
        "T_points": T_points,
        "M_points": M_points,
        "T_marginals": T_marg,
        "M_marginals": M_marg,
        "T_target_corr": T_corr,
        "M_target_corr": M_corr,
    }


def build_region(
    plant: AbstractPlant | None = None,
    *,
    seed: int = TRAINING_SEED,
    sequence: DisturbanceSequence | None = None,
    sequence_settings: SequenceSettings | None = None,
    settings: RegionSettings | None = None,
    nmpc=None,
    progress: bool | AbstractProgressMeter = False,
) -> OperatingRegion:
    """The operating region of ``plant`` (default ``Column()``) end to end from ``seed``.

    **Arguments:** ``sequence``: the training sequence (default ``generate_sequence(seed, plant,
    sequence_settings)``); ``settings``: :class:`RegionSettings`; ``nmpc``: the controller
    (default ``NMPC(plant)``); ``progress``: bool or an
    :class:`~distil_jax.progress.AbstractProgressMeter` over the NMPC run's samples.

    **Returns** the :class:`OperatingRegion`: :func:`run_operating_region`, :func:`fit_region`
    and :func:`sample_region` (sampling seed ``seed``), with seeds, settings and the NMPC's
    statistics in its ``metadata``.
    """
    plant = Column() if plant is None else plant
    settings = RegionSettings() if settings is None else settings
    seq_settings = sequence_settings
    if sequence is None:
        seq_settings = SequenceSettings() if seq_settings is None else seq_settings
        sequence = generate_sequence(seed, plant, seq_settings)
    tic = time.perf_counter()
    result, ctrl = run_operating_region(
        plant, sequence, nmpc=nmpc, sample_time=settings.sample_time, progress=progress
    )
    run_seconds = time.perf_counter() - tic
    fit, kept = fit_region(
        plant, result.t, result.z, keep_from=settings.keep_from, truncation=settings.truncation
    )
    pts = sample_region(plant, fit, settings.n_points, seed)
    metadata = {
        "format_version": REGION_FORMAT_VERSION,
        "distil_jax_version": __version__,
        "seed": int(seed),
        "sequence_seed": int(seed),
        "sampling_seed": int(seed),
        # None when a ready-made sequence was given without its generator settings.
        "sequence_settings": None if seq_settings is None else seq_settings.to_dict(),
        "region_settings": asdict(settings),
        **region_coordinates(plant).describe(),
        "nmpc": {
            "sample_time": ctrl.sample_time,
            "horizon": ctrl.horizon,
            "n_points_horizon": ctrl.n_intervals + 1,
            "summary": ctrl.summary(),
        },
        "run_seconds": run_seconds,
        "cumulative_objective": result.cumulative_objective,
        "n_kept_samples": int(kept.sum()),
    }
    return OperatingRegion(
        **{key: pts[key] for key in POINT_KEYS},
        fit=fit,
        trajectory=_trajectory(result, kept, ctrl.stats),
        sequence=sequence,
        metadata=metadata,
    )


def _trajectory(result, kept: np.ndarray, records) -> RegionTrajectory:
    """The run's samples and the NMPC's per-solve records as a :class:`RegionTrajectory`."""
    return RegionTrajectory(
        t=result.t,
        z=result.z,
        u=result.u,
        d=result.d,
        kept=kept,
        solve_seconds=np.array([r.wall_time for r in records]),
        solve_iterations=np.array([r.iterations for r in records]),
        solve_success=np.array([r.success for r in records]),
    )
