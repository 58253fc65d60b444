"""reproduce's study directory: every output it reuses is verified or redone, one writer at a
time, and the one-core workers its jobs run in."""

import dataclasses
import glob
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from distil_jax import Column
from distil_jax._io import output_lock
from distil_jax._study_jobs import StudyRun, study_jobs, study_sequences, training_config
from distil_jax._workers import ONE_CORE_XLA_FLAGS, Job, run_jobs, usable_cores
from distil_jax.cli import main
from distil_jax.errors import UserInputError
from distil_jax.policy_io import load_policy
from distil_jax.reproduce import PRESETS, _prepare_dir, reproduce


def _one_line_error(rc, err, match):
    assert rc == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert match in lines[0], lines[0]


# ----------------------------------------------------------------------------- one writer


def test_a_second_run_into_the_same_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "study"
    with output_lock(str(out)):  # what a first run holds
        rc = main(["reproduce", "--quick", "--out", str(out), "--no-progress"])
        holder = f"being written by another run (pid {os.getpid()}"
        _one_line_error(rc, capsys.readouterr().err, holder)
        with pytest.raises(UserInputError, match="being written by another run"):
            reproduce(out, quick=True, progress=False)
    assert not out.exists()  # refused before any work
    rc = main(["reproduce", "--quick", "--out", str(out), "--workers", "0"])
    _one_line_error(rc, capsys.readouterr().err, "--workers must be a positive integer")


# ----------------------------------------------------------------------------- the workers


