"""The mismatch study (`distil-jax mismatch`): its quick preset's plan, a shorter quick study
end to end, resuming, refusals, and the mismatch-aware NMPC's model."""

import dataclasses
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax._workers import _check_jobs
from distil_jax.cli import main
from distil_jax.errors import UserInputError
from distil_jax.mismatch_study import (
    MISMATCH_PRESETS,
    MismatchRun,
    _jobs,
    _prepare,
    mismatch_study,
    study_cases,
    training_config,
)
from distil_jax.mismatch_study.plan import _TRACED, _TRAININGS, _nmpc_runs, _sweep_names

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE = os.path.join(ROOT, "results", "paper")


def _one_line_error(rc, err, match):
    assert rc == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert match in lines[0], lines[0]


def test_the_aware_model_folds_the_gain_and_the_parameters_in():
    col = dj.Column()
    z, u, d = col.initial_state(), col.u_nominal, col.d_nominal
    g = jnp.asarray([1.1, 0.9])
    model = dj.Mismatch(gain=(1.1, 0.9), params={"alpha": 1.6}).model(col)
    assert isinstance(model, dj.InputGainPlant) and model.state_bounds["z_max"][0] == 1.0
    true = dj.Mismatch(params={"alpha": 1.6}).apply(col)
    np.testing.assert_allclose(model.rhs(z, u, d), true.rhs(z, g * u, d), rtol=1e-14)
    assert not np.allclose(model.rhs(z, u, d), col.rhs(z, u, d))
    np.testing.assert_allclose(model.stage_cost(z, u), true.stage_cost(z, g * u), rtol=1e-14)
    assert dj.Mismatch(params={"alpha": 1.6}).model(col).alpha == pytest.approx(1.6)
    # The aware NMPC is built on that model, with the column's state bounds either way.
    from distil_jax.nmpc import NMPC

    for mismatch in (dj.Mismatch(gain=(1.1, 0.9)), dj.Mismatch(params={"alpha": 1.6})):
        aware = NMPC.mismatch_aware(col, mismatch, horizon=1.0)
        assert aware.plant == mismatch.model(col) and aware.n_intervals == 2
        np.testing.assert_array_equal(aware.z_max, NMPC(col, horizon=1.0).z_max)
    with pytest.raises(ValueError, match="gain"):
        dj.InputGainPlant(col, (1.1, -0.9))


def test_cases_of_the_full_preset():
    cases = study_cases(MISMATCH_PRESETS["full"])
    assert cases[0].is_nominal and len(cases) == 13
    gains = {c.gain for c in cases if c.gain is not None}
    assert len(gains) == 8 and (1.1, 0.9) in gains  # the 3 × 3 grid without its centre
    col = dj.Column()
    for c in cases:
        c.mismatch(col).check(col)  # every case is a valid mismatch of the column


def test_the_quick_presets_plan_is_well_formed(tmp_path):
    # What `distil-jax mismatch --quick` would run, without running it: every job once, each
    # after jobs that exist, every case a valid mismatch, every training's settings valid.
    col, quick = dj.Column(), MISMATCH_PRESETS["quick"]
    run = MismatchRun(str(tmp_path / "m"), SOURCE, col, quick, 0, False)
    jobs = _jobs(run)
    _check_jobs(jobs)  # unique names, no unknown needs
    cases = study_cases(quick)
    names = {c.name for c in cases}
    assert cases[0].is_nominal and len(names) == len(cases) == 3  # + g = [1.1, 0.9], α × 1.05
    assert set(_TRACED) <= names and set(quick.ekf_noise_cases) <= names
    for c in cases:
        c.mismatch(col).check(col)
    nmpc = [j for j in jobs if j.name.startswith("evaluate nmpc/")]
    assert len(nmpc) == len(_nmpc_runs(run)) and {c for _, c, _ in _nmpc_runs(run)} == names
    trainings = [*_TRAININGS, *_sweep_names(quick)]
    trained = {j.name for j in jobs if j.name.startswith("train ")}
    assert trained == {f"train {n}" for n in trainings}
    for name in trainings:
        config = training_config(name, run)
        assert config.schedule and config.horizon > 0, name
    assert not os.path.exists(run.out)  # planning writes nothing


