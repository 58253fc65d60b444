"""``distil-jax train`` and ``distil-jax simulate`` (SPEC §9): outputs, errors, no partial files."""

import json
import os

import jax
import numpy as np
import pytest

from distil_jax.cli import main
from distil_jax.closed_loop import simulate_sampled
from distil_jax.controllers import ConstantController
from distil_jax.disturbances import read_disturbances
from distil_jax.measurements import NoiseModel
from distil_jax.policy import MLPPolicy
from distil_jax.policy_io import load_policy, policy_paths, save_policy
from distil_jax.training import open_loop_states

SEQ = "t,F,zF,qF\n0,1,0.5,1\n1.2,1.1,0.5,1\n2.1,1.1,0.45,0.9\n3,1.1,0.45,0.9\n"
HEADER = (
    ["t"]
    + [f"x{i}" for i in range(1, 26)]
    + [f"M{i}" for i in range(1, 26)]
    + ["LT", "VB", "F", "zF", "qF"]
)


@pytest.fixture
def seq_csv(tmp_path):
    p = tmp_path / "seq.csv"
    p.write_text(SEQ)
    return p


def _run(capsys, argv):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc, err, match):
    assert rc == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert match in lines[0], lines[0]


def test_simulate_constant_csv_and_json(tmp_path, seq_csv, capsys, column):
    out = tmp_path / "run.csv"
    rc, stdout, stderr = _run(
        capsys,
        [
            "simulate",
            "--controller",
            "constant:2.564,3.065",
            "--disturbances",
            str(seq_csv),
            "--out",
            str(out),
        ],
    )
    assert rc == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == HEADER
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:, 0], np.arange(0, 3.01, 0.5))
    np.testing.assert_allclose(table[:, 51:53], [[2.564, 3.065]] * 7)
    np.testing.assert_allclose(
        table[:, 53:], [[1, 0.5, 1]] * 3 + [[1.1, 0.5, 1]] * 2 + [[1.1, 0.45, 0.9]] * 2
    )
    ref = simulate_sampled(
        column,
        ConstantController([2.564, 3.065]),
        read_disturbances(seq_csv),
        column.equimolar_state(),
    )
    assert summary["total_objective"] == pytest.approx(ref.total_objective, rel=1e-12)
    assert summary["cumulative_objective"] == pytest.approx(ref.cumulative_objective, abs=1e-15)
    assert summary["cumulative_objective"] == 0.0  # the run ends before 15 min
    assert summary["objective_from"] == 15.0  # ... and the command says so
    assert "warning: the run ends at t = 3 min, before the objective starts" in stderr


def test_simulate_saved_policy_noise_and_gain_error(tmp_path, seq_csv, capsys, column):
    pol = MLPPolicy(column, jax.random.PRNGKey(0))
    save_policy(tmp_path / "pol", pol, column=column)
    out = tmp_path / "run.csv"
    rc, stdout, _ = _run(
        capsys,
        [
            "simulate",
            "--controller",
            str(tmp_path / "pol"),
            "--disturbances",
            str(seq_csv),
            "--noise",
            "extreme",
            "--seed",
            "3",
            "--gain-error",
            "1.1,0.9",
            "--t-end",
            "2.5",
            "--out",
            str(out),
        ],
    )
    assert rc == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:, 0], np.arange(0, 2.51, 0.5))
    # Row 0: the applied input is the gain error times the policy at the noisy measurements.
    eta = NoiseModel(column).extreme(jax.random.PRNGKey(3))
    z0, d0 = column.equimolar_state(), column.d_nominal
    u = np.array([1.1, 0.9]) * np.asarray(pol(column.measurements(z0, d0) + eta))
    np.testing.assert_allclose(table[0, 51:53], u, rtol=1e-9)
    assert summary["total_objective"] > 0 and summary["noise"] == "extreme"


