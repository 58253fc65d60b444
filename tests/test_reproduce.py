"""``distil-jax reproduce --quick`` end to end: every file, sane results, resume, no overwrite;
the refusals and the full preset's settings without a study."""

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

from distil_jax.reproduce import POLICY_NAMES, PRESETS


def on_the_quick_study(test):
    """A user of the session's quick study: slow, and on the one pytest-xdist worker (--dist
    loadgroup) that runs every user of it, so that it is computed once."""
    return pytest.mark.slow(pytest.mark.xdist_group("quick_study")(test))


ESTIMATED = ("mpc_ekf", "mpc_ekf_of")  # the output-feedback NMPCs
CONTROLLERS = ("mpc", *ESTIMATED, *POLICY_NAMES)
NN_STUDIES = ("no_noise", "one_noise", "mean_noise", "extreme_mean", "extreme_worst", "gain_error")


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "distil_jax.cli", *args],
        capture_output=True,
        text=True,
        timeout=1800,
    )


@on_the_quick_study
def test_every_output_exists(quick_study):
    out, summary = quick_study
    assert summary["preset"] == "quick"
    for rel in (
        "results.json",
        "results.md",
        "sequences/train.csv",
        "sequences/test.csv",
        "region/region.npz",
        "reproduce.json",
    ):
        assert (out / rel).is_file(), rel
    for name in POLICY_NAMES:
        assert (out / "policies" / f"{name}.eqx").is_file()
        assert (out / "policies" / f"{name}.json").is_file()
        assert not (out / "policies" / f"{name}.ckpt").exists()  # superseded by the policy
    results = json.loads((out / "results.json").read_text())
    assert results["figures"]
    for rel in results["figures"]:
        path = out / rel
        assert path.is_file() and path.stat().st_size > 5000, rel
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    expected = {
        "disturbances_test.png",
        "region_violin.png",
        "temperature_mpc.png",
        "gain_error.png",
        "training_loss.png",
        "reg_selection.png",
        *(f"estimate_{name}.png" for name in ESTIMATED),
    }
    for name in POLICY_NAMES:
        expected |= {
            f"temperature_{name}.png",
            f"noise_output_{name}.png",
            f"noise_temperature_{name}.png",
            f"extreme_output_{name}.png",
            f"extreme_temperature_{name}.png",
        }
    assert expected <= {os.path.basename(f) for f in results["figures"]}


@on_the_quick_study
def test_results_are_sane(quick_study):
    out, _ = quick_study
    results = json.loads((out / "results.json").read_text())
    assert results["quick"] is True and results["preset"] == "quick"
    ctrl = results["controllers"]
    assert set(ctrl) == set(CONTROLLERS)
    assert math.isfinite(ctrl["mpc"]["no_noise"]) and ctrl["mpc"]["no_noise"] > 0
    assert math.isfinite(ctrl["mpc"]["gain_error"])
    assert ctrl["mpc"]["ratio_to_mpc"]["no_noise"] == pytest.approx(1.0)
    for name in POLICY_NAMES:
        m = ctrl[name]
        for study in NN_STUDIES:
            assert math.isfinite(m[study]) and m[study] > 0, (name, study)
            assert m["ratio_to_mpc"][study] == pytest.approx(m[study] / ctrl["mpc"]["no_noise"])
        assert m["extreme_worst"] >= m["extreme_mean"]
        assert m["n_noise"] >= 100 and m["n_extreme"] >= 20
    for name in ESTIMATED:
        m = ctrl[name]
        for study in ("no_noise", "one_noise", "mean_noise", "gain_error"):
            assert math.isfinite(m[study]) and m[study] > 0, (name, study)
        assert m["n_noise"] == PRESETS["quick"].ekf_n_noise
    assert ctrl["all_nonoise"]["training"]["iterations"] > 0
    sel = results["selected_measurements"]
    assert sel["paper"] == ["T1", "T3", "T5", "T6", "T7", "T10", "T13", "F", "qF"]
    assert 1 <= len(sel["reg"]) <= 30
    assert set(results["findings"]) == {
        "sel_most_robust_to_gain_error",
        "all_nonoise_more_noise_sensitive",
        *(f"baseline_{name}" for name in ESTIMATED),
    }
    md = (out / "results.md").read_text()
    assert "QUICK PRESET" in md and "κ_mpc" in md and "0.0076" in md  # beside the paper's values


