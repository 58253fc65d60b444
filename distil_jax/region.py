"""The operating region and its quasi-random discretisation (paper §5.2.2 steps 1–3; SPEC §5).

1. :func:`run_operating_region` simulates the column under the NMPC (κ_mpc) through the training
   disturbance sequence, from the equimolar start, with the one plant simulator
   (:func:`distil_jax.closed_loop.simulate_sampled`), sampled every 30 s.
2. :func:`fit_region` fits one multivariate normal to the 25 tray temperatures and a separate one
   to the 25 holdups (paper footnote: kept apart so that a policy cannot learn the initial holdup
   from the initial temperature profile), each truncated at ±3σ. **Kept samples:** only samples
   from ``keep_from`` = 15 min (the start of the disturbance sequence) on enter the fit; the
   start-up from the equimolar state (x_i = 0.5 on every tray) is not operation and would inflate
   the spread of the middle trays many-fold (the paper's Fig. 3 shows the start-up outside the
   region). The same boundary as SPEC §2's cumulative objective.
3. :func:`sample_region` discretises it with ``n_points`` (1000) quasi-random points: a scrambled
   Sobol sequence (``scipy.stats.qmc.Sobol``) per marginal, mapped through the inverse CDF of the
   marginal's normal truncated at ±3σ (``scipy.stats.truncnorm``), then reordered with the
   Iman–Conover method (:func:`iman_conover`) to induce the fitted correlations. **Truncation:**
   each marginal is truncated at μ_i ± 3σ_i (a box), so every point lies within ±3σ in every
   coordinate. Where a temperature's box would pass a pure component's boiling point (T_bL or
   T_bH, i.e. a composition outside [0, 1]) the box is cut there: the marginal is the normal
   truncated at the boiling point on that side. The paper's column never reaches it (its
   region is unchanged to the bit); purer columns (Skogestad's column A, x_1 ≈ 0.01 with a wide
   spread in operation) do. Temperatures convert back to compositions,
   x = (T_bH − T)/(T_bH − T_bL), giving the ``initial_states`` (n_points, 50). The measurement
   noise is discretised the same way (Sobol through the per-measurement truncated-normal inverse
   CDF of SPEC §3) *without* induced correlation: one multi-dimensional Sobol sequence is
   already a quasi-uniform, independent design on the cube.

Everything, with seeds and settings, is kept in one :class:`OperatingRegion` and saved to ONE
``.npz`` file (:func:`save_region` / :func:`load_region`) that training loads.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats
from scipy.stats import qmc

from ._io import atomic_write
from ._version import __version__
from .column import Column
from .disturbances import (
    TRAINING_SEED,
    DisturbanceSequence,
    SequenceSettings,
    generate_sequence,
)
from .errors import UserInputError

__all__ = [
    "RegionSettings",
    "RegionFit",
    "RegionTrajectory",
    "OperatingRegion",
    "iman_conover",
    "van_der_waerden_scores",
    "spearman_from_pearson",
    "truncated_normal_marginals",
    "sample_truncated_mvn",
    "sample_noise",
    "run_operating_region",
    "fit_region",
    "sample_region",
    "build_region",
    "save_region",
    "load_region",
    "plot_region_violin",
    "REGION_FORMAT_VERSION",
]

REGION_FORMAT_VERSION = 1


@dataclass(frozen=True)
class RegionSettings:
    """How the region is fitted and discretised.

    ``n_points`` quasi-random initial states and noise vectors (1000); ``truncation`` in standard
    deviations (3); ``keep_from`` (min): trajectory samples at t ≥ keep_from enter the fit (15,
    the start of the disturbance sequence); ``sample_time`` (min) of the NMPC closed loop (0.5).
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
    """The two fitted normals (SPEC §5): temperatures (K) and holdups (kmol), ±``truncation``σ."""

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
    """The NMPC closed-loop run: samples every ``sample_time`` (rows of :class:`SampledResult`).

    ``t`` (K,), ``z`` (K, 2n), ``u`` (K, 2) applied, ``d`` (K, 3); ``kept`` (K,) bool, the samples
    that entered the fit; NMPC per-solve ``solve_seconds``, ``solve_iterations``,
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

    ``initial_states`` (n_points, 2n) and ``noise`` (n_points, n+5) are what training samples
    from (row i of each is one quasi-random point; draw rows of the two independently).
    ``T_points``/``M_points`` (n_points, n) are the temperature and holdup points before the
    conversion; ``T_target_corr``/``M_target_corr`` the correlation matrices Iman–Conover was
    given (the fitted ones, regularised to be positive definite if needed). ``sequence``: the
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


# --------------------------------------------------------------------------- Iman–Conover
def van_der_waerden_scores(n: int) -> np.ndarray:
    """Φ⁻¹(i/(n+1)), i = 1..n: the normal scores Iman & Conover (1982) recommend."""
    return stats.norm.ppf(np.arange(1, n + 1) / (n + 1))


def spearman_from_pearson(rho: np.ndarray) -> np.ndarray:
    """Spearman rank correlation of a bivariate normal with correlation ρ: (6/π)·arcsin(ρ/2)."""
    return (6.0 / np.pi) * np.arcsin(np.asarray(rho) / 2.0)


def _nearest_correlation(C: np.ndarray, floor: float = 1e-8) -> tuple[np.ndarray, bool]:
    """``C`` if its Cholesky factor exists, else eigenvalues clipped at ``floor``·max and the
    diagonal rescaled to 1. Returns (matrix, whether it was changed)."""
    C = 0.5 * (C + C.T)
    try:
        np.linalg.cholesky(C)
        return C, False
    except np.linalg.LinAlgError:
        pass
    w, V = np.linalg.eigh(C)
    w = np.maximum(w, floor * w.max())
    A = (V * w) @ V.T
    s = np.sqrt(np.diag(A))
    return A / np.outer(s, s), True


def iman_conover(X: np.ndarray, target_corr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Reorder each column of ``X`` (n, k) so that its ranks follow a normal-scores matrix with
    correlation ``target_corr`` (Iman & Conover 1982, "A distribution-free approach to inducing
    rank correlation among input variables").

    Algorithm: (1) a score matrix S (n, k) whose columns are independent random permutations of
    the van der Waerden scores; (2) E = corr(S) = Q Qᵀ and the target C = P Pᵀ (Cholesky);
    (3) S* = S Q⁻ᵀ Pᵀ has sample correlation exactly C; (4) column j of the result is column j
    of X sorted into the rank order of S*[:, j]. Each output column is a permutation of the input
    column (the marginal values are untouched); the Pearson correlation of the *normal scores* of
    the result is ≈ C, and its Spearman rank correlation ≈ (6/π) arcsin(C/2), the rank correlation
    of a Gaussian copula with correlation C (:func:`spearman_from_pearson`).
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"X must be a 2-D array (n points, k variables); got shape {X.shape}.")
    n, k = X.shape
    C = np.asarray(target_corr, dtype=float)
    if C.shape != (k, k):
        raise ValueError(f"target_corr must have shape ({k}, {k}); got {C.shape}.")
    if n <= k:
        raise ValueError(f"Iman–Conover needs more points than variables; got n={n}, k={k}.")
    if k == 1:
        return X.copy()
    try:
        P = np.linalg.cholesky(C)
    except np.linalg.LinAlgError as err:
        raise ValueError("target_corr must be symmetric positive definite.") from err
    scores = van_der_waerden_scores(n)
    S = np.column_stack([rng.permutation(scores) for _ in range(k)])
    E = np.corrcoef(S, rowvar=False)
    Q = np.linalg.cholesky(E)
    # S* = S (Q⁻¹)ᵀ Pᵀ, computed with a triangular solve instead of an inverse.
    S_star = np.linalg.solve(Q, S.T).T @ P.T
    out = np.empty_like(X)
    for j in range(k):
        ranks = np.argsort(np.argsort(S_star[:, j], kind="stable"), kind="stable")
        out[:, j] = np.sort(X[:, j], kind="stable")[ranks]
    return out


# --------------------------------------------------------------------------- sampling
def _sobol(d: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points of a scrambled d-dimensional Sobol sequence: the first n of 2^m ≥ n (drawing
    a power of two keeps scipy's balance properties and avoids its warning)."""
    m = max(1, int(math.ceil(math.log2(n))))
    return qmc.Sobol(d=d, scramble=True, seed=rng).random_base2(m)[:n]


