"""The mismatch study's results: tables, goals and figures (docs/mismatch_study.md).

:func:`collect` turns the study's evaluations into the results dictionary (every controller in
every case, its ratios to κ_mpc's nominal objective and to the mismatch-aware NMPC of the same
case, the λ1 sweep, the goals with reached/missed computed from the numbers);
:func:`results_markdown` writes it as ``results.md``; :func:`draw_figures` draws the figures.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from .._io import atomic_write

__all__ = ["LABELS", "collect", "draw_figures", "results_markdown", "write_results"]

#: Each controller's name in the tables and figures.
LABELS = {
    "mpc": "κ_mpc",
    "mpc_aware": "mismatch-aware NMPC",
    "mpc_ekf": "κ_mpc^EKF",
    "mpc_ekf_of": "κ_mpc^EKF-OF",
    "all": "κ_all",
    "sel": "κ_sel",
    "reg": "κ_reg",
    "sel_robust": "κ_sel robust",
    "reg_robust": "κ_reg robust",
    "offset_free": "κ_of",
}
POLICIES = ("all", "sel", "reg", "sel_robust", "reg_robust", "offset_free")
GAIN_CASE = "gain_1.1_0.9"


def _nmpc(evals, controller, case, noise=None):
    key = f"nmpc/{controller}__{case}" + ("" if noise is None else f"__noise{noise}")
    return evals[key][0]["J"] if key in evals else None


def _table(run, evals) -> dict[str, dict[str, dict[str, float]]]:
    """``{controller: {case: {"no_noise": J, "mean_noise": J?}}}``."""
    from .plan import study_cases

    cases = [c.name for c in study_cases(run.preset)]
    p = run.preset
    table: dict[str, dict[str, dict[str, float]]] = {}
    for ctrl in ("mpc", "mpc_aware", "mpc_ekf", "mpc_ekf_of"):
        rows = {}
        for case in cases:
            J = _nmpc(evals, "mpc" if ctrl == "mpc_aware" and case == "nominal" else ctrl, case)
            if J is None:
                continue
            rows[case] = {"no_noise": J}
            if ctrl == "mpc_ekf_of" and case in p.ekf_noise_cases:
                Js = [_nmpc(evals, ctrl, case, i) for i in range(p.ekf_n_noise)]
                rows[case]["mean_noise"] = float(np.mean(Js))
                rows[case]["n_noise"] = len(Js)
        table[ctrl] = rows
    for name in POLICIES:
        table[name] = {k: dict(v) for k, v in evals[name][0]["cases"].items()}
    return table


def _with_ratios(table, ref_nominal: float) -> dict:
    out = {}
    for ctrl, rows in table.items():
        out[ctrl] = {}
        for case, m in rows.items():
            aware = table["mpc_aware"][case]["no_noise"]
            r = dict(m)
            for k in ("no_noise", "mean_noise"):
                if k in m:
                    r[f"{k}_to_mpc_nominal"] = m[k] / ref_nominal
                    r[f"{k}_to_aware"] = m[k] / aware
            out[ctrl][case] = r
    return out


def _goal(what: str, value: float | None, limit: float, note: str = "") -> dict:
    reached = None if value is None else bool(value <= limit)
    return {"goal": what, "value": value, "limit": limit, "reached": reached, "note": note}


def _worst(rows: Mapping, cases, key: str):
    vals = [(rows[c][key], c) for c in cases if c in rows and key in rows[c]]
    return max(vals) if vals else (None, None)


def _goals(ctrl: Mapping, cases) -> list[dict]:
    gain_cases = [c.name for c in cases if c.gain is not None]
    param_cases = [c.name for c in cases if c.params]
    of, goals = ctrl["offset_free"], []
    g = GAIN_CASE if GAIN_CASE in of else None
    goals.append(
        _goal(
            "κ_of, nominal plant, no noise: ≤ 1.15 × κ_mpc",
            of["nominal"]["no_noise_to_mpc_nominal"],
            1.15,
        )
    )
    worst, at = _worst(of, gain_cases, "no_noise_to_aware")
    goals.append(
        _goal("κ_of, every gain error of the grid, no noise: ≤ 1.3 × aware", worst, 1.3, f"at {at}")
    )
    worst, at = _worst(of, param_cases, "no_noise_to_aware")
    if worst is not None:
        goals.append(
            _goal("κ_of, every parameter mismatch, no noise: ≤ 1.3 × aware", worst, 1.3, f"at {at}")
        )
    goals.append(
        _goal(
            "κ_of, nominal plant, mean over noise: ≤ 1.3 × κ_mpc's nominal",
            of["nominal"].get("mean_noise_to_mpc_nominal"),
            1.3,
        )
    )
    if g:
        goals.append(
            _goal(
                "κ_of, g = [1.1, 0.9], mean over noise: ≤ 1.5 × aware",
                of[g].get("mean_noise_to_aware"),
                1.5,
            )
        )
    for robust, plain in (("sel_robust", "sel"), ("reg_robust", "reg")):
        r, p = ctrl[robust], ctrl[plain]
        if g:
            goals.append(
                _goal(
                    f"{LABELS[robust]}, g = [1.1, 0.9], no noise: ≤ 0.5 × {LABELS[plain]}'s",
                    r[g]["no_noise"] / p[g]["no_noise"],
                    0.5,
                )
            )
        goals.append(
            _goal(
                f"{LABELS[robust]}, nominal: ratio to κ_mpc ≤ {LABELS[plain]}'s + 0.1",
                r["nominal"]["no_noise_to_mpc_nominal"],
                p["nominal"]["no_noise_to_mpc_nominal"] + 0.1,
            )
        )
    worst, at = _worst(ctrl["mpc_ekf_of"], gain_cases, "no_noise_to_aware")
    goals.append(
        _goal(
            "κ_mpc^EKF-OF, every gain error of the grid, no noise: ≤ 1.3 × aware",
            worst,
            1.3,
            f"at {at}",
        )
    )
    return goals


def _sweep(run, evals, ref_nominal: float) -> list[dict]:
    from .plan import sweep_name

    rows = []
    for robust in (False, True):
        for l1 in run.preset.sweep_l1:
            m = evals[sweep_name(l1, robust)][0]
            row = {
                "l1": l1,
                "robust": robust,
                "measurements": m["measurements"],
                "n_measurements": len(m["measurements"]),
            }
            for case in ("nominal", GAIN_CASE):
                J = m["cases"].get(case, {}).get("no_noise")
                row[f"{case}_to_mpc_nominal"] = None if J is None else J / ref_nominal
            rows.append(row)
    return rows


def collect(
    run, evals: Mapping, elapsed: float, figures: list[str], updates: list | None = None
) -> dict:
    """The results dictionary (results.json's content) from the study's evaluations."""
    from .plan import study_cases

    cases = study_cases(run.preset)
    table = _table(run, evals)
    ref = table["mpc"]["nominal"]["no_noise"]
    ctrl = _with_ratios(table, ref)
    failures = sum(
        int(m.get("nmpc_failures", 0)) for k, (m, _) in evals.items() if k.startswith("nmpc/")
    )
    from .._study_dir import _run_record

    return {
        "preset": run.preset.name,
        "quick": run.preset.name == "quick",
        "seed": run.seed,
        "source": run.source,
        "preset_settings": run.preset.to_json(),
        "cases": [
            {"name": c.name, "label": c.label(), **c.mismatch(run.column).to_json()} for c in cases
        ],
        "mpc_nominal": ref,
        "controllers": ctrl,
        "measurements": {
            name: evals[name][0]["measurements"] for name in POLICIES if name in evals
        },
        "goals": _goals(ctrl, cases),
        "sweep": _sweep(run, evals, ref),
        "nmpc_failures": failures,
        "figures": figures,
        "run": _run_record(elapsed, updates or []),
    }


def _f(v, digits=3) -> str:
    if v is None:
        return "–"
    return f"{v:.{digits}f}"


def results_markdown(results: Mapping[str, Any]) -> str:
    """results.md: the goals, the ratio tables (no noise and mean over noise), the sweep."""
    from .._study_dir import update_note

    cases = results["cases"]
    ctrl = results["controllers"]
    quick = " (quick preset: a smoke test, not the study's numbers)" if results["quick"] else ""
    lines = [
        f"# The mismatch study{quick}",
        "",
        f"Preset `{results['preset']}`, seed {results['seed']}, source `{results['source']}`; "
        f"κ_mpc's nominal objective on the test sequence: {results['mpc_nominal']:.5f}. "
        f"Wall time {results['run']['wall_seconds'] / 60:.1f} min"
        f"{update_note(results['run'], results['source'])} "
        f"({results['run']['machine']}). docs/mismatch_study.md says what runs.",
        "",
        "## Goals",
        "",
        "| goal | value | limit | |",
        "|---|---|---|---|",
    ]
    for g in results["goals"]:
        mark = {True: "reached", False: "**missed**", None: "–"}[g["reached"]]
        note = f" ({g['note']})" if g["note"] else ""
        lines.append(f"| {g['goal']}{note} | {_f(g['value'])} | {_f(g['limit'])} | {mark} |")
    for key, title in (
        ("no_noise_to_aware", "Ratio to the mismatch-aware NMPC of the same case, no noise"),
        ("no_noise_to_mpc_nominal", "Ratio to κ_mpc's nominal objective, no noise"),
        ("mean_noise_to_aware", "Ratio to the mismatch-aware NMPC, mean over noise"),
    ):
        lines += ["", f"## {title}", ""]
        lines.append("| controller | " + " | ".join(c["label"] for c in cases) + " |")
        lines.append("|---" * (len(cases) + 1) + "|")
        for name, rows in ctrl.items():
            vals = [rows.get(c["name"], {}).get(key) for c in cases]
            if all(v is None for v in vals):
                continue
            lines.append(f"| {LABELS[name]} | " + " | ".join(_f(v) for v in vals) + " |")
    n_noise = results["preset_settings"]["n_noise"]
    n_ekf = results["preset_settings"]["ekf_n_noise"]
    lines += [
        "",
        f"The policies' mean is over {n_noise} held noise realisations (the paper study's first, "
        f"the same for every policy); κ_mpc^EKF-OF's over the first {n_ekf} in the cases "
        f"{', '.join(results['preset_settings']['ekf_noise_cases'])} (an NMPC solve per sample "
        "makes each run costly). κ_mpc and the mismatch-aware NMPC see the exact state. "
        f"NMPC solves that failed: {results['nmpc_failures']}.",
        "",
        "## The λ1 sweep",
        "",
        "| λ1 | training | kept | measurements | nominal / κ_mpc | g = [1.1, 0.9] / κ_mpc |",
        "|---|---|---|---|---|---|",
    ]
    for r in results["sweep"]:
        lines.append(
            f"| {r['l1']:g} | {'robust' if r['robust'] else 'nominal'} | {r['n_measurements']} | "
            f"{', '.join(r['measurements']) or 'none'} | {_f(r['nominal_to_mpc_nominal'])} | "
            f"{_f(r[GAIN_CASE + '_to_mpc_nominal'])} |"
        )
    lines += ["", "## Figures", ""] + [f"- `{f}`" for f in results["figures"]]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures


def _bars(results, path) -> str:
    import matplotlib.pyplot as plt

    from ..plots import save

    cases = results["cases"]
    ctrl = {k: v for k, v in results["controllers"].items() if k != "mpc_aware"}
    fig, ax = plt.subplots(figsize=(12, 4.8), constrained_layout=True)
    width = 0.8 / len(ctrl)
    x = np.arange(len(cases))
    for i, (name, rows) in enumerate(ctrl.items()):
        vals = [rows.get(c["name"], {}).get("no_noise_to_aware", np.nan) for c in cases]
        ax.bar(x - 0.4 + (i + 0.5) * width, vals, width, label=LABELS[name])
    ax.axhline(1.3, color="k", ls="--", lw=1, label="1.3 × aware")
    ax.set_yscale("log")
    ax.set_xticks(x, [c["label"] for c in cases], rotation=30, ha="right")
    ax.set_ylabel("objective / mismatch-aware NMPC's")
    ax.set_title("Cumulative objective on the test sequence, no noise")
    ax.legend(ncol=5, fontsize=8)
    return save(fig, path)


def _heat_maps(results, path) -> str | None:
    """Ratio to aware over the gain grid, one panel per controller (3×3 grids only)."""
    import matplotlib.pyplot as plt

    from ..plots import save

    grid = {}
    for c in results["cases"]:
        g = c["gain"] or ([1.0, 1.0] if not c["params"] else None)
        if g is not None:
            grid[(round(g[0], 6), round(g[1], 6))] = c["name"]
    levels_L = sorted({k[0] for k in grid})
    levels_V = sorted({k[1] for k in grid})
    if len(grid) != len(levels_L) * len(levels_V) or len(grid) < 4:
        return None
    names = [n for n in ("mpc", "mpc_ekf_of", "sel", "sel_robust", "offset_free", "reg_robust")]
    fig, axes = plt.subplots(2, 3, figsize=(12, 7), constrained_layout=True)
    for ax, name in zip(axes.flat, names, strict=True):
        rows = results["controllers"][name]
        M = np.array(
            [[rows[grid[(gl, gv)]]["no_noise_to_aware"] for gl in levels_L] for gv in levels_V]
        )
        im = ax.imshow(np.log10(M), origin="lower", cmap="viridis", vmin=0, vmax=2)
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                ax.text(j, i, f"{M[i, j]:.2f}", ha="center", va="center", color="w", fontsize=9)
        ax.set_xticks(range(len(levels_L)), [f"{v:g}" for v in levels_L])
        ax.set_yticks(range(len(levels_V)), [f"{v:g}" for v in levels_V])
        ax.set_xlabel("gain on L_T")
        ax.set_ylabel("gain on V_B")
        ax.set_title(LABELS[name])
    fig.colorbar(im, ax=axes, label="log10(objective / aware NMPC's)", shrink=0.6)
    return save(fig, path)


def _compositions(traces, column, path) -> str | None:
    """x_1 and x_n under g = [1.1, 0.9] for κ_mpc, the aware NMPC, κ_sel and κ_of."""
    import matplotlib.pyplot as plt

    from ..plots import save

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
    n = column.n_stages
    for name, (t, z) in traces.items():
        for ax, i, lab in ((axes[0], 0, "x_1"), (axes[1], n - 1, f"x_{n}")):
            ax.plot(t, z[:, i], lw=1, label=LABELS[name])
            ax.set_ylabel(lab)
    axes[0].axhline(float(column.x_bottom_ref), color="k", ls="--", lw=0.8)
    axes[1].axhline(float(column.x_top_ref), color="k", ls="--", lw=0.8)
    axes[0].set_title("Compositions under the input-gain error g = [1.1, 0.9], no noise")
    axes[1].set_xlabel("t [min]")
    axes[0].legend(fontsize=8, ncol=4)
    return save(fig, path)


def _pareto(results, path) -> str:
    import matplotlib.pyplot as plt

    from ..plots import save

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for robust, marker in ((False, "o"), (True, "s")):
        rows = [r for r in results["sweep"] if r["robust"] == robust and r["n_measurements"]]
        n = [r["n_measurements"] for r in rows]
        word = "robust" if robust else "nominal"
        ax.plot(n, [r["nominal_to_mpc_nominal"] for r in rows], marker, label=f"{word}, nominal")
        ax.plot(
            n,
            [r[GAIN_CASE + "_to_mpc_nominal"] for r in rows],
            marker,
            mfc="none",
            label=f"{word}, g = [1.1, 0.9]",
        )
    ax.set_yscale("log")
    ax.set_xlabel("measurements kept")
    ax.set_ylabel("objective / κ_mpc's nominal")
    ax.set_title("κ_reg's λ1 sweep: measurements against objective (test sequence, no noise)")
    ax.legend(fontsize=8)
    return save(fig, path)


def draw_figures(run, evals, results) -> list[str]:
    """The study's figures under ``out/figures``; returns their paths."""
    fig_dir = run.path("figures")
    os.makedirs(fig_dir, exist_ok=True)
    figs = [_bars(results, os.path.join(fig_dir, "objective_by_case.png"))]
    heat = _heat_maps(results, os.path.join(fig_dir, "gain_grid.png"))
    figs += [heat] if heat else []
    traces = {}
    for name, key in (
        ("mpc", f"nmpc/mpc__{GAIN_CASE}"),
        ("mpc_aware", f"nmpc/mpc_aware__{GAIN_CASE}"),
        ("mpc_ekf_of", f"nmpc/mpc_ekf_of__{GAIN_CASE}"),
        ("sel", "sel"),
        ("offset_free", "offset_free"),
    ):
        if key in evals:
            tr = evals[key][1]
            z = tr.get("z", tr.get(f"z_{GAIN_CASE}"))
            if z is not None:
                traces[name] = (tr["t"], z)
    if traces:
        figs.append(
            _compositions(traces, run.column, os.path.join(fig_dir, f"x1_x25_{GAIN_CASE}.png"))
        )
    figs.append(_pareto(results, os.path.join(fig_dir, "sweep_pareto.png")))
    return [os.path.relpath(f, run.out) for f in figs if f]


def write_results(run, elapsed: float, updates: list | None = None) -> dict:
    """Collect the results, draw the figures, write results.md and results.json (last);
    ``updates``: the state's record of the study's updates."""
    from .evaluation import load_all

    evals = load_all(run)
    results = collect(run, evals, elapsed, [], updates)
    results["figures"] = draw_figures(run, evals, results)
    atomic_write(run.path("results.md"), results_markdown(results))
    atomic_write(run.path("results.json"), json.dumps(results, indent=2, default=float))
    return results
