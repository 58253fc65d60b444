"""`distil-jax showcase`: the committed study's policies re-run now, labelled and checked."""

import dataclasses
import json
import pathlib

import pytest

import distil_jax as dj
from distil_jax.cli import main
from distil_jax.commands import showcase
from distil_jax.commands.showcase import MATCH_RTOL, default_results_dir

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results" / "paper"
POLICIES = ("all_nonoise", "all", "sel", "reg")
# The NMPC over 15 min 30 s (32 solves) keeps the run short; the whole test sequence is still
# re-run for the policies (the objectives results.json holds).
QUICK = ["--nmpc-minutes", "15.5", "--train-iterations", "1", "--no-progress"]


def _showcase(capsys, *args):
    code = main(["showcase", *args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def committed():
    return json.loads((RESULTS / "results.json").read_text())


def test_default_results_dir_is_the_repositorys():
    assert default_results_dir() == RESULTS


def test_showcase_reruns_the_committed_policies_and_labels_every_line(
    capsys, committed, monkeypatch
):
    # The quick training is dj.train's (tests/test_training.py); here it returns the committed
    # κ_sel, so that only its row's wiring and label are tested, without compiling a training.
    def quick_train(column, results_dir, iterations, seed, progress):
        assert (iterations, seed, progress) == (1, 0, False)
        return dj.load_policy(results_dir / "policies" / "sel", column)[0], iterations, 0.0

    monkeypatch.setattr(showcase, "_quick_train", quick_train)
    code, out, err = _showcase(capsys, *QUICK)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    ctrl = committed["controllers"]
    for name in POLICIES:
        whole = summary["whole"][name]
        assert whole["results_json"] == ctrl[name]["no_noise"]
        assert whole["objective"] == pytest.approx(ctrl[name]["no_noise"], rel=MATCH_RTOL)
        assert whole["ratio_to_mpc"] == pytest.approx(
            ctrl[name]["ratio_to_mpc"]["no_noise"], rel=MATCH_RTOL
        )
    assert summary["whole"]["mpc"]["objective"] == ctrl["mpc"]["no_noise"]  # not re-run
    assert summary["matches_results_json"] is True
    rows = out.splitlines()
    tables = [i for i, r in enumerate(rows) if "ratios to" in r]
    assert len(tables) == 2 and "committed objective" in rows[tables[0]]
    assert "First 15.5 min" in rows[tables[1]] and "every controller run now" in rows[tables[1]]
    whole, stretch = rows[tables[0] + 2 : tables[1] - 1], rows[tables[1] + 2 : tables[1] + 8]
    for table in (whole, stretch):
        assert [r.split()[0] for r in table] == [
            "κ_mpc", "κ_all^no-noise", "κ_all", "κ_sel", "κ_reg", "κ_sel",
        ]  # fmt: skip
        assert all("committed full-study policy, re-evaluated now" in r for r in table[1:5])
        assert "this run's quick-trained policy (1 iterations" in table[5]
    assert "the NMPC's committed objective (results.json), not re-run" in whole[0]
    assert "NMPC run now" in stretch[0]
    assert all("matches results.json" in r for r in whole[1:5])
    assert "4 objectives re-run now checked against results.json (a match: relative " in out
    assert out.splitlines()[-2].endswith("all match.")
    assert summary["stretch"]["mpc"]["ratio_to_mpc"] == 1.0
    assert summary["whole"]["sel_quick"]["objective"] == summary["whole"]["sel"]["objective"]


def test_showcase_reports_a_mismatch_and_a_missing_study(capsys, committed, tmp_path):
    study = tmp_path / "study"
    study.mkdir()
    for sub in ("policies", "sequences", "region"):
        (study / sub).symlink_to(RESULTS / sub)
    changed = json.loads(json.dumps(committed))
    changed["controllers"]["sel"]["no_noise"] *= 1.001
    (study / "results.json").write_text(json.dumps(changed))
    code, out, _ = _showcase(
        capsys, "--results", str(study), "--nmpc-minutes", "15.5", "--train-iterations", "0"
    )
    assert code == 1
    sel = next(r for r in out.splitlines() if r.lstrip().startswith("κ_sel "))
    assert f"DIFFERS from results.json's {changed['controllers']['sel']['no_noise']:.6f}" in sel
    assert out.splitlines()[-2].endswith("SOME DIFFER.")
    assert json.loads(out.splitlines()[-1])["matches_results_json"] is False

    code, out, err = _showcase(capsys, "--results", str(tmp_path / "none"))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "no finished study in" in err and "--results DIR" in err
    code, _, err = _showcase(capsys, "--nmpc-minutes", "10")
    assert code == 2 and "--nmpc-minutes must be a number of minutes above 15" in err


def test_the_quick_training_is_the_full_studys_kappa_sel_shortened():
    from distil_jax.commands.showcase import QUICK_ITERATIONS, quick_config, quick_schedule
    from distil_jax.reproduce import PRESETS, training_config

    full = training_config("sel", PRESETS["full"])
    assert full.schedule == ((3000, 4), (1000, 8))  # the proportions quick_schedule keeps
    assert quick_schedule(full.schedule, QUICK_ITERATIONS) == ((600, 4), (200, 8))
    assert quick_schedule(full.schedule, 5) == ((3, 4), (2, 8))
    assert quick_schedule(full.schedule, 1) == ((1, 8),)  # the first stage rounds to none
    assert quick_schedule(((2, 1), (2, 2), (4, 3)), 4) == ((1, 1), (1, 2), (2, 3))
    quick = quick_config(QUICK_ITERATIONS)
    assert quick.iterations == QUICK_ITERATIONS
    # Everything else is the full study's but the polish: the step size 1e-2 decaying to 1e-4,
    # κ_sel's inputs, width and noise.
    assert (quick.learning_rate, quick.final_learning_rate) == (1e-2, 1e-4)
    assert full.polish_iterations > 0 and quick.polish_iterations == 0
    unpolished = dataclasses.replace(full, polish_iterations=0, polish_horizon=None)
    assert quick == dataclasses.replace(unpolished, schedule=quick.schedule)
