"""The NMPC's settings and bounds, checked before anything is built (:class:`~distil_jax.NMPC`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..column import Column


def _vector(value, size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{name} must be a scalar or have shape ({size},); got shape {arr.shape}.")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not contain NaN; got {arr}.")
    return arr


def _state_bounds(plant, z_min, z_max, x_min, x_max, M_min) -> tuple[np.ndarray, np.ndarray]:
    """(z_min, z_max) of the NLP's state bounds: ``z_min``/``z_max`` for any plant (scalars or
    (n_z,), default unbounded); for the column, 0 ≤ x ≤ 1 and M ≥ 0 from ``x_min``/``x_max``/
    ``M_min`` instead (the column's default bounds)."""
    nz = plant.n_states
    column_bounds = {"x_min": x_min, "x_max": x_max, "M_min": M_min}
    if not isinstance(plant, Column):
        given = [k for k, v in column_bounds.items() if v is not None]
        if given:
            raise ValueError(
                f"{', '.join(given)} are the column's composition and holdup bounds; give "
                f"z_min/z_max (shape ({nz},)) for a {type(plant).__name__}."
            )
        lo = _vector(-np.inf if z_min is None else z_min, nz, "z_min")
        hi = _vector(np.inf if z_max is None else z_max, nz, "z_max")
        _check_ordered("z_min", "z_max", lo, hi)
        return lo, hi
    if z_min is not None or z_max is not None:
        raise ValueError("for the column give x_min/x_max/M_min, not z_min/z_max.")
    n = plant.n_stages
    x_lo = _vector(0.0 if x_min is None else x_min, n, "x_min")
    x_hi = _vector(1.0 if x_max is None else x_max, n, "x_max")
    M_lo = _vector(0.0 if M_min is None else M_min, n, "M_min")
    _check_ordered("x_min", "x_max", x_lo, x_hi)
    return np.concatenate([x_lo, M_lo]), np.concatenate([x_hi, np.full(n, np.inf)])


def _check_ordered(lo_name: str, hi_name: str, lo: np.ndarray, hi: np.ndarray) -> None:
    if np.any(lo > hi):
        raise ValueError(
            f"bounds must satisfy {lo_name} <= {hi_name} entrywise; got {lo_name}={lo} and "
            f"{hi_name}={hi}."
        )


def _check_settings(
    sample_time, horizon, max_iter, tol, mu_init, objective_scale, warm_mu_init
) -> int:
    """Raise ValueError for a bad setting; return the number of intervals N = horizon / h."""
    h, H = float(sample_time), float(horizon)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"sample_time must be a finite number > 0 (minutes); got {sample_time!r}.")
    if not (math.isfinite(H) and H > 0):
        raise ValueError(f"horizon must be a finite number > 0 (minutes); got {horizon!r}.")
    N = round(H / h)
    if N < 1 or abs(N * h - H) > 1e-9 * max(H, 1.0):
        raise ValueError(
            f"horizon must be a whole multiple of sample_time; got horizon={H} min and "
            f"sample_time={h} min (ratio {H / h:g})."
        )
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be an integer >= 1; got {max_iter!r}.")
    for name, value in (
        ("tol", tol),
        ("mu_init", mu_init),
        ("warm_mu_init", warm_mu_init),
        ("objective_scale", objective_scale),
    ):
        if not (math.isfinite(float(value)) and float(value) > 0):
            raise ValueError(f"{name} must be a finite number > 0; got {value!r}.")
    return N


def _ipopt_options(max_iter, tol, mu_init, objective_scale, extra) -> dict[str, Any]:
    options = {
        "print_level": 0,
        "sb": "yes",
        "max_iter": max_iter,
        "tol": float(tol),
        "mu_init": float(mu_init),
        "hessian_approximation": "exact",
        "linear_solver": "mumps",
        # The column's cost is ~1e-5 near the set-point (squares of 1e-3 deviations): scale it
        # up so IPOPT's relative tolerances resolve the input penalty (fewer iterations, too).
        "obj_scaling_factor": float(objective_scale),
        "mumps_pivot_order": 0,  # AMD: ~25 % faster than MUMPS' automatic choice on the column
        # Keep the shifted warm start where it is (the column's x_25 ≈ 0.99 lies 0.01 below its
        # bound).
        "bound_push": 1e-8,
        "bound_frac": 1e-8,
    }
    options.update(extra or {})
    return options
