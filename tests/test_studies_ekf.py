"""The output-feedback NMPC in the studies (distil_jax/studies.py ``evaluate_mpc_ekf``) and its
rows, findings and figures in the report (distil_jax/report.py; docs/estimation.md)."""

import copy

import numpy as np
import pytest

import distil_jax as dj
from distil_jax import report, studies


class _Stop(Exception):
    pass


def test_ekf_gets_the_policies_first_noise_realisations(monkeypatch):
    col = dj.CSTR()
    seen = {}

    def batch(plant, policy, z0, seq, ts, *, noise, gain_error):
        seen["policy"] = np.asarray(noise)
        raise _Stop

    def run_all(plant, sequence, jobs, workers, progress, **kwargs):
        seen["ekf"] = np.stack([noise for noise, _ in jobs[1:-1]])
        raise _Stop

    monkeypatch.setattr(studies, "simulate_batch", batch)
    monkeypatch.setattr(studies, "_run_all", run_all)
    seq = dj.DisturbanceSequence([0.0, 1.0], np.stack([col.d_nominal] * 2))
    with pytest.raises(_Stop):
        studies.evaluate_policy(col, None, seq, seed=5, n_noise=100, n_extreme=3)
    with pytest.raises(_Stop):
        studies.evaluate_mpc_ekf(col, seq, offset_free=False, seed=5, n_noise=10)
    # the policies' batch is [zero, the n_noise realisations, the extreme ones]
    np.testing.assert_array_equal(seen["ekf"], seen["policy"][1:11])
    assert np.any(seen["ekf"] != 0.0)


@pytest.fixture(scope="module")
def tiny():
    """The CSTR through one minute at 6-s samples (objective from t = 0), one realisation."""
    cstr = dj.CSTR()
    seq = dj.DisturbanceSequence([0.0, 0.5, 1.0], np.stack([cstr.d_nominal] * 3))
    kwargs = dict(
        offset_free=True, n_noise=1, gain_error=(1.01,), dt=0.1, horizon=1.0, cost_start=0.0
    )
    return cstr, seq, kwargs, studies.evaluate_mpc_ekf(cstr, seq, **kwargs)


def test_evaluate_mpc_ekf_metrics_and_traces(tiny):
    cstr, seq, _, ev = tiny
    m, tr = ev.metrics, ev.traces
    assert m["n_noise"] == 1 and m["offset_free"] and m["tracked"] == ["CA", "T"]
    assert m["one_noise"] == m["mean_noise"] > m["no_noise"] >= 0.0
    assert m["gain_error"] > 0.0 and m["nmpc_failures"] == 0
    assert m["w_hat_gain_error"][0] == pytest.approx(0.01 * float(cstr.u_nominal[0]), rel=0.2)
    assert set(m["estimator_rms_error"]) == {"CA", "T"}
    assert m["estimator_seconds_median"] > 0 and m["nmpc_seconds_median"] > 0
    assert tr["z_nominal"].shape == (11, 2) and tr["estimate_first_noise"].shape == (11, 2)
    np.testing.assert_allclose(tr["truth_nominal"], tr["z_nominal"], rtol=0, atol=0)


def test_evaluate_mpc_ekf_parallel_equals_serial(tiny):
    cstr, seq, kwargs, ev = tiny
    par = studies.evaluate_mpc_ekf(cstr, seq, workers=2, **kwargs)
    for k in ("no_noise", "one_noise", "mean_noise", "gain_error", "estimator_rms_error"):
        assert par.metrics[k] == ev.metrics[k], k
    for k, v in ev.traces.items():
        np.testing.assert_array_equal(par.traces[k], v, err_msg=k)


