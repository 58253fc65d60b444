"""The coordinates an operating region is fitted in (paper §5.2.2 step 2).

The region is two independent normals over two groups of coordinates of the plant's states
(:class:`~distil_jax.region.RegionFit`'s ``T_*`` and ``M_*``). For the column they are the tray
temperatures (K) and the holdups, kept apart as in the paper so that a policy cannot learn the
initial holdup from the initial temperature profile; the temperatures are limited to the boiling
points [T_bL, T_bH] (compositions in [0, 1]). Any other plant gets one normal over its states and
an empty second group, unless it defines ``region_coordinates()`` returning its own
:class:`AbstractRegionCoordinates` (see :func:`region_coordinates`).
"""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..column import Column
from ..plant import AbstractPlant

__all__ = [
    "AbstractRegionCoordinates",
    "ColumnCoordinates",
    "StateCoordinates",
    "ViolinLabels",
    "region_coordinates",
]


class ViolinLabels(NamedTuple):
    """What :func:`~distil_jax.region.plot_region_violin` writes on its axes."""

    title: str
    xlabel: str
    ylabel: str
    ticks: tuple[str, ...]


class AbstractRegionCoordinates(abc.ABC):
    """How a plant's states map to the two groups of coordinates the region fits, and back.

    A concrete class provides :meth:`split`, :meth:`join`, :meth:`check_points`,
    :meth:`describe`, :meth:`mismatch` and :meth:`violin_labels`; :meth:`limits` is optional
    (default: none).
    """

    @abc.abstractmethod
    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``z`` (K, n_z) → the two groups of coordinates, (K, a) and (K, b)."""

    @abc.abstractmethod
    def join(self, first: np.ndarray, second: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`split`: (K, a) and (K, b) → states (K, n_z)."""

    @abc.abstractmethod
    def check_points(self, z: np.ndarray) -> None:
        """Raise ValueError unless every sampled state in ``z`` (K, n_z) is physical."""

    @abc.abstractmethod
    def describe(self) -> dict[str, Any]:
        """The plant's entry in the region's metadata (JSON-serialisable, one key)."""

    @abc.abstractmethod
    def mismatch(self, n_first: int, n_states: int) -> str | None:
        """Why a region with ``n_first`` first-group coordinates and ``n_states`` states is not
        for this plant, or None if it is."""

    @abc.abstractmethod
    def violin_labels(self) -> ViolinLabels:
        """Title, axis labels and one tick label per first-group coordinate."""

    def limits(self, n_first: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Hard lower and upper limits (n_first,) of the first group, or None (default)."""
        return None, None


class ColumnCoordinates(AbstractRegionCoordinates):
    """The column's: tray temperatures T_i = x_i T_bL + (1 − x_i) T_bH (K), limited to
    [T_bL, T_bH], and the holdups M_i (kmol), which must be > 0."""

    def __init__(self, column: Column):
        self.column = column

    def split(self, z):
        n = self.column.n_stages
        return np.asarray(self.column.temperatures(z)), z[:, n:]

    def join(self, first, second):
        x = np.asarray(self.column.compositions_from_temperatures(first))
        return np.concatenate([x, second], axis=1)

    def limits(self, n_first):
        col = self.column
        return np.full(n_first, float(col.T_bL)), np.full(n_first, float(col.T_bH))

    def check_points(self, z):
        if np.any(z[:, self.column.n_stages :] <= 0):
            raise ValueError(
                "the fitted region reaches outside the physical state space (a non-positive "
                "holdup within ±truncation σ); fit on a longer run or lower the truncation."
            )

    def describe(self):
        col = self.column
        return {
            "column": {
                "n_stages": col.n_stages,
                "feed_stage": col.feed_stage,
                "T_bL": float(col.T_bL),
                "T_bH": float(col.T_bH),
            }
        }

    def mismatch(self, n_first, n_states):
        n = self.column.n_stages
        if n_states != 2 * n_first:
            return (
                f"the region is not for a column: its {n_states} states are not two per "
                f"fitted temperature ({n_first})."
            )
        if n_first != n:
            return f"the region is for a {n_first}-stage column; the column has {n} stages."
        return None

    def violin_labels(self):
        n = self.column.n_stages
        return ViolinLabels(
            title="Tray temperatures under NMPC (training sequence)",
            xlabel="stage (1 = reboiler)",
            ylabel="temperature [K]",
            ticks=tuple(str(i) for i in range(1, n + 1)),
        )


class StateCoordinates(AbstractRegionCoordinates):
    """Any plant's default: one normal over its states (first group), none for the second;
    sampled states must pass the plant's ``is_physical``."""

    def __init__(self, plant: AbstractPlant):
        self.plant = plant

    def split(self, z):
        return z, z[:, :0]

    def join(self, first, second):
        return np.concatenate([first, second], axis=1)

    def check_points(self, z):
        ok = np.asarray(jax.vmap(self.plant.is_physical)(jnp.asarray(z)))
        if not np.all(ok):
            k = int(np.argmin(ok))
            raise ValueError(
                f"the fitted region reaches outside the physical state space (point {k}, "
                f"{z[k].tolist()}, is not physical); fit on a longer run or lower the truncation."
            )

    def describe(self):
        p = self.plant
        return {
            "plant": {
                "type": type(p).__name__,
                "state_names": list(p.state_names),
                "input_names": list(p.input_names),
                "disturbance_names": list(p.disturbance_names),
                "measurement_names": list(p.measurement_names),
            }
        }

    def mismatch(self, n_first, n_states):
        if n_states != self.plant.n_states:
            return (
                f"the region is for a plant with {n_states} states; the plant "
                f"({type(self.plant).__name__}) has {self.plant.n_states}."
            )
        return None

    def violin_labels(self):
        return ViolinLabels(
            title="States under NMPC (training sequence)",
            xlabel="state",
            ylabel="value",
            ticks=tuple(self.plant.state_names),
        )


def region_coordinates(plant: AbstractPlant) -> AbstractRegionCoordinates:
    """The coordinates ``plant``'s region is fitted in: the plant's own ``region_coordinates()``
    if it defines one, :class:`ColumnCoordinates` for a :class:`~distil_jax.Column`, else
    :class:`StateCoordinates`.

    **Raises** TypeError if ``plant`` is not an :class:`~distil_jax.AbstractPlant` or its hook
    returns something other than an :class:`AbstractRegionCoordinates`.
    """
    if not isinstance(plant, AbstractPlant):
        raise TypeError(f"plant must be an AbstractPlant; got {type(plant).__name__}.")
    hook = getattr(plant, "region_coordinates", None)
    if hook is not None:
        coords = hook()
        if not isinstance(coords, AbstractRegionCoordinates):
            raise TypeError(
                f"{type(plant).__name__}.region_coordinates() must return an "
                f"AbstractRegionCoordinates; got {type(coords).__name__}."
            )
        return coords
    if isinstance(plant, Column):
        return ColumnCoordinates(plant)
    return StateCoordinates(plant)
