"""Write README.md's results section from results/paper/results.json: the headline table (our
cumulative objectives beside the paper's Table 5), κ_reg's selection, the findings' verdicts and
two figures. Run after a full study has been copied to results/paper/:
``python results/update_readme.py``."""

import json
import pathlib
import sys
import textwrap

from distil_jax.report import objective_table

ROOT = pathlib.Path(__file__).resolve().parent.parent
START, END = "<!-- RESULTS START -->", "<!-- RESULTS END -->"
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


def update(readme: pathlib.Path, results: pathlib.Path) -> str:
    """Rewrite ``readme``'s results section from ``results`` (a results.json); returns the text.

    Raises ``ValueError`` if the markers are missing or the README would exceed 10,000 characters.
    """
    text = readme.read_text()
    if START not in text or END not in text:
        raise ValueError(f"{readme} has no {START} ... {END} markers")
    a, b = text.index(START) + len(START), text.index(END)
    new = text[:a] + "\n" + section(json.loads(results.read_text())) + text[b:]
    if len(new) > README_LIMIT:
        raise ValueError(f"{readme} would be {len(new)} characters (> {README_LIMIT})")
    readme.write_text(new)
    return new


def main() -> None:
    readme = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "README.md"
    update(readme, ROOT / "results" / "paper" / "results.json")


if __name__ == "__main__":
    main()