def test_runs_split_saved_and_put_together_equal_one_evaluation(tiny, tmp_path):
    # The study runs κ_mpc^EKF's runs as separate jobs, saves each and puts them together.
    from distil_jax._study_runs import _save_run, load_run

    cstr, seq, kwargs, ev = tiny
    kwargs = dict(kwargs)
    cases = studies.mpc_ekf_cases(
        cstr, n_noise=kwargs.pop("n_noise"), gain_error=kwargs.pop("gain_error")
    )
    offset_free = kwargs.pop("offset_free")
    runs = []
    for i, part in enumerate((cases[:1], cases[1:])):  # two jobs, in a fresh controller each
        for j, r in enumerate(
            studies.mpc_ekf_runs(cstr, seq, part, offset_free=offset_free, **kwargs)
        ):
            path = str(tmp_path / f"{i}-{j}.npz")
            _save_run(path, r)
            runs.append(load_run(path))
    together = studies.mpc_ekf_evaluation(runs, offset_free, 1, 0.0)
    for k, v in ev.metrics.items():
        if k not in (
            "wall_seconds",
            "estimator_seconds_median",
            "nmpc_seconds_median",
            "solver",
            "solver_gain_error",
        ):
            assert together.metrics[k] == v, k
    for which in ("solver", "solver_gain_error"):  # the same solves; their timings differ
        for k in ("n_solves", "n_failures", "iterations_median", "iterations_max", "statuses"):
            assert together.metrics[which][k] == ev.metrics[which][k], (which, k)
    assert set(together.traces) == set(ev.traces)
    for k, v in ev.traces.items():
        np.testing.assert_array_equal(together.traces[k], v, err_msg=k)


def test_report_rows_findings_and_figures(tiny, tmp_path):
    # An old results.json (no output-feedback rows) and one with them.
    ctrl = {
        "mpc": {"no_noise": 1.0, "gain_error": 40.0},
        "all": {"no_noise": 1.1, "mean_noise": 1.2, "gain_error": 30.0},
        "sel": {"no_noise": 1.2, "mean_noise": 1.3, "gain_error": 20.0},
        "reg": {"no_noise": 1.3, "mean_noise": 1.4, "gain_error": 35.0},
    }
    for c in ctrl.values():
        c.setdefault("one_noise", c["no_noise"])
        c.setdefault("n_noise", 100)
    del ctrl["mpc"]["one_noise"], ctrl["mpc"]["n_noise"]
    assert "κ_mpc^EKF" not in report.objective_table(ctrl)
    assert not any(k.startswith("baseline_") for k in report.findings(ctrl))
    new = copy.deepcopy(ctrl)
    new["mpc_ekf"] = {
        "no_noise": 1.15,
        "one_noise": 1.3,
        "mean_noise": 1.25,
        "n_noise": 10,
        "gain_error": 50.0,
    }
    new["mpc_ekf_of"] = {
        "no_noise": 1.05,
        "one_noise": 1.1,
        "mean_noise": 1.1,
        "n_noise": 10,
        "gain_error": 2.0,
    }
    table = report.objective_table(new)
    assert "| κ_mpc^EKF | 1.1500 | 1.3000 | 1.2500 (10) |" in table
    assert "| κ_mpc^EKF-OF | 1.0500 |" in table
    fnd = report.findings(new)
    assert fnd["baseline_mpc_ekf"]["changed"] == [
        "baseline_best_without_noise",
        "baseline_best_under_noise",
    ]
    assert fnd["baseline_mpc_ekf_of"]["changed"] == ["baseline_best_under_gain_error"]
    assert fnd["baseline_mpc_ekf"]["policy_ratios"]["all"]["no_noise_to_baseline"] == (
        pytest.approx(1.1 / 1.15)
    )
    md = report.results_markdown({"controllers": new, "findings": fnd})
    assert "With κ_mpc^EKF as the baseline" in md and "**unchanged**" not in md
    # The figures of an evaluation: the temperature profile and the estimate against truth.
    _, _, _, ev = tiny
    plant = dj.Column()  # the figures draw column temperatures; give them a column run's shape
    col_ev = studies.PolicyEvaluation(
        dict(ev.metrics, tracked=["x1", "x25"]),
        dict(ev.traces, z_nominal=np.tile(plant.initial_state(), (11, 1))),
    )
    paths = report.draw_policy_figures(plant, "mpc_ekf_of", col_ev, str(tmp_path))
    assert [p.rsplit("/", 1)[-1] for p in paths] == [
        "temperature_mpc_ekf_of.png",
        "estimate_mpc_ekf_of.png",
    ]


def test_the_cli_and_the_studies_read_the_same_measurements():
    from distil_jax.commands.simulate import EKF_MEASUREMENTS

    assert EKF_MEASUREMENTS == studies.COLUMN_EKF_MEASUREMENTS
