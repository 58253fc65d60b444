"""A plant's model as CasADi functions, from its one definition over an array namespace.

This is the only place (with the rest of :mod:`distil_jax.nmpc`) that imports CasADi; the JAX core
never does. :func:`casadi_rhs` evaluates the plant's own
:meth:`~distil_jax.AbstractPlant.dynamics` with CasADi symbols flowing through it and
:data:`CASADI_OPS` as the namespace, so the NMPC optimises exactly the model the JAX simulator
integrates (docs/plants.md). The plant's array fields become CasADi constants first
(:func:`casadi_plant`).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import jax
import numpy as np

from ..plant import AbstractPlant

__all__ = [
    "CASADI_OPS",
    "casadi_measurements",
    "casadi_plant",
    "casadi_rhs",
    "casadi_stage_cost",
]


class _CasadiOps:
    """CasADi flavour of :class:`distil_jax._equations.ArrayOps` (column vectors)."""

    def concat(self, parts: list[Any]) -> Any:
        return ca.vertcat(*parts)

    def const(self, value: np.ndarray) -> Any:
        return ca.DM(np.asarray(value, dtype=float))

    def zeros(self, n: int) -> Any:
        return ca.DM.zeros(n, 1)

    def exp(self, x: Any) -> Any:
        return ca.exp(x)

    def log(self, x: Any) -> Any:
        return ca.log(x)

    def sqrt(self, x: Any) -> Any:
        return ca.sqrt(x)


CASADI_OPS = _CasadiOps()


def _to_casadi_number(leaf) -> Any:
    # Scalars become Python floats, vectors DM column vectors; anything else is left alone.
    if not isinstance(leaf, jax.Array | np.ndarray | np.generic):
        return leaf
    arr = np.asarray(leaf, dtype=float)
    if arr.ndim > 1:
        raise ValueError(f"plant fields must be scalars or vectors; got shape {arr.shape}.")
    return float(arr) if arr.ndim == 0 else ca.DM(arr)


def casadi_plant(plant: AbstractPlant) -> AbstractPlant:
    """``plant`` with every array field a CasADi constant (floats, ``DM`` vectors).

    The copy is rebuilt from the plant's fields without running ``__init__``; use it only to
    evaluate ``dynamics``/``outputs``/``cost`` with :data:`CASADI_OPS`.
    """
    if not isinstance(plant, AbstractPlant):
        raise ValueError(f"plant must be an AbstractPlant; got {type(plant).__name__}.")
    return jax.tree_util.tree_map(_to_casadi_number, plant)


def _symbols(plant: AbstractPlant, sym, *names: str):
    sizes = {"z": plant.n_states, "u": plant.n_inputs, "d": plant.n_disturbances}
    return [sym.sym(name, sizes[name]) for name in names]


def casadi_rhs(plant: AbstractPlant, *, sx: bool = True) -> ca.Function:
    """``ca.Function('rhs', [z, u, d], [dz])`` of the plant's :meth:`dynamics` (SX symbols,
    or MX with ``sx=False``)."""
    z, u, d = _symbols(plant, ca.SX if sx else ca.MX, "z", "u", "d")
    dz = casadi_plant(plant).dynamics(z, u, d, CASADI_OPS)
    return ca.Function("rhs", [z, u, d], [dz], ["z", "u", "d"], ["dz"])


def casadi_stage_cost(plant: AbstractPlant) -> ca.Function:
    """``ca.Function('stage_cost', [z, u], [l])`` of the plant's :meth:`cost` (docs/model.md
    "Objective" for the column)."""
    z, u = _symbols(plant, ca.SX, "z", "u")
    cost = casadi_plant(plant).cost(z, u, CASADI_OPS)
    return ca.Function("stage_cost", [z, u], [cost], ["z", "u"], ["l"])


def casadi_measurements(plant: AbstractPlant) -> ca.Function:
    """``ca.Function('measurements', [z, d], [y])`` of the plant's noise-free :meth:`outputs`."""
    z, d = _symbols(plant, ca.SX, "z", "d")
    y = casadi_plant(plant).outputs(z, d, CASADI_OPS)
    return ca.Function("measurements", [z, d], [y], ["z", "d"], ["y"])
