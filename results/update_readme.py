"""Write README.md's results sections: from results/paper/results.json the headline table (our
cumulative objectives beside the paper's Table 5), κ_reg's selection, the findings' verdicts and
two figures; from results/mismatch/results.json (if there is one) the mismatch study's headline
table and goals. Run after a full study has been copied to results/:
``python results/update_readme.py``."""

import json
import pathlib
import sys
import textwrap

from distil_jax.report import objective_table

ROOT = pathlib.Path(__file__).resolve().parent.parent
START, END = "<!-- RESULTS START -->", "<!-- RESULTS END -->"
MISMATCH_START, MISMATCH_END = "<!-- MISMATCH START -->", "<!-- MISMATCH END -->"
README_LIMIT = 10_000  # characters: the README is a user's page

INTRO = """## Results

The full study, `distil-jax reproduce --out DIR`, is committed in `results/paper/` (policies,
sequences, region, figures). Cumulative objective on the test sequence (from t = 15 min); our
test sequence differs from the paper's, so compare the **ratios to κ_mpc** on the same sequence.
Every study, the findings and the figures:
[`results/paper/results.md`](results/paper/results.md)."""

FIGURES = """| | |
|---|---|
| ![temperature_mpc](results/paper/figures/temperature_mpc.png) | \
![temperature_sel](results/paper/figures/temperature_sel.png) |"""


def _names(names: list[str], last: str = " and ") -> str:
    """``T1, T3 and F`` (``last`` before the last name), with q_F for qF."""
    names = ["q_F" if n == "qF" else n for n in names]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])}{last}{names[-1]}"


def _selection_and_findings(r: dict) -> str:
    """κ_reg's selection against the paper's, and the verdicts of the paper's two findings."""
    sel = r["selected_measurements"]
    dev = r["deviations"]["reg_l1"]
    text = (
        f"κ_reg selected {_names(sel['reg'])} (the paper: {_names(sel['paper'], ', ')}), "
        f"trained with λ1 = {dev['used']:g}"
    )
    if dev["used"] != dev["spec"]:
        text += (
            f" instead of the paper's {dev['spec']:g}, with which nothing is selected "
            "([docs/training.md](docs/training.md#the-studys-preset))"
        )
    robust = r["findings"]["sel_most_robust_to_gain_error"]["holds"]
    noise = r["findings"]["all_nonoise_more_noise_sensitive"]
    if robust and noise["holds"]:
        text += (
            ". The paper's findings hold: κ_sel is the most robust to the gain error, and "
            "κ_all^no-noise's inputs are more sensitive to noise than κ_all's."
        )
    else:
        text += (
            ". The paper's findings, checked: κ_sel the most robust to the gain error — "
            f"**{'holds' if robust else 'does not hold'}**; κ_all^no-noise's inputs more "
            f"sensitive to noise than κ_all's — **{noise['verdict']}**."
        )
    return textwrap.fill(text, width=99, break_long_words=False, break_on_hyphens=False)


_CHECKS = {
    "baseline_best_without_noise": "beats every policy without noise",
    "baseline_best_under_noise": "beats every policy's mean under noise",
    "baseline_best_under_gain_error": "beats every policy under the gain error",
}
_ESTIMATED = {"mpc_ekf": "κ_mpc^EKF", "mpc_ekf_of": "κ_mpc^EKF-OF"}


def _baseline(r: dict) -> str:
    """Which of the paper's conclusions about κ_mpc change once the baseline sees only the
    measurements (the output-feedback NMPCs' findings, as a table); empty without them."""
    found = {
        k: r["findings"][f"baseline_{k}"] for k in _ESTIMATED if f"baseline_{k}" in r["findings"]
    }
    if not found:
        return ""
    yes = {True: "yes", False: "no"}
    head = "| the baseline … | κ_mpc (exact state) | " + " | ".join(_ESTIMATED[k] for k in found)
    rows = [head + " |", "|---|---|" + "---|" * len(found)]
    for name, what in _CHECKS.items():
        checks = [f["checks"][name] for f in found.values()]
        cells = [yes[c["estimator"]] + (" (**changes**)" if c["changes"] else "") for c in checks]
        rows.append(f"| {what} | {yes[checks[0]['full_state']]} | " + " | ".join(cells) + " |")
    intro = (
        "The paper's conclusions about its baseline, checked again once the baseline sees only "
        "noisy temperatures, as the policies do (an EKF, plain or offset-free; "
        "[docs/estimation.md](docs/estimation.md)):"
    )
    intro = textwrap.fill(intro, width=99, break_long_words=False, break_on_hyphens=False)
    return intro + "\n\n" + "\n".join(rows)


