"""The closed loop with NumPy + ``scipy.integrate.solve_ivp``: one trajectory at a time.

What a SciPy user would write: the same column equations (``distil_jax._equations.column_rhs`` on
NumPy arrays through :data:`NUMPY_OPS`), a NumPy copy of the policy (same weights as a
:class:`distil_jax.policy.MLPPolicy`), the stage cost integrated as an extra state, and
``solve_ivp`` with the same tolerances, restarted at every disturbance change (the integrator must
not step across a jump of d).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from distil_jax import _equations

__all__ = ["NUMPY_OPS", "NumpyClosedLoop", "NumpyPolicy", "numpy_params"]


class _NumpyOps:
    """NumPy flavour of :class:`distil_jax._equations.ArrayOps` (1-D vectors)."""

    def concat(self, parts: list[Any]) -> Any:
        return np.concatenate([np.reshape(q, (-1,)) for q in parts])

    def const(self, value: np.ndarray) -> Any:
        return np.asarray(value, dtype=float)

    def zeros(self, n: int) -> Any:
        return np.zeros((n,))


NUMPY_OPS = _NumpyOps()


def numpy_params(column) -> _equations.ColumnParams:
    """The column's numbers as NumPy floats and arrays."""
    p = column.params()
    out = {}
    for name, value in p._asdict().items():
        if name in ("n_stages", "feed_stage"):
            out[name] = value
        else:
            arr = np.array(value, dtype=float)
            out[name] = float(arr) if arr.ndim == 0 else arr
    return _equations.ColumnParams(**out)


class NumpyPolicy:
    """u = ½·u_max ∘ (1 + σ(W1 σ(W0 (H ∘ ζ) + b0) + b1)) (SPEC §4) in NumPy."""

    def __init__(self, policy):
        self.H, self.W0, self.b0, self.W1, self.b1 = (
            np.array(a, dtype=float) for a in (policy.H, policy.W0, policy.b0, policy.W1, policy.b1)
        )
        self.indices = np.asarray(policy.selection.indices)
        self.u_max = np.asarray(policy.u_max, dtype=float)

    def __call__(self, y: np.ndarray) -> np.ndarray:
        zeta = y[self.indices]
        h = 1.0 / (1.0 + np.exp(-(self.W0 @ (self.H * zeta) + self.b0)))
        out = 1.0 / (1.0 + np.exp(-(self.W1 @ h + self.b1)))
        return 0.5 * self.u_max * (1.0 + out)


class NumpyClosedLoop:
    """Policy-in-the-loop column ODE, ``[z, ∫l dt]``, integrated with ``solve_ivp``."""

    def __init__(self, column, policy):
        self.p = numpy_params(column)
        self.n = column.n_stages
        self.policy = NumpyPolicy(policy)
        self.u_nominal = np.array(column.u_nominal, dtype=float)
        self.x_refs = (float(column.x_bottom_ref), float(column.x_top_ref))
        self.input_weight = float(column.input_weight)

    def measurements(self, z: np.ndarray, d: np.ndarray) -> np.ndarray:
        n = self.n
        return np.concatenate([1.0 - z[:n], [d[0], 1.0 - d[1], d[2], z[n], z[2 * n - 1]]])

    def rhs(
        self, t: float, s: np.ndarray, d: np.ndarray, noise: np.ndarray, counted: float
    ) -> np.ndarray:
        """d/dt [z, J, J_c] with the policy in the loop; ``counted`` is 1 once J_c runs."""
        n = self.n
        z = s[: 2 * n]
        u = self.policy(self.measurements(z, d) + noise)
        dz = _equations.column_rhs(self.p, z, u, d, NUMPY_OPS)
        cost = _equations.stage_cost(
            z[0], z[n - 1], u, self.u_nominal, self.x_refs[0], self.x_refs[1], self.input_weight
        )
        return np.concatenate([dz, [cost, counted * cost]])

    def simulate(
        self,
        z0: np.ndarray,
        times: np.ndarray,
        values: np.ndarray,
        noise: np.ndarray,
        *,
        method: str,
        rtol: float,
        atol: float,
        t_end: float | None = None,
        cost_start: float | None = None,
        t_eval_dt: float | None = None,
    ) -> dict[str, Any]:
        """One trajectory through a piecewise-constant disturbance sequence (SPEC §7, §9).

        ``times`` (K,) change times starting at 0, ``values`` (K, 3); integrates to ``t_end``
        (the last change time by default), restarting the integrator at every change and at
        ``cost_start`` (where the cumulative objective J_c starts; None = from 0). With
        ``t_eval_dt`` the state is also returned every ``t_eval_dt`` minutes (dense output).
        Returns the final state ``z``, ``total`` J and ``cumulative`` J_c, the number of
        right-hand-side evaluations ``nfev`` and of accepted ``steps``, and ``ys`` if saved.
        """
        times = np.asarray(times, dtype=float)
        values = np.asarray(values, dtype=float)
        noise = np.asarray(noise, dtype=float)
        t_end = float(times[-1]) if t_end is None else float(t_end)
        c0 = -np.inf if cost_start is None else float(cost_start)
        cuts = np.unique(np.concatenate([times[times < t_end], [t_end]]))
        if 0.0 < c0 < t_end:
            cuts = np.unique(np.append(cuts, c0))
        s = np.concatenate([np.asarray(z0, dtype=float), [0.0, 0.0]])
        nfev = nsteps = 0
        saved = []
        for t0, t1 in zip(cuts[:-1], cuts[1:], strict=True):
            k = int(np.searchsorted(times, t0, side="right")) - 1
            sol = solve_ivp(
                self.rhs,
                (t0, t1),
                s,
                method=method,
                rtol=rtol,
                atol=atol,
                dense_output=t_eval_dt is not None,
                args=(values[k], noise, 1.0 if t0 >= c0 else 0.0),
            )
            if not sol.success:
                raise RuntimeError(f"solve_ivp ({method}) failed on [{t0}, {t1}]: {sol.message}")
            if t_eval_dt is not None:
                grid = t_eval_dt * np.arange(np.ceil(t0 / t_eval_dt), np.floor(t1 / t_eval_dt) + 1)
                grid = grid[(grid >= t0) & (grid < t1)]
                if grid.size:
                    saved.append(sol.sol(grid).T)
            s = sol.y[:, -1]
            nfev += int(sol.nfev)
            nsteps += int(sol.t.size - 1)
        n2 = 2 * self.n
        out = {
            "z": s[:n2],
            "total": float(s[n2]),
            "cumulative": float(s[n2 + 1]),
            "nfev": nfev,
            "steps": nsteps,
        }
        if saved:
            out["ys"] = np.concatenate(saved + [s[None]])
        return out