def test_jobs_run_in_one_core_workers_in_dependency_order():
    jobs = [
        Job("flags", os.getenv, ("XLA_FLAGS",)),
        Job("cores", os.sched_getaffinity, (0,)),
        Job("after", os.getpid, needs=("flags", "cores")),
    ]
    done = run_jobs(jobs, 2)
    assert ONE_CORE_XLA_FLAGS in done["flags"] and done["after"] != os.getpid()
    if len(usable_cores()) >= 2:
        assert len(done["cores"]) == 1
    assert run_jobs([Job("here", os.getpid)], 1) == {"here": os.getpid()}
    # The first error is raised at once and the job still running is ended, its worker gone
    # (were the hour-long job awaited instead, the call would not return).
    before = set(multiprocessing.active_children())
    with pytest.raises(ValueError, match="invalid literal"):
        run_jobs([Job("long", time.sleep, (3600,)), Job("bad", int, ("x",))], 2)
    assert not set(multiprocessing.active_children()) - before
    with pytest.raises(ValueError, match="circular"):
        run_jobs([Job("a", os.getpid, needs=("b",)), Job("b", os.getpid, needs=("a",))], 1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_their_parent():
    code = (
        "import os, time\n"
        "from distil_jax._workers import _pool\n"
        "with _pool(1) as (pool, end):\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    pool.submit(time.sleep, 120)\n"
        "    time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and _alive(worker):
        time.sleep(0.2)
    assert not _alive(worker)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


# ----------------------------------------------------------------------------- recovery


# The tests of a copy of the session's quick study run on its worker under pytest-xdist
# (--dist loadgroup), as test_reproduce's do: on any other worker the study would be run again.
ON_QUICK_STUDY_WORKER = pytest.mark.xdist_group("quick_study")


@pytest.fixture
def study_copy(quick_study, tmp_path):
    """An unfinished copy of the quick study (its results removed) and its StudyRun."""
    out = tmp_path / "copy"
    shutil.copytree(quick_study[0], out, ignore=shutil.ignore_patterns("figures", "results.*"))
    return out, StudyRun(str(out), Column(), PRESETS["quick"], 0, False)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return data[: len(data) // 2]


def _set_aside(out, rel):
    return glob.glob(str(out / "previous" / "damaged-*" / rel))


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
@pytest.mark.parametrize(
    "rel, redone",
    [
        ("evaluations/mpc.npz", ["evaluate mpc"]),
        ("region/region.npz", ["region"]),
        ("policies/sel.eqx", ["train sel", "evaluate sel"]),
        ("policies/reg.json", ["train reg", "evaluate reg"]),
    ],
)
def test_an_output_that_does_not_load_is_set_aside_and_redone(study_copy, rel, redone):
    out, run = study_copy
    assert study_jobs(run) == []  # a whole study: nothing to do
    cut = _truncate(out / rel)
    jobs = study_jobs(run)
    assert [j.name for j in jobs] == redone
    (moved,) = _set_aside(out, rel)
    assert open(moved, "rb").read() == cut and not (out / rel).exists()
    if rel.startswith("policies/"):  # the policy's other file and its evaluation go too
        name = os.path.basename(rel).split(".")[0]
        assert not list((out / "policies").glob(f"{name}.*"))
        assert _set_aside(out, f"evaluations/{name}.npz")


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
def test_the_output_feedback_nmpcs_runs_are_jobs_of_two_and_each_saved_run_is_kept(study_copy):
    from distil_jax._study_runs import _save_run

    out, run = study_copy
    os.unlink(out / "evaluations" / "mpc_ekf_of.npz")
    names = [j.name for j in study_jobs(run)]  # the quick preset: 2 noise realisations
    assert names == [
        "evaluate mpc_ekf_of runs 0-1",
        "evaluate mpc_ekf_of runs 2-3",
        "evaluate mpc_ekf_of",
    ]
    runs = out / "evaluations" / "mpc_ekf_of.runs"
    _save_run(str(runs / "0.npz"), {"J": 1.0, "t": np.zeros(3)})
    (runs / "2.npz").write_bytes(b"PK\x03\x04 cut")
    jobs = study_jobs(run)
    assert [j.name for j in jobs] == [
        "evaluate mpc_ekf_of runs 1-2",
        "evaluate mpc_ekf_of runs 3",
        "evaluate mpc_ekf_of",
    ]
    assert jobs[-1].needs == ("evaluate mpc_ekf_of runs 1-2", "evaluate mpc_ekf_of runs 3")
    assert (runs / "0.npz").is_file() and _set_aside(out, "evaluations/mpc_ekf_of.runs/2.npz")


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
def test_a_checkpoint_that_does_not_verify_or_is_of_other_settings_is_set_aside(study_copy):
    from distil_jax.training import checkpoint

    out, run = study_copy
    os.unlink(out / "policies" / "all.json")  # an unfinished save: all is trained again
    ckpt = out / "policies" / "all.ckpt"
    config = training_config("all", run.preset)
    for seed, kept in ((0, True), (1, False)):  # the study's settings; another seed
        checkpoint.save(str(ckpt), config, seed, (0, 5), {}, np.zeros(3))
        assert [j.name for j in study_jobs(run)] == ["train all", "evaluate all"]
        assert ckpt.exists() is kept
        shutil.rmtree(out / "previous")
        shutil.copy(out / "policies" / "sel.eqx", out / "evaluations" / "all.npz")  # any file
    ckpt.write_bytes(checkpoint.CHECKPOINT_MAGIC + b"\x10")  # truncated
    study_jobs(run)
    assert not ckpt.exists() and _set_aside(out, "policies/all.ckpt")


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
def test_a_sequence_file_that_is_not_its_seeds_is_rewritten(study_copy):
    out, run = study_copy
    test_csv = out / "sequences" / "test.csv"
    whole = test_csv.read_text()
    test_csv.write_text("\n".join(whole.splitlines()[:-3]) + "\n")  # cut at a line
    (out / "sequences" / "train.csv").write_text(whole)  # valid, but another sequence
    study_sequences(run)
    assert test_csv.read_text() == whole
    assert (out / "sequences" / "train.csv").read_text() != whole
    assert _set_aside(out, "sequences/test.csv") and _set_aside(out, "sequences/train.csv")


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
def test_a_damaged_reproduce_json_is_refused_with_what_to_do(study_copy):
    out, _ = study_copy
    _truncate(out / "reproduce.json")
    with pytest.raises(UserInputError, match="reproduce.json is damaged .*force=True"):
        _prepare_dir(str(out), PRESETS["quick"], 0, force=False)
    (out / "reproduce.json").write_text(json.dumps([1, 2]))
    with pytest.raises(UserInputError, match="damaged"):
        _prepare_dir(str(out), PRESETS["quick"], 0, force=False)


# ----------------------------------------------------------------------------- updates


def test_an_update_refuses_what_would_keep_outputs_of_other_settings(tmp_path, capsys):
    # The sequences, the region and the evaluations do not record their settings: an update
    # that changes them, or the seed, is refused before any work; a training setting is taken.
    out = tmp_path / "study"
    quick = PRESETS["quick"]
    _prepare_dir(str(out), quick, 0, force=False)
    (out / "results.json").write_text("{}")
    before = (out / "reproduce.json").read_text()
    for preset, seed, what in (
        (dataclasses.replace(quick, n_noise=3), 0, "n_noise"),
        (dataclasses.replace(quick, region_points=200), 0, "region_points"),
        (dataclasses.replace(quick, n_changes=2), 0, "n_changes"),
        (quick, 1, "seed"),
    ):
        with pytest.raises(UserInputError, match=f"recorded {what}, and those differ"):
            _prepare_dir(str(out), preset, seed, force=False, update=True)
        assert (out / "reproduce.json").read_text() == before
        assert (out / "results.json").is_file() and not (out / "previous").exists()
    rc = main(["reproduce", "--quick", "--out", str(out), "--force", "--update"])
    _one_line_error(rc, capsys.readouterr().err, "--force and --update exclude each other")
    with pytest.raises(UserInputError, match="force=True and update=True exclude each other"):
        reproduce(out, quick=True, force=True, update=True)

    penalised = dataclasses.replace(quick, reg_l1=2e-3)
    state = _prepare_dir(str(out), penalised, 0, force=False, update=True)
    assert state["preset"] == penalised.to_json()
    assert state["updates"][-1]["preset_changed"] == ["reg_l1"]
    assert json.loads((out / "reproduce.json").read_text()) == state
    (moved,) = (out / "previous").iterdir()
    assert (moved / "results.json").read_text() == "{}" and not (out / "results.json").exists()


@pytest.mark.slow
@ON_QUICK_STUDY_WORKER
def test_an_update_retrains_only_the_policies_whose_settings_changed(
    quick_study, tmp_path, monkeypatch, capsys
):
    src, _ = quick_study
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    old = json.loads((out / "results.json").read_text())
    monkeypatch.setitem(PRESETS, "quick", dataclasses.replace(PRESETS["quick"], reg_l1=2e-3))
    kept = [p for p in sorted(os.listdir(out / "policies")) if not p.startswith("reg.")]
    stamps = {p: os.stat(out / "policies" / p).st_mtime_ns for p in kept}
    evals = {
        p: os.stat(out / "evaluations" / p).st_mtime_ns for p in os.listdir(out / "evaluations")
    }
    new = reproduce(out, quick=True, update=True, progress=False, workers=1)
    log = capsys.readouterr().out
    assert "policies/reg.eqx was trained with other settings" in log
    assert stamps == {p: os.stat(out / "policies" / p).st_mtime_ns for p in kept}
    changed = {p for p, t in evals.items() if os.stat(out / "evaluations" / p).st_mtime_ns != t}
    assert changed == {"reg.npz"}
    _, meta = load_policy(out / "policies" / "reg", Column())
    assert meta["training_config"]["l1"] == 2e-3
    for name in ("mpc", "all", "sel"):
        assert new["controllers"][name] == old["controllers"][name], name
    assert new["preset_settings"]["reg_l1"] == 2e-3
    (update,) = new["run"]["updates"]
    assert update["preset_changed"] == ["reg_l1"] and update["wall_seconds"] > 0
    assert new["run"]["wall_seconds"] == pytest.approx(
        old["run"]["wall_seconds"] + update["wall_seconds"]
    )
    assert "its last update" in (out / "results.md").read_text()
    (moved,) = (out / "previous").glob("2*")  # the earlier report, kept
    assert json.loads((moved / "results.json").read_text()) == old
    assert (moved / "figures").is_dir() and (out / "figures").is_dir()
