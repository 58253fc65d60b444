"""The exothermic CSTR, the second plant: its model, its CasADi twin, the NMPC and a trained
policy on it (docs/plants.md).

Tolerances: the JAX and CasADi right-hand sides evaluate the same expressions in the same
order, so they agree to round-off (1e-12 relative). The NMPC discretises with one implicit-Euler
step per 6-s sample; it leaves a small steady offset from the set point because the stage cost
also charges T_c − T_c⁰ (≈ 2e-3 mol/L after the disturbance step below), hence the 5e-3 band.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax.cstr import CSTR
from distil_jax.nmpc import NMPC
from distil_jax.nmpc.model import casadi_measurements, casadi_rhs, casadi_stage_cost

DT = 0.1  # NMPC sample time, min (6 s): the unstable mode (≈ 2.8 /min) needs h·λ well below 1
HORIZON = 5.0  # min: the closed-loop objective's horizon, in training and in the comparison
OPTIONS = dj.SolverOptions(max_steps=2048)  # a runaway transient is stiff
# Four start states and constant disturbances [C_Af, T_f] within the plant's ranges.
EVAL_Z = np.array([[0.4, 345.0], [0.6, 355.0], [0.45, 358.0], [0.55, 342.0]])
EVAL_D = np.array([[1.1, 355.0], [0.9, 345.0], [1.0, 360.0], [1.05, 340.0]])


@pytest.fixture(scope="module")
def cstr():
    return CSTR()


def test_exported_and_sizes(cstr):
    assert dj.CSTR is CSTR and isinstance(cstr, dj.AbstractPlant)
    assert (cstr.n_states, cstr.n_inputs, cstr.n_disturbances, cstr.n_measurements) == (2, 1, 2, 4)


def test_operating_point_is_the_textbook_unstable_steady_state(cstr):
    z, u = cstr.operating_point()
    # Seborg et al.: C_A = 0.5 mol/L, T = 350 K, T_c = 300 K.
    np.testing.assert_allclose(z, [0.5, 350.0], atol=2e-3)
    np.testing.assert_allclose(u, [300.0], atol=2e-3)
    np.testing.assert_array_equal(cstr.u_nominal, u)
    np.testing.assert_allclose(cstr.rhs(z, u, cstr.d_nominal), 0.0, atol=1e-10)
    np.testing.assert_allclose(cstr.steady_state(), cstr.initial_state(), rtol=1e-12)
    jac = jax.jacfwd(lambda z: cstr.rhs(z, u, cstr.d_nominal))(z)
    assert np.max(np.linalg.eigvals(np.asarray(jac)).real) > 2.0  # open-loop unstable
    # The same T_c also holds the low-conversion steady state (C_A ≈ 0.877, T ≈ 324.5 K).
    low = cstr.steady_state(z_guess=jnp.array([0.9, 320.0]))
    np.testing.assert_allclose(low, [0.8773, 324.5], atol=0.03)
    jac = jax.jacfwd(lambda z: cstr.rhs(z, u, cstr.d_nominal))(low)
    assert np.max(np.linalg.eigvals(np.asarray(jac)).real) < 0


def test_jax_and_casadi_models_agree(cstr):
    f, ell, h = casadi_rhs(cstr), casadi_stage_cost(cstr), casadi_measurements(cstr)
    rng = np.random.default_rng(0)
    for _ in range(20):
        z = np.array([rng.uniform(0.0, 1.0), rng.uniform(300.0, 420.0)])
        u = rng.uniform(cstr.u_min, cstr.u_max)
        d = rng.uniform(cstr.d_min, cstr.d_max)
        for ca_value, jax_value in (
            (f(z, u, d), cstr.rhs(z, u, d)),
            (ell(z, u), cstr.stage_cost(z, u)),
            (h(z, d), cstr.measurements(z, d)),
        ):
            np.testing.assert_allclose(
                np.asarray(ca_value).ravel(), np.asarray(jax_value).ravel(), rtol=1e-12, atol=1e-14
            )


def test_batch_forms_equal_members(cstr):
    z = jnp.array([[0.4, 0.6, 0.9], [340.0, 355.0, 330.0]])
    u = jnp.array([[290.0, 300.0, 310.0]])
    d = jnp.array([[0.9, 1.0, 1.1], [345.0, 350.0, 360.0]])
    for b in range(3):
        np.testing.assert_array_equal(
            cstr.rhs_batch(z, u, d)[:, b], cstr.rhs(z[:, b], u[:, b], d[:, b])
        )
        np.testing.assert_array_equal(
            cstr.measurements_batch(z, d)[:, b], cstr.measurements(z[:, b], d[:, b])
        )


def test_bad_values_are_refused(cstr):
    with pytest.raises(ValueError, match=r"CA_sp must lie in \(0, C_Af⁰\)"):
        CSTR(CA_sp=1.2)
    with pytest.raises(ValueError, match="strictly inside"):
        CSTR(Tc_min=301.0)
    with pytest.raises(ValueError, match="'k0' must be > 0"):
        CSTR(k0=0.0)
    with pytest.raises(ValueError, match="need d_min <= d_nominal <= d_max"):
        CSTR(d_nominal=(1.0, 370.0))
    with pytest.raises(ValueError, match="z0: state 0 .* is not physical"):
        dj.simulate_sampled(
            cstr, NMPC(cstr, sample_time=DT, horizon=1.0), cstr.d_nominal, [-0.1, 350.0], 1.0
        )
    with pytest.raises(ValueError, match=r"CAf = -1.0 \(row 0\) must be finite"):
        cstr.check_disturbance_values(np.array([-1.0, 350.0]))


def test_policy_maps_into_the_input_bounds_and_starts_at_the_nominal_input(cstr):
    policy = dj.MLPPolicy(cstr, jax.random.PRNGKey(0), width=10)
    y = cstr.measurements(cstr.initial_state(), cstr.d_nominal)
    u = policy(y)
    assert cstr.u_min[0] < u[0] < cstr.u_max[0]
    assert abs(float(u[0]) - float(cstr.u_nominal[0])) < 5.0
    std, bound = cstr.noise_std_bound()
    assert std.shape == bound.shape == (4,) and np.all(bound == 3 * std)


def test_nmpc_tracks_the_set_point_after_a_disturbance_step(cstr):
    seq = dj.DisturbanceSequence(
        jnp.array([0.0, 1.0, 6.0]), jnp.array([[1.0, 350.0], [1.1, 355.0], [1.1, 355.0]])
    )
    ctrl = NMPC(cstr, sample_time=DT, horizon=HORIZON)
    res = dj.simulate_sampled(cstr, ctrl, seq, cstr.initial_state(), 6.0, dt=DT, cost_start=0.0)
    assert ctrl.n_failures == 0
    assert np.all(res.u >= 280.0) and np.all(res.u <= 320.0)
    # The step moves the reactor off its set point ...
    assert np.abs(res.z[:, 0] - 0.5).max() > 1e-3
    # ... and the NMPC brings C_A back within 5e-3 mol/L by 3 min and holds it (an unstable
    # steady state: without feedback the reactor leaves it).
    late = res.t >= 4.0
    assert np.all(np.abs(res.z[late, 0] - 0.5) < 5e-3), res.z[late, 0]
    # Its steady input is the set point's T_c at the new disturbance.
    np.testing.assert_allclose(
        res.u[-1], cstr.operating_point(jnp.array([1.1, 355.0]))[1], atol=1.0
    )


def _nmpc_objectives(cstr) -> np.ndarray:
    out = []
    for z0, d in zip(EVAL_Z, EVAL_D, strict=True):
        ctrl = NMPC(cstr, sample_time=DT, horizon=HORIZON)
        res = dj.simulate_sampled(cstr, ctrl, d, z0, HORIZON, dt=DT, cost_start=0.0)
        assert ctrl.n_failures == 0
        out.append(res.total_objective)
    return np.asarray(out)


def _policy_objectives(cstr, policy) -> np.ndarray:
    J, ok = dj.batch_objective(
        cstr,
        policy,
        jnp.asarray(EVAL_Z),
        jnp.zeros((4, 4)),
        jnp.asarray(EVAL_D),
        HORIZON,
        options=OPTIONS,
    )
    assert np.all(ok)
    return np.asarray(J)


@pytest.mark.slow
def test_trained_policy_beats_the_untrained_one_and_nears_the_nmpc(cstr):
    """300 RMSProp steps of 4 closed-loop trajectories each, from states around the set point,
    each disturbance drawn from 15 levels of its range, no noise. Objectives over 5 min from
    four start-and-disturbance cases: the policies in the continuous loop (the training's
    objective), the NMPC sampled every 6 s."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    starts = jnp.stack(
        [
            jax.random.uniform(k1, (64,), minval=0.4, maxval=0.6),
            jax.random.uniform(k2, (64,), minval=345.0, maxval=355.0),
        ],
        axis=1,
    )
    config = dj.TrainingConfig(
        preset="cstr",
        width=10,
        schedule=((300, 4),),
        horizon=HORIZON,
        learning_rate=3e-2,
        noise=False,
        solver=OPTIONS,
    )
    result = dj.train(cstr, config, starts, seed=0, progress=False)
    assert result.n_skipped == 0
    untrained = _policy_objectives(cstr, result.initial_policy)
    trained = _policy_objectives(cstr, result.policy)
    nmpc = _nmpc_objectives(cstr)
    # The untrained policy (u ≈ T_c⁰ everywhere) lets the reactor leave the unstable set point.
    assert untrained.sum() > 30 * trained.sum(), (untrained, trained)
    # The trained policy comes within a factor of 3 of the NMPC (which sees the state exactly).
    assert trained.sum() < 3 * nmpc.sum(), (trained, nmpc)