@on_the_quick_study
def test_saved_policies_simulate(quick_study, tmp_path):
    out, _ = quick_study
    csv = tmp_path / "sel.csv"
    proc = _cli(
        "simulate",
        "--controller",
        str(out / "policies" / "sel"),
        "--disturbances",
        str(out / "sequences" / "test.csv"),
        "--t-end",
        "20",
        "--noise",
        "sample",
        "--seed",
        "3",
        "--out",
        str(csv),
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert math.isfinite(res["cumulative_objective"]) and math.isfinite(res["total_objective"])
    assert csv.read_text().splitlines()[0].startswith("t,x1,")


@on_the_quick_study
def test_rerun_refuses_then_resumes_and_force_keeps_old(quick_study, tmp_path, capsys):
    from distil_jax.cli import main
    from distil_jax.reproduce import PRESETS, _prepare_dir, reproduce

    src, _ = quick_study
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    # A finished study is never overwritten without --force.
    rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "already holds a finished study" in err and "Traceback" not in err
    # Other settings into an unfinished run: refused.
    os.unlink(out / "results.json")
    rc = main(["reproduce", "--out", str(out), "--no-progress"])
    assert rc == 2 and "other settings" in capsys.readouterr().err
    # Interrupted run (sel's save unfinished, its evaluation truncated, the results missing):
    # resumes in this one process, reusing the rest; sel, trained again here, is the policy the
    # study's worker process trained, bit for bit.
    os.unlink(out / "policies" / "sel.json")
    sel_npz = out / "evaluations" / "sel.npz"
    sel_npz.write_bytes(sel_npz.read_bytes()[:1000])
    kept = [p for p in os.listdir(out / "policies") if not p.startswith("sel.")]
    stamps = {p: os.stat(out / "policies" / p).st_mtime_ns for p in kept}
    mpc_stamp = os.stat(out / "evaluations" / "mpc.npz").st_mtime_ns
    new = reproduce(out, quick=True, progress=False, workers=1)
    log = capsys.readouterr().out
    assert "resuming" in log and "evaluations/sel.npz does not load (BadZipFile)" in log
    assert stamps == {p: os.stat(out / "policies" / p).st_mtime_ns for p in stamps}
    assert os.stat(out / "evaluations" / "mpc.npz").st_mtime_ns == mpc_stamp
    assert (out / "policies" / "sel.eqx").read_bytes() == (
        src / "policies" / "sel.eqx"
    ).read_bytes()
    old = json.loads((src / "results.json").read_text())
    for name in CONTROLLERS:
        for study in ("no_noise", "gain_error", *NN_STUDIES[1:] * (name in POLICY_NAMES)):
            assert new["controllers"][name][study] == old["controllers"][name][study], study
    # --force: the earlier contents are moved aside, never deleted.
    marker = (out / "results.json").read_text()
    shutil.rmtree(out / "previous")
    os.makedirs(out / "previous")
    _prepare_dir(str(out), PRESETS["quick"], 0, force=True)
    backups = os.listdir(out / "previous")
    assert len(backups) == 1
    assert (out / "previous" / backups[0] / "results.json").read_text() == marker
    assert (out / "previous" / backups[0] / "policies" / "sel.eqx").is_file()
    assert not (out / "results.json").exists()


def test_bad_out_is_refused(tmp_path, capsys):
    from distil_jax.cli import main

    (tmp_path / "notes.txt").write_text("mine")
    rc = main(["reproduce", "--quick", "--out", str(tmp_path), "--no-progress"])
    assert rc == 2 and "not made by `distil-jax reproduce`" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"
    f = tmp_path / "file"
    f.write_text("x")
    rc = main(["reproduce", "--quick", "--out", str(f), "--no-progress"])
    assert rc == 2 and "not a directory" in capsys.readouterr().err


def test_the_full_study_trains_reg_with_a_short_penalty_and_a_faster_retrain():
    from distil_jax.reproduce import PRESETS, training_config

    full = PRESETS["full"]
    reg = training_config("reg", full)
    assert reg.l1 == full.reg_l1 and reg.schedule == full.reg_schedule
    assert reg.phase_schedule(1) == full.reg_retrain_schedule
    assert reg.learning_rate == full.reg_learning_rate != full.learning_rate
    # The retrain at its own step size, decaying to the study's final one.
    retrain = reg.phase(1)
    assert full.reg_retrain_learning_rate not in (None, full.reg_learning_rate)
    assert retrain.learning_rate == full.reg_retrain_learning_rate
    assert retrain.final_learning_rate == full.final_learning_rate
    for name in ("all", "all_nonoise", "sel"):
        cfg = training_config(name, full)
        assert cfg.schedule == full.schedule and cfg.l1 == 0
        assert cfg.learning_rate == full.learning_rate
        assert cfg.final_learning_rate == full.final_learning_rate
    quick = training_config("reg", PRESETS["quick"])
    assert quick.phase_schedule(0) == quick.phase_schedule(1) == PRESETS["quick"].schedule


def test_update_readme_writes_the_headline_results_only(tmp_path):
    import importlib.util

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = importlib.util.spec_from_file_location(
        "update_readme", os.path.join(root, "results", "update_readme.py")
    )
    update_readme = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(update_readme)
    readme = tmp_path / "README.md"
    shutil.copy(os.path.join(root, "README.md"), readme)
    results = os.path.join(root, "results", "paper", "results.json")
    text = update_readme.update(readme, pathlib.Path(results))
    assert len(text) <= 10_000 and readme.read_text() == text
    assert update_readme.update(readme, pathlib.Path(results)) == text  # idempotent
    r = json.loads(pathlib.Path(results).read_text())
    section = text[text.index(update_readme.START) : text.index(update_readme.END)]
    assert "| κ_sel | " in section and "results/paper/results.md" in section
    assert r["run"]["machine"] not in section and "wall time" not in section
    mismatch = pathlib.Path(root, "results", "mismatch", "results.json")
    text = update_readme.update(readme, pathlib.Path(results), mismatch)
    part = text[text.index(update_readme.MISMATCH_START) : text.index(update_readme.MISMATCH_END)]
    m = json.loads(mismatch.read_text())
    of = m["controllers"]["offset_free"]["nominal"]["no_noise_to_mpc_nominal"]
    assert f"| κ_of | {of:.2f} |" in part and "results/mismatch/results.md" in part
    assert len(text) <= 10_000 and "wall time" not in part
    readme.write_text("no markers")
    with pytest.raises(ValueError, match="markers"):
        update_readme.update(readme, pathlib.Path(results))
