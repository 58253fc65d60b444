"""Figures of the case study (paper Figs. 4–13 and the training curves), drawn with matplotlib.

Every function takes plain arrays (times in minutes, states ``z`` as rows ``[x_1..x_n, M_1..M_n]``,
inputs as rows ``[L_T, V_B]``), draws on a given ``ax`` (or a new figure) and returns the figure.
``save(fig, path)`` writes a PNG atomically. The disturbance profile (Fig. 2) is drawn by
:func:`distil_jax.disturbances.plot_disturbances` and the violin plot (Fig. 3) by
:func:`distil_jax.region.plot_region_violin`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import atomic_file  # noqa: E402
from .column import Column  # noqa: E402

__all__ = [
    "plot_temperature_profile",
    "plot_control_band",
    "plot_loss_curves",
    "plot_selected_measurements",
    "plot_gain_mismatch",
    "plot_estimate",
    "save",
]


def _axes(ax, figsize=(8, 4.5)):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    return ax.figure, ax


def plot_temperature_profile(
    column: Column,
    t: np.ndarray,
    z: np.ndarray,
    *,
    used: Sequence[str] | None = None,
    title: str | None = None,
    ax=None,
):
    """Tray temperatures over time (paper Figs. 4–5).

    Black dashed: T_bL and T_bH; red dash-dotted: T_1 and T_n; green: the other trays (grey
    where ``used`` is given and a tray's temperature is not among the policy's inputs).
    """
    fig, ax = _axes(ax)
    t = np.asarray(t)
    T = np.asarray(column.temperatures(np.asarray(z)))
    n = column.n_stages
    used_set = None if used is None else set(used)
    for i in range(1, n - 1):
        colour = "tab:green" if used_set is None or f"T{i + 1}" in used_set else "0.7"
        ax.plot(t, T[:, i], color=colour, lw=0.8)
    ax.plot(t, T[:, 0], "r-.", lw=1.2, label=r"$T_1$ (reboiler)")
    ax.plot(t, T[:, n - 1], "r-.", lw=1.2, label=rf"$T_{{{n}}}$ (condenser)")
    for Tb, name in ((float(column.T_bL), r"$T_{bL}$"), (float(column.T_bH), r"$T_{bH}$")):
        ax.axhline(Tb, color="k", ls="--", lw=1.0)
        ax.annotate(name, (t[-1], Tb), xytext=(3, 0), textcoords="offset points", va="center")
    ax.set_xlabel("time [min]")
    ax.set_ylabel("temperature [K]")
    ax.set_xlim(t[0], t[-1])
    if title:
        ax.set_title(title)
    ax.legend(loc="center right", fontsize=8)
    return fig


def plot_control_band(
    t: np.ndarray,
    u_nominal: np.ndarray,
    u_lo: np.ndarray | None = None,
    u_hi: np.ndarray | None = None,
    *,
    title: str | None = None,
    axes=None,
):
    """Controller output (paper Figs. 6b–12b): the nominal L_T and V_B as lines and, if given,
    the band ``[u_lo, u_hi]`` of outputs under varying noise as a shaded region."""
    if axes is None:
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True, constrained_layout=True)
    fig = axes[0].figure
    t = np.asarray(t)
    u_nominal = np.asarray(u_nominal)
    for j, (ax, name) in enumerate(zip(axes, (r"$L_T$", r"$V_B$"), strict=True)):
        if u_lo is not None and u_hi is not None:
            ax.fill_between(
                t,
                np.asarray(u_lo)[:, j],
                np.asarray(u_hi)[:, j],
                step="post",
                color="tab:blue",
                alpha=0.25,
                lw=0,
                label="range under noise",
            )
        ax.step(t, u_nominal[:, j], where="post", color="tab:blue", lw=1.0, label="no noise")
        ax.set_ylabel(f"{name} [kmol/min]")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [min]")
    axes[-1].set_xlim(t[0], t[-1])
    if title:
        axes[0].set_title(title)
    return fig


def plot_gain_mismatch(
    column: Column, runs: Mapping[str, tuple[np.ndarray, np.ndarray]], *, title=None
):
    """Temperature profiles of several controllers under the input-gain error (paper Fig. 13).

    ``runs`` maps a controller label to ``(t, z)``.
    """
    k = len(runs)
    cols = 2 if k > 1 else 1
    rows = int(np.ceil(k / cols))
    fig, axs = plt.subplots(
        rows, cols, figsize=(6 * cols, 3.6 * rows), squeeze=False, constrained_layout=True
    )
    for ax, (label, (t, z)) in zip(axs.flat, runs.items(), strict=False):
        plot_temperature_profile(column, t, z, title=label, ax=ax)
    for ax in list(axs.flat)[k:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    return fig


def plot_estimate(
    t: np.ndarray,
    runs: Mapping[str, tuple[np.ndarray, np.ndarray]],
    names: Sequence[str],
    *,
    title: str | None = None,
):
    """A state estimator's estimate against the truth, one panel per tracked state (columns of
    the arrays, named by ``names``, e.g. x_1 and x_25), one row per run.

    ``runs`` maps a run's label to ``(estimate, truth)``, each (len(t), len(names)); the truth is
    drawn solid, the estimate dashed.
    """
    k = len(runs)
    fig, axs = plt.subplots(
        k, len(names), figsize=(5.5 * len(names), 3.0 * k), squeeze=False, constrained_layout=True
    )
    for row, (label, (est, truth)) in zip(axs, runs.items(), strict=True):
        for i, (ax, name) in enumerate(zip(row, names, strict=True)):
            ax.plot(t, np.asarray(truth)[:, i], "k-", lw=1.2, label="true")
            ax.plot(t, np.asarray(est)[:, i], "C1--", lw=1.2, label="estimate")
            ax.set_title(f"{label}: {name}", fontsize=9)
            ax.set_xlabel("t (min)")
            ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def plot_loss_curves(histories: Mapping[str, Sequence[float]], *, smooth: int = 50, ax=None):
    """Training loss per iteration (log scale) with a running mean over ``smooth`` iterations."""
    fig, ax = _axes(ax)
    for label, h in histories.items():
        h = np.asarray(h, dtype=float)
        if h.size == 0:
            continue
        it = np.arange(1, h.size + 1)
        (line,) = ax.plot(it, h, lw=0.5, alpha=0.35)
        w = max(1, min(smooth, h.size // 5))
        run = np.convolve(np.nan_to_num(h, nan=np.nanmean(h)), np.ones(w) / w, mode="valid")
        ax.plot(it[w - 1 :], run, color=line.get_color(), lw=1.5, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("minibatch loss")
    ax.legend(fontsize=8)
    return fig


def plot_selected_measurements(
    column: Column,
    selected: Sequence[str],
    *,
    reference: Sequence[str] | None = None,
    title: str | None = None,
):
    """The column drawn as a stack of stages with the selected temperature measurements marked
    (and the feed/holdup measurements listed); ``reference`` (e.g. the paper's nine) is shown
    beside it for comparison."""
    n, nf = column.n_stages, column.feed_stage
    fig, ax = plt.subplots(figsize=(4.2, 7.5), constrained_layout=True)
    sets = [("this run", set(selected), "tab:green", 0.0)]
    if reference is not None:
        sets.append(("paper", set(reference), "tab:orange", 1.4))
    for label, names, colour, x0 in sets:
        for i in range(1, n + 1):
            on = f"T{i}" in names
            ax.add_patch(
                plt.Rectangle(
                    (x0, i - 1),
                    1.0,
                    0.9,
                    facecolor=colour if on else "white",
                    edgecolor="k",
                    lw=0.6,
                )
            )
        others = [m for m in ("F", "TF", "qF", "M1", f"M{n}") if m in names]
        ax.text(x0 + 0.5, n + 0.6, label, ha="center", fontsize=9)
        ax.text(x0 + 0.5, -1.2, ", ".join(others) or "—", ha="center", fontsize=8)
    x_end = sets[-1][3] + 1.0  # the feed arrow points at the right-most column
    ax.annotate(
        "feed",
        (x_end, nf - 0.55),
        xytext=(x_end + 0.5, nf - 0.55),
        va="center",
        fontsize=8,
        arrowprops=dict(arrowstyle="->"),
    )
    for i in range(1, n + 1, 4):
        ax.text(-0.15, i - 0.55, str(i), ha="right", va="center", fontsize=7)
    ax.set_xlim(-0.8, x_end + 1.1)
    ax.set_ylim(-2, n + 1.5)
    ax.axis("off")
    ax.set_title(title or "selected measurements (stage 1 = reboiler)", fontsize=9)
    return fig


def save(fig, path: str | os.PathLike) -> str:
    """Write ``fig`` as PNG to ``path`` atomically (temp file + rename) and close it."""
    path = os.fspath(path)
    try:
        with atomic_file(path) as f:
            fig.savefig(f, format="png", dpi=120)
    finally:
        plt.close(fig)
    return path