def test_malformed_csv_is_one_line_error_and_no_output(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,F,zF,qF\n0,1,0.5,1\n1,abc,0.5,1\n")
    out = tmp_path / "run.csv"
    rc, _, err = _run(
        capsys,
        [
            "simulate",
            "--controller",
            "constant:2.5,3.0",
            "--disturbances",
            str(bad),
            "--out",
            str(out),
        ],
    )
    _one_line_error(rc, err, "bad.csv")
    assert not out.exists() and not list(tmp_path.glob(".tmp-*"))


def test_corrupt_policy_is_one_line_error_and_no_output(tmp_path, seq_csv, capsys, column):
    save_policy(tmp_path / "pol", MLPPolicy(column, jax.random.PRNGKey(0)), column=column)
    leaves = tmp_path / "pol.eqx"
    leaves.write_bytes(leaves.read_bytes()[:100])
    out = tmp_path / "run.csv"
    rc, _, err = _run(
        capsys,
        [
            "simulate",
            "--controller",
            str(tmp_path / "pol"),
            "--disturbances",
            str(seq_csv),
            "--out",
            str(out),
        ],
    )
    _one_line_error(rc, err, "truncated or corrupt")
    assert not out.exists()


@pytest.mark.parametrize(
    "controller, match",
    [
        ("constant:1,2,3", "2 comma-separated finite numbers"),
        ("constant:3.0,3.0", "outside the input bounds"),
        ("nowhere/policy", "neither 'mpc', 'constant:LT,VB' nor a saved policy"),
    ],
)
def test_bad_controller(tmp_path, seq_csv, capsys, controller, match):
    out = tmp_path / "run.csv"
    rc, _, err = _run(
        capsys,
        ["simulate", "--controller", controller, "--disturbances", str(seq_csv), "--out", str(out)],
    )
    _one_line_error(rc, err, match)
    assert not out.exists()


def test_bad_gain_error_and_t_end(tmp_path, seq_csv, capsys):
    base = [
        "simulate",
        "--controller",
        "constant:2.5,3.0",
        "--disturbances",
        str(seq_csv),
        "--out",
        str(tmp_path / "o.csv"),
    ]
    _one_line_error(*_run(capsys, base + ["--gain-error", "1.1"])[::2], "--gain-error")
    _one_line_error(*_run(capsys, base + ["--t-end", "-1"])[::2], "--t-end must be > 0")


def test_mpc_controller(tmp_path, seq_csv, capsys):
    out = tmp_path / "o.csv"
    rc, stdout, _ = _run(
        capsys,
        [
            "simulate",
            "--controller",
            "mpc",
            "--disturbances",
            str(seq_csv),
            "--t-end",
            "1.0",
            "--out",
            str(out),
        ],
    )
    res = json.loads(stdout.strip().splitlines()[-1])
    assert rc == 0 and "cumulative_objective" in res
    assert res["nmpc"]["n_solves"] == 3 and res["nmpc"]["n_failures"] == 0
    assert np.loadtxt(out, delimiter=",", skiprows=1).shape == (3, 56)


@pytest.fixture(scope="module")
def region_file(tmp_path_factory, column):
    path = tmp_path_factory.mktemp("region") / "region.npz"
    np.savez(path, initial_states=np.asarray(open_loop_states(column, jax.random.PRNGKey(11), 8)))
    return path


def test_train_saves_refuses_overwrite_and_resumes(tmp_path, region_file, capsys):
    out = tmp_path / "pols" / "all"
    argv = [
        "train",
        "--preset",
        "all",
        "--out",
        str(out),
        "--region",
        str(region_file),
        "--iterations",
        "4",
        "--batch",
        "2",
        "--horizon",
        "0.5",
        "--seed",
        "1",
        "--checkpoint-every",
        "2",
        "--clip-norm",
        "1e-9",  # binds over half a minute: the resumes below restore a clipped optimiser
        "--polish",
        "2",  # the resumes below restore the polish's L-BFGS state too
        "--polish-batch",
        "2",
        "--no-progress",
    ]
    rc, stdout, _ = _run(capsys, argv)
    assert rc == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["iterations"] == 6 and len(summary["selected_measurements"]) == 30
    policy, meta = load_policy(out)
    assert meta["seed"] == 1 and meta["training_config"]["preset"] == "all"
    assert meta["training_config"]["clip_norm"] == 1e-9
    assert meta["training_config"]["polish_iterations"] == 2
    assert meta["training_config"]["polish_batch"] == 2
    assert len(meta["loss_history"]) == 6 and (tmp_path / "pols" / "all.ckpt").exists()
    # Never overwrite without --force.
    rc, _, err = _run(capsys, argv)
    _one_line_error(rc, err, "refusing to overwrite the existing policy")
    assert load_policy(out)[1]["leaves_sha256"] == meta["leaves_sha256"]
    # --resume from the finished checkpoint reproduces the same parameters.
    rc, _, _ = _run(capsys, argv + ["--resume", "--force"])
    assert rc == 0 and load_policy(out)[1]["leaves_sha256"] == meta["leaves_sha256"]
    # With the policy files gone, the checkpoint left beside them is named as a finished run's,
    # and --resume saves its policy again.
    for p in policy_paths(out):
        os.unlink(p)
    rc, _, err = _run(capsys, argv)
    _one_line_error(rc, err, "is of a finished run (6 iterations) whose policy files are not")
    rc, _, _ = _run(capsys, argv + ["--resume"])
    assert rc == 0 and load_policy(out)[1]["leaves_sha256"] == meta["leaves_sha256"]


def test_train_reg_retrains_for_its_own_iterations(tmp_path, region_file, capsys):
    out = tmp_path / "reg"
    argv = ["train", "--preset", "reg", "--out", str(out), "--region", str(region_file)]
    argv += ["--iterations", "2", "--retrain-iterations", "3", "--batch", "2", "--horizon", "0.5"]
    rc, stdout, _ = _run(capsys, argv + ["--no-progress"])
    assert rc == 0
    _, meta = load_policy(out)
    assert meta["training_config"]["schedule"] == [[2, 2]]
    assert meta["training_config"]["retrain_schedule"] == [[3, 2]]
    assert len(meta["loss_history"]) == 5  # 2 penalised + 3 retrain iterations


def test_train_bad_inputs(tmp_path, region_file, capsys):
    base = ["train", "--out", str(tmp_path / "p"), "--no-progress"]
    _one_line_error(*_run(capsys, base + ["--preset", "best"])[::2], "unknown preset 'best'")
    _one_line_error(
        *_run(capsys, base + ["--preset", "all", "--iterations", "0"])[::2],
        "--iterations must be a positive integer",
    )
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((3, 50)))
    _one_line_error(
        *_run(capsys, base + ["--preset", "all", "--region", str(bad)])[::2],
        "no array 'initial_states'",
    )
    np.savez(bad, initial_states=np.zeros((3, 49)))
    _one_line_error(
        *_run(capsys, base + ["--preset", "all", "--region", str(bad)])[::2], "shape (N >= 1, 50)"
    )
    _one_line_error(
        *_run(capsys, base + ["--preset", "all", "--region", str(region_file), "--resume"])[::2],
        "no checkpoint",
    )
    assert not (tmp_path / "p.eqx").exists()


