"""The column's balances as CasADi expressions, from the one definition in ``_equations``.

This is the only place (with the rest of :mod:`distil_jax.nmpc`) that imports CasADi; the JAX core
never does. ``casadi_rhs(column)`` evaluates :func:`distil_jax._equations.column_rhs` with CasADi
symbols flowing through it, so the NMPC optimises exactly the model the JAX simulator integrates.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .. import _equations
from ..column import Column

__all__ = ["CASADI_OPS", "casadi_params", "casadi_rhs", "casadi_stage_cost"]


class _CasadiOps:
    """CasADi flavour of :class:`distil_jax._equations.ArrayOps` (column vectors)."""

    def concat(self, parts: list[Any]) -> Any:
        return ca.vertcat(*parts)

    def const(self, value: np.ndarray) -> Any:
        return ca.DM(np.asarray(value, dtype=float))

    def zeros(self, n: int) -> Any:
        return ca.DM.zeros(n, 1)


CASADI_OPS = _CasadiOps()


def _num(a) -> Any:
    arr = np.asarray(a, dtype=float)
    return float(arr) if arr.ndim == 0 else ca.DM(arr)


def casadi_params(column: Column) -> _equations.ColumnParams:
    """The column's numbers as CasADi constants (floats and ``DM`` column vectors)."""
    p = column.params()
    return p._replace(
        **{k: _num(v) for k, v in p._asdict().items() if k not in ("n_stages", "feed_stage")}
    )


def casadi_rhs(column: Column, *, sx: bool = True) -> ca.Function:
    """``ca.Function('rhs', [z, u, d], [dz/dt])`` of the shared balances for ``column``."""
    sym = ca.SX if sx else ca.MX
    z = sym.sym("z", column.n_states)
    u = sym.sym("u", 2)
    d = sym.sym("d", 3)
    dz = _equations.column_rhs(casadi_params(column), z, u, d, CASADI_OPS)
    return ca.Function("rhs", [z, u, d], [dz], ["z", "u", "d"], ["dz"])


def casadi_stage_cost(column: Column) -> ca.Function:
    """``ca.Function('stage_cost', [z, u], [l])`` of SPEC §2 (shared definition)."""
    z = ca.SX.sym("z", column.n_states)
    u = ca.SX.sym("u", 2)
    cost = _equations.stage_cost(
        z[0],
        z[column.n_stages - 1],
        u,
        _num(column.u_nominal),
        _num(column.x_bottom_ref),
        _num(column.x_top_ref),
        _num(column.input_weight),
    )
    return ca.Function("stage_cost", [z, u], [cost], ["z", "u"], ["l"])