def section(r: dict) -> str:
    """The results section (between the markers) from a study's results.json."""
    table = objective_table(r["controllers"])
    baseline = _baseline(r)
    baseline = f"{baseline}\n\n" if baseline else ""
    return f"{INTRO}\n\n{table}\n\n{_selection_and_findings(r)}\n\n{baseline}{FIGURES}\n"


_MISMATCH_ROWS = ("mpc", "mpc_ekf_of", "sel", "sel_robust", "reg", "reg_robust", "offset_free")
_MISMATCH_LABELS = {
    "mpc": "κ_mpc",
    "mpc_ekf_of": "κ_mpc^EKF-OF",
    "sel": "κ_sel",
    "sel_robust": "κ_sel robust",
    "reg": "κ_reg",
    "reg_robust": "κ_reg robust",
    "offset_free": "κ_of",
}


def _cell(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def mismatch_section(r: dict) -> str:
    """The mismatch study's headline table and goals from its results.json."""
    gains = [c["name"] for c in r["cases"] if c["gain"] is not None]
    params = [c["name"] for c in r["cases"] if c["params"]]
    g = "gain_1.1_0.9"
    rows = [
        "| controller | nominal / κ_mpc | worst gain error / aware | [1.1, 0.9] / aware | "
        "[1.1, 0.9] noise / aware | worst parameter / aware |",
        "|---|---|---|---|---|---|",
    ]
    for name in _MISMATCH_ROWS:
        c = r["controllers"][name]
        worst = lambda cases, c=c: max(
            (c[k]["no_noise_to_aware"] for k in cases if k in c), default=None
        )
        cells = [
            c["nominal"]["no_noise_to_mpc_nominal"],
            worst(gains),
            c.get(g, {}).get("no_noise_to_aware"),
            c.get(g, {}).get("mean_noise_to_aware"),
            worst(params),
        ]
        rows.append(f"| {_MISMATCH_LABELS[name]} | " + " | ".join(map(_cell, cells)) + " |")
    reached = [x for x in r["goals"] if x["reached"]]
    intro = (
        "`distil-jax mismatch --out DIR` ([docs/mismatch_study.md](docs/mismatch_study.md)) "
        "trains κ_sel and κ_reg over sampled input-gain errors and the offset-free κ_of, and runs "
        "every controller on the test sequence under a 3 × 3 grid of gain errors over "
        "[0.9, 1.1]² and four parameter mismatches; committed in `results/mismatch/`. Ratios to "
        "the *mismatch-aware* NMPC (the NMPC given the true plant) of the same case, no noise "
        f"unless marked (noise: mean over {r['preset_settings']['n_noise']} realisations):"
    )
    intro = textwrap.fill(intro, width=99, break_long_words=False, break_on_hyphens=False)
    goals = (
        f"Goals reached: {len(reached)} of {len(r['goals'])}. Each goal, reached or missed, and "
        "every number: [`results/mismatch/results.md`](results/mismatch/results.md)."
    )
    goals = textwrap.fill(goals, width=99, break_long_words=False, break_on_hyphens=False)
    return "## Under plant–model mismatch\n\n" + f"{intro}\n\n" + "\n".join(rows) + f"\n\n{goals}\n"


def _replace(text: str, start: str, end: str, body: str, readme) -> str:
    if start not in text or end not in text:
        raise ValueError(f"{readme} has no {start} ... {end} markers")
    a, b = text.index(start) + len(start), text.index(end)
    return text[:a] + "\n" + body + text[b:]


def update(readme: pathlib.Path, results: pathlib.Path, mismatch: pathlib.Path | None = None):
    """Rewrite ``readme``'s results sections from ``results`` (a results.json) and, if given,
    ``mismatch`` (the mismatch study's); returns the text.

    Raises ``ValueError`` if the markers are missing or the README would exceed 10,000 characters.
    """
    text = readme.read_text()
    new = _replace(text, START, END, section(json.loads(results.read_text())), readme)
    if mismatch is not None:
        body = mismatch_section(json.loads(mismatch.read_text()))
        new = _replace(new, MISMATCH_START, MISMATCH_END, body, readme)
    if len(new) > README_LIMIT:
        raise ValueError(f"{readme} would be {len(new)} characters (> {README_LIMIT})")
    readme.write_text(new)
    return new


def main() -> None:
    readme = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "README.md"
    mismatch = ROOT / "results" / "mismatch" / "results.json"
    update(
        readme, ROOT / "results" / "paper" / "results.json", mismatch if mismatch.exists() else None
    )


if __name__ == "__main__":
    main()
