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

__all__ = [
    "LABELS",
    "results_markdown",
    "objective_table",
    "draw_policy_figures",
    "draw_study_figures",
    "findings",
]

LABELS = {
    "mpc": "κ_mpc",
    "mpc_ekf": "κ_mpc^EKF",
    "mpc_ekf_of": "κ_mpc^EKF-OF",
    "all_nonoise": "κ_all^no-noise",
    "all": "κ_all",
    "reg": "κ_reg",
    "sel": "κ_sel",
}
_ORDER = ("mpc", "mpc_ekf", "mpc_ekf_of", "all_nonoise", "all", "sel", "reg")  # table rows
_ESTIMATED = ("mpc_ekf", "mpc_ekf_of")  # the output-feedback baselines (docs/estimation.md)
_POLICIES = (
    "all",
    "sel",
    "reg",
)  # the policies the paper's conclusions are about
_PAPER_RATIO = {"all": 1.21, "sel": 1.14, "reg": 1.87}
_GOALS = {"all": 1.15, "sel": 1.10, "reg": 1.50}
_STUDIES = ("no_noise", "one_noise", "mean_noise", "extreme_mean", "extreme_worst", "gain_error")


def _f(v, digits=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and not np.isfinite(v):
        return "nan"
    return f"{v:.{digits}f}"


def _baseline_checks(controllers, key: str) -> dict[str, Any]:
    """The paper's conclusions about its baseline, checked with κ_mpc (exact state) and with
    ``key`` (an output-feedback baseline) in its place: best without noise, best under noise
    (κ_mpc's objective does not depend on the noise: it reads the exact state), best under the
    gain error; and each policy's ratio to either."""
    mpc, est = controllers["mpc"], controllers[key]
    pols = {p: controllers[p] for p in _POLICIES if p in controllers}
    best = {s: min(m[s] for m in pols.values()) for s in ("no_noise", "mean_noise", "gain_error")}
    checks = {}
    for name, study, full_state in (
        ("baseline_best_without_noise", "no_noise", mpc["no_noise"]),
        ("baseline_best_under_noise", "mean_noise", mpc["no_noise"]),
        ("baseline_best_under_gain_error", "gain_error", mpc.get("gain_error", np.inf)),
    ):
        a, e = bool(full_state < best[study]), bool(est[study] < best[study])
        checks[name] = {"full_state": a, "estimator": e, "changes": a != e}
    ratios = {
        p: {
            "no_noise_to_mpc": m["no_noise"] / mpc["no_noise"],
            "no_noise_to_baseline": m["no_noise"] / est["no_noise"],
            "mean_noise_to_baseline": m["mean_noise"] / est["mean_noise"],
        }
        for p, m in pols.items()
    }
    changed = [name for name, c in checks.items() if c["changes"]]
    return {"checks": checks, "policy_ratios": ratios, "changed": changed}


def findings(controllers: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The paper's qualitative findings, checked with numbers (see :mod:`distil_jax.studies`);
    with an output-feedback baseline present, which of its conclusions about κ_mpc change once
    the baseline sees only the measurements (``baseline_<key>``)."""
    out: dict[str, Any] = {}
    if "mpc" in controllers and all(p in controllers for p in _POLICIES):
        for key in (k for k in _ESTIMATED if k in controllers):
            out[f"baseline_{key}"] = _baseline_checks(controllers, key)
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


# ----------------------------------------------------------------------------- results.md


def _header(results: Mapping[str, Any]) -> list[str]:
    """The title, the quick preset's banner and the run's line."""
    quick = results.get("quick", False)
    title = "# distil_jax reproduction of Turan & Jäschke"
    lines = [title + (" — QUICK PRESET (not the paper's settings)" if quick else ""), ""]
    if quick:
        lines += [
            "> **Quick preset**: short sequences and few training iterations, for CI and a first "
            "look. The numbers below are NOT comparable with the paper; run the full preset.",
            "",
        ]
    from ._study_dir import update_note

    meta = results.get("run", {})
    lines += [
        f"Run: preset `{results.get('preset')}`, seed {results.get('seed')}, wall time "
        f"{meta.get('wall_seconds', float('nan')) / 60:.1f} min{update_note(meta)} on "
        f"{meta.get('machine', '?')}; "
        f"distil_jax {meta.get('version', '?')}, jax {meta.get('jax', '?')}.",
        "",
    ]
    return lines


def objective_table(controllers: Mapping[str, Mapping[str, Any]]) -> str:
    """The headline table: each controller's cumulative objectives beside the paper's Table 5.

    **Arguments:** `controllers`, results.json's ``controllers`` (κ_mpc's included).

    **Returns** the Markdown table (no trailing newline).
    """
    mpc = controllers["mpc"]["no_noise"]
    lines = [
        "| controller | no noise | one noise realisation | mean over noise (n) | "
        "extreme mean / worst | gain error [1.1, 0.9] | ratio to κ_mpc (no noise) | "
        "paper: no noise / one / mean | paper ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key in (k for k in _ORDER if k in controllers):
        m = controllers[key]
        paper = PAPER_TABLE5.get(key, {})
        mean = f"{_f(m['mean_noise'])} ({m['n_noise']})" if "mean_noise" in m else "–"
        ext = f"{_f(m['extreme_mean'])} / {_f(m['extreme_worst'])}" if "extreme_mean" in m else "–"
        paper_cells = " / ".join(_f(paper.get(k)) for k in ("no_noise", "one_noise", "mean_noise"))
        lines.append(
            f"| {LABELS[key]} | {_f(m['no_noise'])} | {_f(m.get('one_noise'))} | {mean} | {ext} | "
            f"{_f(m.get('gain_error'))} | {_f(m['no_noise'] / mpc, 3)} | {paper_cells} | "
            f"{_f(_PAPER_RATIO.get(key, 1.0 if key == 'mpc' else None), 2)} |"
        )
    return "\n".join(lines)


def _ratio_table(controllers: Mapping[str, Mapping[str, Any]]) -> list[str]:
    lines = [
        "### Ratios to κ_mpc (no noise) for every study",
        "",
        "| controller | no noise | one noise | mean noise | extreme mean | extreme worst "
        "| gain error |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in (k for k in _ORDER if k in controllers):
        r = controllers[key].get("ratio_to_mpc", {})
        lines.append(f"| {LABELS[key]} | {' | '.join(_f(r.get(k), 3) for k in _STUDIES)} |")
    return lines + [""]


def _goals_table(controllers: Mapping[str, Mapping[str, Any]]) -> list[str]:
    mpc = controllers["mpc"]["no_noise"]
    lines = [
        "### Goals (ratio to κ_mpc, no noise)",
        "",
        "| policy | ours | goal | paper | met |",
        "|---|---|---|---|---|",
    ]
    for key, goal in _GOALS.items():
        if key in controllers:
            r = controllers[key]["no_noise"] / mpc
            lines.append(
                f"| {LABELS[key]} | {r:.3f} | ≤ {goal:.2f} | {_PAPER_RATIO[key]:.2f} | "
                f"{'yes' if r <= goal else f'no (by {r - goal:.3f})'} |"
            )
    return lines + [""]


def _selection(results: Mapping[str, Any]) -> list[str]:
    """κ_reg's selected measurements beside the paper's, and the λ1 deviation."""
    lines = []
    sel = results.get("selected_measurements", {})
    if sel:
        ours = sel.get("reg", [])
        common = sorted(set(ours) & set(PAPER_SELECTION), key=_order)
        lines += [
            "## κ_reg's selected measurements",
            "",
            f"- this run ({len(ours)}): {', '.join(ours)}",
            f"- paper ({len(PAPER_SELECTION)}): {', '.join(PAPER_SELECTION)}",
            f"- in both: {', '.join(common) or '—'}",
            "",
        ]
    dev = results.get("deviations", {}).get("reg_l1")
    if dev:
        lines += [
            f"Note: κ_reg was trained with λ1 = {dev['used']:g} (the paper: {dev['spec']:g}): "
            f"{dev['why']}.",
            "",
        ]
    return lines


def _findings_section(fnd: Mapping[str, Any]) -> list[str]:
    """The paper's qualitative findings with their verdicts (:func:`findings`)."""
    if not fnd:
        return []
    lines = ["## Qualitative findings of the paper, checked", ""]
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
    for key in _ESTIMATED:
        if f"baseline_{key}" in fnd:
            lines += _baseline_lines(LABELS[key], fnd[f"baseline_{key}"])
    return lines + [""]


_CHECK_TEXT = {
    "baseline_best_without_noise": "the baseline beats every policy without noise",
    "baseline_best_under_noise": "the baseline beats every policy under noise (mean)",
    "baseline_best_under_gain_error": "the baseline beats every policy under the gain error",
}


def _baseline_lines(label: str, f: Mapping[str, Any]) -> list[str]:
    """The findings lines of one output-feedback baseline (:func:`_baseline_checks`)."""
    changed = [_CHECK_TEXT[c] for c in f["changed"]]
    lines = [
        f"- With {label} as the baseline (the NMPC on the estimate from the noisy measurements, "
        "not the exact state), the paper's conclusions about κ_mpc: "
        + (f"**change**: {'; '.join(changed)}." if changed else "**unchanged**.")
    ]
    for name, c in f["checks"].items():
        verdict = lambda v: "holds" if v else "does not hold"
        lines.append(
            f"  - {_CHECK_TEXT[name]}: κ_mpc {verdict(c['full_state'])}, {label} "
            f"{verdict(c['estimator'])}."
        )
    ratios = ", ".join(
        f"{LABELS[p]} {r['no_noise_to_mpc']:.3f} → {r['no_noise_to_baseline']:.3f}"
        for p, r in f["policy_ratios"].items()
    )
    lines.append(f"  - policies' no-noise ratio, to κ_mpc → to {label}: {ratios}.")
    return lines


def _figure_list(figs: list[str]) -> list[str]:
    if not figs:
        return []
    return ["## Figures", "", *(f"- `figures/{os.path.basename(f)}`" for f in figs), ""]


def results_markdown(results: Mapping[str, Any]) -> str:
    """results.md: our table beside the paper's Table 5, ratios to κ_mpc, goals, findings.

    **Arguments:** `results`, the dictionary :func:`distil_jax.reproduce.reproduce` returns (and
    writes to results.json).

    **Returns** the Markdown text.
    """
    ctrl = results["controllers"]
    lines = [
        *_header(results),
        "## Cumulative objective on the test sequence (from t = 15 min)",
        "",
        objective_table(ctrl),
        "",
        *_ratio_table(ctrl),
        *_goals_table(ctrl),
        *_selection(results),
        *_findings_section(results.get("findings", {})),
        *_figure_list(results.get("figures", [])),
    ]
    return "\n".join(lines)


def _order(name: str) -> tuple[int, int]:
    if name.startswith("T") and name[1:].isdigit():
        return (0, int(name[1:]))
    return (1, ("F", "TF", "qF", "M1").index(name) if name in ("F", "TF", "qF", "M1") else 9)


# ----------------------------------------------------------------------------- the figures


def _input_figures(fig_dir, column, sequences, region, quick) -> list[str]:
    """The two disturbance sequences (test first) and the operating region."""
    from .disturbances import plot_disturbances
    from .region import plot_region_violin

    paths = []
    for kind in ("test", "train"):
        path = os.path.join(fig_dir, f"disturbances_{kind}.png")
        title = ("test" if kind == "test" else "training") + " disturbance sequence"
        plot_disturbances(
            sequences[kind], path, plant=column, title=title + (" (quick)" if quick else "")
        )
        paths.append(path)
    path = os.path.join(fig_dir, "region_violin.png")
    plot_region_violin(region, path, column=column)
    return paths + [path]


def _comparison_figures(fig_dir, column, evals, loss_histories, selected) -> list[str]:
    """The gain-error runs, the training losses and κ_reg's selection against the paper's."""
    gain_runs = {
        LABELS[k]: (evals[k].traces["t"], evals[k].traces["z_gain_error"])
        for k in ("mpc", *_ESTIMATED, "all", "reg", "sel")
        if k in evals
    }
    gain = plots.plot_gain_mismatch(column, gain_runs, title="input gain error [1.1 L_T, 0.9 V_B]")
    losses = plots.plot_loss_curves({LABELS[k]: h for k, h in loss_histories.items()})
    selection = plots.plot_selected_measurements(column, selected, reference=PAPER_SELECTION)
    return [
        plots.save(gain, os.path.join(fig_dir, "gain_error.png")),
        plots.save(losses, os.path.join(fig_dir, "training_loss.png")),
        plots.save(selection, os.path.join(fig_dir, "reg_selection.png")),
    ]


def draw_study_figures(
    column: Column,
    fig_dir: str,
    *,
    sequences: Mapping[str, Any],
    region: Any,
    evals: Mapping[str, PolicyEvaluation],
    used: Mapping[str, list[str]],
    loss_histories: Mapping[str, list],
    selected: list[str],
    quick: bool = False,
) -> list[str]:
    """Every figure of the study (docs/studies.md), saved as PNG under ``fig_dir``.

    **Arguments:**

    - `column`: the plant.
    - `fig_dir`: the figures' directory.
    - `sequences`: the ``"train"`` and ``"test"`` disturbance sequences.
    - `region`: the operating region (:func:`distil_jax.region.build_region`).
    - `evals`: each controller's studies, κ_mpc's (``"mpc"``) and the four policies'.
    - `used`: each policy's measurement names.
    - `loss_histories`: each policy's training loss history.
    - `selected`: κ_reg's selected measurements.
    - `quick`: label the sequences' figures as the quick preset's.

    **Returns** the paths written: the sequences and the region, each controller's
    (:func:`draw_policy_figures`), then the comparisons.
    """
    paths = _input_figures(fig_dir, column, sequences, region, quick)
    for name, ev in evals.items():
        paths += draw_policy_figures(column, name, ev, fig_dir, used=used.get(name))
    return paths + _comparison_figures(fig_dir, column, evals, loss_histories, selected)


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
    if "estimate_nominal" in tr:  # an output-feedback NMPC: its estimate against the truth
        fig = plots.plot_estimate(
            tr["t_estimate"],
            {
                study: (tr[f"estimate_{k}"], tr[f"truth_{k}"])
                for study, k in (
                    ("no noise", "nominal"),
                    ("first noise realisation", "first_noise"),
                    ("gain error", "gain_error"),
                )
            },
            ev.metrics["tracked"],
            title=f"{label}: estimate against truth",
        )
        paths.append(plots.save(fig, os.path.join(fig_dir, f"estimate_{name}.png")))
    if "z_one_noise" not in tr:  # κ_mpc (with or without an estimator): no band figures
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