def truncated_normal_marginals(
    u: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    truncation: float,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> np.ndarray:
    """Uniform points ``u`` (n, k) → μ_j + σ_j·F⁻¹(u), F the standard normal truncated at
    ±``truncation`` (scipy.stats.truncnorm); a zero σ gives the mean.

    ``lower``/``upper`` (k,), optional: hard limits of each coordinate. Where μ_j ∓ truncation·σ_j
    would pass one, that coordinate's normal is truncated at the limit instead (the box is cut
    at it); elsewhere the result is exactly the ±truncation one.
    """
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    # Standardised bounds: ±truncation, cut at a limit that lies inside them (σ > 0 only: a
    # zero σ gives the mean whatever the bounds).
    live = std > 0
    safe = np.where(live, std, 1.0)
    a = np.full(mean.shape, -float(truncation))
    b = np.full(mean.shape, float(truncation))
    if lower is not None:
        a = np.where(live, np.maximum(a, (lower - mean) / safe), a)
    if upper is not None:
        b = np.where(live, np.minimum(b, (upper - mean) / safe), b)
    if np.any(a >= b):
        raise ValueError(
            "a coordinate's mean lies outside its limits [lower, upper]: nothing to sample."
        )
    z = stats.truncnorm.ppf(u, a[None, :], b[None, :])
    return mean[None, :] + std[None, :] * z


def sample_truncated_mvn(
    mean: np.ndarray,
    cov: np.ndarray,
    n: int,
    truncation: float,
    rng: np.random.Generator,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quasi-random points of N(mean, cov) truncated at ±``truncation``σ per coordinate (and at
    the optional hard limits ``lower``/``upper``, see :func:`truncated_normal_marginals`).

    Returns ``(points, marginal_values, target_corr)``: ``marginal_values`` (n, k) are the
    Sobol-mapped values before Iman–Conover (each column of ``points`` is a permutation of the
    same column there) and ``target_corr`` the correlation handed to :func:`iman_conover`.
    Coordinates with zero variance are held at their mean.
    """
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    k = mean.shape[0]
    if cov.shape != (k, k):
        raise ValueError(f"cov must have shape ({k}, {k}); got {cov.shape}.")
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    marginals = truncated_normal_marginals(_sobol(k, n, rng), mean, std, truncation, lower, upper)
    live = std > 0
    corr = np.eye(k)
    if live.sum() >= 2:
        s = std[live]
        C, _ = _nearest_correlation(cov[np.ix_(live, live)] / np.outer(s, s))
        corr[np.ix_(live, live)] = C
    points = marginals.copy()
    if live.sum() >= 2:
        points[:, live] = iman_conover(marginals[:, live], corr[np.ix_(live, live)], rng)
    return points, marginals, corr


def sample_noise(noise_model, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` quasi-random noise vectors of :class:`~distil_jax.measurements.NoiseModel`: each
    entry σ_j·F_j⁻¹(u), F_j the standard normal truncated at ±bound_j/σ_j (SPEC §3); one Sobol
    point per row, no correlation induced."""
    std = np.asarray(noise_model.std, dtype=float)
    bound = np.asarray(noise_model.bound, dtype=float)
    u = _sobol(std.shape[0], n, rng)
    safe = np.where(std > 0, std, 1.0)
    limit = np.where(std > 0, bound / safe, 0.0)
    z = stats.truncnorm.ppf(u, -limit[None, :], limit[None, :])
    return np.where(std > 0, std * np.nan_to_num(z), 0.0)


# --------------------------------------------------------------------------- steps 1-3
class _ProgressNMPC:
    """The NMPC seen through a tqdm bar: one tick per solve, the last solve's time shown."""

    def __init__(self, nmpc, total: int, desc: str):
        from tqdm.auto import tqdm

        self.nmpc = nmpc
        self.bar = tqdm(total=total, desc=desc, unit="solve")

    def reset(self) -> None:
        self.nmpc.reset()

    def __call__(self, t, z, y, d):
        u = self.nmpc(t, z, y, d)
        rec = self.nmpc.stats[-1]
        self.bar.set_postfix(
            t=f"{t:.1f}min",
            solve=f"{rec.wall_time:.3f}s",
            it=rec.iterations,
            fail=self.nmpc.n_failures,
            refresh=False,
        )
        self.bar.update(1)
        return u


def run_operating_region(
    column: Column,
    sequence: DisturbanceSequence,
    *,
    nmpc=None,
    sample_time: float = 0.5,
    progress: bool = False,
):
    """Step 1: the column under the NMPC through ``sequence`` from the equimolar start.

    Returns ``(result, nmpc)``: the :class:`~distil_jax.closed_loop.SampledResult` (samples
    every ``sample_time``, to the sequence's end) and the controller, whose ``stats`` hold one
    record per solve (aligned with the samples).
    """
    from .closed_loop import simulate_sampled
    from .nmpc import NMPC

    if nmpc is None:
        nmpc = NMPC(column, sample_time=sample_time)
    elif abs(nmpc.sample_time - sample_time) > 1e-12:
        raise ValueError(
            f"the NMPC's sample time ({nmpc.sample_time} min) must equal the closed loop's "
            f"({sample_time} min)."
        )
    ctrl = nmpc
    if progress:
        n_samples = int(math.ceil(float(sequence.t_end) / sample_time - 1e-9)) + 1
        ctrl = _ProgressNMPC(nmpc, n_samples, "NMPC closed loop")
    try:
        result = simulate_sampled(column, ctrl, sequence, column.equimolar_state(), dt=sample_time)
    finally:
        if progress:
            ctrl.bar.close()
    return result, nmpc


def fit_region(
    column: Column, t: np.ndarray, z: np.ndarray, *, keep_from: float = 15.0, truncation=3.0
) -> tuple[RegionFit, np.ndarray]:
    """Step 1 (fit): normals of the temperatures and of the holdups of samples at t ≥ keep_from.

    Returns ``(fit, kept)`` with ``kept`` the boolean mask of the samples used (sample mean and
    the unbiased sample covariance).
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    n = column.n_stages
    if z.ndim != 2 or z.shape[1] != column.n_states or z.shape[0] != t.shape[0]:
        raise ValueError(
            f"z must have shape ({t.shape[0]}, {column.n_states}) matching t; got {z.shape}."
        )
    kept = t >= keep_from
    if kept.sum() < 2:
        raise ValueError(
            f"fewer than 2 trajectory samples at t >= keep_from = {keep_from} min "
            f"(the run ends at {t[-1] if t.size else 'nothing'}); use a longer sequence."
        )
    T = np.asarray(column.temperatures(z[kept]))
    M = z[kept][:, n:]
    fit = RegionFit(
        T_mean=T.mean(axis=0),
        T_cov=np.atleast_2d(np.cov(T, rowvar=False)),
        M_mean=M.mean(axis=0),
        M_cov=np.atleast_2d(np.cov(M, rowvar=False)),
        truncation=float(truncation),
    )
    return fit, kept


def sample_region(
    column: Column, fit: RegionFit, n_points: int, seed: int, noise_model=None
) -> dict[str, np.ndarray]:
    """Steps 2–3: quasi-random initial states and noise vectors from ``fit`` (module docstring).

    Independent streams from ``numpy.random.SeedSequence(seed)`` for the state points, their
    Iman–Conover scores and the noise. Returns a dict with ``initial_states``, ``noise``,
    ``T_points``, ``M_points``, ``T_marginals``, ``M_marginals``, ``T_target_corr``,
    ``M_target_corr``. Compositions stay in [0, 1]: where a temperature's ±truncation σ box
    passes the boiling points [T_bL, T_bH] (columns with purer products than the paper's, e.g.
    Skogestad's column A), that marginal is truncated at the boiling point instead (module doc).
    Raises ValueError if a holdup is not positive within ±truncation σ (the fit then reaches
    outside the physical state space).
    """
    from .measurements import NoiseModel

    noise_model = NoiseModel(column) if noise_model is None else noise_model
    rng_T, rng_M, rng_noise = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
    )
    T_lo = np.full(np.shape(fit.T_mean), float(column.T_bL))
    T_hi = np.full(np.shape(fit.T_mean), float(column.T_bH))
    T_points, T_marg, T_corr = sample_truncated_mvn(
        fit.T_mean, fit.T_cov, n_points, fit.truncation, rng_T, lower=T_lo, upper=T_hi
    )
    T_points = np.clip(T_points, T_lo, T_hi)  # round-off at a cut bound; a no-op elsewhere
    M_points, M_marg, M_corr = sample_truncated_mvn(
        fit.M_mean, fit.M_cov, n_points, fit.truncation, rng_M
    )
    x = np.asarray(column.compositions_from_temperatures(T_points))
    if np.any(M_points <= 0):
        raise ValueError(
            "the fitted region reaches outside the physical state space (a non-positive holdup "
            "within ±truncation σ); fit on a longer run or lower the truncation."
        )
    return {
        "initial_states": np.concatenate([x, M_points], axis=1),
        "noise": sample_noise(noise_model, n_points, rng_noise),
        "T_points": T_points,
        "M_points": M_points,
        "T_marginals": T_marg,
        "M_marginals": M_marg,
        "T_target_corr": T_corr,
        "M_target_corr": M_corr,
    }


def build_region(
    column: Column | None = None,
    *,
    seed: int = TRAINING_SEED,
    sequence: DisturbanceSequence | None = None,
    sequence_settings: SequenceSettings | None = None,
    settings: RegionSettings | None = None,
    nmpc=None,
    progress: bool = False,
) -> OperatingRegion:
    """The region end to end from ``seed``: the training sequence (``generate_sequence(seed)``
    with ``sequence_settings`` unless ``sequence`` is given), the NMPC run, the fit and the
    discretisation (sampling seed = ``seed``, independent streams). ``progress`` shows a tqdm
    bar over the NMPC solves with the time of each."""
    column = Column() if column is None else column
    settings = RegionSettings() if settings is None else settings
    seq_settings = sequence_settings
    if sequence is None:
        seq_settings = SequenceSettings() if seq_settings is None else seq_settings
        sequence = generate_sequence(seed, column, seq_settings)
    tic = time.perf_counter()
    result, ctrl = run_operating_region(
        column, sequence, nmpc=nmpc, sample_time=settings.sample_time, progress=progress
    )
    run_seconds = time.perf_counter() - tic
    fit, kept = fit_region(
        column, result.t, result.z, keep_from=settings.keep_from, truncation=settings.truncation
    )
    pts = sample_region(column, fit, settings.n_points, seed)
    recs = ctrl.stats
    trajectory = RegionTrajectory(
        t=result.t,
        z=result.z,
        u=result.u,
        d=result.d,
        kept=kept,
        solve_seconds=np.array([r.wall_time for r in recs]),
        solve_iterations=np.array([r.iterations for r in recs]),
        solve_success=np.array([r.success for r in recs]),
    )
    summary = ctrl.summary()
    metadata = {
        "format_version": REGION_FORMAT_VERSION,
        "distil_jax_version": __version__,
        "seed": int(seed),
        "sequence_seed": int(seed),
        "sampling_seed": int(seed),
        # None when a ready-made sequence was given without its generator settings.
        "sequence_settings": None if seq_settings is None else seq_settings.to_dict(),
        "region_settings": asdict(settings),
        "column": {
            "n_stages": column.n_stages,
            "feed_stage": column.feed_stage,
            "T_bL": float(column.T_bL),
            "T_bH": float(column.T_bH),
        },
        "nmpc": {
            "sample_time": ctrl.sample_time,
            "horizon": ctrl.horizon,
            "n_points_horizon": ctrl.n_intervals + 1,
            "summary": summary,
        },
        "run_seconds": run_seconds,
        "cumulative_objective": result.cumulative_objective,
        "n_kept_samples": int(kept.sum()),
    }
    return OperatingRegion(
        initial_states=pts["initial_states"],
        noise=pts["noise"],
        fit=fit,
        T_points=pts["T_points"],
        M_points=pts["M_points"],
        T_target_corr=pts["T_target_corr"],
        M_target_corr=pts["M_target_corr"],
        trajectory=trajectory,
        sequence=sequence,
        metadata=metadata,
    )


# --------------------------------------------------------------------------- file
_ARRAYS = {
    # key in the file: expected ndim
    "initial_states": 2,
    "noise": 2,
    "T_mean": 1,
    "T_cov": 2,
    "M_mean": 1,
    "M_cov": 2,
    "T_points": 2,
    "M_points": 2,
    "T_target_corr": 2,
    "M_target_corr": 2,
    "trajectory_t": 1,
    "trajectory_z": 2,
    "trajectory_u": 2,
    "trajectory_d": 2,
    "trajectory_kept": 1,
    "solve_seconds": 1,
    "solve_iterations": 1,
    "solve_success": 1,
    "sequence_times": 1,
    "sequence_values": 2,
}


def _to_arrays(region: OperatingRegion) -> dict[str, np.ndarray]:
    f, tr = region.fit, region.trajectory
    return {
        "initial_states": region.initial_states,
        "noise": region.noise,
        "T_mean": f.T_mean,
        "T_cov": f.T_cov,
        "M_mean": f.M_mean,
        "M_cov": f.M_cov,
        "T_points": region.T_points,
        "M_points": region.M_points,
        "T_target_corr": region.T_target_corr,
        "M_target_corr": region.M_target_corr,
        "trajectory_t": tr.t,
        "trajectory_z": tr.z,
        "trajectory_u": tr.u,
        "trajectory_d": tr.d,
        "trajectory_kept": tr.kept,
        "solve_seconds": tr.solve_seconds,
        "solve_iterations": tr.solve_iterations,
        "solve_success": tr.solve_success,
        "sequence_times": np.asarray(region.sequence.times),
        "sequence_values": np.asarray(region.sequence.values),
    }


def save_region(path, region: OperatingRegion, *, force: bool = False) -> Path:
    """Save ``region`` to ONE ``.npz`` file (arrays + a ``metadata`` JSON string).

    Keys: ``initial_states`` (N, 2n), ``noise`` (N, n+5), ``T_mean``/``T_cov``/``M_mean``/
    ``M_cov`` (the fit), ``T_points``/``M_points``, ``T_target_corr``/``M_target_corr``,
    ``trajectory_{t,z,u,d,kept}``, ``solve_{seconds,iterations,success}``,
    ``sequence_{times,values}`` and ``metadata`` (JSON: seeds, settings, truncation, NMPC
    summary, ``format_version``). Written atomically (temporary file, then rename); an existing
    file is never replaced unless ``force``.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass force=True (--force) to overwrite it.")
    meta = dict(region.metadata)
    meta.setdefault("format_version", REGION_FORMAT_VERSION)
    meta["truncation"] = float(region.fit.truncation)
    arrays = _to_arrays(region)
    buf = io.BytesIO()
    np.savez(buf, metadata=np.array(json.dumps(meta)), **arrays)
    atomic_write(path, buf.getvalue())
    return path


def load_region(path, column: Column | None = None) -> OperatingRegion:
    """Load a region saved by :func:`save_region`, validating it.

    Raises FileNotFoundError, or :class:`~distil_jax.errors.UserInputError` naming the file and
    the problem: not a region file, a missing key, an unknown format version, inconsistent
    shapes, non-finite points, or (if ``column`` is given) a different number of stages.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"region file {path} does not exist.")

    def bad(msg: str):
        raise UserInputError(f"{path}: {msg}")

    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as err:
        bad(f"not a region file (.npz written by save_region): {err}")
    missing = [k for k in ("metadata", *_ARRAYS) if k not in data]
    if missing:
        bad(f"not a region file: missing {', '.join(missing)}.")
    try:
        meta = json.loads(str(data["metadata"]))
    except json.JSONDecodeError as err:
        bad(f"metadata is not valid JSON: {err}")
    version = meta.get("format_version")
    if version != REGION_FORMAT_VERSION:
        bad(f"format_version {version!r} is not supported (expected {REGION_FORMAT_VERSION}).")
    for key, ndim in _ARRAYS.items():
        if data[key].ndim != ndim:
            bad(f"{key} must be {ndim}-D; got shape {data[key].shape}.")
    X, eta = data["initial_states"], data["noise"]
    n = data["T_mean"].shape[0]  # the fit's stage count sets every other shape
    N, nz = X.shape
    if n < 3 or nz != 2 * n:
        bad(
            f"initial_states must have shape (N, 2n) = (N, {2 * n}) for the fitted {n}-stage "
            f"column (T_mean); got {X.shape}."
        )
    checks = {
        "noise": (N, n + 5),
        "T_mean": (n,),
        "T_cov": (n, n),
        "M_mean": (n,),
        "M_cov": (n, n),
        "T_points": (N, n),
        "M_points": (N, n),
        "T_target_corr": (n, n),
        "M_target_corr": (n, n),
    }
    for key, shape in checks.items():
        if data[key].shape != shape:
            bad(
                f"{key} must have shape {shape} (from initial_states {X.shape}); "
                f"got {data[key].shape}."
            )
    K = data["trajectory_t"].shape[0]
    for key, shape in (
        ("trajectory_z", (K, nz)),
        ("trajectory_u", (K, 2)),
        ("trajectory_d", (K, 3)),
    ):
        if data[key].shape != shape:
            bad(f"{key} must have shape {shape}; got {data[key].shape}.")
    for key in ("initial_states", "noise", "T_mean", "T_cov", "M_mean", "M_cov"):
        if not np.all(np.isfinite(data[key])):
            bad(f"{key} contains non-finite values.")
    if column is not None and column.n_stages != n:
        bad(f"the region is for a {n}-stage column; the column has {column.n_stages} stages.")
    fit = RegionFit(
        T_mean=data["T_mean"],
        T_cov=data["T_cov"],
        M_mean=data["M_mean"],
        M_cov=data["M_cov"],
        truncation=float(meta.get("truncation", 3.0)),
    )
    trajectory = RegionTrajectory(
        t=data["trajectory_t"],
        z=data["trajectory_z"],
        u=data["trajectory_u"],
        d=data["trajectory_d"],
        kept=data["trajectory_kept"].astype(bool),
        solve_seconds=data["solve_seconds"],
        solve_iterations=data["solve_iterations"],
        solve_success=data["solve_success"].astype(bool),
    )
    try:
        sequence = DisturbanceSequence(data["sequence_times"], data["sequence_values"])
    except ValueError as err:
        bad(f"sequence: {err}")
    return OperatingRegion(
        initial_states=X,
        noise=eta,
        fit=fit,
        T_points=data["T_points"],
        M_points=data["M_points"],
        T_target_corr=data["T_target_corr"],
        M_target_corr=data["M_target_corr"],
        trajectory=trajectory,
        sequence=sequence,
        metadata=meta,
    )


# --------------------------------------------------------------------------- plot
def plot_region_violin(region: OperatingRegion, path=None, *, column: Column | None = None):
    """Paper Fig. 3: violins of the tray temperatures over the kept NMPC samples, per stage.

    Black ticks mark the fitted mean ± truncation·σ (the box the points are drawn from); dashed
    lines the pure-component boiling points. Returns the Figure; saves a PNG if ``path``.
    """
    from matplotlib.figure import Figure

    column = Column() if column is None else column
    if column.n_stages != region.fit.T_mean.shape[0]:
        raise ValueError(
            f"the region is for a {region.fit.T_mean.shape[0]}-stage column; the column has "
            f"{column.n_stages} stages."
        )
    tr = region.trajectory
    T = np.asarray(column.temperatures(tr.z[tr.kept]))
    n = T.shape[1]
    stages = np.arange(1, n + 1)
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.subplots()
    parts = ax.violinplot(
        [T[:, i] for i in range(n)],
        positions=stages,
        widths=0.8,
        showextrema=True,
        showmedians=True,
    )
    for body in parts["bodies"]:
        body.set_alpha(0.6)
    f = region.fit
    lo, hi = f.T_mean - f.truncation * f.T_std, f.T_mean + f.truncation * f.T_std
    ax.scatter(stages, lo, marker="_", color="k", s=60, label=f"mean ± {f.truncation:g}σ")
    ax.scatter(stages, hi, marker="_", color="k", s=60)
    for Tb in (float(column.T_bL), float(column.T_bH)):
        ax.axhline(Tb, color="k", ls="--", lw=0.7)
    ax.set_xlabel("stage (1 = reboiler)")
    ax.set_ylabel("temperature [K]")
    ax.set_xticks(stages)
    ax.set_title("Tray temperatures under NMPC (training sequence)")
    ax.legend(loc="upper right")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=150)
    return fig
