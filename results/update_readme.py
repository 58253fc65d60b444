"""Write the README's results section from results/paper/results.json (run after a full study
has been copied to results/paper/): ``python results/update_readme.py``."""

import json
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
START, END = "<!-- RESULTS START -->", "<!-- RESULTS END -->"


def section(r: dict, md: str) -> str:
    table = md[md.index("| controller | no noise | one noise") : md.index("### Ratios")].strip()
    goals = md[md.index("| policy | ours | goal") : md.index("## κ_reg's selected")].strip()
    c = r["controllers"]
    ge = {k: c[k]["gain_error"] / c["mpc"]["gain_error"] for k in ("all", "sel", "reg")}
    f = r["findings"]
    noise = f["all_nonoise_more_noise_sensitive"]
    robust = f["sel_most_robust_to_gain_error"]
    sel = r["selected_measurements"]
    schedule = " then ".join(
        f"{it} iterations at minibatch {b}" for it, b in r["preset_settings"]["schedule"]
    )
    note = f"Note: {r['run_note']}." if r.get("run_note") else ""
    reg_sched = r["preset_settings"].get("reg_schedule") or r["preset_settings"]["schedule"]
    reg_schedule = " then ".join(f"{it} at minibatch {b}" for it, b in reg_sched)
    pairs = [
        ("disturbances_test", "region_violin"),
        ("temperature_mpc", "temperature_all"),
        ("temperature_sel", "temperature_reg"),
        ("noise_output_all", "gain_error"),
    ]
    figures = "| | |\n|---|---|\n" + "\n".join(
        f"| ![{a}](results/paper/figures/{a}.png) | ![{b}](results/paper/figures/{b}.png) |"
        for a, b in pairs
    )
    return f"""## Results of the full study (committed in `results/paper/`)

`distil-jax reproduce --out DIR` (copied here without its `evaluations/` cache) on this
project's machine ({r["run"]["machine"]}), wall time
{r["run"]["wall_seconds"] / 60:.1f} min, distil_jax {r["run"]["version"]}, jax {r["run"]["jax"]}.
Our test sequence (seed 2, 100 changes, {r["sequences"]["test_t_end"]:.0f} min) differs from
the paper's, so compare the **ratios to κ_mpc** on the same sequence. {note} The full table, every
study and the findings: [`results/paper/results.md`](results/paper/results.md).

{table}

{goals}

* **κ_reg** selected {len(sel["reg"])} measurements ({", ".join(sel["reg"])}; the paper:
  {", ".join(sel["paper"])}) with λ1 = {r["deviations"]["reg_l1"]["used"]:g}: SPEC's 0.01 drives
  every |H| to RMSProp's noise floor, so nothing is selected (measured; see
  `distil_jax/reproduce.py`).
* **Gain error [1.1 L_T, 0.9 V_B]**: objective relative to κ_mpc's under the same error
  ×{ge["all"]:.1f} (κ_all), ×{ge["sel"]:.1f} (κ_sel), ×{ge["reg"]:.1f} (κ_reg); κ_sel more robust
  than κ_all and κ_reg: **{"holds" if robust["holds"] else "does not hold"}**.
* **Noise sensitivity**: κ_all^no-noise's outputs vs κ_all's (time-mean band over 100
  realisations, fraction of the input span, ratio {noise["ratio"]:.2f}): **{noise["verdict"]}**.
* **Training runs tried** (ratios on the same test sequence): the paper's 2000 + 750 iterations
  at minibatch 1 → 2 gave 1.48 (κ_all^no-noise); at 4 → 8, 1.13–1.20 (κ_all), 1.38–1.59 (κ_sel),
  3.06 (κ_reg) with the losses still falling; 5000 + 1000 at 4 → 8 gave 1.08 (κ_all) and 1.27
  (κ_sel), and κ_reg retrained for 5000 + 1000 on the same selection 1.29, where its retrain of
  2000 + 750 had given 3.06; this run: {schedule} (κ_reg: the penalised phase {reg_schedule},
  see above, then the retrain on the selected measurements as the others).

{figures}

The committed policies run directly, e.g. `distil-jax simulate --controller
results/paper/policies/sel --disturbances results/paper/sequences/test.csv --noise sample
--out sel.csv`.
"""


def main() -> None:
    paper = ROOT / "results" / "paper"
    r = json.loads((paper / "results.json").read_text())
    state = json.loads((paper / "reproduce.json").read_text())
    r["run_note"] = state.get("note", "")
    md = (paper / "results.md").read_text()
    readme = ROOT / "README.md"
    text = readme.read_text()
    a, b = text.index(START) + len(START), text.index(END)
    readme.write_text(text[:a] + "\n" + section(r, md) + text[b:])


if __name__ == "__main__":
    main()