def test_simulate_never_overwrites_without_force_nor_a_policy_or_its_input(
    tmp_path, seq_csv, capsys, column
):
    base = ["simulate", "--controller", "constant:2.5,3.0", "--disturbances", str(seq_csv)]
    out = tmp_path / "o.csv"
    out.write_text("precious")
    rc, _, err = _run(capsys, base + ["--out", str(out)])
    _one_line_error(rc, err, "refusing to overwrite the existing file")
    assert out.read_text() == "precious"
    rc, _, _ = _run(capsys, base + ["--out", str(out), "--force"])
    assert rc == 0 and out.read_text().startswith("t,x1,")
    # A saved policy and the run's own input are never overwritten, --force or not.
    leaves, meta = save_policy(tmp_path / "pol", MLPPolicy(column, jax.random.PRNGKey(0)))
    before = (open(leaves, "rb").read(), open(meta, "rb").read())
    for target in (leaves, meta):
        rc, _, err = _run(capsys, base + ["--out", target, "--force"])
        _one_line_error(rc, err, "is part of a saved policy")
    assert (open(leaves, "rb").read(), open(meta, "rb").read()) == before
    rc, _, err = _run(capsys, base + ["--out", str(seq_csv), "--force"])
    _one_line_error(rc, err, "is an input of this run")
    assert seq_csv.read_text() == SEQ


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--out", "{tmp}"], "is a directory"),
        (["--out", "{tmp}/nodir/x.csv"], "does not exist"),
        (["--out", "{tmp}/" + "a" * 300 + ".csv"], "file name is longer than"),
        (["--out", "{tmp}/o.csv", "--t-end", "10"], "past the end of"),
        (["--out", "{tmp}/o.csv", "--seed", str(2**70)], "--seed must be an integer in [0, 2**32)"),
    ],
)
def test_simulate_refuses_bad_outputs_and_ranges_before_the_run(
    tmp_path, seq_csv, capsys, extra, match
):
    argv = ["simulate", "--controller", "mpc", "--disturbances", str(seq_csv)]
    argv += [a.replace("{tmp}", str(tmp_path)) for a in extra]
    rc, _, err = _run(capsys, argv)  # the NMPC is never built: these fail at once
    _one_line_error(rc, err, match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq.csv"]


def test_train_never_clobbers_a_checkpoint_and_checks_its_flags_first(tmp_path, capsys):
    ckpt = tmp_path / "p.ckpt"
    ckpt.write_bytes(b"an unfinished run")
    base = ["train", "--preset", "all", "--no-progress"]
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "p")])
    _one_line_error(rc, err, "a checkpoint of an unfinished run exists")
    assert "--resume" in err and ckpt.read_bytes() == b"an unfinished run"
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--checkpoint-every", "0"])
    _one_line_error(rc, err, "--checkpoint-every must be a positive number")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path) + "/"])
    _one_line_error(rc, err, "--out must name a policy file")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--seed", "-1"])
    _one_line_error(rc, err, "--seed must be an integer in [0, 2**32)")
    # A seed the generators do not take is refused at once too (it overflowed in JAX's key).
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--seed", str(2**63 - 1)])
    _one_line_error(rc, err, "--seed must be an integer in [0, 2**32)")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--learning-rate", "inf"])
    _one_line_error(rc, err, "the learning rate must be finite and > 0; got inf")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--clip-norm", "0"])
    _one_line_error(rc, err, "clip_norm must be a finite number > 0, or None; got 0.0")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--polish", "-1"])
    _one_line_error(rc, err, "polish_iterations must be an integer >= 0; got -1")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--polish-batch", "0"])
    _one_line_error(rc, err, "polish_batch must be an integer >= 1; got 0")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--l1", "inf"])
    _one_line_error(rc, err, "need a finite λ1 >= 0")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "q"), "--retrain-iterations", "5"])
    _one_line_error(rc, err, "--retrain-iterations applies to a penalised run (--preset reg")
    reg = ["train", "--preset", "reg", "--no-progress", "--out", str(tmp_path / "q")]
    rc, _, err = _run(capsys, reg + ["--retrain-iterations", "0"])
    _one_line_error(rc, err, "--retrain-iterations must be a positive integer; got 0")
    # An --out under a file is refused before training, not when the policy is saved.
    (tmp_path / "f.csv").write_text("x")
    rc, _, err = _run(capsys, base + ["--out", str(tmp_path / "f.csv" / "p")])
    _one_line_error(rc, err, f"the directory of --out {tmp_path / 'f.csv'} exists and is not a")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.csv", "p.ckpt"]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["steady-state", "--u", "nan,3"], "--u must be 2 comma-separated finite numbers"),
        (["steady-state", "--u=-1,3"], "L_T must lie in"),
        (["steady-state", "--u", "5,1"], "L_T must lie in"),
        (["steady-state", "--d", "1,2,1"], "zF = 2.0"),
        (["reproduce", "--quick", "--out", ""], "--out must name the study's directory"),
        (["steady-state", "--d", "0,0.5,1"], "no physical steady state found (Newton's method"),
        (["simulate", "--t-end", "x"], "argument --t-end: invalid float value: 'x' (see"),
        (["train", "--seed", "1"], "the following arguments are required: --preset, --out"),
    ],
)
def test_other_commands_name_bad_values(capsys, argv, match):
    _one_line_error(*_run(capsys, argv)[::2], match)


