"""The extended Kalman filter, its offset-free form and the estimator + NMPC controller
(distil_jax/estimation.py, docs/estimation.md)."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax.estimation import (
    EstimatorController,
    ExtendedKalmanFilter,
    InputDisturbancePlant,
    truncated_normal_variance,
)

TEMPERATURES = ["T5", "T10", "T16", "T21"]  # four trays, as the paper's policies read


@pytest.fixture(scope="module")
def column():
    return dj.Column()


@pytest.fixture(scope="module")
def column_ekf(column):
    return ExtendedKalmanFilter(column, TEMPERATURES)


def test_measurement_covariance_is_the_truncated_normals_variance(column, key):
    noise = dj.NoiseModel(column)
    var = truncated_normal_variance(noise.std, noise.bound)
    sample = np.asarray(noise.sample(key, 50_000))
    np.testing.assert_allclose(sample.var(axis=0), var, rtol=0.04)
    assert np.all(var < np.asarray(noise.std) ** 2)  # truncation removes variance
    ekf = ExtendedKalmanFilter(column, ["T5", "F"])
    np.testing.assert_allclose(np.diag(ekf.R), var[[4, column.measurement_names.index("F")]])


def _true_run(column, key, n_samples, dt=0.5):
    """The column from its equimolar start at nominal inputs; states and noisy measurements
    (a fresh noise draw every sample, as the filter assumes) at the samples."""
    u, d = column.u_nominal, column.d_nominal
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, z, a: column.rhs(z, u, d)),
        diffrax.Kvaerno5(),
        0.0,
        n_samples * dt,
        0.05,
        column.initial_state(),
        saveat=diffrax.SaveAt(ts=dt * jnp.arange(n_samples + 1)),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
    )
    noise = dj.NoiseModel(column).sample(key, n_samples + 1)
    ys = jax.vmap(lambda z: column.measurements(z, d))(sol.ys) + noise
    return sol.ys, ys


def test_ekf_converges_from_the_wrong_initial_state(column, column_ekf, key):
    # The estimate starts at the nominal steady state, the column at the equimolar state
    # (|Δx_1|, |Δx_25| ≈ 0.49). Four noisy temperatures bring the error in x_1 and x_25 down by
    # 10× within 2 min (the model alone, without updates, by less than 4×) and by 100× within
    # 10 min; the normalised innovations are then consistent (mean NIS near k = 4).
    zs, ys = _true_run(column, key, 20)
    u, d = column.u_nominal, column.d_nominal
    idx = np.array([0, column.n_stages - 1])
    err = lambda s, k: np.abs(np.asarray(s.z - zs[k])[idx])
    state = column_ekf.update(column_ekf.init(), ys[0], d)
    model_only = column_ekf.init()
    e0, nis = np.abs(np.asarray(column_ekf.z0 - zs[0])[idx]), []
    for k in range(1, 21):
        state = column_ekf.step(state, ys[k], u, d, 0.5)
        model_only = column_ekf.predict(model_only, u, d, 0.5)
        nis.append(float(state.nis))
        if k == 4:  # 2 min
            assert np.all(err(state, k) < 0.1 * e0), (e0, err(state, k))
            assert np.all(err(model_only, k) > 0.25 * e0), (e0, err(model_only, k))
    assert np.all(err(state, 20) < 0.01 * e0), (e0, err(state, 20))
    assert np.mean(nis[4:]) < 3 * len(TEMPERATURES)
    assert np.all(np.linalg.eigvalsh(np.asarray(state.P)) > 0)


def test_step_compiles_once(column_ekf, column, caplog):
    import logging

    state = column_ekf.init()
    y = column.measurements(column_ekf.z0, column.d_nominal)

    def compiles(n_steps):
        nonlocal state
        caplog.clear()
        with jax.log_compiles(True), caplog.at_level(logging.DEBUG, logger="jax"):
            for _ in range(n_steps):
                state = column_ekf.step(state, y, column.u_nominal, column.d_nominal, 0.5)
        msgs = [r.getMessage() for r in caplog.records]
        return [m for m in msgs if m.startswith("Compiling jit(_step)")]

    first = compiles(1)  # from the initial state
    assert compiles(3) == [], "the EKF step was compiled again"
    assert len(first) <= 1  # (0 when an earlier test compiled it already)


def _cstr_run(disturbance_model, gain):
    cstr = dj.CSTR()
    ekf = ExtendedKalmanFilter(cstr, disturbance_model=disturbance_model)
    ctrl = EstimatorController(ekf, sample_time=0.1, horizon=2.0)
    res = dj.simulate_sampled(
        cstr, ctrl, cstr.d_nominal, cstr.steady_state(), 10.0, dt=0.1, gain_error=np.array([gain])
    )
    return cstr, ctrl, res


def test_offset_free_form_removes_the_offset_of_a_gain_error():
    # A 1 % gain error on the jacket temperature (≈ 3 K): the plain estimator + NMPC settles
    # C_A ≈ 0.05 mol/L off its set point; the input-disturbance form estimates w = (g − 1)·u
    # and brings C_A back to the set point.
    cstr, plain, res_plain = _cstr_run(None, 1.01)
    _, of, res_of = _cstr_run("input", 1.01)
    sp = float(cstr.CA_sp)
    assert abs(res_plain.z[-1, 0] - sp) > 0.02
    assert abs(res_of.z[-1, 0] - sp) < 1e-4
    w = of.records["w_hat"][-1][0]
    np.testing.assert_allclose(w, 0.01 * res_of.u_controller[-1, 0], rtol=1e-3)
    # The estimation records: one per sample, and the error small once converged.
    assert len(of.records["t"]) == res_of.t.size
    assert np.all(np.abs(of.estimation_error()[-10:, 0]) < 1e-4)
    s = of.summary()
    assert set(s["estimator_rms_error"]) == {"CA", "T"} and s["nmpc"]["n_failures"] == 0
    # The plain filter cannot explain the mismatch: its innovations stay inconsistent (NIS
    # ≫ k = 4, about 37), while the offset-free one's are consistent (no noise: NIS ≈ 0).
    assert plain.summary()["nis_median"] > 5 * 4 and s["nis_median"] < 4


def test_controller_never_reads_the_true_state():
    # The control path gets y and d only: a garbage z changes the records, not the input.
    cstr = dj.CSTR()
    ekf = ExtendedKalmanFilter(cstr)
    a, b = (EstimatorController(ekf, sample_time=0.1, horizon=1.0) for _ in range(2))
    z, d = np.asarray(cstr.steady_state()), np.asarray(cstr.d_nominal)
    y = np.asarray(cstr.measurements(z, d))
    for k in range(3):
        np.testing.assert_array_equal(a(0.1 * k, z, y, d), b(0.1 * k, z + 1e3, y, d))


def test_input_disturbance_plant():
    cstr = dj.CSTR()
    aug = InputDisturbancePlant(cstr)
    z, d, u = cstr.steady_state(), cstr.d_nominal, cstr.u_nominal
    za = jnp.concatenate([z, jnp.array([2.0])])
    np.testing.assert_allclose(aug.rhs(za, u, d), jnp.r_[cstr.rhs(z, u + 2.0, d), 0.0])
    np.testing.assert_allclose(aug.stage_cost(za, u), cstr.stage_cost(z, u + 2.0))
    assert aug.state_names == ("CA", "T", "w_Tc")
    np.testing.assert_array_equal(aug.steady_state(), jnp.r_[z, 0.0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"measurements": ["T99"]}, "unknown measurement name"),
        ({"P0": -np.ones(50)}, "P0 must be positive definite"),
        ({"Q": np.ones((3, 3))}, r"Q must have shape \(50, 50\)"),
        ({"R": np.diag([1.0, 2.0]), "measurements": ["T1"]}, r"R must have shape \(1, 1\)"),
        ({"P0": np.triu(np.ones((50, 50)))}, "P0 must be symmetric"),
        ({"disturbance_model": "output"}, "disturbance_model must be None or 'input'"),
        ({"noise": dj.NoiseModel(std=np.zeros(30), bound=np.zeros(30))}, "noise variance 0"),
        ({"z0": np.zeros(3)}, "z0 must be 50 finite numbers"),
    ],
)
def test_bad_settings_raise(column, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ExtendedKalmanFilter(column, **kwargs)


def test_bad_call_shapes_raise(column_ekf, column):
    state = column_ekf.init()
    u, d = column.u_nominal, column.d_nominal
    with pytest.raises(ValueError, match=r"y must have shape \(30,\)"):
        column_ekf.step(state, np.zeros(4), u, d, 0.5)
    with pytest.raises(ValueError, match=r"u must have shape \(2,\)"):
        column_ekf.step(state, np.zeros(30), np.zeros(3), d, 0.5)
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        column_ekf.step(state, np.zeros(30), u, d, 0.0)


def test_non_finite_measurement_raises(column_ekf, column):
    y = np.asarray(column.measurements(column_ekf.z0, column.d_nominal)).copy()
    y[4] = np.nan  # T5, a selected measurement
    with pytest.raises(eqx.EquinoxRuntimeError, match="y is not finite"):
        column_ekf.step(column_ekf.init(), y, column.u_nominal, column.d_nominal, 0.5)


def test_diverging_estimate_raises(column):
    # An overconfident filter (tiny P0) started far from the truth: the first innovation is
    # hundreds of standard deviations; with nis_limit set that is raised, not propagated.
    ekf = ExtendedKalmanFilter(column, TEMPERATURES, P0=np.full(50, 1e-12), nis_limit=400.0)
    y = column.measurements(column.initial_state(), column.d_nominal)
    with pytest.raises(eqx.EquinoxRuntimeError, match="the estimate diverged"):
        ekf.update(ekf.init(), y, column.d_nominal)
