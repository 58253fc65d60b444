"""Quasi-random points of truncated normals with an induced rank correlation (paper §5.2.2 step 3).

A scrambled Sobol sequence (``scipy.stats.qmc.Sobol``) is mapped through the inverse CDF of each
coordinate's truncated normal (``scipy.stats.truncnorm``); the Iman–Conover method then reorders
each coordinate's values to induce the target correlation (Iman & Conover 1982, "A
distribution-free approach to inducing rank correlation among input variables"). The noise set
uses the same map without reordering: one multi-dimensional Sobol sequence is already a
quasi-uniform, independent design. See docs/nmpc.md (Operating region).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats
from scipy.stats import qmc

__all__ = [
    "iman_conover",
    "sample_noise",
    "sample_truncated_mvn",
    "sobol_points",
    "spearman_from_pearson",
    "truncated_normal_marginals",
    "van_der_waerden_scores",
]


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
    correlation ``target_corr`` (k, k) (Iman & Conover 1982).

    (1) A score matrix S (n, k) whose columns are independent random permutations of the van der
    Waerden scores; (2) E = corr(S) = Q Qᵀ and the target C = P Pᵀ (Cholesky); (3) S* = S Q⁻ᵀ Pᵀ
    has sample correlation exactly C; (4) column j of the result is column j of X sorted into the
    rank order of S*[:, j]. Each output column is a permutation of the input column; its Spearman
    rank correlation is ≈ (6/π) arcsin(C/2), a Gaussian copula's (:func:`spearman_from_pearson`).

    **Raises** ValueError for a non-2-D ``X``, a ``target_corr`` of the wrong shape or not
    positive definite, or n ≤ k.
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


def sobol_points(d: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, d) of a scrambled d-dimensional Sobol sequence (``scipy.stats.qmc``): the
    first n of 2^m ≥ n (a power of two keeps scipy's balance properties and avoids its warning)."""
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
    ±``truncation`` (``scipy.stats.truncnorm``); a zero σ gives the mean.

    ``lower``/``upper`` (k,), optional: hard limits of each coordinate. Where μ_j ∓ truncation·σ_j
    would pass one, that coordinate's normal is truncated at the limit instead (the box is cut
    at it); elsewhere the result is exactly the ±truncation one.

    **Raises** ValueError if a mean lies outside its limits.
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
    """``n`` quasi-random points of N(mean, cov) (k coordinates) truncated at ±``truncation``σ
    per coordinate (and at the optional hard limits ``lower``/``upper``, see
    :func:`truncated_normal_marginals`), correlated by :func:`iman_conover`.

    **Returns** ``(points, marginal_values, target_corr)``: ``points`` (n, k); ``marginal_values``
    (n, k) the Sobol-mapped values before Iman–Conover (each column of ``points`` is a
    permutation of the same column there); ``target_corr`` (k, k) the correlation handed to
    :func:`iman_conover` (the fitted one, made positive definite if it is not). Coordinates with
    zero variance are held at their mean; k = 0 gives empty arrays.
    """
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    k = mean.shape[0]
    if cov.shape != (k, k):
        raise ValueError(f"cov must have shape ({k}, {k}); got {cov.shape}.")
    if k == 0:
        return np.empty((n, 0)), np.empty((n, 0)), np.eye(0)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    u = sobol_points(k, n, rng)
    marginals = truncated_normal_marginals(u, mean, std, truncation, lower, upper)
    live = std > 0
    corr = np.eye(k)
    points = marginals.copy()
    if live.sum() >= 2:
        s = std[live]
        C, _ = _nearest_correlation(cov[np.ix_(live, live)] / np.outer(s, s))
        corr[np.ix_(live, live)] = C
        points[:, live] = iman_conover(marginals[:, live], C, rng)
    return points, marginals, corr


def sample_noise(noise_model, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` quasi-random noise vectors (n, m) of a :class:`~distil_jax.measurements.NoiseModel`:
    entry j is σ_j·F_j⁻¹(u), F_j the standard normal truncated at ±bound_j/σ_j
    (docs/model.md, Measurements and noise), u one Sobol point per row; no correlation induced.
    A zero σ or bound gives 0."""
    std = np.asarray(noise_model.std, dtype=float)
    bound = np.asarray(noise_model.bound, dtype=float)
    u = sobol_points(std.shape[0], n, rng)
    safe = np.where(std > 0, std, 1.0)
    limit = np.where(std > 0, bound / safe, 0.0)
    z = stats.truncnorm.ppf(u, -limit[None, :], limit[None, :])
    return np.where(std > 0, std * np.nan_to_num(z), 0.0)