def test_sel_robust_trains_over_its_own_gain_box(tmp_path):
    # κ_sel robust's box (chosen on the validation sequence) is narrower than the one κ_reg
    # robust, κ_of and the robust sweep train over; without it, every one takes gain_range.
    col = dj.Column()

    def box(preset, name):
        run = MismatchRun(str(tmp_path / "m"), SOURCE, col, preset, 0, False)
        m = training_config(name, run).mismatch
        return (*m.gain_low, *m.gain_high)

    full = MISMATCH_PRESETS["full"]
    assert box(full, "sel_robust") == (0.925, 0.925, 1.075, 1.075)
    for name in ("reg_robust", "offset_free", "offset_free_warmup", "sweep/l1_0.001_robust"):
        assert box(full, name) == (0.9, 0.9, 1.1, 1.1), name
    # The paper study's polish is not carried into the trainings over mismatch or the sweep:
    # the study's own preset says which end with one (κ_sel robust alone, chosen on the
    # validation sequence).
    run = MismatchRun(str(tmp_path / "m"), SOURCE, col, full, 0, False)
    for name in ("reg_robust", "offset_free", "offset_free_warmup", "sweep/l1_0.001"):
        assert training_config(name, run).polish_iterations == 0, name
    cfg = training_config("sel_robust", run)
    assert (cfg.polish_iterations, cfg.polish_batch, cfg.polish_horizon) == (150, 256, 40.0)
    same = dataclasses.replace(full, sel_robust_gain_range=None)
    assert box(same, "sel_robust") == (0.9, 0.9, 1.1, 1.1)


def test_the_preset_polishes_the_policies_it_names_and_never_the_sweep(tmp_path):
    col = dj.Column()
    full = MISMATCH_PRESETS["full"]
    preset = dataclasses.replace(
        full, polish=(("sel_robust", 7), ("offset_free", 3)), polish_horizon=30.0, polish_batch=9
    )
    run = MismatchRun(str(tmp_path / "m"), SOURCE, col, preset, 0, False)
    for name, its in (("sel_robust", 7), ("offset_free", 3)):
        cfg = training_config(name, run)
        assert (cfg.polish_iterations, cfg.polish_batch, cfg.polish_horizon) == (its, 9, 30.0)
        # the sample is drawn over the policy's own mismatch distribution
        assert cfg.mismatch == training_config(name, dataclasses.replace(run, preset=full)).mismatch
    for name in ("reg_robust", "offset_free_warmup", "sweep/l1_0.001", "sweep/l1_0.001_robust"):
        assert training_config(name, run).polish_iterations == 0, name
    # Only the study's trained policies can be named; a preset without a polish keeps the
    # state file of a directory made before the polish existed.
    with pytest.raises(ValueError, match="sweep/l1_0.001"):
        dataclasses.replace(full, polish=(("sweep/l1_0.001", 5),))
    assert "polish" not in MISMATCH_PRESETS["quick"].to_json()
    assert preset.to_json()["polish"] == [["sel_robust", 7], ["offset_free", 3]]


def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "m"
    rc = main(["mismatch", "--quick", "--out", str(out), "--seed", "-1"])
    _one_line_error(rc, capsys.readouterr().err, "--seed")
    rc = main(["mismatch", "--quick", "--out", str(out), "--workers", "0"])
    _one_line_error(rc, capsys.readouterr().err, "--workers must be a positive integer")
    rc = main(["mismatch", "--quick", "--out", str(out), "--source", str(tmp_path / "none")])
    _one_line_error(rc, capsys.readouterr().err, "is not a finished reproduce study")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "mine.txt").write_text("keep")
    rc = main(["mismatch", "--quick", "--out", str(tmp_path / "other"), "--source", SOURCE])
    _one_line_error(rc, capsys.readouterr().err, "not made by the mismatch study")
    assert not out.exists() and (tmp_path / "other" / "mine.txt").read_text() == "keep"


def test_an_update_keeps_the_study_where_its_evaluations_still_hold(tmp_path, capsys):
    # An update moves a finished study's report aside and takes the new training settings;
    # it refuses, before any work, what would keep evaluations of other cases or noise.
    out = tmp_path / "m"
    quick = MISMATCH_PRESETS["quick"]
    _prepare(str(out), quick, 0, SOURCE, force=False)
    (out / "results.json").write_text("{}")
    (out / "results.md").write_text("the earlier report")
    before = (out / "mismatch.json").read_text()
    for preset, seed, what in (
        (dataclasses.replace(quick, n_noise=3), 0, "n_noise"),
        (dataclasses.replace(quick, gains=((1.0, 1.0),)), 0, "gains"),
        (quick, 1, "seed"),
    ):
        with pytest.raises(UserInputError, match=f"recorded {what}, and those differ"):
            _prepare(str(out), preset, seed, SOURCE, force=False, update=True)
        assert (out / "mismatch.json").read_text() == before
        assert (out / "results.json").is_file() and not (out / "previous").exists()
    rc = main(["mismatch", "--quick", "--out", str(out), "--source", SOURCE, "--force", "--update"])
    _one_line_error(rc, capsys.readouterr().err, "--force and --update exclude each other")

    boxed = dataclasses.replace(quick, reg_robust_gain_range=(0.95, 1.05))
    state = _prepare(str(out), boxed, 0, SOURCE, force=False, update=True)
    assert state["preset"] == boxed.to_json() and "reg_robust_gain_range" in state["preset"]
    assert state["updates"][-1]["preset_changed"] == ["reg_robust_gain_range"]
    assert json.loads((out / "mismatch.json").read_text()) == state
    (moved,) = (out / "previous").iterdir()
    assert (moved / "results.md").read_text() == "the earlier report"
    assert not (out / "results.json").exists() and not (out / "results.md").exists()
    run = MismatchRun(str(out), SOURCE, dj.Column(), boxed, 0, False)
    m = training_config("reg_robust", run).mismatch
    assert (*m.gain_low, *m.gain_high) == (0.95, 0.95, 1.05, 1.05)


