"""The operating region's figure (paper Fig. 3): violins of the fitted coordinates under NMPC."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..column import Column
from ..plant import AbstractPlant
from .coordinates import region_coordinates
from .operating_region import OperatingRegion

__all__ = ["plot_region_violin"]


def plot_region_violin(
    region: OperatingRegion,
    path=None,
    *,
    plant: AbstractPlant | None = None,
    column: AbstractPlant | None = None,
):
    """Violins of the first group of region coordinates over the kept NMPC samples (the
    column's tray temperatures per stage: paper Fig. 3).

    Black ticks mark the fitted mean ± truncation·σ (the box the points are drawn from); dashed
    lines the coordinates' hard limits (the column's boiling points).

    **Arguments:** ``plant`` the region's plant (default ``Column()``; ``column`` is an alias);
    ``path``: if given, the PNG is saved there.

    **Returns** the matplotlib Figure.

    **Raises** ValueError if the region is not for ``plant``.
    """
    from matplotlib.figure import Figure

    if plant is not None and column is not None:
        raise ValueError("give plant or its alias column, not both.")
    plant = column if plant is None else plant
    plant = Column() if plant is None else plant
    coords = region_coordinates(plant)
    tr, f = region.trajectory, region.fit
    n = f.T_mean.shape[0]
    why = coords.mismatch(n, tr.z.shape[1])
    if why is not None:
        raise ValueError(why)
    values = coords.split(tr.z[tr.kept])[0]
    labels = coords.violin_labels()
    positions = np.arange(1, n + 1)
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.subplots()
    parts = ax.violinplot(
        [values[:, i] for i in range(n)],
        positions=positions,
        widths=0.8,
        showextrema=True,
        showmedians=True,
    )
    for body in parts["bodies"]:
        body.set_alpha(0.6)
    lo, hi = f.T_mean - f.truncation * f.T_std, f.T_mean + f.truncation * f.T_std
    ax.scatter(positions, lo, marker="_", color="k", s=60, label=f"mean ± {f.truncation:g}σ")
    ax.scatter(positions, hi, marker="_", color="k", s=60)
    for limit in coords.limits(n):
        for value in () if limit is None else np.unique(limit):
            ax.axhline(value, color="k", ls="--", lw=0.7)
    ax.set_xlabel(labels.xlabel)
    ax.set_ylabel(labels.ylabel)
    ax.set_xticks(positions, labels.ticks)
    ax.set_title(labels.title)
    ax.legend(loc="upper right")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=150)
    return fig