@pytest.mark.parametrize("command", [["region"], ["reproduce", "--quick"]])
def test_directory_outputs_and_seeds_are_checked_before_any_work(tmp_path, capsys, command):
    (tmp_path / "f.csv").write_text("x")
    rc, _, err = _run(capsys, [*command, "--out", str(tmp_path / "f.csv" / "sub")])
    _one_line_error(rc, err, f"--out {tmp_path / 'f.csv' / 'sub'} cannot be made: ")
    assert f"{tmp_path / 'f.csv'} is a file, not a directory" in err
    rc, _, err = _run(capsys, [*command, "--out", str(tmp_path / "f.csv")])
    _one_line_error(rc, err, "exists and is not a directory")
    rc, _, err = _run(capsys, [*command, "--out", str(tmp_path / "r"), "--seed", str(10**23)])
    _one_line_error(rc, err, "--seed must be an integer in [0, 2**32)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.csv"]


def test_simulate_reports_a_failed_integration_in_its_own_terms(
    tmp_path, seq_csv, capsys, column, monkeypatch
):
    import diffrax

    from distil_jax import closed_loop

    def fails(*args, **kwargs):  # the failure simulate raises when the solver runs out of steps
        closed_loop._checks.raise_failures(
            np.array([False]), diffrax.RESULTS.max_steps_reached, "simulate"
        )

    monkeypatch.setattr(closed_loop, "simulate", fails)
    save_policy(tmp_path / "pol", MLPPolicy(column, jax.random.PRNGKey(0)))
    argv = ["simulate", "--controller", str(tmp_path / "pol"), "--disturbances", str(seq_csv)]
    rc, _, err = _run(capsys, argv + ["--gain-error", "2,2", "--out", str(tmp_path / "o.csv")])
    _one_line_error(rc, err, "could not be integrated to t = 3 min (The maximum number")
    assert "--gain-error 2,2" in err and "throw=False" not in err
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize(
    ("controller", "extra", "names"),
    [
        ("mpc-ekf", ["--noise", "sample", "--seed", "3"], ["T5", "T10", "T16", "T21"]),
        ("mpc-ekf-of", ["--gain-error", "1.1,0.9", "--ekf-measurements", "T5,T21"], ["T5", "T21"]),
    ],
)
def test_simulate_nmpc_with_an_estimator(tmp_path, seq_csv, capsys, controller, extra, names):
    out = tmp_path / "o.csv"
    argv = ["simulate", "--controller", controller, "--disturbances", str(seq_csv)]
    rc, stdout, _ = _run(capsys, argv + ["--t-end", "2.0", "--out", str(out)] + extra)
    assert rc == 0
    with open(out) as fh:
        assert fh.readline().strip().split(",") == HEADER
    assert np.loadtxt(out, delimiter=",", skiprows=1).shape == (5, 56)
    res = json.loads(stdout.strip().splitlines()[-1])
    assert res["controller"] == controller and res["ekf_measurements"] == names
    # The EKF starts from the steady state, the column from the equimolar state (0.49 apart).
    assert set(res["estimator_rms"]) == {"x1", "x25"}
    assert all(0 < v < 0.49 for v in res["estimator_rms"].values())
    assert res["estimator_step_median_s"] > 0
    assert res["nmpc_solve_median_s"] == res["nmpc"]["wall_time_median"] > 0
    assert res["nmpc"]["n_solves"] == 5 and res["nmpc"]["n_failures"] == 0
    assert (res["w_hat"] is None) == (controller == "mpc-ekf")
    if res["w_hat"] is not None:
        assert len(res["w_hat"]) == 2 and all(np.isfinite(res["w_hat"]))


