"""The study's report: results.md beside the paper's Table 5, and every figure
(docs/studies.md)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from . import plots
from .column import Column
from .studies import PAPER_SELECTION, PAPER_TABLE5, PolicyEvaluation

__all__ = ["LABELS", "results_markdown", "draw_policy_figures", "findings"]

LABELS = {
    "mpc": "κ_mpc",
    "all_nonoise": "κ_all^no-noise",
    "all": "κ_all",
    "reg": "κ_reg",
    "sel": "κ_sel",
}
_PAPER_RATIO = {"all": 1.21, "sel": 1.14, "reg": 1.87}
_GOALS = {"all": 1.15, "sel": 1.10, "reg": 1.50}


def _f(v, digits=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and not np.isfinite(v):
        return "nan"
    return f"{v:.{digits}f}"


def findings(controllers: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The paper's qualitative findings, checked with numbers (see :mod:`distil_jax.studies`)."""
    out: dict[str, Any] = {}
    ge = {k: controllers[k]["gain_error"] for k in ("all", "reg", "sel") if k in controllers}
    if len(ge) == 3:
        out["sel_most_robust_to_gain_error"] = {
            "holds": bool(ge["sel"] < ge["all"] and ge["sel"] < ge["reg"]),
            "gain_error_objective": ge,
        }
    if "all" in controllers and "all_nonoise" in controllers:
        s_all = controllers["all"]["noise_band_spread"]
        s_nn = controllers["all_nonoise"]["noise_band_spread"]
        mean_all = float(np.mean(list(s_all.values())))
        mean_nn = float(np.mean(list(s_nn.values())))
        ratio = mean_nn / mean_all if mean_all > 0 else float("inf")
        out["all_nonoise_more_noise_sensitive"] = {
            # "holds" needs a clear margin (10 %): equal spreads are no finding.
            "holds": bool(ratio > 1.1),
            "verdict": "holds"
            if ratio > 1.1
            else ("no clear difference (within 10 %)" if ratio >= 1 / 1.1 else "does not hold"),
            "spread_all_nonoise": s_nn,
            "spread_all": s_all,
            "ratio": ratio,
        }
    return out