@pytest.mark.slow
def test_quick_study_end_to_end_resumes_and_keeps_results(tmp_path, capsys, monkeypatch):
    # The quick preset on a test sequence of one disturbance change (16.6 instead of 29.2 min):
    # the same jobs (its plan is checked above), each NMPC run ~40 % shorter.
    short = dataclasses.replace(MISMATCH_PRESETS["quick"], n_changes=1)
    monkeypatch.setitem(MISMATCH_PRESETS, "quick", short)
    out = tmp_path / "mismatch"
    res = mismatch_study(out, quick=True, source=SOURCE, progress=False, workers=1)
    for rel in ("results.json", "results.md", "mismatch.json", "sequences/test.csv"):
        assert (out / rel).is_file(), rel
    for f in res["figures"]:
        assert (out / f).stat().st_size > 10_000, f
    assert {"figures/objective_by_case.png", "figures/sweep_pareto.png"} <= set(res["figures"])
    assert "figures/x1_x25_gain_1.1_0.9.png" in res["figures"]
    col = dj.Column()
    for name, low in (("offset_free", 0.9), ("sel_robust", 0.925), ("reg_robust", 0.9)):
        policy, meta = dj.load_policy(out / "policies" / name, col)
        assert meta["training_config"]["mismatch"]["gain_low"] == [low, low]
    assert isinstance(dj.load_policy(out / "policies" / "offset_free", col)[0], dj.OffsetFreePolicy)

    ctrl = res["controllers"]
    mpc, aware = ctrl["mpc"], ctrl["mpc_aware"]
    assert aware["nominal"]["no_noise"] == mpc["nominal"]["no_noise"] == res["mpc_nominal"]
    # The mismatch changes the plant, not κ_mpc's model: its objective grows under the gain
    # error, and the aware NMPC, whose model is the true plant, does better there.
    g = "gain_1.1_0.9"
    assert mpc[g]["no_noise"] > mpc["nominal"]["no_noise"]
    assert aware[g]["no_noise"] < mpc[g]["no_noise"]
    for name, rows in ctrl.items():
        for case, m in rows.items():
            ratio = m["no_noise"] / aware[case]["no_noise"]
            assert m["no_noise_to_aware"] == pytest.approx(ratio), (name, case)
    assert set(ctrl["offset_free"]) == {c.name for c in study_cases(MISMATCH_PRESETS["quick"])}
    assert ctrl["offset_free"][g]["n_noise"] == 2
    assert ctrl["mpc_ekf_of"][g]["n_noise"] == 1
    for goal in res["goals"]:
        assert goal["reached"] == (goal["value"] <= goal["limit"]), goal
    assert len(res["sweep"]) == 2 * len(short.sweep_l1)
    assert all("measurements" in r for r in res["sweep"])
    md = (out / "results.md").read_text()
    assert "quick preset" in md and "## Goals" in md and "mismatch-aware NMPC" in md

    # A saved policy runs with `distil-jax simulate --controller`.
    rc = main(
        [
            "simulate",
            "--controller",
            str(out / "policies" / "offset_free"),
            "--disturbances",
            str(out / "sequences" / "test.csv"),
            "--out",
            str(tmp_path / "of.csv"),
            "--t-end",
            "2",
            "--gain-error",
            "1.1,0.9",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    capsys.readouterr()

    # A finished directory is refused without --force, before any work.
    rc = main(["mismatch", "--quick", "--out", str(out), "--source", SOURCE])
    _one_line_error(rc, capsys.readouterr().err, "already holds a finished mismatch study")

    # --update after a training setting changed (here κ_reg robust's box): that policy is
    # retrained and re-evaluated, everything else is kept; the earlier report is kept too.
    boxed = dataclasses.replace(short, reg_robust_gain_range=(0.95, 1.05))
    monkeypatch.setitem(MISMATCH_PRESETS, "quick", boxed)
    untouched = (
        "policies/sel_robust.eqx",
        "policies/offset_free.eqx",
        "evaluations/sel_robust.npz",
        f"evaluations/nmpc/mpc__{g}.npz",
    )
    kept = {p: os.stat(out / p).st_mtime_ns for p in untouched}
    args = ["mismatch", "--quick", "--out", str(out), "--source", SOURCE, "--update"]
    assert main([*args, "--workers", "1", "--no-progress"]) == 0, capsys.readouterr().err
    capsys.readouterr()
    for p, mtime in kept.items():
        assert os.stat(out / p).st_mtime_ns == mtime, p
    meta = dj.load_policy(out / "policies" / "reg_robust", col)[1]
    assert meta["training_config"]["mismatch"]["gain_low"] == [0.95, 0.95]
    updated = json.loads((out / "results.json").read_text())
    assert updated["controllers"]["sel_robust"] == json.loads(json.dumps(ctrl["sel_robust"]))
    assert updated["controllers"]["reg_robust"] != json.loads(json.dumps(ctrl["reg_robust"]))
    assert [u["preset_changed"] for u in updated["run"]["updates"]] == [["reg_robust_gain_range"]]
    assert "its last update" in (out / "results.md").read_text()
    earlier = list((out / "previous").glob("*/results.json"))
    assert len(earlier) == 1 and json.loads(earlier[0].read_text())["controllers"]["reg_robust"]
    assert list((out / "previous").glob("*/policies/reg_robust.eqx"))  # set aside, not lost

    # Interrupted after some outputs: what exists and verifies is loaded, the rest redone.
    os.unlink(out / "results.json")
    os.unlink(out / "evaluations" / "sel.npz")
    (out / "evaluations" / "nmpc" / f"mpc__{g}.npz").write_bytes(b"truncated")
    kept = {
        p: os.stat(out / p).st_mtime_ns
        for p in ("policies/offset_free.eqx", "evaluations/offset_free.npz")
    }
    again = mismatch_study(out, quick=True, source=SOURCE, progress=False, workers=1)
    for p, mtime in kept.items():
        assert os.stat(out / p).st_mtime_ns == mtime, p  # loaded, not redone
    assert again["controllers"]["sel"] == ctrl["sel"]
    assert again["controllers"]["mpc"][g]["no_noise"] == mpc[g]["no_noise"]
    damaged = list((out / "previous").glob("damaged-*/evaluations/nmpc/*.npz"))
    assert len(damaged) == 1  # set aside, not deleted

    # The source study changed (here its κ_sel): what was made from it is redone, the rest is
    # kept: the NMPC runs and what took only its region.
    import shutil

    from distil_jax.mismatch_study import _check_checkpoints
    from distil_jax.mismatch_study.training import source_digests

    source2 = tmp_path / "source2"
    for part in ("policies", "region"):
        shutil.copytree(os.path.join(SOURCE, part), source2 / part)
    for ext in (".eqx", ".json"):
        shutil.copy(out / "policies" / f"sel_robust{ext}", source2 / "policies" / f"sel{ext}")
    run2 = MismatchRun(str(out), str(source2), col, MISMATCH_PRESETS["quick"], 0, False)
    redo = {j.name for j in _jobs(run2)}
    assert {"train offset_free_warmup", "train offset_free", "evaluate sel"} <= redo
    assert {"evaluate offset_free", "evaluate sel_robust"} & redo == {"evaluate offset_free"}
    assert not any(n.startswith("evaluate nmpc/") or n == "evaluate all" for n in redo)
    assert "train sel_robust" not in redo and (out / "policies" / "sel_robust.eqx").is_file()
    assert not (out / "policies" / "offset_free.eqx").exists()  # set aside under previous/
    (out / "policies" / "reg_robust.ckpt").write_bytes(b"a checkpoint")
    state = json.loads((out / "mismatch.json").read_text())
    capsys.readouterr()
    _check_checkpoints(run2, state)  # a checkpoint does not say its source: set aside
    assert not (out / "policies" / "reg_robust.ckpt").exists()
    said = capsys.readouterr().out
    assert said.startswith("[mismatch ") and "policies/reg_robust.ckpt" in said, said
    recorded = json.loads((out / "mismatch.json").read_text())["source_digests"]
    assert recorded == source_digests(str(source2)) != source_digests(SOURCE)

    with pytest.raises(UserInputError, match="other settings"):
        os.unlink(out / "results.json")
        mismatch_study(out, quick=True, seed=1, source=SOURCE, progress=False, workers=1)

    # force starts afresh, moving everything there to previous/<time>/ (nothing is deleted).
    _prepare(str(out), MISMATCH_PRESETS["quick"], 1, SOURCE, force=True)
    moved = sorted(p for p in (out / "previous").iterdir() if not p.name.startswith("damaged-"))
    assert len(moved) == 2  # the update's earlier report, then everything force moved
    assert (moved[-1] / "policies" / "sel_robust.eqx").is_file()
    state = json.loads((out / "mismatch.json").read_text())
    assert state["seed"] == 1 and not (out / "policies").exists()