@pytest.mark.parametrize(
    ("controller", "names", "match"),
    [
        ("mpc-ekf", "T5,T99", "--ekf-measurements T5,T99: unknown measurement name(s) ['T99']"),
        ("mpc-ekf-of", "T5,T5", "duplicate measurement name(s) ['T5']"),
        ("mpc", "T5", "--ekf-measurements applies to --controller mpc-ekf or mpc-ekf-of"),
    ],
)
def test_simulate_bad_ekf_measurements_fail_before_any_work(
    tmp_path, seq_csv, capsys, controller, names, match
):
    argv = ["simulate", "--controller", controller, "--disturbances", str(seq_csv)]
    argv += ["--ekf-measurements", names, "--out", str(tmp_path / "o.csv")]
    rc, _, err = _run(capsys, argv)  # neither the EKF nor the NMPC is built
    _one_line_error(rc, err, match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq.csv"]


def test_simulate_reports_a_diverged_estimate_in_one_line(tmp_path, seq_csv, capsys, monkeypatch):
    from distil_jax.estimation import ExtendedKalmanFilter

    step = ExtendedKalmanFilter.step

    def broken_sensor(self, state, y, u, d, dt):  # a NaN reading from the second sample on
        return step(self, state, np.full_like(np.asarray(y), np.nan), u, d, dt)

    monkeypatch.setattr(ExtendedKalmanFilter, "step", broken_sensor)
    out = tmp_path / "o.csv"
    argv = ["simulate", "--controller", "mpc-ekf", "--disturbances", str(seq_csv)]
    rc, _, err = _run(capsys, argv + ["--t-end", "1.0", "--out", str(out)])
    _one_line_error(
        rc,
        err,
        "--controller mpc-ekf: the estimator stopped the run after t = 0 min "
        "(ExtendedKalmanFilter: y is not finite.)",
    )
    assert not out.exists()