def results_markdown(results: Mapping[str, Any]) -> str:
    """results.md: our table beside the paper's Table 5, ratios to κ_mpc, goals, findings."""
    ctrl = results["controllers"]
    mpc = ctrl["mpc"]["no_noise"]
    quick = results.get("quick", False)
    lines = []
    title = "# distil_jax reproduction of Turan & Jäschke"
    lines.append(title + (" — QUICK PRESET (not the paper's settings)" if quick else ""))
    lines.append("")
    if quick:
        lines.append(
            "> **Quick preset**: short sequences and few training iterations, for CI and a first "
            "look. The numbers below are NOT comparable with the paper; run the full preset."
        )
        lines.append("")
    meta = results.get("run", {})
    lines.append(
        f"Run: preset `{results.get('preset')}`, seed {results.get('seed')}, wall time "
        f"{meta.get('wall_seconds', float('nan')) / 60:.1f} min on {meta.get('machine', '?')}; "
        f"distil_jax {meta.get('version', '?')}, jax {meta.get('jax', '?')}."
    )
    lines.append("")
    lines.append("## Cumulative objective on the test sequence (from t = 15 min)")
    lines.append("")
    lines.append(
        "| controller | no noise | one noise realisation | mean over noise (n) | "
        "extreme mean / worst | gain error [1.1, 0.9] | ratio to κ_mpc (no noise) | "
        "paper: no noise / one / mean | paper ratio |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for key in ("mpc", "all_nonoise", "all", "sel", "reg"):
        if key not in ctrl:
            continue
        m = ctrl[key]
        paper = PAPER_TABLE5.get(key, {})
        mean = f"{_f(m['mean_noise'])} ({m['n_noise']})" if "mean_noise" in m else "–"
        ext = f"{_f(m['extreme_mean'])} / {_f(m['extreme_worst'])}" if "extreme_mean" in m else "–"
        paper_cells = " / ".join(_f(paper.get(k)) for k in ("no_noise", "one_noise", "mean_noise"))
        lines.append(
            f"| {LABELS[key]} | {_f(m['no_noise'])} | {_f(m.get('one_noise'))} | {mean} | {ext} | "
            f"{_f(m.get('gain_error'))} | {_f(m['no_noise'] / mpc, 3)} | {paper_cells} | "
            f"{_f(_PAPER_RATIO.get(key, 1.0 if key == 'mpc' else None), 2)} |"
        )
    lines.append("")
    lines.append("### Ratios to κ_mpc (no noise) for every study")
    lines.append("")
    lines.append(
        "| controller | no noise | one noise | mean noise | extreme mean | extreme worst "
        "| gain error |"
    )
    lines.append("|---|---|---|---|---|---|---|")
    for key in ("mpc", "all_nonoise", "all", "sel", "reg"):
        if key not in ctrl:
            continue
        r = ctrl[key].get("ratio_to_mpc", {})
        cells = " | ".join(
            _f(r.get(k), 3)
            for k in (
                "no_noise",
                "one_noise",
                "mean_noise",
                "extreme_mean",
                "extreme_worst",
                "gain_error",
            )
        )
        lines.append(f"| {LABELS[key]} | {cells} |")
    lines.append("")
    lines.append("### Goals (ratio to κ_mpc, no noise)")
    lines.append("")
    lines.append("| policy | ours | goal | paper | met |")
    lines.append("|---|---|---|---|---|")
    for key, goal in _GOALS.items():
        if key in ctrl:
            r = ctrl[key]["no_noise"] / mpc
            lines.append(
                f"| {LABELS[key]} | {r:.3f} | ≤ {goal:.2f} | {_PAPER_RATIO[key]:.2f} | "
                f"{'yes' if r <= goal else f'no (by {r - goal:.3f})'} |"
            )
    lines.append("")
    sel = results.get("selected_measurements", {})
    if sel:
        lines.append("## κ_reg's selected measurements")
        lines.append("")
        lines.append(f"- this run ({len(sel.get('reg', []))}): {', '.join(sel.get('reg', []))}")
        lines.append(f"- paper ({len(PAPER_SELECTION)}): {', '.join(PAPER_SELECTION)}")
        common = sorted(set(sel.get("reg", [])) & set(PAPER_SELECTION), key=_order)
        lines.append(f"- in both: {', '.join(common) or '—'}")
        lines.append("")
    dev = results.get("deviations", {}).get("reg_l1")
    if dev:
        lines.append(
            f"Note: κ_reg was trained with λ1 = {dev['used']:g} (the paper: {dev['spec']:g}): "
            f"{dev['why']}."
        )
        lines.append("")
    fnd = results.get("findings", {})
    if fnd:
        lines.append("## Qualitative findings of the paper, checked")
        lines.append("")
        g = fnd.get("sel_most_robust_to_gain_error")
        if g:
            vals = ", ".join(f"{LABELS[k]} {v:.4f}" for k, v in g["gain_error_objective"].items())
            lines.append(
                f"- κ_sel more robust than κ_all and κ_reg under the gain error: "
                f"**{'holds' if g['holds'] else 'does not hold'}** ({vals})."
            )
        s = fnd.get("all_nonoise_more_noise_sensitive")
        if s:
            lines.append(
                "- κ_all^no-noise's outputs more sensitive to noise than κ_all's (time-mean "
                "range of the outputs over the noise realisations, fraction of the input span): "
                f"**{s['verdict']}** — κ_all^no-noise L_T "
                f"{s['spread_all_nonoise']['LT']:.4f}, V_B {s['spread_all_nonoise']['VB']:.4f}; "
                f"κ_all L_T {s['spread_all']['LT']:.4f}, V_B {s['spread_all']['VB']:.4f} "
                f"(ratio {s['ratio']:.2f})."
            )
        lines.append("")
    figs = results.get("figures", [])
    if figs:
        lines.append("## Figures")
        lines.append("")
        for f in figs:
            lines.append(f"- `figures/{os.path.basename(f)}`")
        lines.append("")
    return "\n".join(lines)


def _order(name: str) -> tuple[int, int]:
    if name.startswith("T") and name[1:].isdigit():
        return (0, int(name[1:]))
    return (1, ("F", "TF", "qF", "M1").index(name) if name in ("F", "TF", "qF", "M1") else 9)


def draw_policy_figures(
    column: Column,
    name: str,
    ev: PolicyEvaluation,
    fig_dir: str,
    *,
    used: list[str] | None = None,
) -> list[str]:
    """Figures of one controller: the nominal temperature profile (Figs. 4–5); for NN policies
    also the profile with a constant noise bias + the output band under noise (Figs. 6–9), and
    the same under extreme noise (Figs. 10–12)."""
    tr = ev.traces
    label = LABELS.get(name, name)
    paths = []
    fig = plots.plot_temperature_profile(
        column, tr["t"], tr["z_nominal"], used=used, title=f"{label}: test sequence, no noise"
    )
    paths.append(plots.save(fig, os.path.join(fig_dir, f"temperature_{name}.png")))
    if "z_one_noise" not in tr:  # κ_mpc: exact state, no noise studies
        return paths
    n_noise, n_ext = ev.metrics["n_noise"], ev.metrics["n_extreme"]
    for kind, z_key, band, profile_title, band_title in (
        (
            "noise",
            "z_one_noise",
            "noise",
            "constant noise bias (one realisation)",
            f"band over {n_noise} noise realisations",
        ),
        (
            "extreme",
            "z_extreme_worst",
            "extreme",
            f"extreme noise (worst of {n_ext})",
            f"band over {n_ext} extreme realisations",
        ),
    ):
        fig = plots.plot_temperature_profile(
            column, tr["t"], tr[z_key], used=used, title=f"{label}: {profile_title}"
        )
        paths.append(plots.save(fig, os.path.join(fig_dir, f"{kind}_temperature_{name}.png")))
        fig = plots.plot_control_band(
            tr["t"],
            tr["u_nominal"],
            tr[f"u_{band}_lo"],
            tr[f"u_{band}_hi"],
            title=f"{label}: controller output, {band_title}",
        )
        paths.append(plots.save(fig, os.path.join(fig_dir, f"{kind}_output_{name}.png")))
    return paths
